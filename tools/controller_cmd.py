"""`khe-stage controller`: the controller process (Enc(Φ̄), pk and sk_h; never sk_d)."""
from __future__ import annotations

from khe_stage.daemon.ops import config
from khe_stage.daemon.controller.server import ControllerServer
from khe_stage.daemon.ops.notify import Notifier


def add_arguments(p) -> None:
    p.add_argument("--config", required=True, help="controller config (keys.decryption must not be set)")
    p.add_argument("--attack-socket", help="EXPERIMENT ONLY: enable the local attack test interface on this Unix socket")


def main(args) -> int:
    cfg = config.load(args.config)
    notifier = Notifier()
    metrics = None
    if cfg["metrics"]["enabled"]:
        from khe_stage.daemon.ops.metrics import ControllerMetrics

        metrics = ControllerMetrics.serve(cfg)
    server = ControllerServer(cfg, metrics=metrics, notifier=notifier)
    if (cfg.get("experiment") or {}).get("ignore_detection"):
        from khe_stage.tools.unchecked import compute_anyway

        server.compute_anyway = compute_anyway  # EXPERIMENT ONLY: refused products computed anyway
    if args.attack_socket:
        from khe_stage.tools.attack import AttackInterface

        AttackInterface(server, args.attack_socket).start()
    server.serve_forever(ready=lambda: notifier.ready(f"serving on {cfg['transport']['address']}"))
    notifier.stopping()
    return 0
