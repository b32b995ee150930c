"""The controller link: no lock-out by an idle, dribbling or stopped peer; the loop over TCP."""
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from helpers import start_controller, write_config
from khe_stage.daemon.net import protocol
from khe_stage.daemon.ops import config
from khe_stage.daemon.plant.service import make_plant_loop


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _connect(address: str) -> socket.socket:
    from khe_stage.daemon.net import address as net_address

    return net_address.connect(address, 5.0)


def _run_daemon(cfg_path, seconds=1.0):
    cfg = config.load(cfg_path)
    loop, _ = make_plant_loop(cfg, None)
    with loop.driver:
        summary = loop.run(seconds)
    return summary


def _hello_of(cfg_path) -> protocol.Hello:
    from khe_stage.daemon.encrypted.matrix import EncryptedMatrix
    from khe_stage.daemon.khe import keyfiles

    cfg = config.load(cfg_path)
    pk = keyfiles.load_public_key(cfg.keys.public)
    return protocol.Hello.of(pk, EncryptedMatrix.load(cfg.keys.enc_phi, pk))


def _hello(cfg_path) -> bytes:
    return protocol.frame(protocol.HELLO, 0, _hello_of(cfg_path).pack())


@pytest.mark.parametrize("holder", ["idle", "hello_then_idle", "dribbler", "stopped"])
def test_a_stalled_peer_cannot_lock_the_plant_out(tmp_path, keyset, holder):
    cfg_path = write_config(tmp_path, keyset=keyset, reference={"profile": "steps", "steps": [[0.0, 0.01]]})
    ctl = start_controller(tmp_path, cfg_path)
    address = config.load(cfg_path).transport.address
    stop = threading.Event()
    proc = None
    try:
        if holder == "stopped":  # a whole process, frozen after its HELLO, connection open
            code = ("import socket, sys, os, signal\n"
                    "s = socket.socket(socket.AF_UNIX); s.connect(sys.argv[1]); s.sendall(bytes.fromhex(sys.argv[2]))\n"
                    "s.recv(100); os.kill(os.getpid(), signal.SIGSTOP)\n")
            proc = subprocess.Popen([sys.executable, "-c", code, address[len("unix:"):], _hello(cfg_path).hex()])
            time.sleep(0.3)
        else:
            s = _connect(address)
            if holder == "hello_then_idle":
                s.sendall(_hello(cfg_path))
                assert protocol.read_frame(s, 1 << 20)[0] == protocol.HELLO_OK
            if holder == "dribbler":
                frame = _hello(cfg_path)

                def dribble():  # one byte every 0.3 s: each byte would have restarted a per-recv timeout
                    for b in frame:
                        if stop.wait(0.3):
                            return
                        try:
                            s.send(bytes([b]))
                        except OSError:
                            return

                threading.Thread(target=dribble, daemon=True).start()
        summary = _run_daemon(cfg_path, 2.0)  # connects while the slot is held, then runs
        # it connected once the holder was dropped, and ran (before, it ran 0 cycles); a busy
        # machine may still skip or zero many (CI: 60 of 74 in a second), so few are asked
        assert summary["cycles"] - summary["zeroed_cycles"] >= 5
        assert "dropping peer" in ctl.tail(50)
    finally:
        stop.set()
        if proc is not None:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        assert ctl.stop() == 0


def test_a_refused_hello_closes_the_connection(tmp_path, keyset):
    cfg_path = write_config(tmp_path, keyset=keyset)
    ctl = start_controller(tmp_path, cfg_path)
    try:
        s = _connect(config.load(cfg_path).transport.address)
        s.sendall(_hello(cfg_path))
        assert protocol.read_frame(s, 1 << 20)[0] == protocol.HELLO_OK
        import dataclasses

        wrong = protocol.frame(protocol.HELLO, 1, dataclasses.replace(_hello_of(cfg_path), fingerprint="0" * 16).pack())
        s.sendall(wrong)
        ftype, _, payload = protocol.read_frame(s, 1 << 20)
        assert ftype == protocol.ERROR and protocol.parse_error(payload)[0] == protocol.E_KEYSET
        assert s.recv(1) == b""  # closed: it does not go on serving under the first key set
    finally:
        ctl.stop()


def test_the_loop_runs_over_tcp(tmp_path, keyset):
    port = _free_port()
    cfg_path = write_config(tmp_path, keyset=keyset, transport={"address": f"tcp:127.0.0.1:{port}"})
    ctl = start_controller(tmp_path, cfg_path)
    try:
        # The run ends after 30 cycles answered in time, however long a slow host takes to answer
        # them (beside two CPU-bound processes, on a slowed host, 20 of 89 cycles in 1.5 s).
        loop, _ = make_plant_loop(config.load(cfg_path), None)
        answered, record = [], loop._record

        def counting(rec):
            record(rec)
            if not rec.faults:
                answered.append(rec.latency_ms)
                if len(answered) == 30:
                    loop.stop()

        loop._record = counting
        with loop.driver:
            summary = loop.run(30.0)  # an upper bound
    finally:
        ctl.stop()
    # the replies arrive over TCP and are actuated: a clean cycle wrote from its u row
    assert len(answered) == 30 and summary["interrupted"] == "a stop request"
    assert summary["cycles"] - summary["zeroed_cycles"] >= 30 and all(v > 0 for v in answered)


def test_tcp_sockets_have_nodelay_and_keepalive_on_both_ends():
    from khe_stage.daemon.net import address

    port = _free_port()
    srv = address.listen(f"tcp:127.0.0.1:{port}")
    try:
        c = address.connect(f"tcp:127.0.0.1:{port}", 2.0)
        a, _ = srv.accept()
        address.tune(a)
        for s in (a, c):
            assert s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
            assert s.getsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE) == 1
        a.close()
        c.close()
    finally:
        srv.close()


def test_a_controller_serving_another_gamma_or_encoding_is_refused_naming_the_key(tmp_path, keyset, caplog):
    """The bug this binds: an Enc(Φ̄) made with γΦ = 1e14 served to a plant configured with 1e15
    decoded every ǔ ten times too small, with valid tags and no fault."""
    from khe_stage.daemon.encrypted.matrix import encrypt_matrix
    from khe_stage.daemon.khe import keyfiles
    from khe_stage.daemon.plant.service import make_plant_loop

    plant_cfg = write_config(tmp_path, keyset=keyset)
    ctl_dir = tmp_path / "ctl"
    ctl_dir.mkdir()
    ctl_cfg = write_config(ctl_dir, keyset=None, crypto={"gamma_phi": 1e14},
                           transport={"address": config.load(plant_cfg).transport.address})
    c = config.replace(config.load(ctl_cfg), {"keys": config.load(plant_cfg).keys, "keys.enc_phi": str(ctl_dir / "phi14.json")})
    pk = keyfiles.load_public_key(c.keys.public)
    encrypt_matrix(pk, config.controller_design(c).Phi.tolist(), 1e14).save(ctl_dir / "phi14.json")
    config.write(c, ctl_cfg)
    ctl = start_controller(ctl_dir, ctl_cfg)
    try:
        loop, _ = make_plant_loop(config.load(plant_cfg), None)
        with caplog.at_level("ERROR", logger="khe_stage.daemon"), loop.driver:
            summary = loop.run(0.3, connect_timeout_s=1.0)
    finally:
        ctl.stop()
    assert summary["cycles"] == 0 or summary["zeroed_cycles"] == summary["cycles"]  # never actuated from it
    assert "crypto.gamma_phi" in caplog.text and "refused" in caplog.text


def test_the_controller_refuses_an_enc_phi_made_with_another_gain(tmp_path, keyset):
    import subprocess as sp

    from khe_stage.daemon.encrypted.matrix import encrypt_matrix
    from khe_stage.daemon.khe import keyfiles

    cfg_path = write_config(tmp_path, keyset=keyset)
    cfg = config.load(cfg_path)
    pk = keyfiles.load_public_key(cfg.keys.public)
    encrypt_matrix(pk, config.controller_design(cfg).Phi.tolist(), 1e20).save(cfg.keys.enc_phi)
    from khe_stage.tools.run_cmd import controller_config

    r = sp.run([sys.executable, "-m", "khe_stage.tools.cli", "controller", "--config", str(controller_config(cfg, tmp_path / "c.yaml"))],
               capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "crypto.gamma_phi" in r.stderr and "γΦ = 100000000000000000000" in r.stderr


def test_hello_round_trips_and_an_old_version_is_refused_clearly(tmp_path, keyset):
    h = _hello_of(write_config(tmp_path, keyset=keyset))
    assert protocol.Hello.unpack(h.pack()) == h and h.mismatch(h) is None
    import dataclasses
    from fractions import Fraction

    other = dataclasses.replace(h, gamma_phi=Fraction(10) ** 14)
    assert "crypto.gamma_phi" in h.mismatch(other)
    ctl = start_controller(tmp_path, tmp_path / "config.yaml")
    try:
        s = _connect(config.load(tmp_path / "config.yaml").transport.address)
        old = protocol.HEADER.pack(protocol.MAGIC, 1, protocol.HELLO, 0, 20) + bytes(20)
        s.sendall(old)
        ftype, _, payload = protocol.read_frame(s, 1 << 20)
        code, msg = protocol.parse_error(payload)
        assert ftype == protocol.ERROR and code == protocol.E_MAGIC and "version 1 is not supported" in msg and f"version {protocol.VERSION}" in msg
    finally:
        ctl.stop()


def test_experiment_only_products_are_refused_by_a_plant_that_acts_on_bottom(tmp_path, keyset):
    """The 'detection ignored' products travel in their own frame type; a production plant that
    receives one refuses it and drops the connection (0 A), it never decrypts them."""
    from khe_stage.daemon.net.client import ControllerClient, ControllerRefused
    from khe_stage.tools.hazmat.unchecked import UncheckedClient

    cfg_path = write_config(tmp_path, keyset=keyset, experiment={"ignore_detection": True})
    ctl = start_controller(tmp_path, cfg_path, ["--attack-socket", str(tmp_path / "attack.sock")])
    try:
        from khe_stage.tools.attack import send

        send(tmp_path / "attack.sock", {"cmd": "schedule", "component": [6, 7, 2], "lam": 2, "t0_s": 0.0, "t1_s": 1e6, "Ts": 0.01})
        from khe_stage.daemon.encrypted.engines import PlantCrypto
        from khe_stage.daemon.khe import keyfiles

        cfg = config.load(cfg_path)
        pk = keyfiles.load_public_key(cfg.keys.public)
        crypto = PlantCrypto(pk, keyfiles.load_decryption_key(cfg.keys.decryption, pk), 1e15, 1e16, 7)
        for accept in (True, False):
            client = (UncheckedClient if accept else ControllerClient)(cfg.transport.address, _hello_of(cfg_path), 1 << 20)
            client.connect(time.monotonic() + 5)
            client.send_eval(9, [5, 0, 1, 2, 3, 4], [6], crypto.encrypt_xi([0.01]), pk.width)
            if accept:  # the experiment's plant gets the u row with the refused product beside it
                part = client.read_part(9, time.monotonic() + 5, 1, pk.width)
                assert part.eval_bottoms == [(6, 7, 2)] and (5, 0, 1) in part.forced
            else:
                with pytest.raises(ControllerRefused, match="experiment-only"):
                    client.read_part(9, time.monotonic() + 5, 1, pk.width)
                assert not client.connected
            client.close()
    finally:
        ctl.stop()


def test_a_socket_is_owned_live_ones_and_regular_files_are_never_removed(tmp_path):
    from khe_stage.daemon.errors import UserError
    from khe_stage.daemon.net import address as net_address

    addr = f"unix:{tmp_path / 'a.sock'}"
    live = net_address.listen(addr)
    try:
        with pytest.raises(UserError, match="already listens there"):
            net_address.listen(addr)  # a second controller must not steal a live one's socket
    finally:
        live.close()
    net_address.listen(addr).close()  # now stale (nobody listens): replaced
    (tmp_path / "file").write_text("precious")
    with pytest.raises(UserError, match="is not a socket; refusing to delete it"):
        net_address.listen(f"unix:{tmp_path / 'file'}")
    assert (tmp_path / "file").read_text() == "precious"


def test_two_runs_of_the_same_config_at_once_do_not_collide(tmp_path, keyset):
    from helpers import assert_run_completed

    cfg = write_config(tmp_path, keyset=keyset)
    runs = [subprocess.Popen([sys.executable, "-m", "khe_stage.tools.cli", "run", "--config", str(cfg), "--out", str(tmp_path / f"out{i}"),
                              "--duration", "1.5"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (1, 2)]
    import re

    addresses = set()
    for i, r in enumerate(runs, 1):
        out, err = r.communicate(timeout=120)
        r.stderr = err
        s = assert_run_completed(r, tmp_path / f"out{i}")
        assert s["cycles"] > s["zeroed_cycles"]  # it ran (two real-time runs on two cores compete for them)
        log = (tmp_path / f"out{i}" / "controller.log").read_text()
        addresses.update(re.findall(r"controller listening on (unix:\S+)", log))
    assert len(addresses) == 2  # each run had its own controller on its own private socket


def test_connection_lines_are_rate_limited_and_a_stranger_costs_no_info_line(tmp_path, keyset):
    cfg_path = write_config(tmp_path, keyset=keyset)
    ctl = start_controller(tmp_path, cfg_path)
    address = config.load(cfg_path).transport.address
    log_path = tmp_path / "controller.log"

    def lines_since_listening(word):
        text = log_path.read_text()
        return [line for line in text[text.index("controller listening"):].splitlines()[1:] if word in line]

    try:
        for _ in range(20):  # strangers: connect and go without a word
            _connect(address).close()
        s = _connect(address)  # ... or send something other than HELLO first
        s.sendall(protocol.frame(protocol.EVAL, 8, b""))
        ftype, seq, payload = protocol.read_frame(s, 1 << 20)
        assert (ftype, seq, protocol.parse_error(payload)[0]) == (protocol.ERROR, 8, protocol.E_NO_HELLO)
        assert s.recv(1) == b""  # closed
        s.close()
        time.sleep(0.3)
        assert lines_since_listening(" INFO ") == []  # not one INFO line for them
        for _ in range(25):  # a plant that reconnects in a loop: its lines are rate-limited
            s = _connect(address)
            s.sendall(_hello(cfg_path))
            assert protocol.read_frame(s, 1 << 20)[0] == protocol.HELLO_OK
            s.close()
        time.sleep(0.3)
        said = lines_since_listening("plant connected") + lines_since_listening("plant disconnected")
        assert 1 <= len(said) <= 10 and "plant connected (key set" in said[0]
    finally:
        assert ctl.stop() == 0


def test_a_daemon_says_why_it_cannot_connect_from_the_first_attempt(tmp_path, keyset, caplog):
    """No controller at the address: the first failed attempt is a WARNING naming the address and
    the cause, repeats of the same cause are rate-limited, and the summary and the verdict carry it."""
    import logging

    from khe_stage.daemon.plant.service import make_plant_loop

    cfg = write_config(tmp_path, keyset=keyset, daemon={"reconnect_initial_s": 0.01, "reconnect_max_s": 0.02})
    loop, _ = make_plant_loop(config.load(cfg), None)
    with caplog.at_level(logging.DEBUG, logger="khe_stage.daemon"), loop.driver:
        summary = loop.run(0.3, connect_timeout_s=0.5)
    lines = [r for r in caplog.records if "cannot connect to" in r.getMessage()]
    assert lines and lines[0].levelno == logging.WARNING and str(tmp_path / "ctl.sock") in lines[0].getMessage()
    assert len(lines) <= 1 + 3 + 1  # the first, three repeats in the window, one "suppressed" count at most
    assert "cannot connect to" in summary["last_connect_error"]
    assert any("last connect attempt: cannot connect" in r["detail"] for r in summary["verdict_reasons"])
