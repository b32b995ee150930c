/* A stand-in for Interface's GPG-3300 (DA) and GPG-6204 (counter) Linux libraries, for tests.
 * Same exported names and C signatures as the hardware notes give; records what it is asked,
 * and has hooks (Stub*) to read the last DA output, set the counter and inject failures. */
#include <string.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <fcntl.h>
#include <unistd.h>
#include <sys/file.h>

typedef struct { unsigned long ulChNo; unsigned long ulRange; } DASMPLCHREQ;
typedef struct { unsigned long v[9]; } DABOARDSPEC;

static int da_open = 0, pc_open = 0;
static unsigned short last_code = 0;
static unsigned long last_ch = 0, last_range = 0, last_n = 0;
static unsigned long counter = 0;
static unsigned int mode = 0; static int direction = -1;
static long outputs = 0;
static char fail_name[64] = ""; static unsigned int fail_code = 0;
static unsigned long resolution = 16, channels = 2;

static unsigned int check(const char *fn) {
    if (fail_code && strcmp(fn, fail_name) == 0) { unsigned int c = fail_code; fail_code = 0; return c; }
    return 0;
}

/* One process at a time per DA device, as docs/hardware.md assumes of the vendor's driver: a lock
 * file per device in $PEX_STUB_DIR (default /tmp); a second DaOpen, from this process or another,
 * fails with 0xC0000011 while the first holds it. */
static int da_lock_fd = -1;
static FILE *da_log = NULL;
unsigned int DaOpen(int dev) {
    unsigned int rc = check("DaOpen"); if (rc) return rc;
    char path[512]; const char *dir = getenv("PEX_STUB_DIR");
    snprintf(path, sizeof path, "%s/pex-stub-da-%d.lock", dir ? dir : "/tmp", dev);
    int fd = open(path, O_RDWR | O_CREAT | O_CLOEXEC, 0600);
    if (fd < 0) return 0xC0000012u;
    if (flock(fd, LOCK_EX | LOCK_NB) != 0) { close(fd); return 0xC0000011u; }
    da_lock_fd = fd; da_open = 1;
    /* every DA output as "t_s code" (CLOCK_MONOTONIC), flushed at once: readable after a kill */
    const char *logp = getenv("PEX_STUB_DA_LOG");
    if (logp && !da_log) da_log = fopen(logp, "a");
    return 0;
}
unsigned int DaClose(int dev) {
    unsigned int rc = check("DaClose"); da_open = 0;
    if (da_lock_fd >= 0) { close(da_lock_fd); da_lock_fd = -1; }
    return rc;
}
unsigned int DaGetDeviceInfo(int dev, DABOARDSPEC *spec) {
    unsigned int rc = check("DaGetDeviceInfo"); if (rc) return rc;
    memset(spec, 0, sizeof *spec); spec->v[3] = channels; spec->v[4] = resolution; return 0;
}
unsigned int DaOutputDA(int dev, unsigned long n, DASMPLCHREQ *req, void *data) {
    unsigned int rc = check("DaOutputDA"); if (rc) return rc;
    if (!da_open) return 0xC0000010u;
    last_n = n; last_ch = req[0].ulChNo; last_range = req[0].ulRange;
    last_code = ((unsigned short *)data)[0]; outputs++;
    if (da_log) {
        struct timespec ts; clock_gettime(CLOCK_MONOTONIC, &ts);
        fprintf(da_log, "%ld.%09ld %u\n", (long)ts.tv_sec, ts.tv_nsec, (unsigned)last_code); fflush(da_log);
    }
    return 0;
}
unsigned int PencOpen(int dev, unsigned long flags) { unsigned int rc = check("PencOpen"); if (!rc) pc_open = 1; return rc; }
unsigned int PencClose(int dev) { pc_open = 0; return check("PencClose"); }
unsigned int PencReset(int dev, int ch) { counter = 0; return check("PencReset"); }
unsigned int PencSetMode(int dev, int ch, unsigned int m, int dir, int equal, int latch) {
    mode = m; direction = dir; return check("PencSetMode");
}
unsigned int PencSetCounter(int dev, int ch, unsigned long value) { counter = value & 0xFFFFFFFFul; return check("PencSetCounter"); }
unsigned int PencGetCounter(int dev, int ch, unsigned long *value) {
    unsigned int rc = check("PencGetCounter"); if (rc) return rc;
    if (!pc_open) return 0xC0000020u;
    *value = counter; return 0;
}

/* ---- test hooks ---- */
unsigned short StubLastCode(void) { return last_code; }
unsigned long StubLastChannel(void) { return last_ch; }
unsigned long StubLastRange(void) { return last_range; }
unsigned long StubLastCount(void) { return last_n; }
long StubOutputs(void) { return outputs; }
int StubDaOpen(void) { return da_open; }
int StubCounterOpen(void) { return pc_open; }
unsigned int StubMode(void) { return mode; }
int StubDirection(void) { return direction; }
void StubSetCounterRaw(unsigned long v) { counter = v & 0xFFFFFFFFul; }
void StubFailNext(const char *fn, unsigned int code) { strncpy(fail_name, fn, sizeof fail_name - 1); fail_code = code; }
void StubSetBoard(unsigned long res, unsigned long ch) { resolution = res; channels = ch; }
