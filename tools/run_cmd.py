"""`khe-stage run`: one experiment, end to end, with the controller in its own process.

    1. keys: use the configured key files, or generate a key set there (keys.bits) if none exists
    2. Enc(Φ̄) of the configured controller, written to keys.enc_phi (fresh for every run)
    3. DIR/controller.yaml: the same config without keys.decryption, for the controller process
    4. start `khe-stage controller` as a child process; wait for its READY=1 on a notify socket
    5. run the plant loop in this process, in real time, for reference.duration_s
    6. stop the controller (SIGTERM), and write DIR/log.csv and DIR/summary.json

The log is flushed and the summary written even when the run fails part-way.
"""
from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from khe_stage.daemon.ops import config
from khe_stage.daemon.encrypted import matrix as encrypted_product
from khe_stage.daemon.khe import keyfiles
from khe_stage.daemon.khe import textbook as khe_textbook
from khe_stage.daemon.ops.cyclelog import summarize, write_summary
from khe_stage.daemon.errors import UserError
from khe_stage.daemon.plant.service import make_plant_loop

log = logging.getLogger("khe_stage.run")


def add_arguments(p) -> None:
    p.add_argument("--config", required=True)
    p.add_argument("--out", required=True, help="output directory for log.csv, summary.json, controller.log")
    p.add_argument("--duration", type=float, help="override reference.duration_s (seconds)")
    p.add_argument("--attack", help="EXPERIMENT ONLY: attack scenario YAML applied inside the controller")


def ensure_keys(cfg: dict) -> None:
    keys = cfg["keys"]
    pk_path = Path(keys["public"])
    if pk_path.exists():
        return
    if not keys.get("decryption") or not keys.get("homomorphic"):
        raise UserError(f"{pk_path}: no key set, and keys.decryption / keys.homomorphic are not configured to make one")
    t = time.perf_counter()
    pk, skd, skh = khe_textbook.gen(keys["bits"])
    keyfiles.write_key_files(pk_path, keys["decryption"], keys["homomorphic"], pk, skd, skh)
    log.info("generated a %d-bit key set %s in %.0f ms at %s", pk.bits, pk.fingerprint(), 1e3 * (time.perf_counter() - t), pk_path.parent)


def encrypt_phi(cfg: dict) -> None:
    pk = keyfiles.load_public_key(cfg["keys"]["public"])
    design = config.controller_design(cfg)
    encrypted_product.encrypt_matrix(pk, design.Phi.tolist(), cfg["crypto"]["gamma_phi"]).save(cfg["keys"]["enc_phi"])


def controller_config(cfg: dict, path: Path) -> Path:
    doc = {k: v for k, v in cfg.items() if not k.startswith("_")}
    doc["keys"] = dict(doc["keys"], decryption=None)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


class ControllerProcess:
    """The controller as a child process, started and stopped like systemd would."""

    def __init__(self, config_path: Path, log_path: Path, extra_args=(), env=None):
        self.config_path = config_path
        self.log_path = log_path
        self.extra_args = list(extra_args)
        self.env = env
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 30.0) -> None:
        tmp = tempfile.mkdtemp(prefix="khe-notify-")
        addr = os.path.join(tmp, "notify")
        ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        ns.bind(addr)
        env = dict(self.env or os.environ, NOTIFY_SOCKET=addr)
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "khe_stage.tools.cli", "controller", "--config", str(self.config_path), *self.extra_args],
            stdout=self._log, stderr=subprocess.STDOUT, env=env, stdin=subprocess.DEVNULL,
        )
        give_up = time.monotonic() + timeout_s
        try:
            ns.settimeout(0.2)
            while time.monotonic() < give_up:
                if self.proc.poll() is not None:
                    raise UserError(f"controller exited with {self.proc.returncode} during start-up:\n{self.tail()}")
                try:
                    if b"READY=1" in ns.recv(4096):
                        return
                except socket.timeout:
                    continue
            raise UserError(f"controller did not report READY within {timeout_s} s:\n{self.tail()}")
        finally:
            ns.close()
            os.unlink(addr)
            os.rmdir(tmp)

    def tail(self, n: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def stop(self, timeout_s: float = 10.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


def run(cfg: dict, out: Path, duration: float | None = None, attack: str | None = None, progress=None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    ensure_keys(cfg)
    encrypt_phi(cfg)
    ctl_cfg = controller_config(cfg, out / "controller.yaml")
    extra = []
    if attack:
        extra = ["--attack-socket", str(out / "attack.sock")]
    controller = ControllerProcess(ctl_cfg, out / "controller.log", extra)
    duration = cfg["reference"]["duration_s"] if duration is None else duration
    summary = None
    loop = cyclelog = None
    try:
        controller.start()
        if attack:
            from .attack import schedule_attack

            schedule_attack(out / "attack.sock", attack, cfg["controller"]["Ts"])
        metrics = None
        if cfg["metrics"]["enabled"]:
            from khe_stage.daemon.ops.metrics import DaemonMetrics

            metrics = DaemonMetrics.serve(cfg, key_bits=keyfiles.load_public_key(cfg["keys"]["public"]).bits)
        loop, cyclelog = make_plant_loop(cfg, out / "log.csv", metrics=metrics)
        with loop.driver:
            summary = loop.run(duration)
    finally:
        rc = controller.stop()
        if cyclelog is not None:
            cyclelog.close()
        if summary is None:  # a failed run still leaves what it recorded
            rows = cyclelog.rows if cyclelog is not None else []
            summary = summarize(rows, cfg["controller"]["Ts"], loop.deadline_misses if loop else 0, loop.overruns if loop else 0,
                                skipped_periods=loop.skipped_periods if loop else 0, extra={"failed": True})
        summary["controller_exit_code"] = rc
        summary["config"] = cfg.get("_source")
        write_summary(out / "summary.json", summary)
    return summary


def main(args) -> int:
    cfg = config.load(args.config)
    summary = run(cfg, Path(args.out), args.duration, args.attack)
    keep = ("rho", "cycles", "deadline_misses", "zeroed_cycles", "latency_ms", "cycle_ms")
    print(json.dumps({k: summary.get(k) for k in keep} | {"detections": len(summary["detections"])}, indent=1))
    print(f"log: {Path(args.out) / 'log.csv'}  summary: {Path(args.out) / 'summary.json'}")
    return 0
