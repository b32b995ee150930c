"""`khe-stage attack`: parameter falsification inside the controller, as an insider would do it.

The attacker of the paper has access to the controller's memory and multiplies the third
component ε of a stored Enc(Φ̄_ij^θ) by λ, during a window [t0, t1):
c^a = (x0, x1, λε, π̂, η).  Without sk_h it cannot make a matching tag, so Eval returns ⊥.

This is a deliberate test interface of the controller process, off unless the controller is
started with ``--attack-socket PATH`` (a Unix socket, mode 0600, local only).  Commands are JSON
lines:

    {"cmd": "schedule", "component": [i, j, θ], "lam": λ, "t0_s": 5.0, "t1_s": 10.0, "Ts": 0.01}
    {"cmd": "substitute", "component": [i, j, θ], "value": v, "gamma_phi": γΦ, "t0_s": .., "t1_s": .., "Ts": ..}
        (replace the component by a fresh, validly tagged Enc of another value: KHE cannot see it;
         the plant-side consistency check can)
    {"cmd": "clear"}

Timing follows the plant's requests: the controller maps each request's seq to the plant's cycle k (`protocol.cycle_of_seq` with the HELLO's first_cycle), so the
window [t0, t1) covers exactly the cycles with t0 ≤ k·T_s < t1, whatever the wall clock does.
"""
from __future__ import annotations

import json
import logging
import os
import socket
import threading
from pathlib import Path

from khe_stage.daemon.ops import config
from khe_stage.daemon.encrypted import encoder
from khe_stage.daemon.khe import textbook as khe_textbook
from khe_stage.daemon.errors import UserError

log = logging.getLogger("khe_stage.attack")


class ParameterAttack:
    """Falsify one Enc(Φ̄) component for the cycles of a window; restore it afterwards."""

    def __init__(self, component, t0_s: float, t1_s: float, Ts: float, lam: int | None = None, replacement=None):
        self.i, self.j, self.t = (int(x) - 1 for x in component)
        self.t0_s, self.t1_s, self.Ts = t0_s, t1_s, Ts
        self.lam = lam
        self.replacement = replacement
        self.original = None
        self.cycles_attacked = 0

    def active(self, k: int | None) -> bool:
        return k is not None and self.t0_s <= k * self.Ts + 1e-9 < self.t1_s

    def apply(self, engine, k: int | None) -> None:
        """Before the controller answers a request of cycle ``k`` (None: a warm-up)."""
        slot = engine.phi[self.i][self.j]
        if not isinstance(slot, list):
            engine.phi[self.i][self.j] = slot = list(slot)
        if self.active(k):
            if self.original is None:
                self.original = slot[self.t]
                if self.replacement is not None:
                    slot[self.t] = self.replacement
                else:
                    c = self.original
                    slot[self.t] = c._replace(eps=c.eps * self.lam % engine.khe.pk.p)
                log.warning("attack: Enc(Φ̄_%d%d^%d) falsified from cycle %d", self.i + 1, self.j + 1, self.t + 1, k)
            self.cycles_attacked += 1
        elif self.original is not None:
            slot[self.t] = self.original
            self.original = None
            log.warning("attack: Enc(Φ̄_%d%d^%d) restored at cycle %d", self.i + 1, self.j + 1, self.t + 1, k)


class AttackInterface:
    """The controller's local, opt-in attack test socket."""

    def __init__(self, server, path: str):
        self.server = server
        self.path = Path(path)

    def start(self) -> "AttackInterface":
        self.path.unlink(missing_ok=True)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old)
        sock.listen(1)
        log.warning("ATTACK TEST INTERFACE ENABLED on %s", self.path)
        threading.Thread(target=self._serve, args=(sock,), daemon=True, name="attack").start()
        return self

    def _serve(self, sock) -> None:
        while True:
            conn, _ = sock.accept()
            with conn, conn.makefile("rw") as f:
                for line in f:
                    try:
                        f.write(json.dumps(self.handle(json.loads(line))) + "\n")
                    except (ValueError, KeyError, TypeError) as exc:
                        f.write(json.dumps({"ok": False, "error": str(exc)}) + "\n")
                    f.flush()

    def handle(self, cmd: dict) -> dict:
        engine = self.server.engine
        if cmd["cmd"] == "clear":
            if self.server.attack is not None and self.server.attack.original is not None:
                a = self.server.attack
                engine.phi[a.i][a.j][a.t] = a.original
            self.server.attack = None
            return {"ok": True}
        i, j, t = cmd["component"]
        if not (1 <= i <= engine.m and 1 <= j <= engine.n and t in (1, 2)):
            raise ValueError(f"component {cmd['component']} is outside Φ ({engine.m}x{engine.n}, θ ∈ {{1, 2}})")
        if cmd["cmd"] == "schedule":
            self.server.attack = ParameterAttack(cmd["component"], cmd["t0_s"], cmd["t1_s"], cmd["Ts"], lam=int(cmd["lam"]))
        elif cmd["cmd"] == "substitute":
            pk = engine.khe.pk
            m = encoder.ecd(float(cmd["value"]), encoder.as_gain(cmd["gamma_phi"]), pk.p)[t - 1]
            self.server.attack = ParameterAttack(cmd["component"], cmd["t0_s"], cmd["t1_s"], cmd["Ts"],
                                                 replacement=khe_textbook.enc(pk, m))
        else:
            raise ValueError(f"unknown command {cmd['cmd']!r}")
        return {"ok": True}


def send(path, cmd: dict) -> dict:
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(path))
            s.sendall((json.dumps(cmd) + "\n").encode())
            reply = json.loads(s.makefile().readline())
    except (OSError, ValueError) as exc:
        raise UserError(f"cannot reach the attack interface at {path} ({exc}); it exists while a controller started "
                        "with --attack-socket runs") from None
    if not reply.get("ok"):
        raise UserError(f"attack interface refused: {reply.get('error')}")
    return reply


def scenario_command(scenario_path, Ts: float) -> dict:
    """The schedule command of an attack scenario YAML (validated like every config file)."""
    a = config.load(scenario_path, scenario=True)["attack"]
    if a is None:
        raise UserError(f"{scenario_path}: attack: section is required in an attack scenario")
    return {"cmd": "schedule", "component": [int(v) for v in a["component"]], "lam": a["lam"],
            "t0_s": a["t0_s"], "t1_s": a["t1_s"], "Ts": Ts}


def schedule_attack(sock_path, scenario_path, Ts: float) -> None:
    send(sock_path, scenario_command(scenario_path, Ts))


def add_arguments(p) -> None:
    p.add_argument("--socket", required=True, help="the controller's --attack-socket")
    p.add_argument("--scenario", help="attack scenario YAML (config/attack-case1.yaml, ...)")
    p.add_argument("--component", help="I,J,THETA (1-based)")
    p.add_argument("--lam", type=int, default=2, help="λ multiplying ε")
    p.add_argument("--t0", type=float, default=0.0, help="window start (s of the plant's time)")
    p.add_argument("--t1", type=float, default=1e9, help="window end (s)")
    p.add_argument("--Ts", type=float, default=0.01, help="the loop's period (s)")
    p.add_argument("--clear", action="store_true", help="stop any attack and restore the component")


def main(args) -> int:
    if args.clear:
        send(args.socket, {"cmd": "clear"})
    elif args.scenario:
        send(args.socket, scenario_command(args.scenario, args.Ts))
    elif args.component:
        comp = [int(x) for x in args.component.split(",")]
        send(args.socket, {"cmd": "schedule", "component": comp, "lam": args.lam, "t0_s": args.t0, "t1_s": args.t1, "Ts": args.Ts})
    else:
        raise UserError("give --scenario, --component or --clear")
    print("ok")
    return 0
