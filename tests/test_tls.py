"""Mutual TLS on a TCP link: the loop runs over it; strangers and a peer posing as the other side
are refused; a readable private key is refused.  Certificates are made here with `openssl`."""
import shutil
import socket
import subprocess

import pytest
import yaml

from helpers import write_config
from khe_stage.daemon.ops import config
from khe_stage.daemon.plant.service import make_plant_loop
from khe_stage.tools.run_cmd import ControllerProcess, controller_config

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make test certificates")


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_pki(d):
    """Two CAs (the real one and a stranger's) and certificates named controller, plant, stranger."""
    d.mkdir(parents=True, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("ca", "rogue-ca"):
        _openssl("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.crt", "-days", "2", "-subj", f"/CN={ca}", cwd=d)
    for name, ca in (("controller", "ca"), ("plant", "ca"), ("stranger", "rogue-ca")):
        (d / f"{name}.ext").write_text(f"subjectAltName=DNS:{name}\n")
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.crt", "-CAkey", f"{ca}.key", "-CAcreateserial",
                 "-out", f"{name}.crt", "-days", "2", "-extfile", f"{name}.ext", cwd=d)
        (d / f"{name}.key").chmod(0o600)
    return d


def tls(d, me, peer, ca="ca"):
    return {"certificate": str(d / f"{me}.crt"), "key": str(d / f"{me}.key"), "ca": str(d / f"{ca}.crt"), "peer_name": peer}


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def setup(tmp_path, keyset, plant_tls, controller_tls):
    address = f"tcp:127.0.0.1:{_port()}"
    plant_cfg = write_config(tmp_path, keyset=keyset, transport={"address": address, "tls": plant_tls},
                             reference={"profile": "steps", "steps": [[0.0, 0.01]]})
    cfg = config.load(plant_cfg)
    ctl_path = controller_config(cfg, tmp_path / "controller.yaml")
    doc = yaml.safe_load(ctl_path.read_text())
    doc["transport"]["tls"] = controller_tls
    ctl_path.write_text(yaml.safe_dump(doc))
    ctl = ControllerProcess(ctl_path, tmp_path / "controller.log")
    ctl.start()
    return cfg, ctl


def run(cfg, seconds=1.0):
    loop, _ = make_plant_loop(cfg, None)
    with loop.driver:
        return loop.run(seconds, connect_timeout_s=2.0)


def test_the_loop_runs_over_mutual_tls(tmp_path, keyset):
    pki = make_pki(tmp_path / "pki")
    cfg, ctl = setup(tmp_path, keyset, tls(pki, "plant", "controller"), tls(pki, "controller", "plant"))
    try:
        summary = run(cfg, 1.5)
    finally:
        ctl.stop()
    assert summary["cycles"] - summary["zeroed_cycles"] >= 30


@pytest.mark.parametrize("who", ["stranger_plant", "plant_posing_as_controller", "controller_expects_another_name"])
def test_a_peer_without_the_right_certificate_never_reaches_hello(tmp_path, keyset, who):
    pki = make_pki(tmp_path / "pki")
    plant, controller = tls(pki, "plant", "controller"), tls(pki, "controller", "plant")
    if who == "stranger_plant":  # a certificate from another CA
        plant = tls(pki, "stranger", "controller", ca="ca")
    elif who == "plant_posing_as_controller":  # the controller process holds the plant's certificate
        controller = tls(pki, "plant", "plant")
    else:
        controller = tls(pki, "controller", "someone-else")
    cfg, ctl = setup(tmp_path, keyset, plant, controller)
    try:
        summary = run(cfg, 0.3)
    finally:
        ctl.stop()
    assert summary["zeroed_cycles"] == summary["cycles"]  # never connected: 0 A throughout
    if who != "plant_posing_as_controller":
        assert "TLS refused" in ctl.tail(50)


def test_a_private_key_readable_by_others_is_refused(tmp_path, keyset):
    pki = make_pki(tmp_path / "pki")
    (pki / "plant.key").chmod(0o644)
    cfg = config.load(write_config(tmp_path, keyset=keyset,
                                   transport={"address": f"tcp:127.0.0.1:{_port()}", "tls": tls(pki, "plant", "controller")}))
    with pytest.raises(Exception, match="accessible by group or others"):
        make_plant_loop(cfg, None)


def test_tls_needs_a_tcp_address(tmp_path):
    with pytest.raises(config.ConfigError, match="transport.tls: is for a tcp: address"):
        config.validate({"transport": {"address": "unix:/tmp/x.sock", "tls": {"certificate": "a", "key": "b", "ca": "c", "peer_name": "d"}}})
