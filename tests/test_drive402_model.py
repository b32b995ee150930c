"""Tests of the independent CiA 402 drive model (tests/drive402), driven as a master would.

canopen (RemoteNode / BaseNode402 with a master-side object dictionary written here from CiA
301/402) and raw python-can frames on a virtual bus.  Every test uses its own channel name.
Timing bounds are deliberately generous (shared 2-core machine): assertions are on events and
their order, with lower bounds for delays only.
"""
import queue
import struct
import time
import uuid

import can
import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, ObjectDictionary
from canopen.objectdictionary import datatypes as dt
from canopen.profiles.p402 import BaseNode402
from canopen.sdo.exceptions import SdoAbortedError

from drive402 import (
    FAULT, OPERATION_ENABLED, PRE_OPERATIONAL, OPERATIONAL, QUICK_STOP_ACTIVE, READY_TO_SWITCH_ON,
    STOPPED, SWITCH_ON_DISABLED, FAULT_REACTION_ACTIVE, Drive402, DriveOptions, MotionPlant,
)

NODE = 3
MASTER_ID = 0x7E


# ------------------------------------------------------------------ helpers
@pytest.fixture
def channel(request):
    return f"d402-{request.node.name}-{uuid.uuid4().hex[:8]}"


def _var(name, index, sub, dtype, access="rw", pdo=False):
    v = ODVariable(name, index, sub)
    v.data_type, v.access_type, v.pdo_mappable = dtype, access, pdo
    return v


def master_od():
    """The master's view of a CiA 402 drive, written from the standards (not from the model)."""
    od = ObjectDictionary()

    def var(index, name, dtype, access="rw", pdo=False):
        od.add_object(_var(name, index, 0, dtype, access, pdo))

    def record(index, name, members, array=False):
        obj = (ODArray if array else ODRecord)(name, index)
        for sub, (mname, dtype, access) in members.items():
            obj.add_member(_var(mname, index, sub, dtype, access))
        od.add_object(obj)

    var(0x1000, "Device type", dt.UNSIGNED32, "ro")
    var(0x1001, "Error register", dt.UNSIGNED8, "ro")
    record(0x1003, "Pre-defined error field", {0: ("Number of errors", dt.UNSIGNED8, "rw"),
                                               **{s: (f"Error {s}", dt.UNSIGNED32, "ro") for s in range(1, 9)}}, True)
    var(0x1005, "COB-ID SYNC", dt.UNSIGNED32)
    var(0x1006, "Communication cycle period", dt.UNSIGNED32)
    var(0x1008, "Device name", dt.VISIBLE_STRING, "ro")
    var(0x1014, "COB-ID EMCY", dt.UNSIGNED32)
    record(0x1016, "Consumer heartbeat time", {0: ("n", dt.UNSIGNED8, "ro"),
                                               **{s: (f"Consumer {s}", dt.UNSIGNED32, "rw") for s in range(1, 5)}}, True)
    var(0x1017, "Producer heartbeat time", dt.UNSIGNED16)
    record(0x1018, "Identity", {0: ("n", dt.UNSIGNED8, "ro"), 1: ("Vendor", dt.UNSIGNED32, "ro"),
                                2: ("Product", dt.UNSIGNED32, "ro"), 9: ("No such sub", dt.UNSIGNED32, "ro")})
    for k in range(4):
        record(0x1400 + k, f"RPDO{k+1} comm", {0: ("n", dt.UNSIGNED8, "ro"), 1: ("COB-ID", dt.UNSIGNED32, "rw"),
                                               2: ("Type", dt.UNSIGNED8, "rw")})
        record(0x1600 + k, f"RPDO{k+1} map", {0: ("n", dt.UNSIGNED8, "rw"),
                                              **{s: (f"Entry {s}", dt.UNSIGNED32, "rw") for s in range(1, 9)}})
        record(0x1800 + k, f"TPDO{k+1} comm", {0: ("n", dt.UNSIGNED8, "ro"), 1: ("COB-ID", dt.UNSIGNED32, "rw"),
                                               2: ("Type", dt.UNSIGNED8, "rw"), 3: ("Inhibit", dt.UNSIGNED16, "rw"),
                                               5: ("Event timer", dt.UNSIGNED16, "rw")})
        record(0x1A00 + k, f"TPDO{k+1} map", {0: ("n", dt.UNSIGNED8, "rw"),
                                              **{s: (f"Entry {s}", dt.UNSIGNED32, "rw") for s in range(1, 9)}})
    var(0x1234, "Not in the drive", dt.UNSIGNED32)
    var(0x2000, "Command", dt.UNSIGNED32, "wo")
    var(0x2001, "Label", dt.VISIBLE_STRING)
    var(0x603F, "Error code", dt.UNSIGNED16, "ro", True)
    var(0x6007, "Abort connection option code", dt.INTEGER16)
    var(0x6040, "Controlword", dt.UNSIGNED16, "rw", True)
    var(0x6041, "Statusword", dt.UNSIGNED16, "ro", True)
    var(0x605A, "Quick stop option code", dt.INTEGER16)
    var(0x6060, "Modes of operation", dt.INTEGER8, "rw", True)
    var(0x6061, "Modes of operation display", dt.INTEGER8, "ro", True)
    var(0x6064, "Position actual value", dt.INTEGER32, "ro", True)
    var(0x606C, "Velocity actual value", dt.INTEGER32, "ro", True)
    var(0x6071, "Target torque", dt.INTEGER16, "rw", True)
    var(0x6072, "Max torque", dt.UNSIGNED16, "rw", True)
    var(0x6075, "Motor rated current", dt.UNSIGNED32)
    var(0x6076, "Motor rated torque", dt.UNSIGNED32)
    var(0x6077, "Torque actual value", dt.INTEGER16, "ro", True)
    record(0x60C2, "Interpolation time period", {0: ("n", dt.UNSIGNED8, "ro"), 1: ("Value", dt.UNSIGNED8, "rw"),
                                                 2: ("Index", dt.INTEGER8, "rw")})
    var(0x6502, "Supported drive modes", dt.UNSIGNED32, "ro")
    return od


class Master:
    """A canopen network with the drive as a BaseNode402, plus raw frame helpers."""

    def __init__(self, channel, node_id=NODE):
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel, receive_own_messages=False)
        self.node = BaseNode402(node_id, master_od())
        self.network.add_node(self.node)
        self.raw = can.Bus(interface="virtual", channel=channel)
        self.tasks = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        for task in self.tasks:
            task.stop()
        self.raw.shutdown()
        self.network.disconnect()

    def send(self, cob, data=b"", rtr=False):
        self.raw.send(can.Message(arbitration_id=cob, data=bytes(data), is_extended_id=False,
                                  is_remote_frame=rtr, dlc=len(data) if not rtr else 8))

    def drain(self):
        while self.raw.recv(0) is not None:
            pass

    def expect(self, cob, timeout=1.0, pred=lambda m: True):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.raw.recv(max(0.0, deadline - time.monotonic()))
            if m is not None and m.arbitration_id == cob and pred(m):
                return m
        return None

    def sdo_raw(self, request, node=NODE, timeout=0.5):
        self.drain()
        self.send(0x600 + node, bytes(request).ljust(8, b"\0"))
        m = self.expect(0x580 + node, timeout)
        time.sleep(0.005)
        self.node.sdo.responses = queue.Queue()   # canopen's client saw the answer too: forget it
        return None if m is None else bytes(m.data)

    def heartbeat(self, period_s=0.02, state=0x05):
        task = self.network.send_periodic(0x700 + MASTER_ID, [state], period_s)
        self.tasks.append(task)
        return task


@pytest.fixture
def make(channel):
    made = []

    def _make(options=None, plant=None, node_id=NODE):
        drive = Drive402(channel, node_id, options=options or DriveOptions(), plant=plant)
        master = Master(channel, node_id)
        drive.start()
        made.append((drive, master))
        return drive, master

    yield _make
    for drive, master in made:
        master.close()
        drive.stop()


def abort_code(fn):
    with pytest.raises(SdoAbortedError) as info:
        fn()
    return info.value.code


def booted(drive, timeout=2.0):
    assert drive.wait_for(lambda d: d.nmt_state == PRE_OPERATIONAL, timeout)


def enable_cst(drive, master, torque=0):
    """SDO only: mode 10, target, Shutdown, Switch on, Enable operation."""
    sdo = master.node.sdo
    sdo[0x6060].raw = 10
    sdo[0x6071].raw = torque
    for cw in (0x06, 0x07, 0x0F):
        sdo[0x6040].raw = cw
    assert drive.state == OPERATION_ENABLED


# ------------------------------------------------------------------ NMT
def test_bootup_then_nmt_states_gate_sdo_and_pdo(make):
    drive, m = make()
    boot = m.expect(0x700 + NODE, 2.0)
    assert boot is not None and bytes(boot.data) == b"\x00"
    booted(drive)
    assert m.node.sdo[0x1000].raw == 0x00020192
    # pre-operational: no PDO even on a change of the statusword
    m.node.sdo[0x6040].raw = 0x06
    m.drain()
    assert m.expect(0x180 + NODE, 0.2) is None
    # operational: the event-driven TPDO1 (statusword) goes out once at least
    m.node.nmt.send_command(0x01)
    tpdo = m.expect(0x180 + NODE, 1.0)
    assert tpdo is not None and struct.unpack("<H", tpdo.data)[0] & 0x6F == 0x21
    assert drive.nmt_state == OPERATIONAL
    # stopped: SDO unanswered, PDO silent
    m.node.nmt.send_command(0x02)
    assert drive.wait_for(lambda d: d.nmt_state == STOPPED)
    assert m.sdo_raw([0x40, 0x00, 0x10, 0]) is None
    m.send(0x200 + NODE, struct.pack("<H", 0x07))
    time.sleep(0.05)
    assert drive.state == READY_TO_SWITCH_ON
    # pre-operational again: SDO answered
    m.node.nmt.send_command(0x80)
    assert m.sdo_raw([0x40, 0x00, 0x10, 0])[0] == 0x43
    states = [s for _, s in drive.nmt_state_log()]
    assert states == ["INITIALISING", PRE_OPERATIONAL, OPERATIONAL, STOPPED, PRE_OPERATIONAL]
    assert [r.command for r in drive.nmt_log()] == [0x01, 0x02, 0x80]


def test_reset_communication_restores_comm_objects_and_keeps_application(make):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    sdo[0x1017].raw = 50
    sdo[0x1014].raw = 0x80000000 | 0x85
    sdo[0x1800][1].raw = 0x80000000 | 0x183
    enable_cst(drive, m, torque=100)
    m.node.nmt.send_command(0x01)
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
    m.drain()
    m.node.nmt.send_command(0x82)
    boot = m.expect(0x700 + NODE, 1.0, lambda msg: bytes(msg.data) == b"\x00")
    assert boot is not None
    booted(drive)
    assert sdo[0x1017].raw == 0 and sdo[0x1014].raw == 0x80 + NODE and sdo[0x1800][1].raw == 0x180 + NODE
    # the application is not part of the communication reset (CiA 301 §7.2.8.2.2.4)
    assert drive.state == OPERATION_ENABLED and drive.current_at(time.monotonic()) == pytest.approx(0.3)


def test_reset_node_resets_application_and_drops_current(make):
    drive, m = make()
    booted(drive)
    enable_cst(drive, m, torque=200)
    t = time.monotonic()
    assert drive.current_at(t) == pytest.approx(0.6)
    m.drain()
    m.node.nmt.send_command(0x81)
    assert m.expect(0x700 + NODE, 1.0, lambda msg: bytes(msg.data) == b"\x00") is not None
    booted(drive)
    assert drive.state == SWITCH_ON_DISABLED
    assert m.node.sdo[0x6071].raw == 0 and m.node.sdo[0x6060].raw == 0
    reset_t = [r.t for r in drive.nmt_log() if r.command == 0x81][0]
    assert not drive.nonzero_current_after(reset_t + 0.001)


def test_heartbeat_producer(make):
    drive, m = make()
    booted(drive)
    m.drain()
    m.node.sdo[0x1017].raw = 20
    beats = []
    deadline = time.monotonic() + 1.0
    while len(beats) < 5 and time.monotonic() < deadline:
        msg = m.expect(0x700 + NODE, 0.5)
        if msg is not None:
            beats.append(msg)
    assert len(beats) == 5 and all(bytes(b.data) == b"\x7f" for b in beats)
    m.node.nmt.send_command(0x01)
    assert m.expect(0x700 + NODE, 0.5, lambda msg: bytes(msg.data) == b"\x05") is not None
    m.node.nmt.send_command(0x02)
    assert m.expect(0x700 + NODE, 0.5, lambda msg: bytes(msg.data) == b"\x04") is not None


# ------------------------------------------------------------------ SDO
def test_sdo_expedited_and_segmented_both_ways(make):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    assert sdo[0x1008].raw == "Drive402 model servo drive"          # segmented upload
    sdo[0x2001].raw = "a label longer than 7 bytes"                 # segmented download
    assert sdo[0x2001].raw == "a label longer than 7 bytes"
    sdo[0x6071].raw = -123                                         # expedited both ways
    assert sdo[0x6071].raw == -123
    assert sdo[0x1018][1].raw == DriveOptions().vendor_id
    # raw: segmented download of an UNSIGNED16 with a size indicated
    assert m.sdo_raw([0x21, 0x71, 0x60, 0, 2, 0, 0, 0])[0] == 0x60
    assert m.sdo_raw([0x0B, 0x2C, 0x01])[0] == 0x20                 # t=0, n=5, c=1: 0x012C
    assert sdo[0x6071].raw == 300
    # raw: expedited download without size indication
    assert m.sdo_raw([0x22, 0x71, 0x60, 0, 0x10, 0, 0, 0])[0] == 0x60
    assert sdo[0x6071].raw == 16
    log = drive.sdo_log()
    assert any(r.index == 0x1008 and r.access == "read" and r.abort is None for r in log)
    assert any(r.index == 0x2001 and r.access == "write" and r.abort is None for r in log)


def test_sdo_abort_codes(make):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    assert abort_code(lambda: sdo[0x1234].raw) == 0x06020000
    assert abort_code(lambda: sdo[0x1018][9].raw) == 0x06090011
    assert abort_code(lambda: setattr(sdo[0x6041], "raw", 1)) == 0x06010002
    assert abort_code(lambda: sdo[0x2000].raw) == 0x06010001
    assert abort_code(lambda: setattr(sdo[0x2000], "raw", 7)) == 0x08000000
    assert abort_code(lambda: setattr(sdo[0x6007], "raw", 4)) == 0x06090031
    assert abort_code(lambda: setattr(sdo[0x6007], "raw", -1)) == 0x06090032
    assert abort_code(lambda: setattr(sdo[0x6060], "raw", 7)) == 0x06090030
    assert abort_code(lambda: setattr(sdo[0x1003][0], "raw", 3)) == 0x06090030
    # a valid PDO's mapping cannot change (state), an RPDO cannot carry the statusword
    assert abort_code(lambda: setattr(sdo[0x1600][1], "raw", 0x60710010)) == 0x08000022
    sdo[0x1401][1].raw = 0x80000000 | 0x300 + NODE
    assert abort_code(lambda: setattr(sdo[0x1601][1], "raw", 0x60410010)) == 0x06040041
    assert abort_code(lambda: setattr(sdo[0x1601][1], "raw", 0x60710020)) == 0x06040043
    sdo[0x1601][1].raw = 0x60710010
    sdo[0x1601][0].raw = 1
    assert abort_code(lambda: setattr(sdo[0x1601][2], "raw", 0x60400010)) == 0x08000022  # sub0 != 0
    sdo[0x1601][0].raw = 0
    sdo[0x1601][2].raw = 0x60600008
    sdo[0x1601][3].raw = 0x60FF0020
    sdo[0x1601][4].raw = 0x60400010
    assert abort_code(lambda: setattr(sdo[0x1601][0], "raw", 4)) == 0x06040042             # 72 bits
    assert abort_code(lambda: setattr(sdo[0x1601][0], "raw", 9)) == 0x06090031
    assert abort_code(lambda: setattr(sdo[0x1005], "raw", 0x40000080)) == 0x06090030   # not a SYNC producer
    # raw: 4 bytes into an INTEGER16 -> length mismatch; toggle error in a segmented download
    assert m.sdo_raw([0x23, 0x71, 0x60, 0, 1, 0, 0, 0]) == bytes([0x80, 0x71, 0x60, 0]) + struct.pack("<I", 0x06070010)
    assert m.sdo_raw([0x21, 0x01, 0x20, 0, 9, 0, 0, 0])[0] == 0x60
    assert m.sdo_raw([0x10, 1, 2, 3, 4, 5, 6, 7])[4:] == struct.pack("<I", 0x05030000)
    assert m.sdo_raw([0xC0, 0x00, 0x10, 0])[4:] == struct.pack("<I", 0x05040001)   # block upload
    assert [r.abort for r in drive.sdo_log() if r.abort][:2] == [0x06020000, 0x06090011]


# ------------------------------------------------------------------ PDO
def test_pdo_mapping_by_sdo_and_traffic(make):
    drive, m = make()
    booted(drive)
    node = m.node
    node.tpdo.read()
    node.rpdo.read()
    # TPDO2: statusword, torque actual, position; synchronous every SYNC
    tp = node.tpdo[2]
    tp.clear()
    tp.add_variable(0x6041)
    tp.add_variable(0x6077)
    tp.add_variable(0x6064)
    tp.trans_type = 1
    tp.enabled = True
    tp.save()
    # RPDO2: controlword + target torque, event-driven
    rp = node.rpdo[2]
    rp.clear()
    rp.add_variable(0x6040)
    rp.add_variable(0x6071)
    rp.trans_type = 255
    rp.enabled = True
    rp.save()
    assert node.sdo[0x1A01][0].raw == 3 and node.sdo[0x1A01][2].raw == 0x60770010
    assert node.sdo[0x1401][1].raw == 0x300 + NODE
    node.sdo[0x6060].raw = 10
    node.nmt.send_command(0x01)
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
    for cw in (0x06, 0x07, 0x0F):
        rp[0x6040].raw = cw
        rp[0x6071].raw = 250
        rp.transmit()
        time.sleep(0.02)
    assert drive.wait_for(lambda d: d.state == OPERATION_ENABLED)
    assert drive.current_at(time.monotonic()) == pytest.approx(0.75)
    m.drain()
    m.network.sync.transmit()
    msg = m.expect(0x280 + NODE, 1.0)
    assert msg is not None and len(msg.data) == 8
    sw, tq, _ = struct.unpack("<HhI", msg.data)
    assert sw & 0x6F == 0x27 and tq == 250 and sw & (1 << 12)
    outcomes = [r.outcome for r in drive.rpdo_log() if r.number == 2]
    assert outcomes == ["applied"] * 3


def test_synchronous_rpdo_applies_at_next_sync(make):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    sdo[0x1401][1].raw = 0x80000000 | 0x300 + NODE
    sdo[0x1601][0].raw = 0
    sdo[0x1601][1].raw = 0x60710010
    sdo[0x1601][0].raw = 1
    sdo[0x1401][2].raw = 1
    sdo[0x1401][1].raw = 0x300 + NODE
    enable_cst(drive, m)
    m.node.nmt.send_command(0x01)
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
    m.send(0x300 + NODE, struct.pack("<h", 100))
    assert drive.wait_for(lambda d: any(r.outcome == "buffered" for r in d.rpdo_log()))
    time.sleep(0.05)
    assert drive.current_at(time.monotonic()) == 0.0                   # not before the SYNC
    m.send(0x80)
    assert drive.wait_for(lambda d: d.current_at(time.monotonic()) == pytest.approx(0.3))
    sync_t = drive.sync_times()[0]
    assert [t for t, a, _ in drive.current_log() if a > 0][0] >= sync_t
    # a too short RPDO is not processed and signalled by EMCY 8210h
    m.send(0x300 + NODE, b"\x01")
    assert drive.wait_for(lambda d: any(e.code == 0x8210 for e in d.emcy_log()))


def test_tpdo_rtr_and_cobid_rules(make):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    assert abort_code(lambda: setattr(sdo[0x1800][1], "raw", 0x190)) == 0x06090030   # id change while valid
    assert abort_code(lambda: setattr(sdo[0x1800][2], "raw", 245)) == 0x06090030     # reserved type
    assert abort_code(lambda: setattr(sdo[0x1400][2], "raw", 253)) == 0x06090030     # RTR type for an RPDO
    sdo[0x1800][1].raw = 0x80000190
    sdo[0x1800][1].raw = 0x190
    assert sdo[0x1800][1].raw == 0x190
    m.node.nmt.send_command(0x01)
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
    m.drain()
    m.send(0x190, rtr=True)
    assert m.expect(0x190, 1.0) is not None


# ------------------------------------------------------------------ CiA 402 with BaseNode402
def test_full_402_state_walk_with_basenode402(make):
    drive, m = make()
    booted(drive)
    node = m.node
    node.sdo[0x605A].raw = 6                       # stay in quick stop active (transition 16 allowed)
    node.setup_402_state_machine()
    node.nmt.state = "OPERATIONAL"
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    assert node.sdo[0x6061].raw == 10
    walk = ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE",
            "OPERATION ENABLED", "SWITCHED ON", "READY TO SWITCH ON", "SWITCH ON DISABLED",
            "OPERATION ENABLED", "SWITCH ON DISABLED"]
    for target in walk:
        node.state = target
        assert drive.state == target
    seen = [s for _, s in drive.state_log()]
    assert seen == ["NOT READY TO SWITCH ON", "SWITCH ON DISABLED"] + walk[:8] + [
        "READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "SWITCH ON DISABLED"]


def test_statusword_bits(make):
    drive, m = make(DriveOptions(internal_limit_above_permille=500))
    booted(drive)
    assert drive.statusword == 0x0240                          # switch on disabled, remote
    enable_cst(drive, m, torque=100)
    sw = m.node.sdo[0x6041].raw
    assert sw & 0x6F == 0x27 and sw & 0x10 and sw & 0x20       # voltage enabled, no quick stop
    assert sw & (1 << 9) and sw & (1 << 10) and sw & (1 << 12) and not sw & (1 << 11)
    m.node.sdo[0x6071].raw = 800                              # above the internal limit
    sw = m.node.sdo[0x6041].raw
    assert sw & (1 << 11) and not sw & (1 << 10)
    assert drive.current_at(time.monotonic()) == pytest.approx(1.5)
    m.node.sdo[0x6060].raw = 4                                # profile torque: bit 12 reserved
    assert not m.node.sdo[0x6041].raw & (1 << 12)
    m.node.sdo[0x6040].raw = 0x010F                           # halt in profile torque: no torque
    assert drive.current_at(time.monotonic()) == 0.0


def test_torque_only_in_operation_enabled_and_torque_modes(make):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    sdo[0x6071].raw = 200
    for cw in (0x06, 0x07):
        sdo[0x6040].raw = cw
    sdo[0x6060].raw = 10
    assert drive.current_at(time.monotonic()) == 0.0          # switched on: no torque
    sdo[0x6040].raw = 0x0F
    t_on = time.monotonic()
    assert drive.current_at(t_on) == pytest.approx(0.6)       # 200 ‰ of 3 A
    sdo[0x6060].raw = 0                                       # no mode: no torque
    assert drive.current_at(time.monotonic()) == 0.0
    sdo[0x6060].raw = 4
    assert drive.current_at(time.monotonic()) == pytest.approx(0.6)
    sdo[0x6072].raw = 100                                      # max torque clamps
    assert drive.current_at(time.monotonic()) == pytest.approx(0.3)
    sdo[0x6075].raw = 1000                                     # scaling follows 0x6075
    assert drive.current_at(time.monotonic()) == pytest.approx(0.1)
    sdo[0x6040].raw = 0x06
    t_off = time.monotonic()
    assert not drive.nonzero_current_after(t_off)
    assert drive.max_abs_current_after(t_on - 1) == pytest.approx(0.6)


# ------------------------------------------------------------------ errors and EMCY
def test_faults_emcy_and_0000h_with_remaining_register(make):
    drive, m = make()
    booted(drive)
    enable_cst(drive, m, torque=200)
    m.drain()
    t0 = time.monotonic()
    drive.inject_error(0x3210, 0x04)                            # DC link over-voltage
    emcy = m.expect(0x80 + NODE, 1.0)
    assert bytes(emcy.data[:3]) == bytes([0x10, 0x32, 0x05])
    assert drive.wait_for(lambda d: d.state == FAULT)
    assert FAULT_REACTION_ACTIVE in [s for t, s in drive.state_log() if t >= t0]
    assert not drive.nonzero_current_after(t0 + 0.0005)
    drive.inject_error(0x2310, 0x02)                            # continuous over-current
    assert bytes(m.expect(0x80 + NODE, 1.0).data[:3]) == bytes([0x10, 0x23, 0x07])
    assert m.node.sdo[0x1001].raw == 0x07
    assert m.node.sdo[0x1003][0].raw == 2 and m.node.sdo[0x1003][1].raw == 0x2310
    drive.clear_error(0x2310)
    assert bytes(m.expect(0x80 + NODE, 1.0).data[:3]) == bytes([0x00, 0x00, 0x05])
    # a fault reset while 0x3210 is still active does not leave Fault
    m.node.sdo[0x6040].raw = 0x00
    m.node.sdo[0x6040].raw = 0x80
    assert drive.state == FAULT
    drive.clear_error(0x3210)
    assert bytes(m.expect(0x80 + NODE, 1.0).data[:3]) == bytes([0x00, 0x00, 0x00])
    m.node.sdo[0x6040].raw = 0x80                               # bit 7 still 1: no edge
    assert drive.state == FAULT
    m.node.sdo[0x6040].raw = 0x00
    m.node.sdo[0x6040].raw = 0x80
    assert drive.state == SWITCH_ON_DISABLED
    assert [(e.code, e.register) for e in drive.emcy_log()] == [
        (0x3210, 0x05), (0x2310, 0x07), (0x0000, 0x05), (0x0000, 0x00)]
    m.node.sdo[0x2000].raw = 1                                  # manufacturer command: clear history
    assert m.node.sdo[0x1003][0].raw == 0


def test_warning_sets_bit7_without_state_change_and_keeps_torque(make):
    drive, m = make()
    booted(drive)
    enable_cst(drive, m, torque=200)
    drive.inject_error(0x4210, 0x08, fault=False)              # excess temperature, warning
    assert drive.wait_for(lambda d: d.emcy_log())
    assert drive.state == OPERATION_ENABLED and drive.statusword & 0x80
    assert drive.current_at(time.monotonic()) == pytest.approx(0.6)
    assert m.node.sdo[0x603F].raw == 0x4210 and m.node.sdo[0x1001].raw == 0x09
    drive.clear_error(0x4210)
    assert not drive.statusword & 0x80 and m.node.sdo[0x603F].raw == 0


def test_emcy_cobid_in_1014_is_writable_by_the_rules(make):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    assert sdo[0x1014].raw == 0x80 + NODE
    assert abort_code(lambda: setattr(sdo[0x1014], "raw", 0xA2)) == 0x06090030
    sdo[0x1014].raw = 0x80000000 | 0xA2
    drive.inject_error(0x5000, 0x01)
    time.sleep(0.05)
    assert drive.emcy_log() == []                               # EMCY not valid: nothing sent
    drive.clear_error(0x5000)
    sdo[0x1014].raw = 0xA2
    m.drain()
    drive.inject_error(0x5000, 0x01, fault=False)
    assert m.expect(0xA2, 1.0) is not None and drive.emcy_log()[-1].cob_id == 0xA2


# ------------------------------------------------------------------ heartbeat consumer / 0x6007
@pytest.mark.parametrize("option,expected", [(0, OPERATION_ENABLED), (1, FAULT), (2, SWITCH_ON_DISABLED),
                                             (3, SWITCH_ON_DISABLED)])
def test_heartbeat_consumer_timeout_acts_per_6007(make, option, expected):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    sdo[0x6007].raw = option
    sdo[0x1016][1].raw = (MASTER_ID << 16) | 100
    hb = m.heartbeat(0.02)
    enable_cst(drive, m, torque=200)
    time.sleep(0.3)
    assert drive.state == OPERATION_ENABLED and drive.emcy_log() == []     # heartbeat present
    hb.stop()
    t_stop = time.monotonic()
    assert drive.wait_for(lambda d: any(e.code == 0x8130 for e in d.emcy_log()), 2.0)
    assert drive.wait_for(lambda d: d.state == expected, 1.0)
    emcy_t = [e.t for e in drive.emcy_log() if e.code == 0x8130][0]
    assert emcy_t - t_stop >= 0.08                             # not before the consumer time
    if option == 0:
        assert drive.current_at(time.monotonic()) == pytest.approx(0.6)  # "no action" keeps torque
    else:
        assert not drive.nonzero_current_after(emcy_t + 0.001)
    if option == 3:
        assert QUICK_STOP_ACTIVE in [s for t, s in drive.state_log() if t >= emcy_t - 0.001]
    # the heartbeat comes back: EMCY 0000h with the remaining register
    m.heartbeat(0.02)
    assert drive.wait_for(lambda d: d.emcy_log()[-1].code == 0x0000, 1.0)
    assert drive.emcy_log()[-1].register == 0x00


def test_heartbeat_consumer_rules(make):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    sdo[0x1016][1].raw = (MASTER_ID << 16) | 50
    assert abort_code(lambda: setattr(sdo[0x1016][2], "raw", (MASTER_ID << 16) | 80)) == 0x06040043
    time.sleep(0.2)                                           # monitoring starts with a first heartbeat
    assert drive.emcy_log() == []


# ------------------------------------------------------------------ options
def test_option_boot_delay(make):
    t0 = time.monotonic()
    drive, m = make(DriveOptions(boot_delay_s=0.3))
    assert m.sdo_raw([0x40, 0x00, 0x10, 0], timeout=0.1) is None     # not booted: no answer
    boot = m.expect(0x700 + NODE, 2.0)
    assert boot is not None and time.monotonic() - t0 >= 0.3
    assert m.sdo_raw([0x40, 0x00, 0x10, 0])[0] == 0x43
    assert drive.sdo_log()[0].index == 0x1000 and len(drive.sdo_log()) == 1


def test_option_operational_delay_drops_early_controlwords(make):
    drive, m = make(DriveOptions(operational_delay_s=(0.1, 0.15)))
    booted(drive)
    m.node.nmt.send_command(0x01)
    m.send(0x200 + NODE, struct.pack("<H", 0x06))                # RPDO1: controlword
    m.node.sdo[0x6040].raw = 0x06                                 # by SDO too
    time.sleep(0.01)
    assert drive.state == SWITCH_ON_DISABLED and drive.nmt_state == PRE_OPERATIONAL
    assert drive.rpdo_log()[0].outcome == "dropped: not yet operational"
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL, 1.0)
    m.send(0x200 + NODE, struct.pack("<H", 0x06))
    assert drive.wait_for(lambda d: d.state == READY_TO_SWITCH_ON)
    assert [c[3] for c in drive.controlword_log()] == [False, True]          # the SDO one, then the RPDO


def test_option_controlword_twice(make):
    drive, m = make(DriveOptions(controlword_twice=True))
    booted(drive)
    sdo = m.node.sdo
    sdo[0x6040].raw = 0x06
    assert drive.state == SWITCH_ON_DISABLED
    sdo[0x6040].raw = 0x06
    assert drive.state == READY_TO_SWITCH_ON
    drive.inject_error(0x7500, 0x01)
    assert drive.wait_for(lambda d: d.state == FAULT)
    drive.clear_error(0x7500)
    sdo[0x6040].raw = 0x00
    sdo[0x6040].raw = 0x80                                        # bit 7 held for one frame only
    sdo[0x6040].raw = 0x00
    assert drive.state == FAULT
    sdo[0x6040].raw = 0x00
    sdo[0x6040].raw = 0x80
    sdo[0x6040].raw = 0x80
    assert drive.state == SWITCH_ON_DISABLED


def test_option_cobid_bit30_forced(make):
    drive, m = make(DriveOptions(cobid_bit30_forced=True))
    booted(drive)
    sdo = m.node.sdo
    assert sdo[0x1800][1].raw == 0x40000000 | 0x180 + NODE
    sdo[0x1800][1].raw = 0x80000000 | 0x180 + NODE
    assert sdo[0x1800][1].raw == 0xC0000000 | 0x180 + NODE
    sdo[0x1800][1].raw = 0x180 + NODE
    assert sdo[0x1800][1].raw == 0x40000000 | 0x180 + NODE
    m.node.nmt.send_command(0x01)
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
    time.sleep(0.05)
    m.drain()
    m.send(0x180 + NODE, rtr=True)
    assert m.expect(0x180 + NODE, 0.2) is None                    # no RTR on this device


def test_option_tpdo_cobid_read_only(make):
    drive, m = make(DriveOptions(tpdo_cobid_read_only=True))
    booted(drive)
    sdo = m.node.sdo
    assert [sdo[0x1800 + k][1].raw for k in range(4)] == [0x180 + NODE, 0x280 + NODE, 0x380 + NODE, 0x480 + NODE]
    assert abort_code(lambda: setattr(sdo[0x1801][1], "raw", 0x80000000 | 0x280 + NODE)) == 0x06010002
    sdo[0x1A01][0].raw = 0                                        # mapping still possible in pre-op
    sdo[0x1A01][1].raw = 0x60410010
    sdo[0x1A01][0].raw = 1
    m.node.nmt.send_command(0x01)
    assert m.expect(0x280 + NODE, 1.0) is not None


def test_option_emcy_cobid(make):
    drive, m = make(DriveOptions(emcy_cobid=0x0A1))
    booted(drive)
    assert m.node.sdo[0x1014].raw == 0x0A1
    m.drain()
    drive.inject_error(0x4310, 0x08, fault=False)
    assert m.expect(0x0A1, 1.0) is not None
    assert m.expect(0x80 + NODE, 0.1) is None


def test_option_mode_stuck(make):
    drive, m = make(DriveOptions(mode_stuck=3))
    booted(drive)
    sdo = m.node.sdo
    sdo[0x6060].raw = 10
    assert sdo[0x6060].raw == 10 and sdo[0x6061].raw == 3
    enable_cst(drive, m, torque=0)
    # the drive runs its velocity loop: a 0 ‰ torque command still gives its standstill current
    assert drive.current_at(time.monotonic()) == pytest.approx(0.18)
    assert not drive.statusword & (1 << 11)


def test_option_sdo_delay(make):
    drive, m = make(DriveOptions(sdo_delay_s=0.05))
    booted(drive)
    t = time.monotonic()
    assert m.sdo_raw([0x40, 0x00, 0x10, 0], timeout=2.0)[0] == 0x43
    assert time.monotonic() - t >= 0.05


def test_option_start_enabled_with_torque(make):
    drive, m = make(DriveOptions(start_enabled_with_torque=300))
    t0 = time.monotonic()
    assert drive.state == OPERATION_ENABLED and drive.nmt_state == OPERATIONAL
    assert drive.current_at(t0) == pytest.approx(0.9)
    assert m.node.sdo[0x6007].raw == 0 and m.node.sdo[0x6061].raw == 10
    assert not any(data == b"\x00" and cob == 0x700 + NODE for _, cob, data in drive.sent_frames())
    m.node.sdo[0x6040].raw = 0x06                                  # Shutdown by SDO first
    t1 = time.monotonic()
    assert not drive.nonzero_current_after(t1)


def test_options_missing_objects_and_scaling(make):
    drive, m = make(DriveOptions(has_60c2=False, has_6072=False, has_6075=False, has_6076=False,
                                 rated_current_ma=2000, max_torque_permille=1500))
    booted(drive)
    sdo = m.node.sdo
    for index in (0x6072, 0x6075, 0x6076):
        assert abort_code(lambda: sdo[index].raw) == 0x06020000
    assert abort_code(lambda: sdo[0x60C2][1].raw) == 0x06020000
    enable_cst(drive, m, torque=2000)
    assert drive.current_at(time.monotonic()) == pytest.approx(3.0)   # 1500 ‰ of 2 A
    assert drive.statusword & (1 << 11)


def test_options_present_objects_defaults(make):
    drive, m = make(DriveOptions(rated_current_ma=2500, rated_torque_mnm=800, max_torque_permille=1200))
    booted(drive)
    sdo = m.node.sdo
    assert (sdo[0x6075].raw, sdo[0x6076].raw, sdo[0x6072].raw) == (2500, 800, 1200)
    assert (sdo[0x60C2][1].raw, sdo[0x60C2][2].raw) == (1, -3)
    sdo[0x60C2][1].raw = 10
    assert sdo[0x60C2][1].raw == 10
    assert sdo[0x6502].raw & (1 << 9)


def test_option_sync_window_counts_deviating_syncs(make):
    drive, m = make(DriveOptions(sync_window=3000))
    booted(drive)
    m.node.sdo[0x1006].raw = 20000
    for gap in (0.02, 0.02, 0.02, 0.001, 0.02, 0.08):
        m.send(0x80)
        time.sleep(gap)
    m.send(0x80)
    assert drive.wait_for(lambda d: len(d.sync_times()) == 7)
    intervals = drive.sync_intervals()
    assert len(intervals) == 6
    dev = drive.sync_deviations()
    # the 1 ms and the 80 ms gaps deviate for sure; the 20 ms ones may on a loaded machine
    assert 2 <= len(dev) <= 6 and all(p == 20000 for _, _, p in dev)
    assert any(iv < 10000 for _, iv, _ in dev) and any(iv > 60000 for _, iv, _ in dev)


# ------------------------------------------------------------------ plant
@pytest.mark.parametrize("sign", [1, -1])
def test_plant_moves_with_torque_and_polarity(make, sign):
    plant = MotionPlant(counts_per_rev=4096, sign=sign)
    drive, m = make(plant=plant)
    booted(drive)
    enable_cst(drive, m, torque=50)
    time.sleep(0.2)
    p = m.node.sdo[0x6064].raw
    assert sign * p > 50
    assert sign * m.node.sdo[0x606C].raw > 0
    m.node.sdo[0x6040].raw = 0x06


def test_plant_end_stops(make):
    plant = MotionPlant(counts_per_rev=1000, end_stops_rev=(-0.5, 0.5))
    drive, m = make(plant=plant)
    booted(drive)
    enable_cst(drive, m, torque=500)
    assert drive.wait_for(lambda d: d.position == 500, 3.0)


# ------------------------------------------------------------------ more CiA 402 behaviour
def test_mode_by_rpdo_updates_display_and_set_before_start(channel):
    drive = Drive402(channel, NODE)
    drive.set(0x1017, 0, 25)                                     # prepared before power-on
    with drive, Master(channel) as m:
        booted(drive)
        assert m.node.sdo[0x1017].raw == 25
        sdo = m.node.sdo
        sdo[0x1400][1].raw = 0x80000000 | 0x200 + NODE
        sdo[0x1600][0].raw = 0
        sdo[0x1600][2].raw = 0x60600008
        sdo[0x1600][0].raw = 2
        sdo[0x1400][1].raw = 0x200 + NODE
        m.node.nmt.send_command(0x01)
        assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
        m.send(0x200 + NODE, struct.pack("<Hb", 0x06, 10))
        assert drive.wait_for(lambda d: d.mode_display == 10 and d.state == READY_TO_SWITCH_ON)
        assert sdo[0x6061].raw == 10
        m.send(0x200 + NODE, struct.pack("<Hb", 0x06, 7))           # unsupported mode: not taken
        time.sleep(0.05)
        assert sdo[0x6060].raw == 10 and sdo[0x6061].raw == 10


@pytest.mark.parametrize("sign,runaway", [(1, False), (-1, True)])
def test_closed_loop_over_sync_pdos(make, sign, runaway):
    """A master PD loop on SYNC: TPDO1 (statusword, position) sync, RPDO1 (controlword, target
    torque) event-driven.  With the encoder reversed (sign -1) the loop is positive feedback and
    the stage ends on its end stop; the record shows the current that did it."""
    plant = MotionPlant(counts_per_rev=10000, sign=sign, end_stops_rev=(-1.0, 1.0))
    drive, m = make(plant=plant)
    booted(drive)
    node = m.node
    node.tpdo.read()
    node.rpdo.read()
    tp = node.tpdo[1]
    tp.clear(); tp.add_variable(0x6041); tp.add_variable(0x6064); tp.trans_type = 1; tp.enabled = True
    tp.save()
    rp = node.rpdo[1]
    rp.clear(); rp.add_variable(0x6040); rp.add_variable(0x6071); rp.trans_type = 255; rp.enabled = True
    rp.save()
    node.sdo[0x6060].raw = 10
    node.sdo[0x1006].raw = 10000
    node.nmt.send_command(0x01)
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
    target = 1000                                                  # counts
    cw = [0x06, 0x07] + [0x0F] * 150
    prev = None
    for c in cw:
        # canopen's wait_for_reception waits for the *next* TPDO: one that comes between the SYNC
        # and the call is missed (seen beside two CPU-bound processes).  Holding its condition
        # across the SYNC leaves no such gap: the reception's notify waits for our wait.
        with tp.receive_condition:
            tp.is_received = False
            m.network.sync.transmit()
            assert tp.receive_condition.wait_for(lambda: tp.is_received, 1.0)
        pos = tp[0x6064].raw
        vel = 0 if prev is None else (pos - prev) / 0.01
        prev = pos
        torque = int(max(-800, min(800, 0.05 * (target - pos) - 0.004 * vel)))
        rp[0x6040].raw = c
        rp[0x6071].raw = torque
        rp.transmit()
        time.sleep(0.01)
    rp[0x6040].raw = 0x06
    rp[0x6071].raw = 0
    rp.transmit()
    final = drive.position
    if runaway:
        assert abs(final) == 10000                                 # on the end stop
    else:
        assert abs(final - target) < 300
    assert drive.wait_for(lambda d: d.state == READY_TO_SWITCH_ON)
    assert len(drive.sync_times()) == len(cw)


def test_heartbeat_fault_then_restart_by_the_next_master(make):
    """0x6007 = 1: a master that leaves without stopping the consumer makes the drive fault; the
    next master's NMT reset node clears the communication error (not a hardware cause), a
    reset communication leaves Fault to be reset by controlword bit 7."""
    drive, m = make()
    booted(drive)
    m.node.sdo[0x6007].raw = 1
    m.node.sdo[0x1016][1].raw = (MASTER_ID << 16) | 100
    hb = m.heartbeat(0.02)
    time.sleep(0.1)
    hb.stop()
    assert drive.wait_for(lambda d: d.state == FAULT, 2.0)
    m.drain()
    m.node.nmt.send_command(0x82)                               # reset communication
    assert m.expect(0x700 + NODE, 1.0, lambda msg: bytes(msg.data) == b"\x00") is not None
    assert drive.state == FAULT and drive.active_errors() == {}
    assert m.node.sdo[0x1016][1].raw == 0
    m.node.sdo[0x6040].raw = 0x00
    m.node.sdo[0x6040].raw = 0x80
    assert drive.state == SWITCH_ON_DISABLED
    # once more, then a reset node: the application restarts without the fault
    m.node.sdo[0x1016][1].raw = (MASTER_ID << 16) | 100
    hb = m.heartbeat(0.02)
    time.sleep(0.1)
    hb.stop()
    assert drive.wait_for(lambda d: d.state == FAULT, 2.0)
    m.drain()
    m.node.nmt.send_command(0x81)
    assert m.expect(0x700 + NODE, 1.0, lambda msg: bytes(msg.data) == b"\x00") is not None
    assert drive.state == SWITCH_ON_DISABLED and drive.error_register == 0


def test_tpdo_event_timer_and_acyclic_synchronous(make):
    drive, m = make()
    booted(drive)
    sdo = m.node.sdo
    sdo[0x1800][5].raw = 20                                      # event timer: every 20 ms
    m.node.nmt.send_command(0x01)
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
    time.sleep(0.3)
    frames = [t for t, cob, _ in drive.sent_frames() if cob == 0x180 + NODE]
    assert len(frames) >= 5
    # type 0: sent at a SYNC only when the mapped data changed
    m.node.nmt.send_command(0x80)
    sdo[0x1800][5].raw = 0
    sdo[0x1800][2].raw = 0
    m.node.nmt.send_command(0x01)
    assert drive.wait_for(lambda d: d.nmt_state == OPERATIONAL)
    m.drain()
    m.send(0x80)
    first = m.expect(0x180 + NODE, 1.0)                         # entering operational counts as a change
    m.send(0x80)
    assert first is not None and m.expect(0x180 + NODE, 0.2) is None
    sdo[0x6040].raw = 0x06                                       # statusword changes
    m.send(0x80)
    msg = m.expect(0x180 + NODE, 1.0)
    assert msg is not None and struct.unpack("<H", msg.data)[0] & 0x6F == 0x21
