"""Live key rotation (issue 25, docs/rotation.md): the wire format, erasure, and whole runs with a
controller process — epochs switched, replies of another epoch refused as replays, a controller
that misses a switch leaving the plant at 0 A until it recovers.  No timing is asserted: what a
loaded host changes (timeouts, overruns) is allowed for, by kind."""
from __future__ import annotations

import dataclasses
import logging
import os
import socket
import threading
from fractions import Fraction

import pytest

from helpers import start_controller, write_config
from khe_stage.daemon.khe import rotation as khe_rotation
from khe_stage.daemon.khe import textbook
from khe_stage.daemon.khe.keyfiles import load_public_key
from khe_stage.daemon.net import protocol
from khe_stage.daemon.net.client import link_carries_keys
from khe_stage.daemon.ops import config
from khe_stage.daemon.plant.record import FaultKind
from khe_stage.daemon.plant.service import make_plant_loop
from khe_stage.tools.mitm import Mitm


class Records:
    def __init__(self):
        self.recs = []

    def append(self, rec):
        self.recs.append(rec)

    def close(self):
        pass


# ---- the wire ---------------------------------------------------------------------------------------
def test_a_hello_without_epoch_is_the_v3_hello_and_one_with_it_round_trips():
    h = protocol.Hello(15, 6, 7, "5d6c4afcee64d162", bytes(range(32)), Fraction(10**15), 0)
    assert len(h.pack()) == 62 + 16  # byte for byte the version-3 layout (tests/test_vectors.py holds its bytes)
    assert protocol.Hello.unpack(h.pack()).epoch is None
    r = dataclasses.replace(h, epoch=7)
    assert r.pack()[:-4] == h.pack() and protocol.Hello.unpack(r.pack()) == r
    assert h.mismatch(r) is None  # the epoch names no key set: the fingerprint and digest do
    with pytest.raises(protocol.ProtocolError):
        protocol.Hello.unpack(h.pack() + b"\0\0")  # neither length


def test_keys_frame_round_trips_and_refuses_another_shape():
    from khe_stage.daemon.encrypted import matrix

    pk, _skd, skh = textbook.gen(64)
    enc = matrix.encrypt_matrix(pk, [[0.5, -1.0, 2.0], [1.0, 0.0, -0.25]], 10**6)
    payload = protocol.pack_keys(protocol.KeySet(3, 1234, pk, skh, enc.cts), pk.width)
    ks = protocol.unpack_keys(payload, 2, 3, pk.width)
    assert (ks.epoch, ks.switch_cycle, ks.pk, ks.skh) == (3, 1234, pk, skh)
    assert [[tuple(map(tuple, pair)) for pair in row] for row in ks.cts] == [[tuple(map(tuple, pair)) for pair in row] for row in enc.cts]
    khe_rotation.check_epoch_keys(ks.pk, ks.skh, pk.width, pk.bits)
    with pytest.raises(protocol.ProtocolError, match="2x3"):
        protocol.unpack_keys(payload, 3, 2, pk.width)
    with pytest.raises(protocol.ProtocolError, match="bytes"):
        protocol.unpack_keys(payload[:-1], 2, 3, pk.width)
    with pytest.raises(khe_rotation.EpochKeyError, match="bits"):
        khe_rotation.check_epoch_keys(ks.pk, ks.skh, pk.width, pk.bits + 8)
    assert protocol.unpack_keys_reply(protocol.pack_keys_reply(3, False, 1500, "no")) == (3, False, 1500, "no")


def test_an_epoch_trailer_names_its_epoch_and_key_set():
    body, epoch, kid = protocol.split_epoch(b"abc" + protocol.epoch_trailer(9, "0123456789abcdef"))
    assert (body, epoch, kid) == (b"abc", 9, bytes.fromhex("0123456789abcdef"))
    with pytest.raises(protocol.ProtocolError):
        protocol.split_epoch(b"short")


def test_only_a_unix_peer_of_this_uid_or_tls_may_carry_a_key():
    a, b = socket.socketpair(socket.AF_UNIX)
    try:
        assert link_carries_keys(a, tls=False)[0]
        assert link_carries_keys(a, tls=False, peer_uid=os.getuid() + 1)[0]
    finally:
        a.close()
        b.close()
    srv = socket.create_server(("127.0.0.1", 0))
    c = socket.create_connection(srv.getsockname())
    try:
        ok, why = link_carries_keys(c, tls=False)
        assert not ok and "TCP without mutual TLS" in why
        assert link_carries_keys(c, tls=True)[0]
    finally:
        c.close()
        srv.close()


def test_erase_file_overwrites_the_bytes_then_unlinks(tmp_path):
    f = tmp_path / "skd.json"
    f.write_bytes(b"secret key material " * 100)
    os.chmod(f, 0o600)
    witness = tmp_path / "witness"
    os.link(f, witness)  # a second name for the same inode: it shows what the erasure left in the file
    assert khe_rotation.erase_file(f)
    assert not f.exists()
    assert witness.read_bytes() == bytes(2000)
    assert not khe_rotation.erase_file(f)
    (tmp_path / "d/epoch-1").mkdir(parents=True)
    (tmp_path / "d/epoch-1/pk.json").write_text("x")
    assert khe_rotation.erase_folder(tmp_path / "d") == 1 and not (tmp_path / "d").exists()


def test_rotation_on_tcp_without_tls_is_refused_in_one_line(tmp_path, keyset, caplog):
    cfg = config.load(write_config(tmp_path, keyset=keyset, keys={"rotate_s": 5.0}, transport={"address": "tcp:127.0.0.1:1"}))
    with caplog.at_level(logging.WARNING, logger="khe_stage.daemon"):
        loop, _ = make_plant_loop(cfg, None)
    assert loop.rotation is None
    lines = [r.getMessage() for r in caplog.records if "rotate_s" in r.getMessage()]
    assert len(lines) == 1 and "TCP without mutual TLS" in lines[0]


# ---- whole runs -------------------------------------------------------------------------------------
def _stop_when(done, limit_s=45.0):
    """A `during` that ends the run once ``done(loop, recs)`` holds (or after ``limit_s``): how long
    a loaded host takes to make and hand over an epoch is not asserted, only what then happens."""
    def during(loop, holder, tmp_path, cfg_path):
        import time

        give_up = time.monotonic() + limit_s
        while time.monotonic() < give_up and not holder.get("done") and not done(loop, {r.k: r for r in list(loop.cyclelog.recs)}):
            time.sleep(0.05)
        time.sleep(0.3)
        loop.stop()
    return during


def _run(tmp_path, keyset, seconds, rules=None, during=None, **keys):
    cfg_path = write_config(tmp_path, keyset=keyset, keys={"rotate_s": 1.0, "rotate_dir": str(tmp_path / "epochs"), **keys})
    ctl = start_controller(tmp_path, cfg_path)
    holder = {"ctl": ctl}
    proxy = watcher = None
    try:
        cfg = config.load(cfg_path)
        if rules is not None:
            addr = f"unix:{tmp_path / 'proxy.sock'}"
            proxy = Mitm(addr, cfg.transport.address, rules, pk=load_public_key(cfg.keys.public)).start()
            cfg = config.replace(cfg, {"transport.address": addr})
        loop, _ = make_plant_loop(cfg, None)
        recs = loop.cyclelog = Records()
        if during is not None:
            watcher = threading.Thread(target=during, args=(loop, holder, tmp_path, cfg_path), daemon=True)
            watcher.start()
        with loop.driver:
            summary = loop.run(seconds)
    finally:
        # the watcher may be about to start a controller: it must see the run over and end first,
        # or that controller outlives the test (started from a thread, it does not die with us)
        holder["done"] = True
        if watcher is not None:
            watcher.join(30.0)
        if proxy is not None:
            proxy.stop()
        holder["ctl"].stop()
    return summary, {r.k: r for r in recs.recs}, proxy, loop


def _kinds(rec):
    return {f.kind for f in rec.faults}


def test_epochs_switch_with_the_new_key_set_answering_and_their_files_erased(tmp_path, keyset):
    summary, recs, _, loop = _run(tmp_path, keyset, 60.0, during=_stop_when(lambda lp, rs: len(lp.rotation.switches) >= 2))
    rot = summary["rotation"]
    assert rot["switches"], rot
    first = rot["switches"][0]
    assert first["epoch"] == 1 and first["confirmed_before"]
    assert first["cycle"] == first["agreed_cycle"]
    # the controller answered under the new key set: valid currents after the switch
    after = [r for k, r in recs.items() if k >= first["cycle"] and not r.faults]
    assert after and any(r.u_a != 0.0 for r in after)
    # no cycle after the switch was refused for its epoch (the hand-over came before the switch)
    assert not any(FaultKind.REFUSED in _kinds(r) or FaultKind.REPLAY in _kinds(r) for k, r in recs.items() if k >= first["cycle"])
    # every epoch's files are gone, the generator has ended
    assert list((tmp_path / "epochs").iterdir()) == []
    assert not loop.rotation.proc.is_alive()
    assert loop.rotation.current.skd is None  # the last epoch's references dropped at close


def test_a_reply_is_accepted_in_its_own_epoch_and_refused_as_a_replay_from_the_next(tmp_path, keyset):
    # without the consistency check (sim-dob-pid.yaml has it off), as today: cycle 20's reply
    # replayed within epoch 0 passes; replies of an earlier epoch replayed in every later one
    # (replay_epoch, always on: it acts from epoch 1) are refused at the first cycle
    rules = [{"kind": "replay", "source_cycle": 20, "t0_s": 0.3, "t1_s": 0.9},  # 60 cycles: a busy host times many out
             {"kind": "replay_epoch"}]
    summary, recs, proxy, _ = _run(tmp_path, keyset, 60.0, rules,
                                   during=_stop_when(lambda lp, rs: lp.rotation.switches and max(rs, default=0) > lp.rotation.switches[0]["cycle"] + 20))
    switch = summary["rotation"]["switches"][0]["cycle"]
    assert switch > 90  # epoch 0 outlasted the in-epoch window (the switch is at cycle 100 at the earliest)
    applied = {k for k, kind in proxy.applied if kind == "replay"}
    same = [recs[k] for k in applied if k in recs]
    assert same and not any(FaultKind.REPLAY in _kinds(r) for r in same)
    answered = [r for r in same if not _kinds(r) & {FaultKind.TIMEOUT, FaultKind.LOST, FaultKind.OVERRUN}]
    assert answered and all(not r.faults and r.u_a != 0.0 for r in answered)  # accepted, actuated
    later = sorted(k for k, kind in proxy.applied if kind == "replay_epoch")
    assert later and later[0] == switch  # from the first cycle of epoch 1
    for k in later:
        if k in recs:
            r = recs[k]
            assert r.zeroed and r.u_a == 0.0
            assert r.fault.kind in (FaultKind.REPLAY, FaultKind.TIMEOUT, FaultKind.OVERRUN), r.fault
    # named a replay at the first cycle it reached the plant (at the switch, unless a busy host
    # timed that cycle out before the reply came)
    first = next(recs[k] for k in later if k in recs and recs[k].fault.kind not in (FaultKind.TIMEOUT, FaultKind.OVERRUN))
    assert first.fault.kind is FaultKind.REPLAY and "replay" in first.fault.detail
    assert summary["zeroed_by_reason"].get("replay", 0) >= 1  # the summary, metrics and journal name it by kind


def _restart_after_switch(loop, holder, tmp_path, cfg_path):
    import time

    give_up = time.monotonic() + 30
    while not loop.rotation.switches and time.monotonic() < give_up and not holder.get("done"):
        time.sleep(0.02)
    holder["switched_at"] = loop.rotation.switches[0]["cycle"] if loop.rotation.switches else None
    holder["ctl"].stop()  # the controller goes, and with it every epoch it held
    time.sleep(0.3)
    if holder.get("done"):
        return
    holder["ctl"] = start_controller(tmp_path, cfg_path)
    holder["restarted"] = True
    restart_k = max(r.k for r in list(loop.cyclelog.recs))
    give_up = time.monotonic() + 40
    while time.monotonic() < give_up and not holder.get("done"):  # until served again (or give up: the test then fails)
        if sum(1 for r in list(loop.cyclelog.recs) if r.k > restart_k + 100 and not r.faults) > 20:
            break
        time.sleep(0.05)
    loop.stop()


def test_a_restarted_controller_leaves_the_plant_at_zero_until_the_epoch_is_handed_over_again(tmp_path, keyset):
    summary, recs, _, loop = _run(tmp_path, keyset, 90.0, during=_restart_after_switch)
    first = summary["rotation"]["switches"][0]["cycle"]
    lost = [k for k, r in recs.items() if k > first and FaultKind.LOST in _kinds(r)]
    assert lost, "the controller's restart was not seen"
    gap_end = max(k for k in lost if k < min(lost) + 200)
    # at 0 A from the loss until served again; never a current from another epoch's key
    assert all(recs[k].u_a == 0.0 for k in range(min(lost), gap_end + 1) if k in recs)
    recovered = [k for k, r in recs.items() if k > gap_end and not r.faults]
    assert recovered, ("the plant did not recover after the restart", sorted({str(r.fault)[:150] for k, r in recs.items() if k > gap_end}), summary["rotation"]["switches"])
    assert any(recs[k].u_a != 0.0 for k in recovered)
    assert not any(FaultKind.REPLAY in _kinds(r) for r in recs.values())


def test_an_ended_epoch_is_wiped_on_both_sides(keyset):
    """What can be erased in memory is: the containers emptied, the references dropped."""
    from khe_stage.daemon.controller.server import ControllerServer
    from khe_stage.daemon.encrypted import matrix
    from khe_stage.daemon.encrypted.engines import ControllerEngine, PlantCrypto
    from khe_stage.daemon.plant.rotation import Epoch, Rotation

    pk, skd, skh = keyset
    enc = matrix.encrypt_matrix(pk, [[0.5, -1.0], [1.0, 0.25]], 10**6)
    engine = ControllerEngine(pk, skh, enc)
    engine.refill()
    ControllerServer._erase_engine(engine)
    assert engine.phi == [] and engine._prepared == [] and engine.skh is None and engine.khe is None
    crypto = PlantCrypto(pk, skd, 10**6, 10**6, 2)
    crypto.refill()
    pool = crypto._pool
    st = Epoch(1, None, pk, skd, skh, enc, crypto, None, b"keys")
    cts = enc.cts
    Rotation._erase(None, st)
    assert cts == [] and pool == []
    assert all(getattr(st, name) is None for name in ("pk", "skd", "skh", "enc_phi", "crypto", "payload"))


def test_idle_time_prepares_an_agreed_epoch_to_the_end_then_leaves_it_alone(keyset):
    """The worker's idle step: the current engine first, then the agreed epoch's in chunks until
    it is full; a full one is not scanned again each period for the rest of the epoch."""
    import weakref

    from khe_stage.daemon.controller.server import REFILL_CHUNK, ControllerServer
    from khe_stage.daemon.encrypted import matrix
    from khe_stage.daemon.encrypted.engines import ControllerEngine

    pk, _skd, skh = keyset
    enc = matrix.encrypt_matrix(pk, [[0.5, -1.0, 2.0], [1.0, 0.25, -0.5]], 10**6)
    current, agreed = ControllerEngine(pk, skh, enc), ControllerEngine(pk, skh, enc)
    calls = {id(current): 0, id(agreed): 0}
    for engine in (current, agreed):
        real = engine.refill

        def counted(budget=None, real=real, engine=engine):
            calls[id(engine)] += 1
            return real(budget)

        engine.refill = counted
    srv = ControllerServer.__new__(ControllerServer)  # only the state `_refill_step` uses
    srv.engine, srv._retired, srv._ready, srv.keys_cpu_s = current, [], weakref.WeakSet(), 0.0
    srv._epochs = {0: (0, current, "a"), 1: (1000, agreed, "b")}
    steps = 0
    while not srv._refill_step():
        steps += 1
        assert steps < 100
    assert all(v is not None for row in agreed._prepared for pair in row for v in pair)  # 12 Evals, prepared
    assert calls[id(agreed)] == -(-12 // REFILL_CHUNK)  # in chunks, to the end
    before = dict(calls)
    for _ in range(50):
        assert srv._refill_step()
    assert calls[id(agreed)] == before[id(agreed)]  # not scanned again
    assert calls[id(current)] == before[id(current)] + 50  # the current one is (its Evals are used)
    assert srv.keys_cpu_s > 0


def test_a_rotation_step_waits_for_a_period_with_room_left(keyset):
    """On a slowed host a cycle can end near its deadline; the erasure (or load, or build) of an
    epoch then waits for a later period instead of pushing this one over."""
    from khe_stage.daemon.encrypted import matrix
    from khe_stage.daemon.encrypted.engines import PlantCrypto
    from khe_stage.daemon.plant.rotation import Epoch, Rotation

    pk, skd, skh = keyset
    enc = matrix.encrypt_matrix(pk, [[0.5, -1.0], [1.0, 0.25]], 10**6)
    crypto = PlantCrypto(pk, skd, 10**6, 10**6, 2)
    ended = Epoch(1, None, pk, skd, skh, enc, crypto, None, b"keys")
    rot = Rotation.__new__(Rotation)  # only the state `idle` uses before its first step
    rot.retired, rot.skipped_steps, rot.daemon_cpu_s = [ended], 0, 0.0

    class Loop:
        t = 5.0

        def now(self):
            return self.t

    loop = Loop()
    rot.idle(loop, 7, until=4.9)  # no room: nothing done, counted
    assert rot.retired == [ended] and ended.skd is skd and rot.skipped_steps == 1
    rot.idle(loop, 8, until=5.5)  # room: the ended epoch is erased
    assert rot.retired == [] and ended.skd is None and ended.crypto is None and rot.skipped_steps == 1


def test_bench_rotation_tells_switch_windows_and_their_cost_from_the_rest():
    from khe_stage.tools import bench_rotation as br

    def row(k, cycle_ms, fault=""):
        return {"k": str(k), "cycle_ms": str(cycle_ms), "pre_ms": str(cycle_ms / 2), "pre_wait_ms": "1.0",
                "zeroed": "1" if fault else "0", "fault": fault}

    # Cycles 0..99, switches at 30 and 70: K−1 costs 2 ms more, cycle 71 zeroed, cycle 28 missed.
    rows = {k: row(k, 6.0 if k in (29, 69) else 4.0) for k in range(100) if k != 28}
    rows[71] = row(71, 9.0, fault="timeout")
    assert br._around(rows, 30, 2) == {"zeroed": {}, "missed": [28]}
    assert br._around(rows, 70, 2) == {"zeroed": {71: "timeout"}, "missed": []}
    by = br._by_offset(rows, [30, 70], 2)
    assert by["-1"] == {"n": 2, "cycle_ms": 6.0, "pre_ms": 3.0, "pre_wait_ms": 1.0}
    assert by["+1"]["n"] == 1 and by["+1"]["cycle_ms"] == 4.0  # the zeroed cycle 71 is not a clean one
    assert by["-2"]["n"] == 1  # cycle 28 has no record
    assert by["rest"] == {"n": 90, "cycle_ms": 4.0, "pre_ms": 2.0, "pre_wait_ms": 1.0}
