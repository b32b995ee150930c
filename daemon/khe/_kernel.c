/* The compiled arithmetic kernel of khe.kernel: the per-ciphertext loops of khe.fast, in C on GMP.
 *
 * It computes exactly what khe/fast.py computes (tests/test_kernel.py proves both equal to the
 * textbook oracle), with three changes of *where*, never of *what*:
 *   - numbers live in GMP's mpz_t for a whole batch.  The GIL is kept while a batch runs (a
 *     batch is at most a few milliseconds): the loop's thread is the one that matters, and a
 *     released GIL would let a helper thread (log writer, metrics server) take it and make the
 *     loop wait for it back.  Releasing it made no measurable difference here either way;
 *   - SHA-256 (for Γ and f) runs here, on the same fixed-width big-endian bytes;
 *   - the six public bases g0, g1, s, ŝ, s̃0, s̃1 have fixed-base tables, so g^ω costs about
 *     ⌈|q|/w⌉ multiplications instead of a full exponentiation;
 *   - where the CPU allows, single products use MULX/ADX and batches (Dec, verify, eval_many)
 *     run eight ciphertexts at a time on AVX-512 IFMA lanes; `arith` says which, and
 *     `Group(arith="mpn")` turns both off so that tests can prove the paths equal.
 *
 * Numbers cross the boundary as Python ints (never as gmpy2 objects: gmpy2's wheels carry their
 * own GMP, and two GMPs must never share one number).  This file links the system's libgmp.
 *
 * Every input a caller gives may come from an adversary: a wrong type, a negative or too-wide
 * integer, a short η are answered with ⊥ (None), never with an exception or a crash.  A caller's
 * misuse (a list changed by an __index__ while it is read, a Group used before or after a failed
 * __init__, a second __init__) is answered with a Python exception or a well-defined answer, never
 * a crash either: lists are read through a snapshot, η is copied before any __index__ runs, and
 * every method checks that __init__ succeeded (tests/test_kernel_misuse.py, and under ASan and
 * UBSan at 40 to 3072 bits in tests/test_kernel_sanitizers.py).  The AVX-512 functions run only
 * where the lanes are in use, so one build runs on any x86-64 at any optimisation level.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <gmp.h>
#include <stdint.h>
#include <string.h>

/* ---- SHA-256 (FIPS 180-4), written for this kernel and tested against hashlib ---------------- */
typedef struct {
    uint32_t h[8];
    uint64_t length; /* bytes hashed so far */
    unsigned char block[64];
    size_t used;
} sha256_ctx;

static const uint32_t K256[64] = {
    0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
    0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
    0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
    0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
    0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
    0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
    0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
    0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2,
};

#define ROTR(x, n) (((x) >> (n)) | ((x) << (32 - (n))))

static void sha256_block(uint32_t h[8], const unsigned char *b) {
    uint32_t w[64];
    for (int t = 0; t < 16; t++)
        w[t] = (uint32_t)b[4 * t] << 24 | (uint32_t)b[4 * t + 1] << 16 | (uint32_t)b[4 * t + 2] << 8 | b[4 * t + 3];
    for (int t = 16; t < 64; t++) {
        uint32_t s0 = ROTR(w[t - 15], 7) ^ ROTR(w[t - 15], 18) ^ (w[t - 15] >> 3);
        uint32_t s1 = ROTR(w[t - 2], 17) ^ ROTR(w[t - 2], 19) ^ (w[t - 2] >> 10);
        w[t] = w[t - 16] + s0 + w[t - 7] + s1;
    }
    uint32_t a = h[0], bb = h[1], c = h[2], d = h[3], e = h[4], f = h[5], g = h[6], hh = h[7];
    for (int t = 0; t < 64; t++) {
        uint32_t t1 = hh + (ROTR(e, 6) ^ ROTR(e, 11) ^ ROTR(e, 25)) + ((e & f) ^ (~e & g)) + K256[t] + w[t];
        uint32_t t2 = (ROTR(a, 2) ^ ROTR(a, 13) ^ ROTR(a, 22)) + ((a & bb) ^ (a & c) ^ (bb & c));
        hh = g; g = f; f = e; e = d + t1; d = c; c = bb; bb = a; a = t1 + t2;
    }
    h[0] += a; h[1] += bb; h[2] += c; h[3] += d; h[4] += e; h[5] += f; h[6] += g; h[7] += hh;
}

static void sha256_init(sha256_ctx *s) {
    static const uint32_t iv[8] = {0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a,
                                   0x510e527f, 0x9b05688c, 0x1f83d9ab, 0x5be0cd19};
    memcpy(s->h, iv, sizeof iv);
    s->length = 0;
    s->used = 0;
}

static void sha256_update(sha256_ctx *s, const unsigned char *data, size_t n) {
    s->length += n;
    while (n > 0) {
        size_t take = 64 - s->used < n ? 64 - s->used : n;
        memcpy(s->block + s->used, data, take);
        s->used += take; data += take; n -= take;
        if (s->used == 64) { sha256_block(s->h, s->block); s->used = 0; }
    }
}

static void sha256_final(sha256_ctx *s, unsigned char out[32]) {
    uint64_t bits = s->length * 8;
    unsigned char pad = 0x80, zero = 0, len[8];
    sha256_update(s, &pad, 1);
    while (s->used != 56) sha256_update(s, &zero, 1);
    for (int i = 0; i < 8; i++) len[i] = (unsigned char)(bits >> (56 - 8 * i));
    sha256_update(s, len, 8);
    for (int i = 0; i < 8; i++) {
        out[4 * i] = (unsigned char)(s->h[i] >> 24); out[4 * i + 1] = (unsigned char)(s->h[i] >> 16);
        out[4 * i + 2] = (unsigned char)(s->h[i] >> 8); out[4 * i + 3] = (unsigned char)s->h[i];
    }
}

/* ---- Python int <-> mpz_t, through fixed-width big-endian bytes ------------------------------- */
/* 1: converted; 0: not a non-negative integer of at most `width` bytes (the caller answers ⊥). */
static int mpz_from_py(mpz_t out, PyObject *o, unsigned char *buf, size_t width) {
    if (PyBool_Check(o)) return 0; /* the oracle refuses bools as group elements */
    PyObject *v = PyNumber_Index(o);
    if (v == NULL) { PyErr_Clear(); return 0; }
#if PY_VERSION_HEX >= 0x030D0000
    Py_ssize_t need = PyLong_AsNativeBytes(v, buf, (Py_ssize_t)width,
                                           Py_ASNATIVEBYTES_BIG_ENDIAN | Py_ASNATIVEBYTES_UNSIGNED_BUFFER |
                                           Py_ASNATIVEBYTES_REJECT_NEGATIVE);
    Py_DECREF(v);
    if (need < 0) { PyErr_Clear(); return 0; }
    if ((size_t)need > width) return 0;
#else
    int r = _PyLong_AsByteArray((PyLongObject *)v, buf, width, 0, 0);
    Py_DECREF(v);
    if (r < 0) { PyErr_Clear(); return 0; }
#endif
    mpz_import(out, width, 1, 1, 1, 0, buf);
    return 1;
}

static void mpz_to_bytes(unsigned char *buf, const mpz_t x, size_t width) {
    size_t n = (mpz_sizeinbase(x, 2) + 7) / 8;
    if (mpz_sgn(x) == 0) n = 0;
    memset(buf, 0, width - n);
    if (n) mpz_export(buf + (width - n), NULL, 1, 1, 1, 0, x);
}

static PyObject *py_from_mpz(const mpz_t x, unsigned char *buf, size_t width) {
    mpz_to_bytes(buf, x, width);
#if PY_VERSION_HEX >= 0x030D0000
    return PyLong_FromUnsignedNativeBytes(buf, (Py_ssize_t)width, Py_ASNATIVEBYTES_BIG_ENDIAN);
#else
    return _PyLong_FromByteArray(buf, width, 0, 0);
#endif
}

/* A tuple of seq's items, taken once before any of them is converted.  PySequence_Fast hands a list
 * back as itself, and an item's __index__ (which mpz_from_py runs) may shrink or clear that list
 * while the caller still reads it by position: a use after free.  A tuple cannot change and holds
 * a reference to every item.  (The PySequence_Fast_GET_* macros read tuples as well as lists.) */
static PyObject *snapshot(PyObject *seq, const char *what) {
    PyObject *t = PySequence_Tuple(seq);
    if (!t && PyErr_ExceptionMatches(PyExc_TypeError)) { PyErr_Clear(); PyErr_SetString(PyExc_TypeError, what); }
    return t;
}

/* ---- the group: p, q, widths, the hash domains and the fixed-base tables ------------------- */
#define NBASES 6

/* Montgomery multiplication on n-limb numbers (R = 2^(n·GMP_NUMB_BITS)), for the fixed-base tables:
 * mpz_mul + mpz_mod costs several times one step of mpz_powm (which works this way inside). */
typedef struct {
    mp_size_t n;     /* limbs of p */
    mp_limb_t *p;    /* p, n limbs */
    mp_limb_t pinv;  /* −p^(−1) mod 2^GMP_NUMB_BITS */
    int mulx;        /* 2 ≤ n ≤ MULX_MAXN and the CPU has BMI2 and ADX: mont_mul_mulx instead of mpn calls */
} Mont;

static mp_limb_t neg_inverse(mp_limb_t p0) {
    mp_limb_t x = p0; /* p0·p0 ≡ 1 mod 8 for odd p0; each Newton step doubles the correct bits */
    for (int i = 0; i < 6; i++) x *= 2 - p0 * x;
    return (mp_limb_t)0 - x;
}

/* r = t·R^(−1) mod p for the 2n-limb product t of two numbers below p (REDC); t[2n] is scratch. */
static void mont_redc(const Mont *m, mp_limb_t *r, mp_limb_t *t) {
    mp_size_t n = m->n;
    t[2 * n] = 0;
    for (mp_size_t i = 0; i < n; i++) {
        mp_limb_t c = mpn_addmul_1(t + i, m->p, n, t[i] * m->pinv); /* makes t[i] zero */
        mpn_add_1(t + i + n, t + i + n, n + 1 - i, c);
    }
    /* t[n … 2n] < 2p */
    if (t[2 * n] || mpn_cmp(t + n, m->p, n) >= 0) mpn_sub_n(r, t + n, m->p, n);
    else mpn_copyi(r, t + n, n);
}

/* ---- Montgomery products with MULX/ADX at 2 to 6 limbs (keys of 65 to 384 bits) --------------
 * At a few limbs the general path above is call-bound: mpn_mul_n, then n mpn_addmul_1 and
 * mpn_add_1, each a library call on n limbs.  Here the whole CIOS product (Koç et al.: one limb of b
 * at a time, multiplied in and reduced at once, t < 2p throughout) is straight-line code in
 * registers, with MULX and the two carry chains of ADCX/ADOX, one function per width.  Measured
 * beside the mpn path (dependent chains, interleaved, median of 301 blocks): 1.7× faster per
 * product and 1.56× per square at 200 bits; per operation `khe-stage bench-kernel`.  At five and six
 * limbs (a C microbenchmark of dependent products, median of 1001 interleaved blocks, on an AMD EPYC
 * without AVX-512): 1.6–1.7× per product at five, 1.5–1.6× at six; the generated 2- to 4-limb
 * functions run as fast as the hand-written ones they replace (docs/performance.md).  Wider keys
 * keep the mpn path (seven limbs and more were not measured; the published 1536- to 3072-bit groups
 * are 24 to 48 limbs, far past what registers hold).  Used only where the CPU has both instructions
 * (CPUID leaf 7); `Group(arith="mpn")` forces the general path, so that tests can prove both equal. */
#define MULX_MAXN 6 /* the most limbs a MULX product takes (keys of up to 384 bits) */
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__)) && GMP_NUMB_BITS == 64 && GMP_NAIL_BITS == 0
#define KHE_MULX 1
#include <cpuid.h>
#include <immintrin.h>
typedef unsigned long long u64;

static int cpu_has_mulx_adx(void) {
    unsigned a, b, c, d;
    if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return 0;
    return (b & (1u << 8)) && (b & (1u << 19)); /* BMI2 (MULX) and ADX */
}

/* One description of the CIOS product (Koç et al.), spelled out for each width n: LIMBSn(F) is
 * F(0, 1) F(1, 2) … F(n − 1, n), so that every limb is its own variable (the compiler keeps them in
 * registers; the same code as loops over arrays kept them on the stack and ran 2.3× slower at four
 * limbs).  For each limb b_i of b:
 * t += a·b_i, then t += m·p with m = t_0·pinv mod 2^64 (which makes t_0 zero), then t /= 2^64.
 * t < 2p < 2^(64n + 1) after each step, so t takes limbs t_0 … t_n and `top` the carry out of t_n
 * for the one step it exists.  The low halves of the n products go into t_0 … t_(n−1) on one carry
 * chain, the high halves into t_1 … t_n on another (the two chains ADCX and ADOX can run). */
#define LIMBS1(F) F(0, 1)
#define LIMBS2(F) LIMBS1(F) F(1, 2)
#define LIMBS3(F) LIMBS2(F) F(2, 3)
#define LIMBS4(F) LIMBS3(F) F(3, 4)
#define LIMBS5(F) LIMBS4(F) F(4, 5)
#define LIMBS6(F) LIMBS5(F) F(5, 6)

#define CIOS_DECL(j, k) u64 t##j = 0, l##j, h##j;
#define CIOS_A(j, k) const u64 a##j = a[j];
#define CIOS_P(j, k) const u64 p##j = m->p[j];
#define CIOS_MUL_a(j, k) l##j = _mulx_u64(a##j, y, &h##j);           /* (h_j, l_j) = a_j · y */
#define CIOS_MUL_p(j, k) l##j = _mulx_u64(p##j, y, &h##j);           /* (h_j, l_j) = p_j · y */
#define CIOS_LO(j, k) c1 = _addcarryx_u64(c1, t##j, l##j, &t##j);   /* t_j += l_j, chain 1 */
#define CIOS_HI(j, k) c2 = _addcarryx_u64(c2, t##k, h##j, &t##k);   /* t_(j+1) += h_j, chain 2 */
#define CIOS_SHIFT(j, k) t##j = t##k;
#define CIOS_SUB(j, k) bw = _subborrow_u64(bw, t##j, p##j, &l##j);   /* l = t − p */
#define CIOS_OUT(j, k) r[j] = bw ? t##j : l##j;

/* t += x·y over N limbs (x: a or p), the carries out of t_N into top */
#define CIOS_ADD_PRODUCT(N, x, Y)                                                                  \
    do {                                                                                           \
        const u64 y = (Y);                                                                         \
        unsigned char c1 = 0, c2 = 0;                                                              \
        LIMBS##N(CIOS_MUL_##x)                                                                     \
        LIMBS##N(CIOS_LO) c1 = _addcarryx_u64(c1, t##N, 0, &t##N); top += c1;                      \
        LIMBS##N(CIOS_HI) top += c2;                                                               \
    } while (0)

/* mont_mulN_mulx(m, r, a, b): r = a·b·R^(−1) mod p, R = 2^(64N), for N-limb a, b < p (r may alias a
 * or b: every read comes before the first write) */
#define MONT_MUL_MULX(N)                                                                           \
    __attribute__((target("bmi2,adx")))                                                            \
    static void mont_mul##N##_mulx(const Mont *m, mp_limb_t *r, const mp_limb_t *a, const mp_limb_t *b) { \
        LIMBS##N(CIOS_A) LIMBS##N(CIOS_P)                                                          \
        const u64 pinv = m->pinv;                                                                  \
        LIMBS##N(CIOS_DECL) u64 t##N = 0;                                                          \
        _Pragma("GCC unroll 8") for (int i = 0; i < N; i++) {                                      \
            u64 top = 0;                                                                           \
            CIOS_ADD_PRODUCT(N, a, b[i]);                                                          \
            CIOS_ADD_PRODUCT(N, p, t0 * pinv); /* t_0 is now zero */                               \
            LIMBS##N(CIOS_SHIFT) t##N = top;                                                       \
        }                                                                                          \
        unsigned char bw = 0; /* t < 2p: subtract p once unless that borrows */                    \
        LIMBS##N(CIOS_SUB) bw = _subborrow_u64(bw, t##N, 0, &t##N);                                \
        LIMBS##N(CIOS_OUT)                                                                         \
    }

MONT_MUL_MULX(2)
MONT_MUL_MULX(3)
MONT_MUL_MULX(4)
MONT_MUL_MULX(5)
MONT_MUL_MULX(6)

/* the MULX product of m's width (m->mulx set: 2 ≤ n ≤ MULX_MAXN) */
static void mont_mul_mulx(const Mont *m, mp_limb_t *r, const mp_limb_t *a, const mp_limb_t *b) {
    switch (m->n) {
    case 2: mont_mul2_mulx(m, r, a, b); break;
    case 3: mont_mul3_mulx(m, r, a, b); break;
    case 4: mont_mul4_mulx(m, r, a, b); break;
    case 5: mont_mul5_mulx(m, r, a, b); break;
    default: mont_mul6_mulx(m, r, a, b); break;
    }
}
#else
#define KHE_MULX 0
static int cpu_has_mulx_adx(void) { return 0; }
#endif

/* the eight-lane batch products (below) need the same compilers and CPU family */
#define KHE_LANES KHE_MULX

/* r = a·b·R^(−1) mod p for a, b < p (r may alias a or b); t: scratch of 2n + 1 limbs. */
static void mont_mul(const Mont *m, mp_limb_t *r, const mp_limb_t *a, const mp_limb_t *b, mp_limb_t *t) {
#if KHE_MULX
    if (m->mulx) { mont_mul_mulx(m, r, a, b); return; }
#endif
    mpn_mul_n(t, a, b, m->n);
    mont_redc(m, r, t);
}

/* limbs (n, little-endian, zero-padded) of x mod p, times R if `to_mont` */
static void mont_from_mpz(const Mont *m, mp_limb_t *out, const mpz_t x, const mpz_t p, int to_mont) {
    mpz_t t;
    mpz_init(t);
    if (to_mont) mpz_mul_2exp(t, x, (mp_bitcnt_t)m->n * GMP_NUMB_BITS);
    else mpz_set(t, x);
    mpz_mod(t, t, p);
    mp_size_t k = (mp_size_t)mpz_size(t);
    memset(out, 0, sizeof(mp_limb_t) * m->n);
    if (k) memcpy(out, mpz_limbs_read(t), sizeof(mp_limb_t) * k);
    mpz_clear(t);
}

/* the w bits of e (e ≥ 0) from bit `bit` on, read from its limbs (a digit may straddle two) */
static mp_limb_t digit_at(const mpz_t e, size_t bit, size_t w) {
    size_t nlimbs = mpz_size(e), limb = bit / GMP_NUMB_BITS, shift = bit % GMP_NUMB_BITS;
    if (limb >= nlimbs) return 0;
    mp_limb_t d = mpz_getlimbn(e, (mp_size_t)limb) >> shift;
    if (shift + w > GMP_NUMB_BITS && limb + 1 < nlimbs) d |= mpz_getlimbn(e, (mp_size_t)limb + 1) << (GMP_NUMB_BITS - shift);
    return d & (((mp_limb_t)1 << w) - 1);
}

typedef struct {
    int rows, window;  /* entry (r, d) = g^(d · 2^(w·r)) · R mod p, d = 1 … 2^w − 1 */
    mp_limb_t *entries; /* rows × (2^w − 1) × n limbs */
} FixedBase;

#define LANES 8      /* 64-bit lanes of a 512-bit vector */
#define LANES_MAXL 5 /* 52-bit limbs: p of at most 258 bits */
typedef struct {
    int L;                    /* 52-bit limbs of p; 0: batches do not use the lanes */
    uint64_t p52[LANES_MAXL]; /* p */
    uint64_t k0;              /* −p^(−1) mod 2^52 */
    uint64_t one[LANES_MAXL]; /* R mod p, R = 2^(52L) */
} Lanes;

/* ---- the group: p, q, widths, the hash domains and the fixed-base tables ------------------- */
typedef struct {
    PyObject_HEAD
    mpz_t p, q;
    size_t width;
    unsigned char *gamma_domain, *f_domain;
    size_t gamma_len, f_len;
    int have_bases, have_numbers;
    /* ready: __init__ succeeded, so p, q, width, mont, lanes and the domains agree (every method
     * checks it: an object from Group.__new__ alone, or one whose __init__ failed, has none of them);
     * initialising: an __init__ is running (a base's __index__ may call __init__ again) */
    int ready, initialising;
    Mont mont;
    Lanes lanes;
    FixedBase fb[NBASES];
} Group;

typedef struct { /* scratch of one call: never shared between threads */
    mpz_t a, b, c, t;
    unsigned char *buf;
    mp_limb_t *limbs; /* 4n + 1: accumulator, one, and mont_mul's 2n + 1 */
} Scratch;

static int scratch_init(Scratch *s, Group *g) {
    s->buf = PyMem_Malloc(4 * g->width + 64 + g->gamma_len + g->f_len);
    s->limbs = PyMem_Malloc(sizeof(mp_limb_t) * (4 * (size_t)g->mont.n + 2));
    if (!s->buf || !s->limbs) { PyMem_Free(s->buf); PyMem_Free(s->limbs); PyErr_NoMemory(); return 0; }
    mpz_inits(s->a, s->b, s->c, s->t, NULL);
    return 1;
}

static void scratch_free(Scratch *s) {
    mpz_clears(s->a, s->b, s->c, s->t, NULL);
    PyMem_Free(s->buf);
    PyMem_Free(s->limbs);
}

static void fixed_base_free(FixedBase *f) {
    PyMem_Free(f->entries);
    f->entries = NULL;
}

static int fixed_base_build(Group *g, FixedBase *f, const mpz_t base, int window) {
    const Mont *m = &g->mont;
    mp_size_t n = m->n;
    size_t per = ((size_t)1 << window) - 1;
    f->window = window;
    f->rows = (int)((mpz_sizeinbase(g->q, 2) + window - 1) / window);
    f->entries = PyMem_Malloc(sizeof(mp_limb_t) * n * per * f->rows);
    mp_limb_t *row_base = PyMem_Malloc(sizeof(mp_limb_t) * (3 * n + 1));
    if (!f->entries || !row_base) { PyMem_Free(f->entries); f->entries = NULL; PyMem_Free(row_base); PyErr_NoMemory(); return 0; }
    mp_limb_t *t = row_base + n;
    mont_from_mpz(m, row_base, base, g->p, 1);
    for (int r = 0; r < f->rows; r++) {
        mp_limb_t *row = f->entries + (size_t)r * per * n;
        mpn_copyi(row, row_base, n);
        for (size_t d = 1; d < per; d++) mont_mul(m, row + d * n, row + (d - 1) * n, row_base, t);
        mont_mul(m, row_base, row + (per - 1) * n, row_base, t); /* next row's base: row_base^(2^w) */
    }
    PyMem_Free(row_base);
    return 1;
}

/* out = base^e for 0 ≤ e < 2^(w·rows): one table entry per non-zero w-bit digit of e. */
static void fixed_base_pow(Group *g, Scratch *s, const FixedBase *f, mpz_t out, const mpz_t e) {
    const Mont *m = &g->mont;
    mp_size_t n = m->n;
    size_t per = ((size_t)1 << f->window) - 1, w = (size_t)f->window;
    mp_limb_t *acc = s->limbs, *one = s->limbs + n, *t = s->limbs + 2 * n;
    int started = 0;
    /* First every entry this power will read is asked for, then the products run.  The six tables
     * (⌈|q|/w⌉ rows of 2^w − 1 entries each: 2.4 MB at 320 bits) outgrow the caches, and a product
     * that loads its entry as it starts waits for memory each time: at 320 bits, perf put half of
     * `randomizers`' time on that one load.  A prefetch changes no result. */
    for (int r = 0; r < f->rows && (size_t)r * w < mpz_size(e) * GMP_NUMB_BITS; r++) {
        mp_limb_t d = digit_at(e, (size_t)r * w, w);
        if (!d) continue;
        const char *entry = (const char *)(f->entries + ((size_t)r * per + d - 1) * n);
        __builtin_prefetch(entry);
        __builtin_prefetch(entry + sizeof(mp_limb_t) * n - 1); /* an entry may straddle two cache lines */
    }
    for (int r = 0; r < f->rows && (size_t)r * w < mpz_size(e) * GMP_NUMB_BITS; r++) {
        mp_limb_t d = digit_at(e, (size_t)r * w, w);
        if (!d) continue;
        const mp_limb_t *entry = f->entries + ((size_t)r * per + d - 1) * n;
        if (started) mont_mul(m, acc, acc, entry, t);
        else { mpn_copyi(acc, entry, n); started = 1; }
    }
    if (!started) { mpz_set_ui(out, 1); return; }
    memset(one, 0, sizeof(mp_limb_t) * n);
    one[0] = 1;
    mont_mul(m, acc, acc, one, t); /* out of Montgomery form */
    mpz_import(out, (size_t)n, -1, sizeof(mp_limb_t), 0, 0, acc);
}

/* r = a² · R^(−1) mod p: mont_mul with GMP's squaring (cheaper than a general product); at the
 * MULX widths the general MULX product is faster still than mpn_sqr plus REDC. */
static void mont_sqr(const Mont *m, mp_limb_t *r, const mp_limb_t *a, mp_limb_t *t) {
#if KHE_MULX
    if (m->mulx) { mont_mul_mulx(m, r, a, a); return; }
#endif
    mpn_sqr(t, a, m->n);
    mont_redc(m, r, t);
}

/* ---- one base, several exponents (Dec: x0^α, x0^κ̂, x0^(τ0+δτ1), x0^(q−κ)) ----------------------
 * Each mpz_powm would square its way up from x0 on its own: about |q| squarings per exponent.
 * Here one chain c_j = x0^(2^(w·j)) (|q| squarings in all) serves every exponent, and each
 * exponent e = Σ d_j 2^(w·j) is then Yao's product: bucket B_d = Π_{j: d_j = d} c_j, and
 * x0^e = Π_d B_d^d, taken as a running product from d = 2^w − 1 down to 1 (2 · (2^w − 1)
 * multiplications more).  At 200 bits, w = 4: about 200 + 4 · (47 + 30) = 508 modular products for
 * four exponents, against 4 · ~245 for four mpz_powm.  Like mpz_powm it is not constant-time in the
 * exponent (the threat model of this loop is the network, not a local timing observer). */
#define SHARED_W 4
#define SHARED_BUCKETS ((1 << SHARED_W) - 1)

typedef struct {
    int rows;            /* ⌈|q| / w⌉ */
    mp_limb_t *chain;    /* rows × n: c_j in Montgomery form */
    mp_limb_t *buckets;  /* SHARED_BUCKETS × n */
    mp_limb_t *acc, *run, *one, *t; /* n, n, n, 2n + 1 */
} SharedBase;

static int shared_base_init(Group *g, SharedBase *sb) {
    mp_size_t n = g->mont.n;
    sb->rows = (int)((mpz_sizeinbase(g->q, 2) + SHARED_W - 1) / SHARED_W);
    sb->chain = PyMem_Malloc(sizeof(mp_limb_t) * n * ((size_t)sb->rows + SHARED_BUCKETS + 5) + sizeof(mp_limb_t));
    if (!sb->chain) { PyErr_NoMemory(); return 0; }
    sb->buckets = sb->chain + (size_t)sb->rows * n;
    sb->acc = sb->buckets + (size_t)SHARED_BUCKETS * n;
    sb->run = sb->acc + n;
    sb->one = sb->run + n;
    sb->t = sb->one + n;
    memset(sb->one, 0, sizeof(mp_limb_t) * n);
    sb->one[0] = 1;
    return 1;
}

static void shared_base_free(SharedBase *sb) { PyMem_Free(sb->chain); }

/* the chain for base x (0 < x < p) */
static void shared_base_set(Group *g, SharedBase *sb, const mpz_t x) {
    const Mont *m = &g->mont;
    mp_size_t n = m->n;
    mont_from_mpz(m, sb->chain, x, g->p, 1);
    for (int j = 1; j < sb->rows; j++) {
        mp_limb_t *c = sb->chain + (size_t)j * n;
        mont_sqr(m, c, c - n, sb->t);
        for (int k = 1; k < SHARED_W; k++) mont_sqr(m, c, c, sb->t);
    }
}

/* out = x^e for the chain's x (base: the same x as an mpz, for exponents outside 0 ≤ e < 2^(w·rows),
 * which a well-formed key never has) */
static void shared_base_pow(Group *g, SharedBase *sb, mpz_t out, const mpz_t base, const mpz_t e) {
    const Mont *m = &g->mont;
    mp_size_t n = m->n;
    if (mpz_sgn(e) < 0 || mpz_sizeinbase(e, 2) > (size_t)sb->rows * SHARED_W) {
        mpz_powm(out, base, e, g->p);
        return;
    }
    unsigned used = 0; /* bit d − 1: bucket d holds a product */
    for (int j = 0; j < sb->rows && (size_t)j * SHARED_W < mpz_size(e) * GMP_NUMB_BITS; j++) {
        mp_limb_t d = digit_at(e, (size_t)j * SHARED_W, SHARED_W);
        if (!d) continue;
        mp_limb_t *b = sb->buckets + (d - 1) * n;
        if (used & (1u << (d - 1))) mont_mul(m, b, b, sb->chain + (size_t)j * n, sb->t);
        else { mpn_copyi(b, sb->chain + (size_t)j * n, n); used |= 1u << (d - 1); }
    }
    if (!used) { mpz_set_ui(out, 1); return; }
    int run_started = 0, acc_started = 0;
    for (int d = SHARED_BUCKETS; d >= 1; d--) { /* acc = Π_d B_d^d as Σ over d of the running product */
        if (used & (1u << (d - 1))) {
            if (run_started) mont_mul(m, sb->run, sb->run, sb->buckets + (d - 1) * n, sb->t);
            else { mpn_copyi(sb->run, sb->buckets + (d - 1) * n, n); run_started = 1; }
        }
        if (!run_started) continue;
        if (acc_started) mont_mul(m, sb->acc, sb->acc, sb->run, sb->t);
        else { mpn_copyi(sb->acc, sb->run, n); acc_started = 1; }
    }
    mont_mul(m, sb->acc, sb->acc, sb->one, sb->t); /* out of Montgomery form */
    mpz_import(out, (size_t)n, -1, sizeof(mp_limb_t), 0, 0, sb->acc);
}

/* out = x^e mod p (0 < x < p, e ≥ 0), one base, one exponent (Eval's and verify's T1^δ).  With the
 * 4-limb MULX product: a fixed-window (w = 4) Montgomery power, about 14 + |e| + |e|/4 products;
 * elsewhere mpz_powm, which beat it at one exponent at 2 and 3 limbs (`khe-stage bench-kernel`:
 * 0.95× and 0.87× at 120 and 160 bits) and at 5 and 6 limbs (0.96× and 0.85× at 320 and 384 bits,
 * eval_online_1, AMD EPYC: GMP's own squaring and REDC are in assembly there), and beats the general
 * mont_mul path everywhere. */
static void pow_var(Group *g, mpz_t out, const mpz_t x, const mpz_t e) {
#if KHE_MULX
    const Mont *m = &g->mont;
    if (m->mulx && m->n == 4 && mpz_sgn(e) >= 0) { /* elsewhere mpz_powm was faster (bench-kernel) */
        mp_limb_t tbl[15][4], acc[4], one[4] = {1, 0, 0, 0};
        size_t bits = mpz_sizeinbase(e, 2);
        if (mpz_sgn(e) == 0) { mpz_set_ui(out, 1); return; }
        mont_from_mpz(m, tbl[0], x, g->p, 1);
        for (int d = 1; d < 15; d++) mont_mul_mulx(m, tbl[d], tbl[d - 1], tbl[0]);
        size_t j = (bits + 3) / 4;  /* digits; the top one is non-zero */
        mp_limb_t d = digit_at(e, 4 * (j - 1), 4);
        memcpy(acc, tbl[d - 1], sizeof acc);
        while (j-- > 1) {
            for (int k = 0; k < 4; k++) mont_mul_mulx(m, acc, acc, acc);
            d = digit_at(e, 4 * (j - 1), 4);
            if (d) mont_mul_mulx(m, acc, acc, tbl[d - 1]);
        }
        mont_mul_mulx(m, acc, acc, one); /* out of Montgomery form */
        mpz_import(out, (size_t)m->n, -1, sizeof(mp_limb_t), 0, 0, acc);
        return;
    }
#endif
    mpz_powm(out, x, e, g->p);
}

/* δ = Γ(x0, x1, ε, π̂) mod q, into out. */
static void gamma_hash(Group *g, Scratch *s, mpz_t out, const mpz_t x0, const mpz_t x1, const mpz_t eps, const mpz_t ph) {
    size_t w = g->width;
    unsigned char *b = s->buf, digest[32];
    memcpy(b, g->gamma_domain, g->gamma_len);
    mpz_to_bytes(b + g->gamma_len, x0, w);
    mpz_to_bytes(b + g->gamma_len + w, x1, w);
    mpz_to_bytes(b + g->gamma_len + 2 * w, eps, w);
    mpz_to_bytes(b + g->gamma_len + 3 * w, ph, w);
    sha256_ctx c;
    sha256_init(&c);
    sha256_update(&c, b, g->gamma_len + 4 * w);
    sha256_final(&c, digest);
    mpz_import(out, 32, 1, 1, 1, 0, digest);
    mpz_mod(out, out, g->q);
}

/* η = f(z) into out[32]. */
static void f_hash(Group *g, Scratch *s, unsigned char out[32], const mpz_t z) {
    unsigned char *b = s->buf;
    memcpy(b, g->f_domain, g->f_len);
    mpz_to_bytes(b + g->f_len, z, g->width);
    sha256_ctx c;
    sha256_init(&c);
    sha256_update(&c, b, g->f_len + g->width);
    sha256_final(&c, out);
}

/* ---- eight lanes: AVX-512 IFMA Montgomery products for batches (Dec, verification, Eval) ------
 * A batch's ciphertexts go through the same sequence of products, so eight of them run at once,
 * one per 64-bit lane of a 512-bit vector, with VPMADD52LUQ/HUQ (52 × 52-bit products, low and high
 * halves added to 64-bit lanes).  A number is L limbs of 52 bits, R = 2^(52L); p < 2^(52L − 2)
 * (4p < R), so a Montgomery product of two numbers below 2p is below 2p and never needs the final
 * subtraction (Gueron and Krasnov's "almost Montgomery multiplication"); a number leaves the lanes
 * through a product with 1, which lands below p.  Operand scanning as in the scalar CIOS product:
 * for each limb b_i, X += a·b_i, y = X_0·k0 mod 2^52, X += y·p, X >>= 52 — the accumulators are
 * 64-bit lanes, so carries wait until the end (at most 4L + 1 52-bit terms meet in one lane).
 * Measured beside the 4-limb MULX product (dependent chains, a C microbenchmark): ~5 ns against
 * ~20–35 ns per product at 200 bits; per operation `khe-stage bench-kernel` ("ifma" against
 * "mulx": 2.17× on Dec, 2.42× on verify, 1.70× on a part's Evals).  Used where the CPU has AVX512F
 * and AVX512IFMA and the OS saves the ZMM state (CPUID leaves 1 and 7, XGETBV); `arith="mulx"` or
 * `"mpn"` turns it off, so tests prove the paths equal. */
#if KHE_LANES
#define LANE_TARGET __attribute__((target("avx512f,avx512ifma")))
#define M52 (((uint64_t)1 << 52) - 1)
#define LANE_W 4                       /* the shared chain's digit width, as SHARED_W */
#define LANE_ROWS ((52 * LANES_MAXL + LANE_W - 1) / LANE_W)

static int cpu_has_ifma(void) {
    unsigned a, b, c, d;
    if (!__get_cpuid(1, &a, &b, &c, &d) || !(c & (1u << 27))) return 0; /* OSXSAVE: XGETBV is usable */
    unsigned lo, hi;
    __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
    if ((lo & 0xe6) != 0xe6) return 0; /* the OS saves SSE, AVX, opmask and both halves of ZMM */
    if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return 0;
    return (b & (1u << 16)) && (b & (1u << 21)); /* AVX512F and AVX512IFMA */
}

typedef __m512i Vec[LANES_MAXL]; /* one number per lane, limb-major */

/* r = a·b·R^(−1) mod p (< 2p) in each lane, for a, b < 2p with 52-bit limbs; r may alias a or b.
 * Inlined with L a constant (lane_mul below), so every loop unrolls into straight-line code. */
LANE_TARGET static inline __attribute__((always_inline)) void lane_mul_n(const int L, const Lanes *ln, __m512i *r,
                                                                          const __m512i *a, const __m512i *b) {
    __m512i X[LANES_MAXL + 1], P[LANES_MAXL];
    const __m512i z = _mm512_setzero_si512(), k0 = _mm512_set1_epi64((long long)ln->k0);
    _Pragma("GCC unroll 8") for (int j = 0; j < L; j++) P[j] = _mm512_set1_epi64((long long)ln->p52[j]);
    _Pragma("GCC unroll 8") for (int j = 0; j <= L; j++) X[j] = z;
    _Pragma("GCC unroll 8") for (int i = 0; i < L; i++) {
        const __m512i bi = b[i];
        _Pragma("GCC unroll 8") for (int j = 0; j < L; j++) X[j] = _mm512_madd52lo_epu64(X[j], a[j], bi);
        _Pragma("GCC unroll 8") for (int j = 0; j < L; j++) X[j + 1] = _mm512_madd52hi_epu64(X[j + 1], a[j], bi);
        const __m512i y = _mm512_madd52lo_epu64(z, X[0], k0); /* (X_0 mod 2^52)·k0 mod 2^52 */
        _Pragma("GCC unroll 8") for (int j = 0; j < L; j++) X[j] = _mm512_madd52lo_epu64(X[j], P[j], y);
        _Pragma("GCC unroll 8") for (int j = 0; j < L; j++) X[j + 1] = _mm512_madd52hi_epu64(X[j + 1], P[j], y);
        X[1] = _mm512_add_epi64(X[1], _mm512_srli_epi64(X[0], 52)); /* X_0 ≡ 0 mod 2^52 now */
        _Pragma("GCC unroll 8") for (int j = 0; j < L; j++) X[j] = X[j + 1];
        X[L] = z;
    }
    const __m512i mask = _mm512_set1_epi64((long long)(M52));
    __m512i c = z;
    _Pragma("GCC unroll 8") for (int j = 0; j < L; j++) {
        const __m512i t = _mm512_add_epi64(X[j], c);
        r[j] = _mm512_and_si512(t, mask);
        c = _mm512_srli_epi64(t, 52);
    }
}

LANE_TARGET static void lane_mul1(const Lanes *ln, __m512i *r, const __m512i *a, const __m512i *b) { lane_mul_n(1, ln, r, a, b); }
LANE_TARGET static void lane_mul2(const Lanes *ln, __m512i *r, const __m512i *a, const __m512i *b) { lane_mul_n(2, ln, r, a, b); }
LANE_TARGET static void lane_mul3(const Lanes *ln, __m512i *r, const __m512i *a, const __m512i *b) { lane_mul_n(3, ln, r, a, b); }
LANE_TARGET static void lane_mul4(const Lanes *ln, __m512i *r, const __m512i *a, const __m512i *b) { lane_mul_n(4, ln, r, a, b); }
LANE_TARGET static void lane_mul5(const Lanes *ln, __m512i *r, const __m512i *a, const __m512i *b) { lane_mul_n(5, ln, r, a, b); }

LANE_TARGET static void lane_mul(const Lanes *ln, __m512i *r, const __m512i *a, const __m512i *b) {
    switch (ln->L) {
    case 1: lane_mul1(ln, r, a, b); break;
    case 2: lane_mul2(ln, r, a, b); break;
    case 3: lane_mul3(ln, r, a, b); break;
    case 4: lane_mul4(ln, r, a, b); break;
    default: lane_mul5(ln, r, a, b); break;
    }
}

/* the 52-bit limbs of x (0 ≤ x < 2^(52L)) */
static void limbs52(const Lanes *ln, uint64_t *out, const mpz_t x) {
    uint64_t w[LANES_MAXL + 2] = {0};
    size_t count = 0;
    mpz_export(w, &count, -1, sizeof(uint64_t), 0, 0, x);
    for (int k = 0; k < ln->L; k++) {
        unsigned bit = 52u * (unsigned)k, i = bit / 64, s = bit % 64;
        uint64_t v = w[i] >> s;
        if (s > 12) v |= w[i + 1] << (64 - s);
        out[k] = v & (M52);
    }
}

/* v[lane] = x[lane]·R mod p (Montgomery form); t: scratch */
LANE_TARGET static void lanes_in(const Lanes *ln, const mpz_t p, __m512i *v, mpz_t *const x[LANES], mpz_t t) {
    uint64_t cols[LANES_MAXL][LANES] __attribute__((aligned(64)));
    for (int lane = 0; lane < LANES; lane++) {
        uint64_t limbs[LANES_MAXL];
        mpz_mul_2exp(t, *x[lane], 52u * (unsigned)ln->L);
        mpz_mod(t, t, p);
        limbs52(ln, limbs, t);
        for (int k = 0; k < ln->L; k++) cols[k][lane] = limbs[k];
    }
    for (int k = 0; k < ln->L; k++) v[k] = _mm512_load_si512(cols[k]);
}

/* out[lane] = v[lane]·R^(−1) mod p, fully reduced */
LANE_TARGET static void lanes_out(const Lanes *ln, mpz_t *const out[LANES], const __m512i *v) {
    Vec one, r;
    one[0] = _mm512_set1_epi64(1);
    for (int k = 1; k < ln->L; k++) one[k] = _mm512_setzero_si512();
    lane_mul(ln, r, v, one); /* below p + 1, and never p itself: v is a unit */
    uint64_t cols[LANES_MAXL][LANES] __attribute__((aligned(64)));
    for (int k = 0; k < ln->L; k++) _mm512_store_si512(cols[k], r[k]);
    for (int lane = 0; lane < LANES; lane++) {
        uint64_t w[LANES_MAXL + 1] = {0};
        for (int k = 0; k < ln->L; k++) {
            unsigned bit = 52u * (unsigned)k, i = bit / 64, s = bit % 64;
            w[i] |= cols[k][lane] << s;
            if (s > 12) w[i + 1] |= cols[k][lane] >> (64 - s);
        }
        mpz_import(*out[lane], LANES_MAXL + 1, -1, sizeof(uint64_t), 0, 0, w);
    }
}

/* chain[j] = x^(2^(w·j)), j < rows, in every lane */
LANE_TARGET static void lanes_chain(const Lanes *ln, Vec *chain, int rows, const __m512i *x) {
    for (int k = 0; k < ln->L; k++) chain[0][k] = x[k];
    for (int j = 1; j < rows; j++) {
        lane_mul(ln, chain[j], chain[j - 1], chain[j - 1]);
        for (int s = 1; s < LANE_W; s++) lane_mul(ln, chain[j], chain[j], chain[j]);
    }
}

/* out = x^e[lane] in each lane, Montgomery form, from x's chain (Yao, as shared_base_pow): bucket
 * B_d = Π_{j: d_j = d} c_j, then Π_d B_d^d as a running product.  Where all lanes have the same digit
 * (a key's exponent) a bucket takes c_j as one vector; elsewhere each lane's bucket is gathered,
 * multiplied and scattered back.  Every exponent is below 2^(w·rows). */
/* the base-2^w digits d_j of e ≥ 0, j < rows, at out[j·stride] (w = 4 divides the limb size).  `cap`
 * is out's size in bytes: a write beyond it is never made (the callers' rows ≤ LANE_ROWS makes every
 * digit fit; the bound keeps that a fact of this function, not of its callers). */
static void exp_digits(const mpz_t e, int rows, uint8_t *out, int stride, size_t cap) {
    size_t n = mpz_size(e);
    for (int j = 0; j < rows && (size_t)j * stride < cap; j++) {
        size_t bit = (size_t)j * LANE_W, limb = bit / GMP_NUMB_BITS;
        out[(size_t)j * stride] = limb < n ? (uint8_t)((mpz_getlimbn(e, (mp_size_t)limb) >> (bit % GMP_NUMB_BITS)) & ((1u << LANE_W) - 1)) : 0;
    }
}

/* digits[j·LANES + lane], or with `uniform` digits[j] for every lane (a key's exponent) */
LANE_TARGET static void lanes_pow(const Lanes *ln, __m512i *out, Vec *chain, int rows, const uint8_t *digits, int uniform) {
    const int L = ln->L;
    Vec buckets[(1 << LANE_W) - 1];
    unsigned touched = 0; /* bit d − 1: bucket d differs from 1 in some lane */
    memset(buckets, 0, sizeof buckets); /* defined values in the lanes a gather reads but never keeps */
    for (int j = 0; j < rows; j++) {
        uint64_t d[LANES] __attribute__((aligned(64)));
        int same = 1, any = 0;
        for (int lane = 0; lane < LANES; lane++) {
            d[lane] = uniform ? digits[j] : digits[(size_t)j * LANES + lane];
            same &= d[lane] == d[0];
            any |= d[lane] != 0;
        }
        if (!any) continue;
        if (same) {
            unsigned bit = 1u << (d[0] - 1);
            if (touched & bit) lane_mul(ln, buckets[d[0] - 1], buckets[d[0] - 1], chain[j]);
            else { for (int k = 0; k < L; k++) buckets[d[0] - 1][k] = chain[j][k]; touched |= bit; }
            continue;
        }
        for (int lane = 0; lane < LANES; lane++) { /* the lanes' buckets start at 1 (Montgomery: R mod p) */
            if (!d[lane] || (touched & (1u << (d[lane] - 1)))) continue;
            for (int k = 0; k < L; k++) buckets[d[lane] - 1][k] = _mm512_set1_epi64((long long)ln->one[k]);
            touched |= 1u << (d[lane] - 1);
        }
        uint64_t at_words[LANES] __attribute__((aligned(64))); /* word of (d − 1, limb 0, lane) in buckets */
        __mmask8 live = 0;
        for (int lane = 0; lane < LANES; lane++) {
            at_words[lane] = d[lane] ? (d[lane] - 1) * LANES_MAXL * LANES + (uint64_t)lane : (uint64_t)lane;
            if (d[lane]) live |= (__mmask8)(1u << lane);
        }
        const __m512i at = _mm512_load_si512(at_words); /* dead lanes read bucket 1 and write nothing */
        Vec v;
        for (int k = 0; k < L; k++)
            v[k] = _mm512_i64gather_epi64(_mm512_add_epi64(at, _mm512_set1_epi64(8LL * k)), (const void *)buckets, 8);
        lane_mul(ln, v, v, chain[j]);
        for (int k = 0; k < L; k++)
            _mm512_mask_i64scatter_epi64((void *)buckets, live, _mm512_add_epi64(at, _mm512_set1_epi64(8LL * k)), v[k], 8);
    }
    Vec run, acc;
    int run_started = 0, acc_started = 0;
    for (int d = (1 << LANE_W) - 1; d >= 1; d--) {
        if (touched & (1u << (d - 1))) {
            if (run_started) lane_mul(ln, run, run, buckets[d - 1]);
            else { for (int k = 0; k < L; k++) run[k] = buckets[d - 1][k]; run_started = 1; }
        }
        if (!run_started) continue;
        if (acc_started) lane_mul(ln, acc, acc, run);
        else { for (int k = 0; k < L; k++) acc[k] = run[k]; acc_started = 1; }
    }
    for (int k = 0; k < L; k++) out[k] = acc_started ? acc[k] : _mm512_set1_epi64((long long)ln->one[k]);
}

/* the lanes' constants for p (L limbs of 52 bits, p < 2^(52L − 2)) */
static void lanes_setup(Group *g, int L) {
    Lanes *ln = &g->lanes;
    ln->L = L;
    limbs52(ln, ln->p52, g->p);
    ln->k0 = neg_inverse(mpz_getlimbn(g->p, 0)) & (M52); /* −p^(−1) mod 2^64, so also mod 2^52 */
    mpz_t r;
    mpz_init_set_ui(r, 1);
    mpz_mul_2exp(r, r, 52u * (unsigned)L);
    mpz_mod(r, r, g->p);
    limbs52(ln, ln->one, r);
    mpz_clear(r);
}
#else
static int cpu_has_ifma(void) { return 0; }
#endif

static int equal32(const unsigned char *a, const unsigned char *b) { /* constant time, like hmac.compare_digest */
    unsigned char d = 0;
    for (int i = 0; i < 32; i++) d |= a[i] ^ b[i];
    return d == 0;
}

static int in_range(Group *g, const mpz_t x) { return mpz_cmp_ui(x, 1) >= 0 && mpz_cmp(x, g->p) < 0; }
static int in_group(Group *g, const mpz_t x) { return in_range(g, x) && mpz_legendre(x, g->p) == 1; }

/* ---- a batch of ciphertexts, parsed once ---------------------------------------------------- */
typedef struct {
    Py_ssize_t n;
    mpz_t *x; /* 4 per ciphertext: x0, x1, ε, π̂ */
    unsigned char *eta; /* 32 per ciphertext */
    char *ok;  /* 1: parsed (four non-negative ints of at most `width` bytes and a 32-byte η) */
} Batch;

static void batch_free(Batch *b) {
    if (b->x) { for (Py_ssize_t i = 0; i < 4 * b->n; i++) mpz_clear(b->x[i]); PyMem_Free(b->x); }
    PyMem_Free(b->eta);
    PyMem_Free(b->ok);
}

static int batch_parse(Group *g, Batch *b, PyObject *seq, unsigned char *buf) {
    PyObject *fast = snapshot(seq, "ciphertexts must be a sequence");
    if (!fast) return 0;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fast);
    b->x = PyMem_Malloc(sizeof(mpz_t) * 4 * (n ? n : 1));
    b->eta = PyMem_Malloc(32 * (n ? n : 1));
    b->ok = PyMem_Calloc(n ? n : 1, 1);
    if (!b->x || !b->eta || !b->ok) {
        PyMem_Free(b->x); PyMem_Free(b->eta); PyMem_Free(b->ok);
        b->x = NULL; b->eta = NULL; b->ok = NULL;
        Py_DECREF(fast); PyErr_NoMemory(); return 0;
    }
    b->n = n;
    for (Py_ssize_t i = 0; i < 4 * n; i++) mpz_init(b->x[i]);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *item = PySequence_Fast_GET_ITEM(fast, i), *c;
        /* any 5-element iterable unpacks in the oracle (x0, x1, ε, π̂, η = c); anything else is ⊥ */
        if (PyTuple_Check(item)) { c = Py_NewRef(item); }
        else if (item == Py_None || !(c = PySequence_Tuple(item))) { PyErr_Clear(); continue; }
        if (PyTuple_GET_SIZE(c) != 5) { Py_DECREF(c); continue; }
        PyObject *eta = PyTuple_GET_ITEM(c, 4);
        const char *e = NULL;
        if (PyBytes_Check(eta) && PyBytes_GET_SIZE(eta) == 32) e = PyBytes_AS_STRING(eta);
        else if (PyByteArray_Check(eta) && PyByteArray_GET_SIZE(eta) == 32) e = PyByteArray_AS_STRING(eta);
        /* η is copied before the integers are converted: a bytearray's buffer moves or goes when an
         * __index__ below resizes it, and `e` would then point at freed memory */
        int good = e != NULL;
        if (good) memcpy(b->eta + 32 * i, e, 32);
        for (int k = 0; k < 4 && good; k++) good = mpz_from_py(b->x[4 * i + k], PyTuple_GET_ITEM(c, k), buf, g->width);
        if (good) b->ok[i] = 1;
        Py_DECREF(c);
    }
    Py_DECREF(fast);
    return 1;
}

/* ---- the batch operations on eight lanes ------------------------------------------------------ */
#if KHE_LANES
static int lane_rows(Group *g) { return (int)((mpz_sizeinbase(g->q, 2) + LANE_W - 1) / LANE_W); }

static int fits_rows(const mpz_t e, int rows) { return mpz_sizeinbase(e, 2) <= (size_t)rows * LANE_W; }

/* how many of a batch's `count` items go to the lanes: every whole vector of eight, and the rest
 * where it is at least the number from which one vector beats single products.  Measured on
 * batches of 1 … 8 (Dec, verify, Eval, each item its own base): at 200 bits, against the 4-limb
 * MULX product, two items came out even (0.92–1.16×) and three won (1.29–1.87×); at 120 bits
 * four were even and five won. */
static Py_ssize_t lanes_share(Group *g, Py_ssize_t count) {
    Py_ssize_t tail = count % LANES, least = g->mont.n >= 4 ? 3 : 4;
    return count - tail + (tail >= least ? tail : 0);
}

/* Dec's α path (Group_dec_dh) for the ciphertexts `idx` that passed its shape checks, eight at a time:
 * x0's chain once, then x0^α, x0^κ̂, x0^(τ0 + δτ1), x0^(q − κ) from it, all four before any is looked
 * at (as the scalar loop: a rejection costs what an acceptance does). */
LANE_TARGET static void dec_dh_lanes(Group *g, Scratch *s, Batch *b, mpz_t *k, const Py_ssize_t *idx, Py_ssize_t count,
                                     mpz_t *m, char *state) {
    const Lanes *ln = &g->lanes;
    const int rows = lane_rows(g);
    Vec chain[LANE_ROWS], v;
    uint8_t fixed[3][LANE_ROWS], tag_digits[LANE_ROWS * LANES]; /* α, κ̂, q − κ; τ0 + δτ1 per lane */
    const int which[3] = {0, 1, 4};
    for (int q = 0; q < 3; q++) exp_digits(k[which[q]], rows, fixed[q], 1, sizeof fixed[q]);
    mpz_t r[4][LANES];
    for (int lane = 0; lane < LANES; lane++)
        for (int q = 0; q < 4; q++) mpz_init(r[q][lane]);
    for (Py_ssize_t c0 = 0; c0 < count; c0 += LANES) {
        mpz_t *x0s[LANES];
        for (int lane = 0; lane < LANES; lane++) {
            Py_ssize_t i = idx[c0 + lane < count ? c0 + lane : c0]; /* spare lanes repeat the first */
            mpz_t *x = b->x + 4 * i;
            x0s[lane] = &x[0];
            gamma_hash(g, s, s->b, x[0], x[1], x[2], x[3]);
            mpz_mul(s->c, s->b, k[3]); mpz_add(s->c, s->c, k[2]); mpz_mod(s->c, s->c, g->q);
            exp_digits(s->c, rows, tag_digits + lane, LANES, sizeof tag_digits - lane);
        }
        lanes_in(ln, g->p, v, x0s, s->t);
        lanes_chain(ln, chain, rows, v);
        for (int q = 0; q < 4; q++) { /* r: x0^α, x0^κ̂, x0^(τ0 + δτ1), x0^(q − κ) */
            mpz_t *outs[LANES];
            for (int lane = 0; lane < LANES; lane++) outs[lane] = &r[q][lane];
            if (q == 2) lanes_pow(ln, v, chain, rows, tag_digits, 0);
            else lanes_pow(ln, v, chain, rows, fixed[q < 2 ? q : 2], 1);
            lanes_out(ln, outs, v);
        }
        for (int lane = 0; lane < LANES && c0 + lane < count; lane++) {
            Py_ssize_t i = idx[c0 + lane];
            mpz_t *x = b->x + 4 * i;
            /* as the scalar loop: the same work whichever check fails */
            int dh = mpz_cmp(r[0][lane], x[1]) == 0, pi_hat_ok = mpz_cmp(r[1][lane], x[3]) == 0;
            unsigned char eta[32];
            f_hash(g, s, eta, r[2][lane]);
            int eta_ok = equal32(eta, b->eta + 32 * i);
            mpz_mul(m[i], x[2], r[3][lane]); mpz_mod(m[i], m[i], g->p);
            if (!dh) state[i] = in_group(g, x[1]) && in_group(g, x[3]) ? 2 : 0;
            else state[i] = pi_hat_ok & eta_ok;
        }
    }
    for (int lane = 0; lane < LANES; lane++)
        for (int q = 0; q < 4; q++) mpz_clear(r[q][lane]);
}

/* verify's tags (Group_verify) for the ciphertexts `idx` that passed its shape checks, eight at a
 * time: T0 = x0^k̃00 x1^k̃01 and T1 = x0^k̃10 x1^k̃11 over the chains of x0 and x1, then T0 T1^δ over
 * T1's; good[i] says whether η = f(T0 T1^δ). */
LANE_TARGET static void verify_lanes(Group *g, Scratch *s, Batch *b, mpz_t *kt, const Py_ssize_t *idx, Py_ssize_t count,
                                     mpz_t *t, char *good) {
    const Lanes *ln = &g->lanes;
    const int rows = lane_rows(g);
    Vec chain[LANE_ROWS], v, a0, a1, c0v, c1v, t0, t1;
    uint8_t fixed[4][LANE_ROWS], delta_digits[LANE_ROWS * LANES];
    for (int q = 0; q < 4; q++) exp_digits(kt[q], rows, fixed[q], 1, sizeof fixed[q]);
    mpz_t tag[LANES];
    for (int lane = 0; lane < LANES; lane++) mpz_init(tag[lane]);
    for (Py_ssize_t c0 = 0; c0 < count; c0 += LANES) {
        mpz_t *xs[2][LANES], *t0s[LANES], *t1s[LANES], *tags[LANES];
        for (int lane = 0; lane < LANES; lane++) {
            Py_ssize_t i = idx[c0 + lane < count ? c0 + lane : c0];
            mpz_t *x = b->x + 4 * i;
            xs[0][lane] = &x[0]; xs[1][lane] = &x[1];
            t0s[lane] = &t[2 * i]; t1s[lane] = &t[2 * i + 1]; tags[lane] = &tag[lane];
            gamma_hash(g, s, s->c, x[0], x[1], x[2], x[3]);
            exp_digits(s->c, rows, delta_digits + lane, LANES, sizeof delta_digits - lane);
        }
        lanes_in(ln, g->p, v, xs[0], s->t);
        lanes_chain(ln, chain, rows, v);
        lanes_pow(ln, a0, chain, rows, fixed[0], 1);  /* x0^k̃00 */
        lanes_pow(ln, c0v, chain, rows, fixed[2], 1); /* x0^k̃10 */
        lanes_in(ln, g->p, v, xs[1], s->t);
        lanes_chain(ln, chain, rows, v);
        lanes_pow(ln, a1, chain, rows, fixed[1], 1);  /* x1^k̃01 */
        lanes_pow(ln, c1v, chain, rows, fixed[3], 1); /* x1^k̃11 */
        lane_mul(ln, t0, a0, a1); /* Montgomery forms multiply into the Montgomery form of the product */
        lane_mul(ln, t1, c0v, c1v);
        if (c0 + LANES > count) /* spare lanes write scratch, not another ciphertext's tags */
            for (int lane = (int)(count - c0); lane < LANES; lane++) { t0s[lane] = &tag[lane]; t1s[lane] = &tag[lane]; }
        lanes_out(ln, t0s, t0);
        lanes_out(ln, t1s, t1);
        lanes_chain(ln, chain, rows, t1);
        lanes_pow(ln, v, chain, rows, delta_digits, 0);
        lane_mul(ln, v, v, t0); /* T0 T1^δ */
        lanes_out(ln, tags, v);
        for (int lane = 0; lane < LANES && c0 + lane < count; lane++) {
            Py_ssize_t i = idx[c0 + lane];
            unsigned char eta[32];
            f_hash(g, s, eta, tag[lane]);
            good[i] = equal32(eta, b->eta + 32 * i);
        }
    }
    for (int lane = 0; lane < LANES; lane++) mpz_clear(tag[lane]);
}
/* tag[i] = T0 T1^δ for the Eval items of Group_eval_many (v: 12 numbers per item, T0 at 4, T1 at 5,
 * δ at 6), eight at a time: T1's chain, then T1^δ with each lane's own δ. */
LANE_TARGET static void eval_lanes(Group *g, Scratch *s, mpz_t *v, Py_ssize_t n, mpz_t *tag) {
    const Lanes *ln = &g->lanes;
    const int rows = lane_rows(g);
    Vec chain[LANE_ROWS], x, t0;
    uint8_t delta_digits[LANE_ROWS * LANES];
    mpz_t spare;
    mpz_init(spare);
    for (Py_ssize_t c0 = 0; c0 < n; c0 += LANES) {
        mpz_t *t0s[LANES], *t1s[LANES], *outs[LANES];
        for (int lane = 0; lane < LANES; lane++) {
            Py_ssize_t i = c0 + lane < n ? c0 + lane : c0; /* spare lanes repeat the first */
            t0s[lane] = &v[12 * i + 4]; t1s[lane] = &v[12 * i + 5];
            outs[lane] = c0 + lane < n ? &tag[i] : &spare;
            exp_digits(v[12 * i + 6], rows, delta_digits + lane, LANES, sizeof delta_digits - lane);
        }
        lanes_in(ln, g->p, x, t1s, s->t);
        lanes_chain(ln, chain, rows, x);
        lanes_pow(ln, x, chain, rows, delta_digits, 0);
        lanes_in(ln, g->p, t0, t0s, s->t);
        lane_mul(ln, x, x, t0);
        lanes_out(ln, outs, x);
    }
    mpz_clear(spare);
}
#endif

/* ---- methods --------------------------------------------------------------------------------- */
static int get_mpz_arg(Group *g, mpz_t out, PyObject *o, unsigned char *buf, const char *what) {
    if (!mpz_from_py(out, o, buf, g->width)) {
        PyErr_Format(PyExc_ValueError, "%s must be a non-negative integer below 2^(8·width)", what);
        return 0;
    }
    return 1;
}

static PyObject *Group_new(PyTypeObject *type, PyObject *args, PyObject *kw) {
    Group *g = (Group *)type->tp_alloc(type, 0); /* zeroed: no tables, no domains yet */
    if (!g) return NULL;
    mpz_inits(g->p, g->q, NULL);
    g->have_numbers = 1;
    return (PyObject *)g;
}

/* v[0 … n−1] initialised, and set from objs (named by names[i], or all by `what`): 1, or 0 with a
 * ValueError set.  The caller frees v with mpz_clear_n whatever the result. */
static int mpz_args(Group *g, mpz_t *v, PyObject *const *objs, int n, unsigned char *buf,
                    const char *const *names, const char *what) {
    for (int i = 0; i < n; i++) mpz_init(v[i]);
    for (int i = 0; i < n; i++)
        if (!get_mpz_arg(g, v[i], objs[i], buf, names ? names[i] : what)) return 0;
    return 1;
}

static void mpz_clear_n(mpz_t *v, int n) {
    for (int i = 0; i < n; i++) mpz_clear(v[i]);
}

/* back to what Group_new made (no tables, no domains, p = q = 0, not ready): what a failed __init__
 * leaves, so that nothing half-built can be used (and a later __init__ may try again) */
static void group_clear(Group *g) {
    for (int i = 0; i < NBASES; i++) fixed_base_free(&g->fb[i]);
    PyMem_Free(g->mont.p);
    PyMem_Free(g->gamma_domain);
    PyMem_Free(g->f_domain);
    g->gamma_domain = g->f_domain = NULL;
    g->gamma_len = g->f_len = 0;
    memset(&g->mont, 0, sizeof g->mont);
    memset(&g->lanes, 0, sizeof g->lanes);
    g->width = 0;
    g->have_bases = 0;
    g->ready = 0;
    if (g->have_numbers) { mpz_set_ui(g->p, 0); mpz_set_ui(g->q, 0); }
}

static void Group_dealloc(Group *g) {
    group_clear(g);
    if (g->have_numbers) mpz_clears(g->p, g->q, NULL);
    Py_TYPE(g)->tp_free((PyObject *)g);
}

/* 1 if g may be used; else 0 with RuntimeError set (Group.__new__ without __init__, or a failed __init__) */
static int group_ready(Group *g) {
    if (g->ready) return 1;
    PyErr_SetString(PyExc_RuntimeError, "this Group is not initialised (its __init__ did not run or failed)");
    return 0;
}

static int Group_init(Group *g, PyObject *args, PyObject *kw) {
    static char *names[] = {"p", "bases", "gamma_domain", "f_domain", "window", "arith", NULL};
    PyObject *p, *bases;
    Py_buffer gd, fd;
    int window = 8;
    const char *arith = "auto";
    if (!PyArg_ParseTupleAndKeywords(args, kw, "OOy*y*|is", names, &p, &bases, &gd, &fd, &window, &arith)) return -1;
    int ok = 0, mine = 0; /* mine: this call owns the object's initialisation */
    if (strcmp(arith, "auto") && strcmp(arith, "mpn") && strcmp(arith, "mulx") && strcmp(arith, "ifma")) {
        PyErr_SetString(PyExc_ValueError, "arith must be 'auto', 'mpn', 'mulx' or 'ifma'");
        goto done;
    }
    if (g->ready || g->initialising) { PyErr_SetString(PyExc_RuntimeError, "a Group is initialised once"); goto done; }
    g->initialising = mine = 1;
    if (window < 1 || window > 12) { PyErr_SetString(PyExc_ValueError, "window must be 1 … 12 bits"); goto done; }
    PyObject *pl = PyNumber_Index(p);
    if (!pl) goto done;
    PyObject *bits = PyObject_CallMethod(pl, "bit_length", NULL);
    long nbits = bits ? PyLong_AsLong(bits) : -1;
    Py_XDECREF(bits);
    if (nbits < 3) { Py_DECREF(pl); if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "p is too small"); goto done; }
    g->width = (size_t)(nbits + 7) / 8;
    unsigned char *buf = PyMem_Malloc(g->width);
    if (!buf) { Py_DECREF(pl); PyErr_NoMemory(); goto done; }
    int positive = mpz_from_py(g->p, pl, buf, g->width);
    Py_DECREF(pl);
    if (!positive) { PyMem_Free(buf); PyErr_SetString(PyExc_ValueError, "p must be a positive odd integer"); goto done; }
    mpz_sub_ui(g->q, g->p, 1);
    mpz_fdiv_q_2exp(g->q, g->q, 1);
    if (mpz_even_p(g->p)) { PyMem_Free(buf); PyErr_SetString(PyExc_ValueError, "p must be odd"); goto done; }
    g->mont.n = (mp_size_t)mpz_size(g->p);
    g->mont.p = PyMem_Malloc(sizeof(mp_limb_t) * g->mont.n);
    if (!g->mont.p) { PyMem_Free(buf); PyErr_NoMemory(); goto done; }
    memcpy(g->mont.p, mpz_limbs_read(g->p), sizeof(mp_limb_t) * g->mont.n);
    g->mont.pinv = neg_inverse(g->mont.p[0]);
    /* the MULX product where it applies, unless the general path is asked for */
    g->mont.mulx = KHE_MULX && g->mont.n >= 2 && g->mont.n <= MULX_MAXN && cpu_has_mulx_adx() && strcmp(arith, "mpn") != 0;
    if (!strcmp(arith, "mulx") && !g->mont.mulx) {
        PyMem_Free(buf);
        PyErr_SetString(PyExc_ValueError, "arith='mulx' needs a p of 2 to 6 limbs (65 to 384 bits) and a CPU with BMI2 and ADX");
        goto done;
    }
#if KHE_LANES
    /* the eight lanes for batches, unless a scalar product is asked for by name.  L ≤ LANES_MAXL
     * limbs means |p| ≤ 258, so |q| ≤ 257 and an exponent below q has at most LANE_ROWS digits: the
     * size of every digit row and chain in the lanes' functions (checked here, not assumed) */
    if (strcmp(arith, "mpn") && strcmp(arith, "mulx") && (nbits + 2 + 51) / 52 <= LANES_MAXL
        && (mpz_sizeinbase(g->q, 2) + LANE_W - 1) / LANE_W <= LANE_ROWS && cpu_has_ifma())
        lanes_setup(g, (int)((nbits + 2 + 51) / 52));
#endif
    if (!strcmp(arith, "ifma") && !g->lanes.L) {
        PyMem_Free(buf);
        PyErr_SetString(PyExc_ValueError, "arith='ifma' needs a p of at most 258 bits and a CPU with AVX512F and AVX512IFMA");
        goto done;
    }
    g->gamma_len = (size_t)gd.len; g->f_len = (size_t)fd.len;
    g->gamma_domain = PyMem_Malloc(gd.len + 1); g->f_domain = PyMem_Malloc(fd.len + 1);
    if (!g->gamma_domain || !g->f_domain) { PyMem_Free(buf); PyErr_NoMemory(); goto done; }
    memcpy(g->gamma_domain, gd.buf, gd.len); memcpy(g->f_domain, fd.buf, fd.len);
    if (bases != Py_None) {
        PyObject *fast = snapshot(bases, "bases must be a sequence of six group elements");
        if (!fast) { PyMem_Free(buf); goto done; }
        if (PySequence_Fast_GET_SIZE(fast) != NBASES) {
            PyErr_SetString(PyExc_ValueError, "bases must be (g0, g1, s, ŝ, s̃0, s̃1)");
            Py_DECREF(fast); PyMem_Free(buf); goto done;
        }
        mpz_t b;
        mpz_init(b);
        for (int i = 0; i < NBASES; i++) {
            if (!mpz_from_py(b, PySequence_Fast_GET_ITEM(fast, i), buf, g->width) || !in_group(g, b)) {
                PyErr_Format(PyExc_ValueError, "base %d is not an element of G", i);
                mpz_clear(b); Py_DECREF(fast); PyMem_Free(buf); goto done;
            }
            if (!fixed_base_build(g, &g->fb[i], b, window)) { mpz_clear(b); Py_DECREF(fast); PyMem_Free(buf); goto done; }
        }
        mpz_clear(b);
        Py_DECREF(fast);
        g->have_bases = 1;
    }
    PyMem_Free(buf);
    ok = 1;
done:
    if (mine) { /* a refused call leaves the object as it was */
        if (!ok) group_clear(g);
        g->ready = ok;
        g->initialising = 0;
    }
    PyBuffer_Release(&gd);
    PyBuffer_Release(&fd);
    return ok ? 0 : -1;
}

/* randomizers(omegas) -> [(g0^ω, g1^ω, s^ω, ŝ^ω, s̃0^ω, s̃1^ω)] by the fixed-base tables. */
static PyObject *Group_randomizers(Group *g, PyObject *omegas) {
    if (!group_ready(g)) return NULL;
    if (!g->have_bases) { PyErr_SetString(PyExc_RuntimeError, "this group was made without its bases"); return NULL; }
    PyObject *fast = snapshot(omegas, "omegas must be a sequence of ints");
    if (!fast) return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fast);
    Scratch s;
    if (!scratch_init(&s, g)) { Py_DECREF(fast); return NULL; }
    mpz_t *w = PyMem_Malloc(sizeof(mpz_t) * (n ? n : 1)), *r = PyMem_Malloc(sizeof(mpz_t) * NBASES * (n ? n : 1));
    unsigned char *buf = s.buf;
    PyObject *out = NULL;
    if (!w || !r) { PyErr_NoMemory(); goto fail_alloc; }
    for (Py_ssize_t i = 0; i < n; i++) mpz_init(w[i]);
    for (Py_ssize_t i = 0; i < NBASES * n; i++) mpz_init(r[i]);
    for (Py_ssize_t i = 0; i < n; i++) {
        if (!get_mpz_arg(g, w[i], PySequence_Fast_GET_ITEM(fast, i), buf, "ω")) goto fail;
        mpz_mod(w[i], w[i], g->q);
    }
    for (Py_ssize_t i = 0; i < n; i++)
        for (int k = 0; k < NBASES; k++) fixed_base_pow(g, &s, &g->fb[k], r[NBASES * i + k], w[i]);
    out = PyList_New(n);
    if (!out) goto fail;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *t = PyTuple_New(NBASES);
        if (!t) { Py_CLEAR(out); goto fail; }
        PyList_SET_ITEM(out, i, t);
        for (int k = 0; k < NBASES; k++) {
            PyObject *v = py_from_mpz(r[NBASES * i + k], buf, g->width);
            if (!v) { Py_CLEAR(out); goto fail; }
            PyTuple_SET_ITEM(t, k, v);
        }
    }
fail:
    for (Py_ssize_t i = 0; i < n; i++) mpz_clear(w[i]);
    for (Py_ssize_t i = 0; i < NBASES * n; i++) mpz_clear(r[i]);
fail_alloc:
    PyMem_Free(w); PyMem_Free(r);
    scratch_free(&s);
    Py_DECREF(fast);
    return out;
}

/* prepared(omegas, lefts) -> [(x0 g0^ω, x1 g1^ω, ε s^ω, π̂ ŝ^ω, T0 s̃0^ω, T1 s̃1^ω) mod p]: Eval's offline
 * half, for each verified left operand (x0, x1, ε, π̂, T0, T1) and its own fresh ω.  The same values as
 * `randomizers` followed by FastKHE.prepare's six products, without handing the six powers to Python
 * and back (in Python ints those six products cost ~13 µs per Eval at 320 bits, a third of its
 * randomizer's powers). */
static PyObject *Group_prepared(Group *g, PyObject *args) {
    if (!group_ready(g)) return NULL;
    if (!g->have_bases) { PyErr_SetString(PyExc_RuntimeError, "this group was made without its bases"); return NULL; }
    PyObject *omegas, *lefts;
    if (!PyArg_ParseTuple(args, "OO", &omegas, &lefts)) return NULL;
    PyObject *fw = snapshot(omegas, "omegas must be a sequence of ints");
    if (!fw) return NULL;
    PyObject *fl = snapshot(lefts, "lefts must be a sequence of 6-tuples");
    if (!fl) { Py_DECREF(fw); return NULL; }
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fw);
    if (PySequence_Fast_GET_SIZE(fl) != n) {
        PyErr_SetString(PyExc_ValueError, "one left operand for each ω");
        Py_DECREF(fw); Py_DECREF(fl);
        return NULL;
    }
    Scratch s;
    if (!scratch_init(&s, g)) { Py_DECREF(fw); Py_DECREF(fl); return NULL; }
    unsigned char *buf = s.buf;
    mpz_t left[NBASES];
    for (int k = 0; k < NBASES; k++) mpz_init(left[k]);
    PyObject *out = PyList_New(n);
    if (!out) goto done;
    static const char *const names[NBASES] = {"x0", "x1", "ε", "π̂", "T0", "T1"};
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *item = snapshot(PySequence_Fast_GET_ITEM(fl, i), "lefts must be a sequence of 6-tuples");
        if (!item) { Py_CLEAR(out); goto done; }
        int ok = PySequence_Fast_GET_SIZE(item) == NBASES;
        if (!ok) PyErr_SetString(PyExc_ValueError, "a left operand is (x0, x1, ε, π̂, T0, T1)");
        for (int k = 0; ok && k < NBASES; k++) ok = get_mpz_arg(g, left[k], PySequence_Fast_GET_ITEM(item, k), buf, names[k]);
        Py_DECREF(item);
        if (!ok || !get_mpz_arg(g, s.a, PySequence_Fast_GET_ITEM(fw, i), buf, "ω")) { Py_CLEAR(out); goto done; }
        mpz_mod(s.a, s.a, g->q);
        PyObject *t = PyTuple_New(NBASES);
        if (!t) { Py_CLEAR(out); goto done; }
        PyList_SET_ITEM(out, i, t);
        for (int k = 0; k < NBASES; k++) {
            fixed_base_pow(g, &s, &g->fb[k], s.b, s.a);
            mpz_mul(s.b, s.b, left[k]); mpz_mod(s.b, s.b, g->p);
            PyObject *v = py_from_mpz(s.b, buf, g->width);
            if (!v) { Py_CLEAR(out); goto done; }
            PyTuple_SET_ITEM(t, k, v);
        }
    }
done:
    for (int k = 0; k < NBASES; k++) mpz_clear(left[k]);
    scratch_free(&s);
    Py_DECREF(fw); Py_DECREF(fl);
    return out;
}

/* pow_fixed(k, e) -> bases[k]^(e mod q), for tests of the tables. */
static PyObject *Group_pow_fixed(Group *g, PyObject *args) {
    if (!group_ready(g)) return NULL;
    int k;
    PyObject *e;
    if (!PyArg_ParseTuple(args, "iO", &k, &e)) return NULL;
    if (!g->have_bases || k < 0 || k >= NBASES) { PyErr_SetString(PyExc_ValueError, "no such fixed base"); return NULL; }
    Scratch s;
    if (!scratch_init(&s, g)) return NULL;
    PyObject *out = NULL;
    if (get_mpz_arg(g, s.a, e, s.buf, "e")) {
        mpz_mod(s.a, s.a, g->q);
        fixed_base_pow(g, &s, &g->fb[k], s.b, s.a);
        out = py_from_mpz(s.b, s.buf, g->width);
    }
    scratch_free(&s);
    return out;
}

/* enc(m, r0, r1, rs, rs_hat, rt0, omega) -> (ε, η): Enc with a precomputed randomizer.
 * (s̃1^ω)^δ = s̃1^(ωδ mod q) in a group of order q, so the tag's one exponentiation uses the table of s̃1. */
static PyObject *Group_enc(Group *g, PyObject *const *args, Py_ssize_t nargs) {
    if (!group_ready(g)) return NULL;
    if (nargs != 7) { PyErr_SetString(PyExc_TypeError, "enc(m, r0, r1, rs, rs_hat, rt0, omega)"); return NULL; }
    if (!g->have_bases) { PyErr_SetString(PyExc_RuntimeError, "this group was made without its bases"); return NULL; }
    Scratch s;
    if (!scratch_init(&s, g)) return NULL;
    mpz_t v[7];
    PyObject *out = NULL;
    static const char *const names[7] = {"m", "r0", "r1", "rs", "rs_hat", "rt0", "omega"};
    if (!mpz_args(g, v, args, 7, s.buf, names, NULL)) goto done;
    mpz_mul(s.a, v[0], v[3]); mpz_mod(s.a, s.a, g->p);                 /* ε = m s^ω */
    gamma_hash(g, &s, s.b, v[1], v[2], s.a, v[4]);                        /* δ */
    mpz_mul(s.c, v[6], s.b); mpz_mod(s.c, s.c, g->q);                  /* ωδ mod q */
    fixed_base_pow(g, &s, &g->fb[5], s.t, s.c);                               /* s̃1^(ωδ) */
    mpz_mul(s.t, s.t, v[5]); mpz_mod(s.t, s.t, g->p);                  /* (s̃0 s̃1^δ)^ω */
    unsigned char eta[32];
    f_hash(g, &s, eta, s.t);
    PyObject *eps = py_from_mpz(s.a, s.buf, g->width);
    if (eps) { out = Py_BuildValue("(Ny#)", eps, (const char *)eta, (Py_ssize_t)32); }
done:
    mpz_clear_n(v, 7);
    scratch_free(&s);
    return out;
}

/* verify(cts, k̃00, k̃01, k̃10, k̃11) -> [(T0, T1) or None]: Eval's input check with sk_h.
 * Full shape (four elements of G, 32-byte η), then η = f(T0 T1^δ), T0 = x0^k̃00 x1^k̃01, T1 = x0^k̃10 x1^k̃11. */
static PyObject *Group_verify(Group *g, PyObject *args) {
    if (!group_ready(g)) return NULL;
    PyObject *cts, *ko[4];
    if (!PyArg_ParseTuple(args, "OOOOO", &cts, &ko[0], &ko[1], &ko[2], &ko[3])) return NULL;
    Scratch s;
    if (!scratch_init(&s, g)) return NULL;
    SharedBase sb;
    if (!shared_base_init(g, &sb)) { scratch_free(&s); return NULL; }
    Batch b = {0};
    mpz_t kt[4];
    PyObject *out = NULL;
    mpz_t *t = NULL;
    char *good = NULL;
    Py_ssize_t *idx = NULL, count = 0, in_lanes = 0;
    if (!mpz_args(g, kt, ko, 4, s.buf, NULL, "k̃")) goto done;
    if (!batch_parse(g, &b, cts, s.buf)) goto done;
    t = PyMem_Malloc(sizeof(mpz_t) * 2 * (b.n ? b.n : 1));
    good = PyMem_Calloc(b.n ? b.n : 1, 1);
    if (!t || !good) { PyErr_NoMemory(); goto done; }
    for (Py_ssize_t i = 0; i < 2 * b.n; i++) mpz_init(t[i]);
    idx = PyMem_Malloc(sizeof(Py_ssize_t) * (b.n ? b.n : 1));
    if (!idx) { PyErr_NoMemory(); goto done; }
    for (Py_ssize_t i = 0; i < b.n; i++) { /* the shape: four elements of G (else ⊥) */
        mpz_t *x = b.x + 4 * i;
        if (b.ok[i] && in_group(g, x[0]) && in_group(g, x[1]) && in_group(g, x[2]) && in_group(g, x[3])) idx[count++] = i;
    }
#if KHE_LANES
    if (g->lanes.L && fits_rows(kt[0], lane_rows(g)) && fits_rows(kt[1], lane_rows(g)) && fits_rows(kt[2], lane_rows(g))
        && fits_rows(kt[3], lane_rows(g)))
        in_lanes = lanes_share(g, count);
    if (in_lanes) /* only where the lanes run: the function is built for AVX-512 (its prologue may use it) */
        verify_lanes(g, &s, &b, kt, idx, in_lanes, t, good);
#endif
    for (Py_ssize_t c = in_lanes; c < count; c++) {
        Py_ssize_t i = idx[c];
        mpz_t *x = b.x + 4 * i;
        if (g->mont.mulx) { /* x0^k̃00, x0^k̃10 over x0's chain; x1^k̃01, x1^k̃11 over x1's */
            shared_base_set(g, &sb, x[0]);
            shared_base_pow(g, &sb, t[2 * i], x[0], kt[0]);
            shared_base_pow(g, &sb, t[2 * i + 1], x[0], kt[2]);
            shared_base_set(g, &sb, x[1]);
            shared_base_pow(g, &sb, s.a, x[1], kt[1]);
            shared_base_pow(g, &sb, s.b, x[1], kt[3]);
        } else {
            mpz_powm(t[2 * i], x[0], kt[0], g->p); mpz_powm(s.a, x[1], kt[1], g->p);
            mpz_powm(t[2 * i + 1], x[0], kt[2], g->p); mpz_powm(s.b, x[1], kt[3], g->p);
        }
        mpz_mul(t[2 * i], t[2 * i], s.a); mpz_mod(t[2 * i], t[2 * i], g->p);             /* T0 */
        mpz_mul(t[2 * i + 1], t[2 * i + 1], s.b); mpz_mod(t[2 * i + 1], t[2 * i + 1], g->p); /* T1 */
        gamma_hash(g, &s, s.c, x[0], x[1], x[2], x[3]);
        pow_var(g, s.a, t[2 * i + 1], s.c);
        mpz_mul(s.a, s.a, t[2 * i]); mpz_mod(s.a, s.a, g->p);
        unsigned char eta[32];
        f_hash(g, &s, eta, s.a);
        good[i] = equal32(eta, b.eta + 32 * i);
    }
    out = PyList_New(b.n);
    if (!out) goto done;
    for (Py_ssize_t i = 0; i < b.n; i++) {
        PyObject *item;
        if (good[i]) {
            PyObject *t0 = py_from_mpz(t[2 * i], s.buf, g->width), *t1 = t0 ? py_from_mpz(t[2 * i + 1], s.buf, g->width) : NULL;
            item = t1 ? PyTuple_Pack(2, t0, t1) : NULL;
            Py_XDECREF(t0); Py_XDECREF(t1);
            if (!item) { Py_CLEAR(out); goto done; }
        } else {
            item = Py_NewRef(Py_None);
        }
        PyList_SET_ITEM(out, i, item);
    }
done:
    if (t) { for (Py_ssize_t i = 0; i < 2 * b.n; i++) mpz_clear(t[i]); PyMem_Free(t); }
    PyMem_Free(idx);
    PyMem_Free(good);
    batch_free(&b);
    mpz_clear_n(kt, 4);
    shared_base_free(&sb);
    scratch_free(&s);
    return out;
}

/* (x0, x1, ε, π̂, η) as Python ints and 32 bytes, or NULL with an exception set */
static PyObject *ciphertext_tuple(Group *g, Scratch *s, mpz_t *x, const unsigned char eta[32]) {
    PyObject *c = PyTuple_New(5);
    if (!c) return NULL;
    for (int k = 0; k < 4; k++) {
        PyObject *v = py_from_mpz(x[k], s->buf, g->width);
        if (!v) { Py_DECREF(c); return NULL; }
        PyTuple_SET_ITEM(c, k, v);
    }
    PyObject *e = PyBytes_FromStringAndSize((const char *)eta, 32);
    if (!e) { Py_DECREF(c); return NULL; }
    PyTuple_SET_ITEM(c, 4, e);
    return c;
}

/* eval(px0, px1, pε, pπ̂, pT0, pT1, cx0, cx1, cε, cπ̂, cT0, cT1) -> (x0, x1, ε, π̂, η): the online half of
 * Eval for a prepared left operand (p…) and a verified right one (c…, with its tag bases). */
static PyObject *Group_eval(Group *g, PyObject *const *args, Py_ssize_t nargs) {
    if (!group_ready(g)) return NULL;
    if (nargs != 12) { PyErr_SetString(PyExc_TypeError, "eval takes 12 integers"); return NULL; }
    Scratch s;
    if (!scratch_init(&s, g)) return NULL;
    mpz_t v[12];
    PyObject *out = NULL;
    if (!mpz_args(g, v, args, 12, s.buf, NULL, "an Eval operand")) goto done;
    for (int k = 0; k < 4; k++) { mpz_mul(v[k], v[k], v[6 + k]); mpz_mod(v[k], v[k], g->p); }  /* x0, x1, ε, π̂ */
    gamma_hash(g, &s, s.a, v[0], v[1], v[2], v[3]);
    mpz_mul(s.b, v[5], v[11]); mpz_mod(s.b, s.b, g->p);   /* T1 */
    pow_var(g, s.c, s.b, s.a);                             /* T1^δ */
    mpz_mul(s.c, s.c, v[4]); mpz_mod(s.c, s.c, g->p);
    mpz_mul(s.c, s.c, v[10]); mpz_mod(s.c, s.c, g->p);    /* T0 T1^δ */
    unsigned char eta[32];
    f_hash(g, &s, eta, s.c);
    out = ciphertext_tuple(g, &s, v, eta);
done:
    mpz_clear_n(v, 12);
    scratch_free(&s);
    return out;
}

/* dec_dh(cts, α, κ̂, τ0, τ1, q − κ) -> [m, None (⊥) or False (not a DH pair: the caller's general path)].
 * The same steps as FastKHE.dec_many's α path: shape, x0, ε ∈ G; x1 = x0^α; π̂ = x0^κ̂;
 * η = f(x0^(τ0 + δτ1)); m = ε x0^(q−κ).  Every DH pair costs all four powers and the hash, whichever
 * check fails; a non-DH pair costs the caller's general path instead (docs/scheme.md, "Cost and
 * timing side channels").
 *
 * Weighed and dropped: checking x1 = x0^α and π̂ = x0^κ̂ for a whole batch by the small-exponent
 * test (64-bit random exponents, Montgomery multi-exponentiation) instead of two exponentiations
 * per ciphertext.  Measured here it was slower at 120 bits (24.0 against 19.9 µs per ciphertext in
 * the loop's 12-ciphertext parts) and no faster at 200 (67.6 against 65.5): the multi-exponentiation
 * and the two extra Legendre symbols it needs cost about what they save. */
static PyObject *Group_dec_dh(Group *g, PyObject *args) {
    if (!group_ready(g)) return NULL;
    PyObject *cts, *ko[5];
    if (!PyArg_ParseTuple(args, "OOOOOO", &cts, &ko[0], &ko[1], &ko[2], &ko[3], &ko[4])) return NULL;
    Scratch s;
    if (!scratch_init(&s, g)) return NULL;
    SharedBase sb;
    if (!shared_base_init(g, &sb)) { scratch_free(&s); return NULL; }
    Batch b = {0};
    mpz_t k[5];
    PyObject *out = NULL;
    mpz_t *m = NULL;
    char *state = NULL; /* 0 ⊥, 1 plaintext, 2 general path */
    Py_ssize_t *idx = NULL, count = 0, in_lanes = 0; /* the well-shaped ones; the first in_lanes go to the lanes */
    if (!mpz_args(g, k, ko, 5, s.buf, NULL, "a Dec exponent")) goto done;
    if (!batch_parse(g, &b, cts, s.buf)) goto done;
    m = PyMem_Malloc(sizeof(mpz_t) * (b.n ? b.n : 1));
    state = PyMem_Calloc(b.n ? b.n : 1, 1);
    if (!m || !state) { PyErr_NoMemory(); goto done; }
    for (Py_ssize_t i = 0; i < b.n; i++) mpz_init(m[i]);
    idx = PyMem_Malloc(sizeof(Py_ssize_t) * (b.n ? b.n : 1));
    if (!idx) { PyErr_NoMemory(); goto done; }
    for (Py_ssize_t i = 0; i < b.n; i++) { /* the shape: anything else is ⊥ */
        mpz_t *x = b.x + 4 * i;
        if (b.ok[i] && in_group(g, x[0]) && in_range(g, x[1]) && in_group(g, x[2]) && in_range(g, x[3])) idx[count++] = i;
    }
#if KHE_LANES
    if (g->lanes.L && fits_rows(k[0], lane_rows(g)) && fits_rows(k[1], lane_rows(g)) && fits_rows(k[4], lane_rows(g)))
        in_lanes = lanes_share(g, count);
    if (in_lanes) /* only where the lanes run (as verify's) */
        dec_dh_lanes(g, &s, &b, k, idx, in_lanes, m, state);
#endif
    for (Py_ssize_t c = in_lanes; c < count; c++) {
        Py_ssize_t i = idx[c];
        mpz_t *x = b.x + 4 * i;
        /* For a DH pair, all four exponentiations and the hash whichever check fails: the time of a
         * rejection then does not say whether π̂ or η was wrong (as on the lanes), and a ciphertext
         * that Enc or Eval made (it passes all checks) costs what it always did.  A non-DH pair
         * leaves here for the general path, which costs more: that one difference is measured in
         * docs/scheme.md ("Cost and timing side channels"). */
        shared_base_set(g, &sb, x[0]); /* the four exponentiations below share x0's squarings */
        shared_base_pow(g, &sb, s.a, x[0], k[0]);                                  /* x0^α */
        if (mpz_cmp(s.a, x[1]) != 0) { /* not a DH pair: the general path if the whole shape holds, else ⊥ (as fast.py) */
            state[i] = in_group(g, x[1]) && in_group(g, x[3]) ? 2 : 0;
            continue;
        }
        shared_base_pow(g, &sb, s.a, x[0], k[1]);                                  /* x0^κ̂ */
        int pi_hat_ok = mpz_cmp(s.a, x[3]) == 0;
        gamma_hash(g, &s, s.b, x[0], x[1], x[2], x[3]);
        mpz_mul(s.c, s.b, k[3]); mpz_add(s.c, s.c, k[2]); mpz_mod(s.c, s.c, g->q);
        shared_base_pow(g, &sb, s.t, x[0], s.c);                                   /* x0^(τ0 + δτ1) */
        unsigned char eta[32];
        f_hash(g, &s, eta, s.t);
        int eta_ok = equal32(eta, b.eta + 32 * i);
        shared_base_pow(g, &sb, s.a, x[0], k[4]);                                  /* π^(−1) = x0^(q − κ) */
        mpz_mul(m[i], x[2], s.a); mpz_mod(m[i], m[i], g->p);
        state[i] = pi_hat_ok & eta_ok;
    }
    out = PyList_New(b.n);
    if (!out) goto done;
    for (Py_ssize_t i = 0; i < b.n; i++) {
        PyObject *item = state[i] == 1 ? py_from_mpz(m[i], s.buf, g->width) : Py_NewRef(state[i] == 2 ? Py_False : Py_None);
        if (!item) { Py_CLEAR(out); goto done; }
        PyList_SET_ITEM(out, i, item);
    }
done:
    if (m) { for (Py_ssize_t i = 0; i < b.n; i++) mpz_clear(m[i]); PyMem_Free(m); }
    PyMem_Free(idx);
    PyMem_Free(state);
    batch_free(&b);
    mpz_clear_n(k, 5);
    shared_base_free(&sb);
    scratch_free(&s);
    return out;
}

/* eval_many(items) -> [(x0, x1, ε, π̂, η)]: `eval` for each item of 12 integers (a prepared left
 * operand and a verified right one); with the lanes, T1^δ of eight items at a time. */
static PyObject *Group_eval_many(Group *g, PyObject *items) {
    if (!group_ready(g)) return NULL;
    PyObject *fast = snapshot(items, "items must be a sequence of 12-integer sequences");
    if (!fast) return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fast);
    Scratch s;
    if (!scratch_init(&s, g)) { Py_DECREF(fast); return NULL; }
    mpz_t *v = PyMem_Malloc(sizeof(mpz_t) * 12 * (n ? n : 1)), *tag = PyMem_Malloc(sizeof(mpz_t) * (n ? n : 1));
    PyObject *out = NULL;
    Py_ssize_t inited = 0;
    if (!v || !tag) { PyErr_NoMemory(); goto done; }
    for (; inited < n; inited++) { for (int k = 0; k < 12; k++) mpz_init(v[12 * inited + k]); mpz_init(tag[inited]); }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *item = snapshot(PySequence_Fast_GET_ITEM(fast, i), "an Eval item must be a sequence of 12 integers");
        if (!item) goto done;
        int good = PySequence_Fast_GET_SIZE(item) == 12;
        if (!good) PyErr_SetString(PyExc_ValueError, "an Eval item is 12 integers");
        for (int k = 0; k < 12 && good; k++) good = get_mpz_arg(g, v[12 * i + k], PySequence_Fast_GET_ITEM(item, k), s.buf, "an Eval operand");
        Py_DECREF(item);
        if (!good) goto done;
        mpz_t *x = v + 12 * i;
        for (int k = 0; k < 4; k++) { mpz_mul(x[k], x[k], x[6 + k]); mpz_mod(x[k], x[k], g->p); }  /* x0, x1, ε, π̂ */
        gamma_hash(g, &s, x[6], x[0], x[1], x[2], x[3]);                                       /* δ */
        mpz_mul(x[4], x[4], x[10]); mpz_mod(x[4], x[4], g->p);                                 /* T0 */
        mpz_mul(x[5], x[5], x[11]); mpz_mod(x[5], x[5], g->p);                                 /* T1 */
    }
    Py_ssize_t in_lanes = 0;
#if KHE_LANES
    if (g->lanes.L) in_lanes = lanes_share(g, n);
    if (in_lanes) eval_lanes(g, &s, v, in_lanes, tag);
#endif
    for (Py_ssize_t i = in_lanes; i < n; i++) {
        pow_var(g, tag[i], v[12 * i + 5], v[12 * i + 6]);
        mpz_mul(tag[i], tag[i], v[12 * i + 4]); mpz_mod(tag[i], tag[i], g->p);
    }
    out = PyList_New(n);
    if (!out) goto done;
    for (Py_ssize_t i = 0; i < n; i++) {
        unsigned char eta[32];
        f_hash(g, &s, eta, tag[i]);
        PyObject *c = ciphertext_tuple(g, &s, v + 12 * i, eta);
        if (!c) { Py_CLEAR(out); goto done; }
        PyList_SET_ITEM(out, i, c);
    }
done:
    for (Py_ssize_t i = 0; i < inited; i++) { for (int k = 0; k < 12; k++) mpz_clear(v[12 * i + k]); mpz_clear(tag[i]); }
    PyMem_Free(v); PyMem_Free(tag);
    scratch_free(&s);
    Py_DECREF(fast);
    return out;
}

/* powmod_list(xs, e) -> [x^e mod p]: the yardstick exponentiation (variable base), as GMP does it here. */
static PyObject *Group_powmod_list(Group *g, PyObject *args) {
    if (!group_ready(g)) return NULL;
    PyObject *xs, *eo;
    if (!PyArg_ParseTuple(args, "OO", &xs, &eo)) return NULL;
    PyObject *fast = snapshot(xs, "xs must be a sequence of ints");
    if (!fast) return NULL;
    Scratch s;
    if (!scratch_init(&s, g)) { Py_DECREF(fast); return NULL; }
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fast);
    mpz_t *v = PyMem_Malloc(sizeof(mpz_t) * (n ? n : 1));
    PyObject *out = NULL;
    if (!v) { PyErr_NoMemory(); goto done_alloc; }
    for (Py_ssize_t i = 0; i < n; i++) mpz_init(v[i]);
    if (!get_mpz_arg(g, s.a, eo, s.buf, "e")) goto done;
    for (Py_ssize_t i = 0; i < n; i++) if (!get_mpz_arg(g, v[i], PySequence_Fast_GET_ITEM(fast, i), s.buf, "x")) goto done;
    for (Py_ssize_t i = 0; i < n; i++) mpz_powm(v[i], v[i], s.a, g->p);
    out = PyList_New(n);
    if (!out) goto done;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *x = py_from_mpz(v[i], s.buf, g->width);
        if (!x) { Py_CLEAR(out); goto done; }
        PyList_SET_ITEM(out, i, x);
    }
done:
    for (Py_ssize_t i = 0; i < n; i++) mpz_clear(v[i]);
done_alloc:
    PyMem_Free(v);
    scratch_free(&s);
    Py_DECREF(fast);
    return out;
}

static PyObject *Group_gamma(Group *g, PyObject *args) {
    if (!group_ready(g)) return NULL;
    PyObject *o[4];
    if (!PyArg_ParseTuple(args, "OOOO", &o[0], &o[1], &o[2], &o[3])) return NULL;
    Scratch s;
    if (!scratch_init(&s, g)) return NULL;
    mpz_t v[4];
    for (int i = 0; i < 4; i++) mpz_init(v[i]);
    PyObject *out = NULL;
    int ok = 1;
    for (int i = 0; i < 4 && ok; i++) ok = get_mpz_arg(g, v[i], o[i], s.buf, "a group element");
    if (ok) { gamma_hash(g, &s, s.a, v[0], v[1], v[2], v[3]); out = py_from_mpz(s.a, s.buf, g->width); }
    for (int i = 0; i < 4; i++) mpz_clear(v[i]);
    scratch_free(&s);
    return out;
}

static PyObject *Group_f(Group *g, PyObject *z) {
    if (!group_ready(g)) return NULL;
    Scratch s;
    if (!scratch_init(&s, g)) return NULL;
    PyObject *out = NULL;
    if (get_mpz_arg(g, s.a, z, s.buf, "z")) {
        unsigned char eta[32];
        f_hash(g, &s, eta, s.a);
        out = PyBytes_FromStringAndSize((const char *)eta, 32);
    }
    scratch_free(&s);
    return out;
}

static PyObject *kernel_sha256(PyObject *self, PyObject *arg) {
    Py_buffer b;
    if (PyObject_GetBuffer(arg, &b, PyBUF_SIMPLE) < 0) return NULL;
    sha256_ctx c;
    unsigned char d[32];
    sha256_init(&c);
    sha256_update(&c, b.buf, (size_t)b.len);
    sha256_final(&c, d);
    PyBuffer_Release(&b);
    return PyBytes_FromStringAndSize((const char *)d, 32);
}

static PyObject *Group_get_width(Group *g, void *closure) { return PyLong_FromSize_t(g->width); }
static PyObject *Group_get_arith(Group *g, void *closure) {
    return PyUnicode_FromString(g->lanes.L ? "ifma" : g->mont.mulx ? "mulx" : "mpn");
}

static PyMethodDef Group_methods[] = {
    {"randomizers", (PyCFunction)Group_randomizers, METH_O, "randomizers(omegas) -> [(g0^ω, g1^ω, s^ω, ŝ^ω, s̃0^ω, s̃1^ω)]"},
    {"prepared", (PyCFunction)Group_prepared, METH_VARARGS, "prepared(omegas, lefts) -> [left_k · base_k^ω mod p for k < 6]: Eval's offline half"},
    {"pow_fixed", (PyCFunction)Group_pow_fixed, METH_VARARGS, "pow_fixed(k, e) -> bases[k]^(e mod q)"},
    {"enc", (PyCFunction)(void (*)(void))Group_enc, METH_FASTCALL, "enc(m, r0, r1, rs, rs_hat, rt0, omega) -> (ε, η)"},
    {"verify", (PyCFunction)Group_verify, METH_VARARGS, "verify(cts, k̃00, k̃01, k̃10, k̃11) -> [(T0, T1) or None]"},
    {"eval", (PyCFunction)(void (*)(void))Group_eval, METH_FASTCALL, "eval(prepared 6, right 6) -> ciphertext"},
    {"eval_many", (PyCFunction)Group_eval_many, METH_O, "eval_many([(prepared 6, right 6)]) -> [ciphertext]"},
    {"dec_dh", (PyCFunction)Group_dec_dh, METH_VARARGS, "dec_dh(cts, α, κ̂, τ0, τ1, q−κ) -> [m, None or False]"},
    {"powmod_list", (PyCFunction)Group_powmod_list, METH_VARARGS, "powmod_list(xs, e) -> [x^e mod p]"},
    {"gamma", (PyCFunction)Group_gamma, METH_VARARGS, "gamma(x0, x1, ε, π̂) -> Γ mod q"},
    {"f", (PyCFunction)Group_f, METH_O, "f(z) -> 32 bytes"},
    {NULL}};

static PyGetSetDef Group_getset[] = {
    {"width", (getter)Group_get_width, NULL, "bytes per group element", NULL},
    {"arith", (getter)Group_get_arith, NULL, "the products in use: 'ifma' (batches on eight AVX-512 IFMA lanes, p of at most 258 bits; single products as 'mulx' where it applies), 'mulx' (2 to 6 limbs, BMI2+ADX) or 'mpn'", NULL},
    {NULL}};

static PyTypeObject GroupType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "khe_stage.daemon.khe._kernel.Group",
    .tp_basicsize = sizeof(Group),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Group(p, bases, gamma_domain, f_domain, window=8, arith='auto'): G ⊂ Z_p* with fixed-base tables for bases",
    .tp_new = Group_new,
    .tp_init = (initproc)Group_init,
    .tp_dealloc = (destructor)Group_dealloc,
    .tp_methods = Group_methods,
    .tp_getset = Group_getset,
};

static PyMethodDef module_methods[] = {{"sha256", kernel_sha256, METH_O, "sha256(data) -> digest (for tests)"}, {NULL}};

static struct PyModuleDef kernel_module = {PyModuleDef_HEAD_INIT, "_kernel", "khe-stage's compiled KHE kernel (GMP)", -1, module_methods};

PyMODINIT_FUNC PyInit__kernel(void) {
    if (PyType_Ready(&GroupType) < 0) return NULL;
    PyObject *m = PyModule_Create(&kernel_module);
    if (!m) return NULL;
    Py_INCREF(&GroupType);
    if (PyModule_AddObject(m, "Group", (PyObject *)&GroupType) < 0) { Py_DECREF(&GroupType); Py_DECREF(m); return NULL; }
    PyModule_AddStringConstant(m, "GMP_VERSION", gmp_version);
    PyModule_AddIntConstant(m, "MULX", KHE_MULX && cpu_has_mulx_adx()); /* the MULX products can run here */
    PyModule_AddIntConstant(m, "IFMA", KHE_LANES && cpu_has_ifma());     /* so can the eight IFMA lanes */
    return m;
}
