"""The same loop, unchanged, on the PEX back end (stub library) and the CAN back end (virtual bus)."""
from pathlib import Path

from helpers import rows_of, start_controller, write_config
from khe_stage.daemon.ops import config
from khe_stage.daemon.plant.service import make_plant_loop


def run(cfg_path, tmp_path, seconds):
    loop, log = make_plant_loop(config.load(cfg_path), tmp_path / "log.csv")
    try:
        with loop.driver:
            summary = loop.run(seconds)
    finally:
        log.close()
    return loop, summary, rows_of(tmp_path / "log.csv")


def test_closed_loop_on_the_pex_back_end(tmp_path, keyset, stub):
    cfg_path = write_config(tmp_path, keyset=keyset, driver={"name": "pex", "pex": {"da_library": stub.path, "counter_library": stub.path}})
    ctl = start_controller(tmp_path, cfg_path)
    try:
        before = stub.StubOutputs()
        loop, summary, rows = run(cfg_path, tmp_path, 1.0)
    finally:
        ctl.stop()
    assert not any(r["fault"].startswith("driver") for r in rows)
    assert stub.StubOutputs() - before >= len(rows)  # a DA write every cycle
    assert stub.StubLastCode() == loop.driver.zero_code and stub.StubDaOpen() == 0  # 0 V, closed


def test_closed_loop_on_the_can_back_end(tmp_path, keyset):
    cfg_path = write_config(
        tmp_path, keyset=keyset,
        driver={"name": "can", "can": {"interface": "virtual", "channel": "loop-e2e", "simulate_drive": True, "reply_timeout_s": 0.004,
                                       "eds": str(Path(__file__).resolve().parent.parent / "config" / "cia402-drive.eds")}},
        reference={"profile": "steps", "steps": [[0.0, 0.01]], "duration_s": 3.0},
    )
    ctl = start_controller(tmp_path, cfg_path)
    try:
        loop, summary, rows = run(cfg_path, tmp_path, 3.0)
    finally:
        ctl.stop()
    clean = [r for r in rows if not r["fault"]]
    assert len(clean) >= 0.25 * len(rows)  # (timing on a shared machine varies; the position is the point)
    measured = [float(r["y_m"]) for r in rows if r["y_m"] != "nan"]  # (a read that timed out gives no sample)
    assert abs(measured[-1] - 0.01) < 0.002  # the drive node's stage followed the reference
    assert loop.driver.bus is None  # closed: safe state, bus released
    assert not any(r["fault"].startswith("driver") for r in rows)  # no EMCY, heartbeat or state fault on the way
