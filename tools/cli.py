"""`khe-stage`: one command, one subcommand per job.  Each subcommand lives in its own module."""
from __future__ import annotations

import argparse
import logging
import sys


def _keygen(args) -> int:
    from khe_stage.daemon.khe import group
    from khe_stage.daemon.khe import keyfiles
    from khe_stage.daemon.khe import textbook as khe_textbook

    p = group.published_safe_prime(args.group) if args.group else None
    pk, skd, skh = khe_textbook.gen(bits=args.bits, p=p)
    paths = keyfiles.write_keys(args.out, pk, skd, skh, overwrite=args.force)
    print(f"key set {pk.fingerprint()} ({pk.bits}-bit p)")
    for name, path in paths.items():
        print(f"  {name}: {path}")
    return 0


def _encrypt_phi(args) -> int:
    from khe_stage.daemon.ops import config
    from khe_stage.daemon.encrypted import matrix as encrypted_product
    from khe_stage.daemon.khe import keyfiles

    cfg = config.load(args.config)
    pk = keyfiles.load_public_key(cfg["keys"]["public"])
    design = config.controller_design(cfg)
    enc = encrypted_product.encrypt_matrix(pk, design.Phi.tolist(), cfg["crypto"]["gamma_phi"])
    enc.save(args.out)
    print(f"Enc(Φ̄) {enc.shape[0]}x{enc.shape[1]} ({design.kind}) written to {args.out}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="khe-stage", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("keygen", help="generate pk, sk_d and sk_h as three files")
    p.add_argument("--bits", type=int, default=120, help="key length ℓ = bit length of p (default 120)")
    p.add_argument("--group", help="use a published safe prime instead (rfc3526-1536, rfc3526-2048, rfc3526-3072)")
    p.add_argument("--out", required=True, help="directory for pk.json, skd.json, skh.json")
    p.add_argument("--force", action="store_true", help="overwrite existing key files")
    p.set_defaults(func=_keygen)

    p = sub.add_parser("encrypt-phi", help="encrypt the configured controller's Φ with the public key")
    p.add_argument("--config", required=True)
    p.add_argument("--out", required=True)
    p.set_defaults(func=_encrypt_phi)

    p = sub.add_parser("zero-output", help="write 0 A through the configured driver and exit (systemd ExecStopPost)")
    p.add_argument("--config", required=True)
    p.set_defaults(func=lambda a: __import__("khe_stage.tools.daemon_cmd", fromlist=["zero_output"]).zero_output(a))

    p = sub.add_parser("config-reference", help="print every config key with its unit and default (Markdown)")
    p.set_defaults(func=lambda a: print(__import__("khe_stage.daemon.config", fromlist=["describe"]).describe()) or 0)

    p = sub.add_parser("bench", help="time Enc / Eval / Dec+ for the paper's Φ (textbook vs optimized)")
    p.add_argument("--bits", default="120", help="a key length or a range start:stop:step (e.g. 40:200:20)")
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--json", action="store_true", help="print one JSON object (a list for a range)")
    p.add_argument("--plot", help="draw the four panels to this PNG file (needs matplotlib)")
    p.set_defaults(func=lambda a: __import__("khe_stage.tools.bench", fromlist=["main"]).main(a))

    for name, module, helptext in (
        ("analyze", "analyze", "closed-loop analysis of a configured controller"),
        ("controller", "controller_cmd", "run the controller process (Enc(Φ̄), pk, sk_h only)"),
        ("daemon", "daemon_cmd", "run the plant-side 10 ms daemon"),
        ("run", "run_cmd", "run one experiment: controller process + daemon, then log and summary"),
        ("attack", "attack", "EXPERIMENT ONLY: falsify an Enc(Φ̄) component through the controller's attack interface"),
        ("mitm", "mitm", "EXPERIMENT ONLY: man-in-the-middle proxy between daemon and controller"),
        ("experiment", "experiment", "the paper's experiments on the simulated stage, with figures and report.md"),
        ("bench-metrics", "bench_metrics", "cost of the metric updates on the loop's thread, with and without a scraper"),
        ("bench-wakeup", "bench_wakeup", "how late this machine wakes a blocked vs a spinning process (choice of realtime.wait)"),
    ):
        p = sub.add_parser(name, help=helptext)
        mod = __import__(f"khe_stage.tools.{module}", fromlist=["add_arguments", "main"])
        mod.add_arguments(p)
        p.set_defaults(func=mod.main)

    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a clear one-line error for the operator; the traceback with -v
        from khe_stage.daemon.errors import UserError

        if isinstance(exc, UserError) and not args.verbose:
            print(f"khe-stage {args.command}: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
