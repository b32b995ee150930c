"""What the services say: journald priorities, and lines that cannot flood the journal."""
import logging
import os
import socket
import subprocess
import sys
import time

from helpers import run_virtual, start_controller, virtual_loop, write_config
from khe_stage.daemon.ops import journal


def test_rate_limited_lines_report_what_they_suppressed(caplog):
    now = [0.0]
    rl = journal.RateLimited(logging.getLogger("t"), burst=3, window_s=10.0, clock=lambda: now[0])
    with caplog.at_level(logging.INFO, logger="t"):
        sent = [rl.log(logging.WARNING, "line %d", k) for k in range(10)]
        now[0] = 11.0
        rl.log(logging.WARNING, "later %s", "x" * 1000)
    assert sent == [True] * 3 + [False] * 7
    lines = [r.getMessage() for r in caplog.records]
    assert lines[:3] == ["line 0", "line 1", "line 2"]
    assert lines[3].endswith("(7 similar lines suppressed before this one)") and len(lines[3]) < journal.MAX_LINE_CHARS + 60


def test_priorities_go_to_the_journal_only_when_stderr_is_its_stream(tmp_path):
    code = ("import logging; from khe_stage.daemon.ops import journal; journal.configure(logging.INFO)\n"
            "log = logging.getLogger('khe_stage.daemon'); log.info('hello'); log.warning('careful'); log.error('bad')\n")
    err = tmp_path / "stderr"
    with open(err, "w") as fh:
        st = os.fstat(fh.fileno())
        env = dict(os.environ, JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}")
        subprocess.run([sys.executable, "-c", code], stderr=fh, env=env, check=True)
    assert err.read_text().splitlines() == ["<6>khe_stage.daemon: hello", "<4>khe_stage.daemon: careful", "<3>khe_stage.daemon: bad"]
    with open(err, "w") as fh:  # JOURNAL_STREAM inherited, but stderr is somewhere else: plain lines
        subprocess.run([sys.executable, "-c", code], stderr=fh, env=dict(os.environ, JOURNAL_STREAM="1:2"), check=True)
    lines = err.read_text().splitlines()
    assert len(lines) == 3 and not lines[0].startswith("<") and "INFO khe_stage.daemon: hello" in lines[0]


def test_a_storm_of_short_fault_episodes_costs_a_few_lines(tmp_path, keyset, caplog):
    # every 15th cycle's y-column reply withheld: a new timeout episode each time, 60 in 9 s
    holder = []

    def script(seq, part, payload):
        loop = holder[0]
        t_start = getattr(loop, "t_start", None)
        if t_start is None:
            return payload
        k = round((loop.now() - t_start) / 0.01)
        return None if k % 15 == 0 and k > 0 else payload

    loop, log, _, _ = virtual_loop(tmp_path, keyset, script=script, log=False)
    holder.append(loop)
    with caplog.at_level(logging.INFO, logger="khe_stage.daemon"):
        summary = run_virtual(loop, log, 9.0)
    episode_lines = [r.getMessage() for r in caplog.records if "fault episode" in r.getMessage()]
    assert summary["fault_episodes_total"] >= 40  # the storm happened ...
    assert len(episode_lines) <= 2 * 20  # ... and cost at most the limit (20 per 10 s) of lines
    assert "(i, j, θ)" not in episode_lines[0] and "timeout from t =" in episode_lines[0]


def test_a_peer_sending_garbage_fills_no_journal(tmp_path, keyset):
    cfg = write_config(tmp_path, keyset=keyset)
    ctl = start_controller(tmp_path, cfg)
    try:
        path = str(tmp_path / "ctl.sock")
        for _ in range(60):
            with socket.socket(socket.AF_UNIX) as s:
                s.connect(path)
                s.sendall(b"\xde\xad\xbe\xef" * 64)
                s.settimeout(2)
                try:
                    s.recv(4096)
                except OSError:
                    pass
        time.sleep(0.3)
        text = (tmp_path / "controller.log").read_text()
    finally:
        ctl.stop()
    lines = [line for line in text.splitlines() if "refused" in line or "dropping peer" in line]
    assert 1 <= len(lines) <= 12, lines  # 60 bad peers, at most the limit (10 per 10 s) of lines
    assert "Traceback" not in text and max(len(line) for line in text.splitlines()) < 600
