"""The CiA 402 back end against a simulated drive node on python-can's virtual bus."""
import itertools
import time

import pytest

from khe_stage.daemon.ops import config
from khe_stage.drivers import DriverError, create
from khe_stage.drivers.can_drive import state_of

_ids = itertools.count()


def section(**kw):
    return config.validate({"driver": {"name": "can", "can": {"interface": "virtual", "channel": f"test{next(_ids)}",
                                                                "simulate_drive": True, "reply_timeout_s": 0.05, **kw}}})["driver"]


def test_brought_to_operation_enabled_and_back_to_a_safe_state():
    drv = create(section())
    with drv:
        node = drv.sim_node
        assert node.objects[(0x6060, 0)] == 10  # cyclic synchronous torque
        assert node.state == "ready to switch on" and node.stage.current == 0.0
        drv.enable()
        assert node.state == "operation enabled" and state_of(drv.statusword) == "operation enabled"
        drv.write_current_a(0.6)
        drv.read_position_m()  # SYNC: the drive applies the target
        time.sleep(0.05)
        assert node.target_permille == 500 and node.stage.current == pytest.approx(0.6)
        drv.disable()
        time.sleep(0.05)
        assert node.state == "ready to switch on" and node.stage.current == 0.0
    assert node.nmt == "pre-operational" and node.stage.current == 0.0


def test_position_moves_with_current_and_survives_int32_wrap():
    drv = create(section(counts_per_rev=2**24, lead_m=0.001))  # int32 wraps at 0.128 m here
    with drv:
        drv.enable()
        drv.write_current_a(2.0)
        xs = []
        for _ in range(60):
            time.sleep(0.01)
            xs.append(drv.read_position_m())
        drv.write_current_a(0.0)
    assert xs[-1] > 0.2 and all(b >= a - 1e-9 for a, b in zip(xs, xs[1:]))


def test_missing_drive_is_a_clear_error():
    cfg = config.validate({"driver": {"name": "can", "can": {"interface": "virtual", "channel": f"empty{next(_ids)}", "sdo_timeout_s": 0.05}}})
    with pytest.raises(DriverError, match="no SDO answer from node 1"):
        create(cfg["driver"]).open()


def test_fault_statusword_is_reported():
    drv = create(section())
    with drv:
        drv.sim_node.state = "fault"
        drv.read_position_m()
        assert any("drive fault" in str(f) for f in drv.faults())
