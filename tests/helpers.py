"""Test helpers: configs in a temporary folder, key sets, the controller as a real process."""
from __future__ import annotations

from pathlib import Path

import yaml

from khe_stage.daemon.ops import config
from khe_stage.daemon.khe import keyfiles
from khe_stage.tools.run_cmd import ControllerProcess, controller_config, encrypt_phi

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config"


def write_config(tmp: Path, base: str = "sim-dob-pid.yaml", keyset=None, **sections) -> Path:
    """A config like config/BASE with keys and the socket inside ``tmp``; ``sections`` override
    top-level sections key by key (e.g. daemon={"on_fault": "latch"})."""
    doc = yaml.safe_load((CONFIG / base).read_text())
    doc["keys"] = {"public": str(tmp / "keys/pk.json"), "decryption": str(tmp / "keys/skd.json"),
                   "homomorphic": str(tmp / "keys/skh.json"), "enc_phi": str(tmp / "keys/phi.enc.json"), "bits": 120}
    doc["transport"] = {"address": f"unix:{tmp / 'ctl.sock'}"}
    # No CPU pinning in tests: the test process also runs proxies and helpers beside the loop.
    doc["daemon"]["realtime"] = {}
    doc["controller_process"] = {"realtime": {}}
    for name, values in sections.items():
        doc[name] = {**(doc.get(name) or {}), **values} if isinstance(values, dict) else values
    path = tmp / "config.yaml"
    path.write_text(yaml.safe_dump(doc))
    if keyset is not None and not (tmp / "keys/pk.json").exists():
        keyfiles.write_keys(tmp / "keys", *keyset)
        encrypt_phi(config.load(path))
    return path


def start_controller(tmp: Path, cfg_path: Path, extra=()) -> ControllerProcess:
    cfg = config.load(cfg_path)
    proc = ControllerProcess(controller_config(cfg, tmp / "controller.yaml"), tmp / "controller.log", extra)
    proc.start()
    return proc


def rows_of(path: Path) -> list[dict]:
    import csv

    return list(csv.DictReader(open(path)))
