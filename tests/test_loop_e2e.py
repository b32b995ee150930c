"""The daemon and the controller as real processes on a real socket, with the simulated stage."""
import json
import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest

from helpers import assert_run_completed, rows_of, start_controller, write_config
from khe_stage.daemon.ops import config
from khe_stage.daemon.net import protocol
from khe_stage.daemon.encrypted.engines import PlantCrypto
from khe_stage.daemon.khe import kernel
from khe_stage.daemon.khe.keyfiles import load_decryption_key, load_public_key
from khe_stage.daemon.plant.service import make_plant_loop
from khe_stage.tools.mitm import Mitm


def test_clean_10_s_run_end_to_end(tmp_path):
    cfg = write_config(tmp_path)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "run", "--config", str(cfg), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    summary = assert_run_completed(r, out)
    rows = rows_of(out / "log.csv")
    # every period ran or was skipped after an overrun (a skipped one has no row; a loaded host skips many)
    assert len(rows) == summary["cycles"] > 0 and summary["cycles"] + summary["skipped_periods"] >= 1000
    assert summary["detections"] == [] and not any("bottom" in row["fault"] for row in rows)
    # Every answered cycle actuated what the plaintext controller computes from the same ξ (to the
    # quantization error, ~1e-12 A here): the encrypted loop over two real processes is right.
    clean = [r for r in rows if not r["fault"]]
    assert clean  # how many depends on the machine (a loaded one times many out): not this test's claim
    assert all(abs(float(r["u_check_a"]) - float(r["u_plain_a"])) < 1e-6 for r in clean)
    # The loop closed: open loop gives ρ = 5e-2 m. The finer claim (DOB-PID below the plain PID,
    # about 2.6e-3 against 4.0e-3) is a virtual-time test (test_simulation); here a busy host's
    # overruns and skipped cycles cost tracking (3.6e-3 and, on an overloaded day, 1.5e-2 seen),
    # so a tight bound would test the host.
    assert summary["rho"] < 2.5e-2
    for key in ("p50", "p99", "max"):
        assert summary["latency_ms"][key] > 0 and summary["cycle_ms"][key] > 0
    # The summary names the products the key length got, "auto" made definite (issue 26: a
    # benchmark at 320 bits must say it ran MULX, not the lanes).
    pk = load_public_key(tmp_path / "keys/pk.json")
    assert summary["key_bits"] == pk.bits and summary["arith"] == kernel.make(pk).arith
    assert summary["arith"] in (("ifma", "mulx", "mpn") if kernel.compiled_available() else ("gmpy2",))
    # the controller process never saw the decryption key
    ctl = (out / "controller.yaml").read_text()
    assert "skd.json" not in ctl
    assert summary["controller_exit_code"] == 0  # it stopped cleanly on SIGTERM


def test_controller_refuses_a_config_with_the_decryption_key(tmp_path, keyset):
    cfg = write_config(tmp_path, keyset=keyset)
    r = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "controller", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "must never hold the decryption key" in r.stderr


def run_loop(cfg_path, seconds, tmp_path, during=None):
    cfg = config.load(cfg_path)
    loop, log = make_plant_loop(cfg, tmp_path / "log.csv")
    worker = threading.Thread(target=during, args=(loop,), daemon=True) if during else None
    if worker:
        worker.start()
    try:
        with loop.driver:
            summary = loop.run(seconds)
    finally:
        log.close()
    if worker:
        worker.join(30)
    return loop, summary, rows_of(tmp_path / "log.csv")


def test_controller_killed_mid_run_goes_to_zero_and_recovers(tmp_path, keyset):
    cfg_path = write_config(tmp_path, keyset=keyset, daemon={"reconnect_initial_s": 0.02, "reconnect_max_s": 0.2})
    ctl = start_controller(tmp_path, cfg_path)
    events = {}

    def chaos(loop):
        # 1.5 s into the schedule, not into the set-up: on a busy host the set-up alone took longer,
        # the kill came before the loop had connected, and the test saw a clean run on ctl2
        give_up = time.monotonic() + 60
        while (getattr(loop, "t_start", None) is None or time.monotonic() < loop.t_start + 1.5) and time.monotonic() < give_up:
            time.sleep(0.01)
        ctl.proc.send_signal(signal.SIGKILL)
        ctl.proc.wait()
        # the instant it is surely dead (its workers die with it: PR_SET_PDEATHSIG)
        events["kill"] = time.monotonic()
        time.sleep(0.5)
        events["restart"] = time.monotonic()
        events["ctl2"] = start_controller(tmp_path, cfg_path)

    try:
        loop, summary, rows = run_loop(cfg_path, 5.0, tmp_path, chaos)
    finally:
        ctl.stop()
        events.get("ctl2") and events["ctl2"].stop()
    Ts = 0.01
    k_kill = math.ceil((events["kill"] - loop.t_start) / Ts)
    k_back = math.ceil((events["restart"] - loop.t_start) / Ts)
    assert 100 <= k_kill < k_back  # killed while the schedule ran
    by_k = {int(r["k"]): r for r in rows}
    # within one cycle of the kill the current is exactly 0 A, for as long as the controller is gone
    first = by_k[min(k for k in by_k if k > k_kill)]  # (k_kill + 1, unless a loaded host skipped it)
    assert float(first["u_a"]) == 0.0 and first["fault"].startswith(("lost", "timeout"))
    for k in range(k_kill + 1, k_back):
        if k in by_k:
            assert float(by_k[k]["u_a"]) == 0.0 and by_k[k]["zeroed"] == "1"
    # the loop survived, reconnected and resumed
    resumed = [r for r in rows if int(r["k"]) > k_back and not r["fault"]]
    # (how many of the ~300 after the restart are clean depends on the machine: a loaded one times many out)
    assert resumed and any(float(r["u_a"]) != 0.0 for r in resumed)
    assert summary["interrupted"] is None and summary["cycles"] + summary["skipped_periods"] >= 500  # ran to its end


def test_a_reply_that_misses_its_deadline_gives_zero_current(tmp_path, keyset):
    cfg_path = write_config(tmp_path, keyset=keyset)
    ctl = start_controller(tmp_path, cfg_path)
    proxy_addr = f"unix:{tmp_path / 'proxy.sock'}"
    proxy_cfg = write_config(tmp_path, keyset=keyset, transport={"address": proxy_addr})
    cfg = config.load(proxy_cfg)
    mitm = Mitm(proxy_addr, f"unix:{tmp_path / 'ctl.sock'}", [{"kind": "delay", "seconds": 0.008, "t0_s": 1.0, "t1_s": 1.1}],
                pk=load_public_key(cfg.keys.public)).start()
    try:
        _, summary, rows = run_loop(proxy_cfg, 2.0, tmp_path)
    finally:
        mitm.stop()
        ctl.stop()
    late = [r for r in rows if 1.0 <= float(r["t_s"]) < 1.1]
    assert late and all(float(r["u_a"]) == 0.0 and r["fault"] for r in late)
    # each a timeout, unless a loaded host had already faulted the cycle otherwise (overrun, no pre-evaluation)
    assert any(r["fault"] == "timeout" for r in late) and {r["fault"] for r in late} <= {"timeout", "overrun", "lost"}
    # and it is not stuck: clean cycles again after the window (the in-process proxy's threads
    # share this process's GIL and CPUs, so on a slow host a good share of cycles still time out)
    after = [r for r in rows if float(r["t_s"]) >= 1.5]
    assert any(not r["fault"] for r in after), [(r["k"], r["fault"], r["fault_phase"]) for r in after if r["fault"]][:10]
    assert summary["deadline_misses"] >= len(late)


def _raw(tmp_path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5)
    s.connect(str(tmp_path / "ctl.sock"))
    return s


def _expect_error(s, code):
    ftype, _, payload = protocol.read_frame(s, 1 << 20)
    assert ftype == protocol.ERROR and protocol.parse_error(payload)[0] == code


def _closed(s):
    try:
        return s.recv(1) == b""
    except OSError:
        return True


def test_garbage_oversized_truncated_and_out_of_sequence_frames(tmp_path, keyset):
    cfg_path = write_config(tmp_path, keyset=keyset)
    ctl = start_controller(tmp_path, cfg_path)
    cfg = config.load(cfg_path)
    pk = load_public_key(cfg.keys.public)
    try:
        s = _raw(tmp_path)
        s.sendall(b"GET / HTTP/1.0\r\n\r\n")  # garbage: wrong magic
        _expect_error(s, protocol.E_MAGIC)
        assert _closed(s)

        s = _raw(tmp_path)
        s.sendall(struct.pack(">2sBBII", b"KS", protocol.VERSION, protocol.EVAL, 1, 1 << 30))  # 1 GiB frame announced
        _expect_error(s, protocol.E_TOO_LARGE)
        assert _closed(s)

        s = _raw(tmp_path)
        s.sendall(struct.pack(">2sBBII", b"KS", protocol.VERSION, protocol.EVAL, 1, 100) + b"x" * 10)
        s.close()  # truncated: the server must just drop it

        s = _raw(tmp_path)
        from khe_stage.daemon.encrypted.matrix import EncryptedMatrix

        hello = protocol.Hello.of(pk, EncryptedMatrix.load(cfg.keys.enc_phi, pk))
        s.sendall(protocol.frame(protocol.HELLO, 0, hello.pack()))
        assert protocol.read_frame(s, 1 << 20)[0] == protocol.HELLO_OK
        s.sendall(protocol.frame(protocol.EVAL, 5, b"\x01\x05\x01\x06" + b"short"))  # malformed payload
        _expect_error(s, protocol.E_MALFORMED)
        assert _closed(s)  # every refused frame closes the connection (a peer cannot hold it with garbage)

        def after_hello():
            s = _raw(tmp_path)
            s.sendall(protocol.frame(protocol.HELLO, 0, hello.pack()))
            assert protocol.read_frame(s, 1 << 20)[0] == protocol.HELLO_OK
            return s

        s = after_hello()
        s.sendall(protocol.frame(0x33, 6, b""))  # unknown type
        _expect_error(s, protocol.E_TYPE)
        assert _closed(s)
        # a new connection serves a valid request ...
        s = after_hello()
        plant = PlantCrypto(pk, load_decryption_key(cfg.keys.decryption, pk), 1e15, 1e16, 7)
        req = protocol.pack_eval([5, 0, 1, 2, 3, 4], [6], plant.encrypt_xi([0.01]), pk.width)
        s.sendall(protocol.frame(protocol.EVAL, 7, req))
        ftype, seq, payload = protocol.read_frame(s, 1 << 20)
        part = protocol.unpack_part(payload, 1, pk.width)
        assert ftype == protocol.EVAL_PART and seq == 7 and list(part.rows) == [5] and not part.eval_bottoms
        assert plant.dec_plus(part.rows, [6]).ok
        state_rows = []  # then the state rows in order, one per part or (IFMA kernel) together, the last part flagged
        while not part.last:
            part = protocol.unpack_part(protocol.read_frame(s, 1 << 20)[2], 1, pk.width)
            state_rows += list(part.rows)
        assert state_rows == [0, 1, 2, 3, 4]
        # ... and refuses a replayed (out-of-sequence) request
        s.sendall(protocol.frame(protocol.EVAL, 7, req))
        _expect_error(s, protocol.E_SEQUENCE)
        assert _closed(s)
        s.close()
        assert ctl.proc.poll() is None  # still running after all of it
    finally:
        assert ctl.stop() == 0


def test_driver_errors_give_zero_current_and_are_recorded(tmp_path, keyset):
    from khe_stage.drivers import DriverError
    from khe_stage.drivers.sim import SimDriver

    class FlakyDriver(SimDriver):
        """Fails its reads for 20 cycles, then its writes of non-zero current for 20 more, and ends
        the run 50 reads later (counted in reads, not seconds: a slow host skips periods)."""

        reads = 0
        enough = None

        def read_position_m(self):
            FlakyDriver.reads += 1
            if FlakyDriver.reads == 170:
                FlakyDriver.enough()
            if 60 <= FlakyDriver.reads < 80:
                raise DriverError("encoder board not answering")
            return super().read_position_m()

        def _write_current_hw(self, amperes):
            if 100 <= FlakyDriver.reads < 120 and amperes != 0.0:
                raise DriverError("DA write failed")
            super()._write_current_hw(amperes)

    cfg_path = write_config(tmp_path, keyset=keyset, reference={"profile": "steps", "steps": [[0.0, 0.02]]})
    cfg = config.load(cfg_path)
    ctl = start_controller(tmp_path, cfg_path)
    try:
        loop, log = make_plant_loop(cfg, tmp_path / "log.csv", driver=FlakyDriver.from_config(cfg.driver))
        FlakyDriver.enough = loop.stop
        try:
            with loop.driver:
                loop.run(20.0)  # an upper bound: the driver stops it
        finally:
            log.close()
    finally:
        ctl.stop()
    rows = rows_of(tmp_path / "log.csv")
    bad = [r for r in rows if r["fault"].startswith("driver")]
    assert any("encoder board" in r["fault_detail"] and r["fault_phase"] == "sense" for r in bad)
    assert any("DA write failed" in r["fault_detail"] and r["fault_phase"] == "u_row" for r in bad)
    assert all(float(r["u_a"]) == 0.0 for r in bad)
    assert loop.driver.last_current_a == 0.0  # the base class wrote 0 A after each failed write
    # and the loop carried on: after the last driver fault no other, and clean cycles again (a busy
    # host may time out many; only some of the rows after are asked to be clean)
    assert loop.stopped_by == "a stop request" and FlakyDriver.reads == 170
    after = rows[rows.index(bad[-1]) + 1:]
    assert after and not [r for r in after if r["fault"].startswith("driver")]
    assert any(not r["fault"] for r in after)


def test_a_failing_run_still_leaves_its_log_and_summary(tmp_path, monkeypatch):
    from khe_stage.daemon.plant import loop as plant_loop
    from khe_stage.tools import run_cmd

    real_cycle = plant_loop.PlantLoop.cycle

    def cycle_that_breaks(self, k, t_sched):
        if k >= 50:  # (≥: on a busy machine period 50 itself may be skipped after an overrun)
            raise RuntimeError(f"simulated bug in the loop at cycle {k}")
        return real_cycle(self, k, t_sched)

    monkeypatch.setattr(plant_loop.PlantLoop, "cycle", cycle_that_breaks)
    cfg = config.load(write_config(tmp_path))
    with pytest.raises(RuntimeError, match="simulated bug"):
        run_cmd.run(cfg, tmp_path / "out", duration=2.0)
    rows = rows_of(tmp_path / "out" / "log.csv")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert int(rows[-1]["k"]) < 50 and rows  # every cycle before the failure ...
    assert summary["failed"] and summary["cycles"] == len(rows)  # ... is in the log and the summary
    assert len(rows) + summary["skipped_periods"] >= 50
    assert summary["controller_exit_code"] == 0  # and the controller was stopped cleanly


def test_an_overrun_writes_zero_at_once_and_counts_every_skipped_period(tmp_path, keyset):
    from khe_stage.drivers.sim import SimDriver

    class RecordingDriver(SimDriver):
        reads = 0
        writes: list = []

        def read_position_m(self):
            RecordingDriver.reads += 1
            return super().read_position_m()

        def _write_current_hw(self, amperes):
            RecordingDriver.writes.append((RecordingDriver.reads, amperes))
            super()._write_current_hw(amperes)

    class StallingMetrics:
        """Stalls 35 ms after the first clean cycle from 40 on is complete (one that left a
        current on the DA: a busy host may zero some): only the overrun path can react to it."""

        stalled_at = None

        def cycle_done(self, rec):
            if rec.k >= 40 and self.stalled_at is None and rec.fault is None and rec.u_a != 0.0:
                self.stalled_at = rec.k
                self.reads_then = RecordingDriver.reads
                time.sleep(0.035)

        skipped = None

        def overrun(self, skipped, newly_missed=True, zeroed_by_it=True):
            if self.stalled_at is not None and self.skipped is None:  # the stalled cycle's own overrun
                self.skipped = skipped

        def state(self, connected, latched, open_kinds):
            pass

    cfg_path = write_config(tmp_path, keyset=keyset, reference={"profile": "steps", "steps": [[0.0, 0.02]]})
    cfg = config.load(cfg_path)
    ctl = start_controller(tmp_path, cfg_path)
    metrics = StallingMetrics()
    try:
        loop, log = make_plant_loop(cfg, tmp_path / "log.csv", driver=RecordingDriver.from_config(cfg.driver), metrics=metrics)
        try:
            with loop.driver:
                summary = loop.run(1.0)
        finally:
            log.close()
    finally:
        ctl.stop()
    ks = [int(r["k"]) for r in rows_of(tmp_path / "log.csv")]
    k0 = metrics.stalled_at
    after = ks[ks.index(k0) + 1]
    assert after - k0 - 1 >= 3 and metrics.skipped == after - k0 - 1  # the swallowed periods have no row ...
    assert summary["overruns"] >= 1 and summary["deadline_misses"] >= after - k0 - 1  # ... and each is a miss
    assert summary["skipped_periods"] >= after - k0 - 1
    # the stalled cycle wrote its current, then 0 A came before the next cycle's read
    during = [a for n, a in RecordingDriver.writes if n == metrics.reads_then]
    assert during[0] != 0.0 and during[-1] == 0.0


def test_both_processes_spinning_serve_a_clean_run(tmp_path, keyset):
    """Spinning waits on both sides deliver correct replies, late ones are only lateness (0 A), and
    a spinning controller stops on SIGTERM.  Periods of 250 ms, with 150 ms for a reply, so that a
    loaded machine (CPU-bound processes beside both) still answers in time: how many 10 ms periods
    a machine serves clean (31 of 140 on a loaded CI machine) is `khe-stage bench-wakeup`'s
    measure (blocked against spinning wake-ups), not this test's."""
    cfg_path = write_config(tmp_path, keyset=keyset, controller={"Ts": 0.25},
                            daemon={"realtime": {"wait": "spin"}, "reply_deadline_s": 0.15, "state_deadline_s": 0.2},
                            controller_process={"realtime": {"wait": "spin"}})
    ctl = start_controller(tmp_path, cfg_path)
    try:
        loop, summary, rows = run_loop(cfg_path, 2.5, tmp_path)
    finally:
        assert ctl.stop() == 0  # a spinning controller still stops cleanly on SIGTERM
    assert loop.link.spin and loop.clock.spin_s == 0.0005
    assert len(rows) == summary["cycles"] > 0
    clean = [r for r in rows if not r["fault"]]
    assert len(clean) >= len(rows) // 2, [(r["k"], r["fault"], r["fault_phase"]) for r in rows]
    assert all(float(r["u_a"]) == float(r["u_check_a"]) for r in clean)
    assert all(abs(float(r["u_check_a"]) - float(r["u_plain_a"])) < 1e-6 for r in clean)  # the right current
    # a busy machine makes replies late (timeout, overrun, no pre-evaluation: lost), never wrong
    assert {r["fault"] for r in rows if r["fault"]} <= {"timeout", "overrun", "lost"}
    assert all(float(r["u_a"]) == 0.0 for r in rows if r["fault"])  # and each such cycle ended at 0 A
