"""The CiA 402 back end against the independent simulated drive (a canopen LocalNode) on
python-can's virtual bus; and the simulated drive itself against the standard's state table."""
import itertools
import time
from pathlib import Path

import canopen
import pytest

from khe_stage.daemon.ops import config
from khe_stage.drivers import DriverError, create
from khe_stage.drivers.can_sim_drive import SimulatedDrive

EDS = str(Path(__file__).resolve().parent.parent / "config" / "cia402-drive.eds")
_ids = itertools.count()


def section(simulate=True, **kw):
    can = {"interface": "virtual", "channel": f"test{next(_ids)}", "simulate_drive": simulate, "reply_timeout_s": 0.05,
           "eds": EDS, "sdo_timeout_s": 0.2, **kw}
    return config.validate({"driver": {"name": "can", "can": can}})["driver"]


def eventually(predicate, timeout_s=1.0):
    give_up = time.monotonic() + timeout_s
    while time.monotonic() < give_up:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def cycles(drv, n, amperes):
    """n loop cycles: read (SYNC, TPDO1), then write, 10 ms apart; the faults of each."""
    seen = []
    for _ in range(n):
        drv.read_position_m()
        seen.append(drv.faults())
        drv.write_current_a(amperes)
        time.sleep(0.01)
    return seen


@pytest.fixture
def enabled():
    drv = create(section())
    drv.open()
    drv.enable()
    yield drv, drv.sim_node
    drv.close()


# ---- set-up ---------------------------------------------------------------------------------------
def test_open_configures_every_object_by_sdo_and_reads_it_back():
    drv = create(section(), period_s=0.01)
    with drv:
        node = drv.sim_node
        v = node.value
        assert v(0x6060) == 10 and v(0x6061) == 10  # cyclic synchronous torque
        assert (v(0x1005), v(0x1006)) == (0x80, 10_000)  # SYNC on 0x080, period 10 ms in µs
        assert (v(0x1400, 1), v(0x1400, 2), v(0x1600, 0), v(0x1600, 1), v(0x1600, 2)) == (0x201, 255, 2, 0x60400010, 0x60710010)
        assert (v(0x1800, 1), v(0x1800, 2), v(0x1A00, 0), v(0x1A00, 1), v(0x1A00, 2)) == (0x181, 1, 2, 0x60410010, 0x60640020)
        assert v(0x1017) == 50 and v(0x1016, 1) == (127 << 16) | 100 and v(0x6007) == 2
        assert node.nmt_state == "OPERATIONAL" and node.state.name == "READY_TO_SWITCH_ON" and node.stage.current == 0.0
        assert drv.network.notifier is None  # canopen's notifier served the set-up only
    assert node.stage.current == 0.0


def test_enable_walks_shutdown_switch_on_enable_operation_and_torque_acts_on_receipt(enabled):
    drv, node = enabled
    assert node.state.name == "OPERATION_ENABLED" and node.received_controlwords[-2:] == [0x07, 0x0F]
    drv.write_current_a(0.6)  # no SYNC after it: transmission type 255 applies it when it arrives
    assert eventually(lambda: node.stage.current == pytest.approx(0.6))
    drv.disable()
    assert eventually(lambda: node.state.name == "READY_TO_SWITCH_ON") and node.stage.current == 0.0


def test_a_drive_that_applies_rpdos_at_sync_gets_its_own_sync_after_every_write():
    drv = create(section(rpdo_applies="at_sync"))
    with drv:
        node = drv.sim_node
        assert node.value(0x1400, 2) == 1
        drv.enable()
        drv.write_current_a(0.6)
        assert node.stage.current == pytest.approx(0.6)  # applied before write_current_a returned
        drv.write_current_a(0.0)
        assert node.stage.current == 0.0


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
    with pytest.raises(DriverError, match="no SDO answer from node 1"):
        create(section(simulate=False)).open()


@pytest.mark.parametrize("eds, message", [(None, "driver.can.eds is required"), ("/nonexistent.eds", "no such file")])
def test_the_eds_is_required(eds, message):
    sec = section()
    sec["can"]["eds"] = eds
    with pytest.raises(DriverError, match=message):
        create(sec).open()


def test_an_eds_without_a_needed_object_is_refused_naming_it(tmp_path):
    text = Path(EDS).read_text().replace("[6071]", "[2071]")  # no target torque
    (tmp_path / "drive.eds").write_text(text)
    with pytest.raises(DriverError, match=r"lacks 0x6071 \(target torque\)"):
        create(section(eds=str(tmp_path / "drive.eds"))).open()


# ---- a drive that refuses or changes the mapping -----------------------------------------------
@pytest.fixture
def lone_drive():
    """A simulated drive started on its own, and a driver section for its bus."""
    sec = section(simulate=False)
    node = SimulatedDrive(EDS, 1, "virtual", sec["can"]["channel"]).start()
    yield sec, node
    node.stop()


def test_a_mapping_the_drive_refuses_is_refused_at_open_naming_the_object(tmp_path):
    text = Path(EDS).read_text()
    head, tail = text.split("[6071]", 1)
    (tmp_path / "drive.eds").write_text(head + "[6071]" + tail.replace("PDOMapping=1", "PDOMapping=0", 1))
    sec = section(simulate=False)
    node = SimulatedDrive(str(tmp_path / "drive.eds"), 1, "virtual", sec["can"]["channel"]).start()
    try:
        with pytest.raises(DriverError, match=r"refused 0x1600:02 .*= 0x60710010: SDO abort 0x06040041"):
            create(sec).open()
    finally:
        node.stop()
    assert node.stage.current == 0.0 and node.state.name == "SWITCH_ON_DISABLED"


def test_a_mapping_that_reads_back_differently_is_refused_naming_the_object(lone_drive):
    sec, node = lone_drive
    node.node.add_read_callback(lambda index, subindex, od: 0x60770010 if (index, subindex) == (0x1A00, 2) else None)
    with pytest.raises(DriverError, match=r"reads back 0x1A00:02 .*as 0x60770010, not 0x60640020"):
        create(sec).open()


def test_a_drive_that_sends_no_heartbeat_is_refused_at_open(lone_drive):
    sec, node = lone_drive
    node.node.nmt.start_heartbeat = lambda ms: None  # ignores 0x1017
    with pytest.raises(DriverError, match=r"no heartbeat from drive node 1 within 250 ms of setting 0x1017 to 50 ms"):
        create(sec).open()
    assert node.stage.current == 0.0


def test_a_drive_found_faulted_is_refused_with_its_error_code_and_not_reset(lone_drive):
    sec, node = lone_drive
    node.inject_fault(0x2310, persistent=False)
    with pytest.raises(DriverError, match=r"in fault, error code 0x2310.*does not reset"):
        create(sec).open()
    assert node.state.name == "FAULT" and not any(cw & 0x80 for cw in node.received_controlwords)


# ---- faults per the standard ----------------------------------------------------------------------
def test_emcy_forces_0_a_until_reset_and_the_reset_walks_the_standard_transitions(enabled):
    drv, node = enabled
    cycles(drv, 3, 0.6)
    assert node.stage.current == pytest.approx(0.6)
    node.inject_fault(0x2310)  # continuous over-current
    seen = cycles(drv, 5, 0.6)
    assert [str(f) for f in seen[-1]] == ["EMCY (code 0x2310)", "drive fault, statusword (code 0x0218)"]
    assert node.stage.current == 0.0 and not any(cw & 0x80 for cw in node.received_controlwords)  # nobody reset it
    before = len(node.received_controlwords)
    drv.reset_faults()
    seen = cycles(drv, 8, 0.6)
    walk = [cw for i, cw in enumerate(node.received_controlwords[before:]) if i == 0 or cw != node.received_controlwords[before + i - 1]]
    assert walk[:4] == [0x80, 0x06, 0x07, 0x0F]  # rising edge of bit 7, Shutdown, Switch On, Enable Operation
    assert seen[-1] == [] and not drv.errors  # the drive's EMCY 0x0000 cleared them
    assert node.state.name == "OPERATION_ENABLED" and node.stage.current == pytest.approx(0.6)


def test_a_persistent_fault_is_not_hammered_with_resets(enabled):
    drv, node = enabled
    drv.s["fault_reset_retry_s"] = 0.3
    node.inject_fault(0x4310, persistent=True)  # excess temperature: the cause stays
    cycles(drv, 2, 0.6)
    drv.reset_faults()
    cycles(drv, 5, 0.6)
    assert node.state.name == "FAULT" and node.stage.current == 0.0
    resets = sum(1 for a, b in zip(node.received_controlwords, node.received_controlwords[1:]) if b & 0x80 and not a & 0x80)
    drv.reset_faults()  # within fault_reset_retry_s: ignored
    cycles(drv, 3, 0.6)
    again = sum(1 for a, b in zip(node.received_controlwords, node.received_controlwords[1:]) if b & 0x80 and not a & 0x80)
    assert resets == 1 and again == resets  # one rising edge of bit 7, not one per cycle
    node.clear_cause()
    time.sleep(0.3)
    drv.reset_faults()
    assert eventually(lambda: not cycles(drv, 1, 0.6)[0] and node.state.name == "OPERATION_ENABLED", 2.0)


def test_an_error_emcy_is_cleared_by_code_0000_and_a_warning_never_forces_0_a(enabled):
    drv, node = enabled
    node.inject_warning(0x4210)  # temperature warning: error register 0
    seen = cycles(drv, 3, 0.6)
    assert seen[-1] == [] and drv.warnings == {0x4210} and node.stage.current == pytest.approx(0.6)
    node.node.emcy.send(0x3210, 0x05)  # an error (register: generic + voltage) with no state change
    seen = cycles(drv, 3, 0.6)
    assert [str(f) for f in seen[-1]] == ["EMCY (code 0x3210)"] and node.stage.current == 0.0
    node.node.emcy.reset(0)
    seen = cycles(drv, 3, 0.6)
    assert seen[-1] == [] and node.stage.current == pytest.approx(0.6)


def test_a_lost_drive_heartbeat_is_a_fault(enabled):
    drv, node = enabled
    assert cycles(drv, 3, 0.0)[-1] == []
    node.stop_heartbeat()
    seen = cycles(drv, 20, 0.0)  # 200 ms > 3 × 50 ms
    assert any(f.what.startswith("drive heartbeat lost") for f in seen[-1])


def test_the_drive_stops_by_itself_when_the_loop_stalls_with_a_current_standing(enabled):
    drv, node = enabled
    cycles(drv, 3, 0.6)
    assert node.stage.current == pytest.approx(0.6)
    t0 = time.monotonic()  # no call: past loop_stall_s (50 ms) the heartbeat stops; 100 ms later the drive acts
    # 0x6007 = 2: disable voltage, torque off (read together: the drive's own thread acts)
    assert eventually(lambda: node.state.name == "SWITCH_ON_DISABLED" and node.stage.current == 0.0, 2.0)
    assert time.monotonic() - t0 >= 0.1  # not before the consumer time ran out
    seen = cycles(drv, 3, 0.6)
    assert any("left operation enabled" in f.what for f in seen[-1])
    drv.reset_faults()  # the heartbeat is back; the walk enables again
    assert eventually(lambda: not cycles(drv, 1, 0.6)[0] and node.state.name == "OPERATION_ENABLED", 2.0)


def test_an_idle_driver_keeps_the_drive_alive_and_a_dead_process_does_not():
    drv = create(section())
    with drv:
        node = drv.sim_node
        time.sleep(0.4)  # open, not enabled, nobody calling: 0 A stands, so the heartbeat goes on
        assert node.state.name == "READY_TO_SWITCH_ON" and not node._master_hb_lost
        drv._hb_stop.set()  # the process is gone: no more heartbeats
        assert eventually(lambda: node._master_hb_lost and node.state.name == "SWITCH_ON_DISABLED")


def test_zero_output_needs_no_set_up(enabled):
    drv, node = enabled
    cycles(drv, 3, 0.6)
    assert node.stage.current == pytest.approx(0.6)
    other = create({**drv_section_of(drv)})  # as systemd's ExecStopPost: a new process, no SDO
    other.zero_output()
    assert eventually(lambda: node.stage.current == 0.0 and node.nmt_state == "PRE-OPERATIONAL")


def drv_section_of(drv):
    sec = section()
    sec["can"] = {**drv.s, "simulate_drive": False}
    return sec


# ---- the simulated drive against CiA 402's state table ------------------------------------------
SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE, QUICK_STOP, RESET = 0x06, 0x07, 0x0F, 0x00, 0x02, 0x80
STATUS = {"switch on disabled": (0x4F, 0x40), "ready to switch on": (0x6F, 0x21), "switched on": (0x6F, 0x23),
          "operation enabled": (0x6F, 0x27), "quick stop active": (0x6F, 0x07), "fault": (0x4F, 0x08)}
PATH = {"switch on disabled": [], "ready to switch on": [SHUTDOWN], "switched on": [SHUTDOWN, SWITCH_ON],
        "operation enabled": [SHUTDOWN, SWITCH_ON, ENABLE]}
# (number in CiA 402, from, command(s), to), with quick stop option code 0x605A
TABLE = [
    (2, "switch on disabled", [SHUTDOWN], "ready to switch on", 2),
    (3, "ready to switch on", [SWITCH_ON], "switched on", 2),
    ("3+4", "ready to switch on", [ENABLE], "operation enabled", 2),
    (4, "switched on", [ENABLE], "operation enabled", 2),
    (5, "operation enabled", [SWITCH_ON], "switched on", 2),
    (6, "switched on", [SHUTDOWN], "ready to switch on", 2),
    (7, "ready to switch on", [DISABLE_VOLTAGE], "switch on disabled", 2),
    ("7q", "ready to switch on", [QUICK_STOP], "switch on disabled", 2),
    (8, "operation enabled", [SHUTDOWN], "ready to switch on", 2),
    (9, "operation enabled", [DISABLE_VOLTAGE], "switch on disabled", 2),
    (10, "switched on", [DISABLE_VOLTAGE], "switch on disabled", 2),
    ("10q", "switched on", [QUICK_STOP], "switch on disabled", 2),
    ("11+12", "operation enabled", [QUICK_STOP], "switch on disabled", 2),
    (11, "operation enabled", [QUICK_STOP], "quick stop active", 6),
    (16, "operation enabled", [QUICK_STOP, ENABLE], "operation enabled", 6),
    ("12", "operation enabled", [QUICK_STOP, DISABLE_VOLTAGE], "switch on disabled", 6),
    ("no 4 from switch on disabled", "switch on disabled", [ENABLE], "switch on disabled", 2),
]


@pytest.fixture
def sdo_master():
    """A plain canopen master (not the driver) talking to a lone simulated drive by SDO."""
    channel = f"table{next(_ids)}"
    node = SimulatedDrive(EDS, 1, "virtual", channel).start()
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    remote = net.add_node(1, EDS)
    yield node, remote
    net.disconnect()
    node.stop()


def state_shown(remote) -> str:
    sw = remote.sdo[0x6041].raw
    return next(name for name, (mask, value) in STATUS.items() if sw & mask == value)


@pytest.mark.parametrize("number, start, commands, end, option", TABLE, ids=[str(t[0]) for t in TABLE])
def test_every_state_transition_of_the_simulated_drive(sdo_master, number, start, commands, end, option):
    node, remote = sdo_master
    remote.sdo[0x605A].raw = option
    for cw in PATH[start]:
        remote.sdo[0x6040].raw = cw
    assert state_shown(remote) == start
    for cw in commands:
        remote.sdo[0x6040].raw = cw
    assert state_shown(remote) == end


def test_fault_13_14_and_reset_15_on_a_rising_edge_only_once_the_cause_is_gone(sdo_master):
    node, remote = sdo_master
    for cw in PATH["operation enabled"]:
        remote.sdo[0x6040].raw = cw
    node.inject_fault(0x2310, persistent=True)
    assert state_shown(remote) == "fault" and remote.sdo[0x603F].raw == 0x2310
    remote.sdo[0x6040].raw = RESET
    assert state_shown(remote) == "fault"  # the cause is still there
    node.clear_cause()
    remote.sdo[0x6040].raw = RESET | ENABLE  # bit 7 still set: no rising edge, nothing happens
    assert state_shown(remote) == "fault"
    remote.sdo[0x6040].raw = 0
    remote.sdo[0x6040].raw = RESET
    assert state_shown(remote) == "switch on disabled" and remote.sdo[0x603F].raw == 0


def test_the_simulated_drive_enforces_the_pdo_mapping_rules(sdo_master):
    node, remote = sdo_master
    with pytest.raises(canopen.SdoAbortedError) as e:
        remote.sdo[0x1600][1].raw = 0x60400010  # RPDO1 valid: its mapping may not change
    assert e.value.code == 0x08000022
    remote.sdo[0x1400][1].raw = 0x80000201
    with pytest.raises(canopen.SdoAbortedError) as e:
        remote.sdo[0x1600][1].raw = 0x60400010  # count not 0
    assert e.value.code == 0x08000022
    remote.sdo[0x1600][0].raw = 0
    with pytest.raises(canopen.SdoAbortedError) as e:
        remote.sdo[0x1600][1].raw = 0x60410010  # the statusword is read-only: not an RPDO object
    assert e.value.code == 0x06040041
    with pytest.raises(canopen.SdoAbortedError) as e:
        remote.sdo[0x1600][1].raw = 0x20000010  # no such object
    assert e.value.code == 0x06020000
