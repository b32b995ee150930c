"""`khe-stage`: one command, one subcommand per job, each in a module of its own.

Only the chosen subcommand's module is imported (a `khe-stage zero-output` run by systemd after a
crash does not load the experiment's plotting code, nor the daemon the crypto of the benchmark).
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

# name: (module in khe_stage.tools, function adding its arguments, function running it, help)
COMMANDS = {
    "keygen": ("keys_cmd", "add_keygen_arguments", "keygen", "generate pk, sk_d and sk_h as three files"),
    "encrypt-phi": ("keys_cmd", "add_encrypt_phi_arguments", "encrypt_phi", "encrypt the configured controller's Φ with the public key"),
    "run": ("run_cmd", "add_arguments", "main", "run one experiment: controller process + daemon, then log and summary"),
    "daemon": ("daemon_cmd", "add_arguments", "main", "run the plant-side 10 ms daemon"),
    "controller": ("controller_cmd", "add_arguments", "main", "run the controller process (Enc(Φ̄), pk, sk_h only)"),
    "zero-output": ("daemon_cmd", "add_zero_output_arguments", "zero_output", "write 0 A through the configured driver and exit (systemd ExecStopPost)"),
    "config-reference": ("keys_cmd", "add_config_reference_arguments", "config_reference", "print every config key with its unit and default (Markdown)"),
    "analyze": ("analyze", "add_arguments", "main", "closed-loop analysis of a configured controller"),
    "bench": ("bench", "add_arguments", "main", "time Enc / Eval / Dec+ for the paper's Φ (textbook vs optimized)"),
    "bench-kernel": ("bench_kernel", "add_arguments", "main", "the compiled kernel's mpn and MULX Montgomery products, side by side"),
    "bench-metrics": ("bench_metrics", "add_arguments", "main", "cost of the metric updates on the loop's thread, with and without a scraper"),
    "bench-wakeup": ("bench_wakeup", "add_arguments", "main", "how late this machine wakes a blocked vs a spinning process (choice of realtime.wait)"),
    "bench-can": ("bench_can", "add_arguments", "main", "SYNC → TPDO round trip: the CAN driver's direct receive path vs canopen's notifier"),
    "bench-watchdog": ("bench_watchdog", "add_arguments", "main", "SIGSTOP a running loop with a current standing: how long until the output stage's watchdog writes 0 A"),
    "bench-link": ("bench_link", "add_arguments", "main", "reply times of the controller over a Unix socket and over TCP, side by side"),
    "experiment": ("experiment", "add_arguments", "main", "the paper's experiments on the simulated stage, with figures and report.md"),
    "attack": ("attack", "add_arguments", "main", "EXPERIMENT ONLY: falsify an Enc(Φ̄) component through the controller's attack interface"),
    "mitm": ("mitm", "add_arguments", "main", "EXPERIMENT ONLY: man-in-the-middle proxy between daemon and controller"),
}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    top = argparse.ArgumentParser(
        prog="khe-stage", description=__doc__.splitlines()[0],
        epilog="commands:\n" + "\n".join(f"  {name:<17} {c[3]}" for name, c in COMMANDS.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    top.add_argument("-v", "--verbose", action="store_true", help="debug logging, and tracebacks")
    top.add_argument("command", choices=COMMANDS, metavar="COMMAND", help="one of the commands below")
    top.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    ns = top.parse_args(argv)
    module, add, run, helptext = COMMANDS[ns.command]
    mod = importlib.import_module(f"khe_stage.tools.{module}")
    sub = argparse.ArgumentParser(prog=f"khe-stage {ns.command}", description=helptext)
    sub.add_argument("-v", "--verbose", action="store_true", help="debug logging, and tracebacks")
    getattr(mod, add)(sub)
    args = sub.parse_args(ns.args)
    args.command = ns.command
    args.verbose = ns.verbose = args.verbose or ns.verbose
    from khe_stage.daemon.ops import journal

    journal.configure(logging.DEBUG if ns.verbose else logging.INFO)  # sd-daemon priorities under systemd
    logging.getLogger("canopen").setLevel(logging.DEBUG if ns.verbose else logging.WARNING)  # a line per SDO at INFO
    try:
        return getattr(mod, run)(args)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a clear one-line error for the operator; the traceback with -v
        from khe_stage.daemon.errors import UserError

        if isinstance(exc, UserError) and not ns.verbose:
            print(f"khe-stage {ns.command}: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
