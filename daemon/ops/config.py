"""One YAML schema for every khe-stage configuration file, owned by the code.

`load(path)` reads a file, fills defaults and validates it against `SCHEMA`; any unknown key,
wrong type, out-of-range value or missing required key is refused with a `ConfigError` that names
the file, the key path (``daemon.period_s``) and what was expected.  Relative paths are resolved
against the directory of the config file.  `describe()` prints every key with its unit and default
(the README's configuration reference is generated from it).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from khe_stage.daemon.control import design
from khe_stage.drivers.stage_model import StageParams
from khe_stage.daemon.errors import UserError

_SP = StageParams()  # the simulated stage's defaults live with the model


class ConfigError(UserError):
    """A configuration that does not match the schema."""


_REQUIRED = object()


@dataclass
class Key:
    """One leaf of the schema: its type, default, bounds and documentation."""

    type: str  # float | int | bool | str | path | floats | ints | matrix | address | any-of choices
    doc: str
    default: Any = _REQUIRED
    unit: str = ""
    min: float | None = None
    max: float | None = None
    choices: tuple = ()
    length: int | None = None  # for floats and ints
    nullable: bool = False
    positive: bool = False  # for float and int: strictly above 0


@dataclass
class Section:
    keys: dict
    doc: str = ""
    optional: bool = False  # an optional section may be absent entirely (then it is None)
    open: bool = False  # accepts any keys (driver-specific blocks are validated by the driver)


def _stage_section() -> Section:
    return Section(
        {
            "K": Key("float", "true plant gain of P(s) = K/(s(s+a))", _SP.K, "m/(A·s²)", min=0),
            "a": Key("float", "true plant pole of P(s)", _SP.a, "1/s", min=0),
            "coulomb_friction_amperes": Key("float", "Coulomb friction, as an equivalent current", _SP.coulomb_friction_amperes, "A", min=0),
            "static_friction_amperes": Key("float", "break-away (static) friction; at least the Coulomb value", _SP.static_friction_amperes, "A", min=0),
            "viscous_friction_amperes_per_mps": Key("float", "viscous friction beyond the model's a", _SP.viscous_friction_amperes_per_mps, "A/(m/s)", min=0),
            "load_disturbance_amperes": Key("float", "constant load disturbance d (enters as −B_p d)", _SP.load_disturbance_amperes, "A"),
            "initial_position_m": Key("float", "stage position at start", _SP.initial_position_m, "m"),
            "travel_m": Key("float", "travel between the end stops, centred on 0", _SP.travel_m, "m", min=0),
            "counts_per_rev": Key("int", "encoder counts per motor revolution (after ×4)", _SP.counts_per_rev, "counts", min=1),
            "lead_m": Key("float", "ball-screw lead", _SP.lead_m, "m/rev", min=0),
            "max_current_amperes": Key("float", "amplifier current limit", _SP.max_current_amperes, "A", min=0),
            "amperes_per_volt": Key("float", "amplifier scale: current per volt of DA command", _SP.amperes_per_volt, "A/V", min=0),
            "da_range_volts": Key("float", "DA bipolar range ±V", _SP.da_range_volts, "V", min=0),
            "da_bits": Key("int", "DA resolution", _SP.da_bits, "bits", min=1, max=32),
            "substeps": Key("int", "integration substeps per period", _SP.substeps, min=1, max=10000),
            "seed": Key("int", "seed of the encoder noise generator", _SP.seed),
            "encoder_noise_counts": Key("float", "standard deviation of encoder read noise", _SP.encoder_noise_counts, "counts", min=0),
            "output_stage": Key("str", "sim only: 'process' = the stage is a board in its own process, which holds the output "
                                "and its watchdog (drivers/output_stage.py); 'inline' = in the loop's process (virtual time)",
                                "process", choices=("process", "inline")),
            "da_log": Key("path", "sim only: append every DA write the board receives as CSV t_s,amperes,source "
                          "(CLOCK_MONOTONIC seconds; source loop or watchdog)", None, nullable=True),
        },
        "the simulated stage (driver 'sim', and the CAN test drive)",
    )


def _realtime_section(gc_when: str) -> Section:
    """Scheduling settings of one process (`realtime.apply`)."""
    return Section(
        {
            "required": Key("bool", "stop if a realtime setting is refused (else warn)", False),
            "priority": Key("int", "SCHED_FIFO priority, 0 = leave the scheduler alone", 0, min=0, max=99),
            "cpus": Key("ints", "CPU affinity (list of CPU numbers), empty = all", []),
            "mlockall": Key("bool", "lock the process's memory", False),
            "gc_freeze": Key("bool", f"freeze the garbage collector {gc_when}", True),
            "wait": Key(
                "str",
                "how to wait for the socket: spin (poll, never sleep: the CPU stays out of idle states, "
                "a VM's vCPU stays scheduled; a SCHED_FIFO spinner starves its CPU), block (sleep in the kernel), "
                "auto = spin when cpus is set",
                "auto",
                choices=("auto", "spin", "block"),
            ),
            "keep_awake": Key("bool", "run an idle-priority busy process on each of cpus (only with cpus), so a VM's vCPU never halts while "
                              "the loop sleeps (see realtime.keep_awake); not for bare metal", False),
            "spin_before_deadline_s": Key(
                "float", "daemon only, when spinning: sleep until this long before the next period, then spin", 0.0005, "s", min=0, max=0.1
            ),
        }
    )


SCHEMA = Section(
    {
        "controller": Section(
            {
                "kind": Key("str", "controller structure", "dob_pid", choices=("dob_pid", "pid")),
                "Ts": Key("float", "sampling period T_s", 0.01, "s", min=1e-4, max=1.0),
                "gains": Section(
                    {
                        "Kp": Key("float", "proportional gain", 12.0, "A/m"),
                        "Ki": Key("float", "integral gain", 0.25, "A/(m·s)"),
                        "Kd": Key("float", "derivative gain", 0.030, "A·s/m"),
                    }
                ),
                "observer": Section(
                    {
                        "Lx": Key("floats", "DOB state-estimate gain L_x", [2.7118, 199.28], length=2),
                        "Ld": Key("float", "DOB disturbance gain L_d", -380.4456),
                    },
                    "DOB gains (dob_pid only)",
                ),
            },
            "the controller design, from which Φ is built",
        ),
        "plant": Section(
            {
                "K": Key("float", "design model gain of P(s) = K/(s(s+a)); ignored when Ap is given", 28.288, "m/(A·s²)", min=0),
                "a": Key("float", "design model pole; ignored when Ap is given", 34.0, "1/s", min=0),
                "Ap": Key("matrix", "discrete A_p (2×2); when given, K and a are not used", None, nullable=True),
                "Bp": Key("floats", "discrete B_p", None, length=2, nullable=True),
                "Cp": Key("floats", "discrete C_p", [1.0, 0.0], length=2),
            },
            "the design model of the stage (input A, output m)",
        ),
        "crypto": Section(
            {
                "gamma_phi": Key("float", "quantization gain γΦ", 1e15, positive=True),
                "gamma_xi": Key("float", "quantization gain γξ", 1e16, positive=True),
                "xi_bounds": Key("floats", "bound on |ξ_j| per component (overflow check and run-time bounds)", None, nullable=True),
                "u_bound_amperes": Key("float", "decoding sanity bound: a decoded |ǔ| above it is a fault like ⊥ (must exceed the "
                                       "driver's max_current_amperes, to which a valid ǔ is saturated)", 10.0, "A", min=0),
            },
            "encoding and the overflow guarantee",
        ),
        "keys": Section(
            {
                "public": Key("path", "public key file", "keys/pk.json"),
                "decryption": Key("path", "decryption key file (plant only; the controller refuses to start if set there)", None, nullable=True),
                "homomorphic": Key("path", "homomorphic-operation key file (controller only)", None, nullable=True),
                "enc_phi": Key("path", "Enc(Φ̄) file", "keys/phi.enc.json"),
                "bits": Key("int", "key length for keys generated by 'khe-stage run'", 120, "bits", min=16, max=4096),
            }
        ),
        "transport": Section(
            {
                "address": Key("address", "controller address: unix:PATH or tcp:HOST:PORT", "unix:/run/khe-stage/controller.sock"),
                "max_frame_bytes": Key("int", "hard cap on one frame's payload", 1 << 20, "bytes", min=1024, max=1 << 26),
                "tls": Section(
                    {
                        "certificate": Key("path", "this side's certificate chain (PEM)"),
                        "key": Key("path", "its private key (PEM; refused when group or others may read it)"),
                        "ca": Key("path", "the CA certificate that signs both sides' certificates (PEM)"),
                        "peer_name": Key("str", "the DNS name (subjectAltName) the peer's certificate must carry, e.g. "
                                                "'controller' in the plant's config, 'plant' in the controller's"),
                    },
                    "optional mutual TLS for a tcp: address (net/tls.py)",
                    optional=True,
                ),
                "hello_timeout_s": Key("float", "controller: a peer that has not completed HELLO this long after connecting is dropped",
                                       0.5, "s", min=0.01, max=60),
                "idle_timeout_s": Key("float", "controller: a plant that sends no complete frame for this long is dropped (the next "
                                      "queued peer is then served); longer than a warm-up or a short host stall", 1.0, "s", min=0.05, max=600),
            }
        ),
        "daemon": Section(
            {
                "reply_deadline_s": Key("float", "latest arrival of the u-row reply after the cycle start", 0.006, "s", min=1e-4),
                "state_deadline_s": Key("float", "latest arrival of the state-row replies after the cycle start: a current "
                                        "written from the u row never stays on past it if they are missing", 0.008, "s", min=1e-4),
                "reinit_after_cycles": Key("int", "resume only: re-initialise x̌ from the measurement after this many consecutive "
                                           "cycles in which the held state failed its bounds (0 = never); never for ⊥", 3, min=0),
                "on_fault": Key("str", "after a fault: resume on the next valid reply, or latch at 0 A until re-armed", "resume", choices=("resume", "latch")),
                "reconnect_initial_s": Key("float", "first reconnect back-off", 0.02, "s", min=0.001),
                "reconnect_max_s": Key("float", "largest reconnect back-off", 1.0, "s", min=0.001),
                "consistency_check": Key("bool", "plant-side check Dec(Ψ̄) = Φ̄·ξ̄ (catches substitution and replay)", False),
                "log_csv": Key("path", "per-cycle log file (a start rotates an existing one to .1, never truncates it)", None, nullable=True),
                "log_rotate_bytes": Key("int", "rotate the cycle log when it passes this size (≈ 40 kB/s at 100 Hz)", 100_000_000,
                                        "bytes", min=10_000),
                "log_keep_files": Key("int", "rotated cycle logs kept (log_csv.1 … .N); with log_rotate_bytes, bounds the disk used",
                                      20, min=0),
                "watchdog_ms": Key("float", "output watchdog: a current stands at most this long after the loop stops "
                                   "writing (output-stage process, or the CAN drive's heartbeat consumer)", 30.0, "ms",
                                   min=5.0, max=1000.0),
                "realtime": _realtime_section("while the loop runs"),
                "verdict": Section(
                    {
                        "max_miss_fraction": Key("float", "a run whose periods missed their deadline more often than this "
                                                 "(outside fault windows asked for) is judged invalid", 0.01, min=0.0, max=1.0),
                    },
                    "when a run's numbers can be trusted (plant/verdict.py)",
                ),
            },
            "the plant-side loop",
        ),
        "controller_process": Section(
            {
                "realtime": _realtime_section("while serving"),
            },
            "the controller process's own settings",
        ),
        "metrics": Section(
            {
                "enabled": Key("bool", "serve Prometheus metrics", False),
                "address": Key("str", "listen address", "127.0.0.1"),
                "daemon_port": Key("int", "daemon's metrics port", 9108, min=0, max=65535),
                "controller_port": Key("int", "controller's metrics port", 9109, min=0, max=65535),
            }
        ),
        "reference": Section(
            {
                "profile": Key("str", "reference r(t): 'paper' (0, 0.05, 0.10, 0.05, 0 m every 2 s) or 'steps'", "paper", choices=("paper", "steps", "zero")),
                "steps": Key("matrix", "for 'steps': [[t_s, r_m], ...], r held from each t", None, nullable=True),
                "duration_s": Key("float", "run length", 10.0, "s", min=0.01),
            }
        ),
        "driver": Section(
            {
                "name": Key("str", "back end: sim, pex, can (or a registered lab driver)", "sim"),
                "sim": _stage_section(),
                "pex": Section(
                    {
                        "da_library": Key("str", "DA library (GPG-3300)", "libgpg3300.so"),
                        "counter_library": Key("str", "counter library (GPG-6204)", "libgpg6204.so"),
                        "da_device": Key("int", "DA board device number", 1, min=0),
                        "da_channel": Key("int", "DA channel of the torque command (1-based)", 1, min=1),
                        "da_range": Key("str", "DA output range", "bipolar_10v", choices=("bipolar_10v", "bipolar_5v")),
                        "da_bits": Key("int", "DA resolution (checked against the board)", 16, "bits", min=1, max=32),
                        "amperes_per_volt": Key("float", "amplifier scale: I_max / 8 V · PC13/100 for MR-J5-A", 0.45, "A/V", min=0),
                        "current_polarity": Key("int", "+1, or −1 to flip the current's sign", 1, choices=(1, -1)),
                        "max_current_amperes": Key("float", "software clamp on the command", 3.6, "A", min=0),
                        "counter_device": Key("int", "counter board device number", 1, min=0),
                        "counter_channel": Key("int", "counter channel (1-based)", 1, min=1),
                        "counter_open_flags": Key("int", "PencOpen flags: 0 exclusive, 2 shared", 0, choices=(0, 2)),
                        "counter_mode": Key("int", "PencSetMode mode: 0x06 = A/B ×4, 0x05 ×2, 0x04 ×1", 6, choices=(4, 5, 6)),
                        "counter_direction": Key("int", "PencSetMode direction: 0 up, 1 down", 0, choices=(0, 1)),
                        "reset_counter_on_open": Key("bool", "zero the count when the daemon starts", True),
                        "position_sign": Key("int", "+1, or −1 to flip the axis in software", 1, choices=(1, -1)),
                        "counts_per_rev": Key("int", "counts per motor revolution as the board counts them", 67108864, "counts", min=1),
                        "lead_m": Key("float", "ball-screw lead", 0.010, "m/rev", min=0),
                        "output_stage": Key("str", "'process' = the DA is held by an output-stage process with the watchdog "
                                            "(drivers/output_stage.py); 'inline' = by the loop's process, no watchdog",
                                            "process", choices=("process", "inline")),
                        "da_log": Key("path", "with output_stage: process, append every DA write as CSV t_s,amperes,source",
                                      None, nullable=True),
                    },
                    "Interface PEX boards on the stage PC (driver 'pex')",
                ),
                "can": Section(
                    {
                        "interface": Key("str", "python-can interface (socketcan, virtual, ...)", "socketcan"),
                        "channel": Key("str", "bus channel (can0, or a virtual bus name)", "can0"),
                        "bitrate": Key("int", "bit rate (ignored by socketcan; set with ip link)", 1000000, "bit/s", min=1),
                        "node_id": Key("int", "CANopen node id of the drive", 1, min=1, max=127),
                        "rated_current_amperes": Key("float", "current at 1000 ‰ of the target-torque object", 1.2, "A", min=0),
                        "max_current_amperes": Key("float", "software clamp on the command", 3.6, "A", min=0),
                        "counts_per_rev": Key("int", "position-actual counts per revolution", 67108864, "counts", min=1),
                        "lead_m": Key("float", "ball-screw lead", 0.010, "m/rev", min=0),
                        "position_sign": Key("int", "+1, or −1 to flip the axis", 1, choices=(1, -1)),
                        "eds": Key("path", "the drive's EDS or DCF file (relative to this config)", None, nullable=True),
                        "rpdo_applies": Key("str", "when the drive applies RPDO1: on_receipt (transmission type 255) or "
                                            "at_sync (type 1; every write is then followed by its own SYNC)", "on_receipt",
                                            choices=("on_receipt", "at_sync")),
                        "reply_timeout_s": Key("float", "wait for the drive's PDO after SYNC", 0.002, "s", min=1e-4),
                        "sdo_timeout_s": Key("float", "wait for an SDO answer", 0.5, "s", min=1e-3),
                        "master_node_id": Key("int", "node id whose heartbeat (0x700 + id) the daemon produces", 127, min=1, max=127),
                        "master_heartbeat_ms": Key("int", "the daemon's heartbeat period, at most (at most a third of the consumer time is used)", 20, "ms", min=1, max=65535),
                        "loop_stall_s": Key("float", "while a current stands, the heartbeat stops when the loop has not called "
                                            "the driver for this long, at most (with the consumer time within daemon.watchdog_ms)", 0.05, "s", positive=True),
                        "drive_consumer_timeout_ms": Key("int", "0x1016:01: the drive acts (0x6007) when our heartbeat is "
                                                         "missing this long, at most (a third of daemon.watchdog_ms is used)", 100, "ms", min=1, max=65535),
                        "drive_heartbeat_ms": Key("int", "0x1017: the drive's heartbeat period; 3 missed are a fault", 50, "ms",
                                                  min=1, max=65535),
                        "abort_connection_option": Key("int", "0x6007: what the drive does when we are gone: 0 nothing, 1 fault, "
                                                       "2 disable voltage, 3 quick stop", 2, choices=(0, 1, 2, 3)),
                        "fault_reset_retry_s": Key("float", "least time between two fault-reset walks", 1.0, "s", min=0),
                        "simulate_drive": Key("bool", "run a simulated drive node on the bus (tests, virtual bus)", False),
                    },
                    "CANopen CiA 402 drive in cyclic synchronous torque mode (driver 'can')",
                ),
            }
        ),
        "experiment": Section(
            {
                "ignore_detection": Key("bool", "EXPERIMENT ONLY: actuate what falsified ciphertexts decrypt to, instead of 0 A", False),
            },
            "settings that exist only to reproduce the paper's experiments",
        ),
        "attack": Section(
            {
                "component": Key("ints", "[i, j, θ] (1-based) of Enc(Φ̄_ij^θ)", None, length=3),
                "lam": Key("int", "factor λ multiplying ε", 2, min=1),
                "t0_s": Key("float", "attack window start", 5.0, "s", min=0),
                "t1_s": Key("float", "attack window end (exclusive)", 10.0, "s", min=0),
            },
            "parameter falsification scenario",
            optional=True,
        ),
    }
)


def _fail(src: str, path: str, msg: str):
    raise ConfigError(f"{src}: {path or '<top level>'}: {msg}")


def _check_leaf(key: Key, value, src: str, path: str, base: Path):
    if value is None:
        if key.nullable:
            return None
        _fail(src, path, f"is required ({key.doc})")
    t = key.type
    if t == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            if isinstance(value, str):
                try:
                    value = float(value)
                except ValueError:
                    _fail(src, path, f"expected a number, got {value!r}")
            else:
                _fail(src, path, f"expected a number, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            _fail(src, path, f"expected a finite number, got {value!r}")
    elif t == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(src, path, f"expected an integer, got {type(value).__name__} {value!r}")
    elif t == "bool":
        if not isinstance(value, bool):
            _fail(src, path, f"expected true or false, got {value!r}")
    elif t in ("str", "address", "path"):
        if not isinstance(value, str) or not value:
            _fail(src, path, f"expected a non-empty string, got {value!r}")
        if t == "address" and not (value.startswith("unix:") or value.startswith("tcp:")):
            _fail(src, path, f"expected unix:PATH or tcp:HOST:PORT, got {value!r}")
        if t == "path":
            value = str((base / value) if not Path(value).is_absolute() else Path(value))
    elif t == "floats":
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            _fail(src, path, f"expected a list of numbers, got {value!r}")
        if key.length is not None and len(value) != key.length:
            _fail(src, path, f"expected {key.length} numbers, got {len(value)}")
        value = [float(v) for v in value]
        if not all(math.isfinite(v) for v in value):
            _fail(src, path, f"expected finite numbers, got {value!r}")
    elif t == "ints":
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            _fail(src, path, f"expected a list of integers, got {value!r}")
        if key.length is not None and len(value) != key.length:
            _fail(src, path, f"expected {key.length} integers, got {len(value)}")
    elif t == "matrix":
        if not isinstance(value, list) or not value or any(not isinstance(r, list) for r in value):
            _fail(src, path, f"expected a list of rows, got {value!r}")
        if len({len(r) for r in value}) != 1 or any(isinstance(v, bool) or not isinstance(v, (int, float)) for r in value for v in r):
            _fail(src, path, "expected rows of numbers, all of the same length")
        value = [[float(v) for v in r] for r in value]
    if key.choices and value not in key.choices:
        _fail(src, path, f"expected one of {', '.join(map(str, key.choices))}, got {value!r}")
    if key.min is not None and t in ("float", "int") and value < key.min:
        _fail(src, path, f"must be ≥ {key.min}{' ' + key.unit if key.unit else ''}, got {value}")
    if key.positive and t in ("float", "int") and not value > 0:
        _fail(src, path, f"must be > 0{' ' + key.unit if key.unit else ''}, got {value}")
    if key.max is not None and t in ("float", "int") and value > key.max:
        _fail(src, path, f"must be ≤ {key.max}{' ' + key.unit if key.unit else ''}, got {value}")
    return value


def _validate(section: Section, data, src: str, path: str, base: Path) -> dict:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        _fail(src, path, f"expected a mapping, got {type(data).__name__}")
    if section.open:
        return copy.deepcopy(data)
    out = {}
    unknown = set(data) - set(section.keys)
    if unknown:
        name = sorted(map(str, unknown))[0]
        _fail(src, f"{path}.{name}" if path else name, f"unknown key (expected one of: {', '.join(section.keys)})")
    for name, spec in section.keys.items():
        sub = f"{path}.{name}" if path else name
        if isinstance(spec, Section):
            if spec.optional and data.get(name) is None:
                out[name] = None
            else:
                out[name] = _validate(spec, data.get(name), src, sub, base)
        elif name in data:
            out[name] = _check_leaf(spec, data[name], src, sub, base)
        elif spec.default is _REQUIRED:
            _fail(src, sub, f"is required ({spec.doc})")
        else:
            out[name] = _check_leaf(spec, copy.deepcopy(spec.default), src, sub, base) if spec.default is not None else None
    return out


def validate(data, src: str = "<config>", base: Path | str = ".") -> dict:
    """Validate a parsed document; return it complete with defaults."""
    cfg = _validate(SCHEMA, data, src, "", Path(base))
    _cross_checks(cfg, src)
    return cfg


def _cross_checks(cfg: dict, src: str) -> None:
    st = cfg["driver"]["sim"]
    if st["static_friction_amperes"] < st["coulomb_friction_amperes"]:
        _fail(src, "driver.sim.static_friction_amperes", "must be at least driver.sim.coulomb_friction_amperes")
    if cfg["daemon"]["reply_deadline_s"] >= cfg["controller"]["Ts"]:
        _fail(src, "daemon.reply_deadline_s", f"must be shorter than the period controller.Ts ({cfg['controller']['Ts']} s)")
    if not cfg["daemon"]["reply_deadline_s"] < cfg["daemon"]["state_deadline_s"] < cfg["controller"]["Ts"]:
        _fail(src, "daemon.state_deadline_s", f"must lie between daemon.reply_deadline_s ({cfg['daemon']['reply_deadline_s']} s) "
                                              f"and the period controller.Ts ({cfg['controller']['Ts']} s)")
    if cfg["transport"]["tls"] is not None and not cfg["transport"]["address"].startswith("tcp:"):
        _fail(src, "transport.tls", "is for a tcp: address (a Unix socket is protected by its file mode)")
    drv = cfg["driver"].get(cfg["driver"]["name"])
    limit = drv.get("max_current_amperes") if isinstance(drv, dict) else None
    if limit is not None and not cfg["crypto"]["u_bound_amperes"] > limit:
        _fail(src, "crypto.u_bound_amperes", f"must exceed driver.{cfg['driver']['name']}.max_current_amperes ({limit} A): "
                                             "a valid ǔ beyond the current limit is saturated, only a ǔ beyond this bound is a fault")
    p = cfg["plant"]
    if (p["Ap"] is None) != (p["Bp"] is None):
        _fail(src, "plant.Ap" if p["Ap"] is None else "plant.Bp", "Ap and Bp go together")
    if p["Ap"] is not None and (len(p["Ap"]) != 2 or len(p["Ap"][0]) != 2):
        _fail(src, "plant.Ap", "expected a 2×2 matrix")
    if cfg["reference"]["profile"] == "steps" and not cfg["reference"]["steps"]:
        _fail(src, "reference.steps", "is required when reference.profile is 'steps'")
    n_xi = design.xi_size(cfg["controller"]["kind"])
    b = cfg["crypto"]["xi_bounds"]
    if b is not None and len(b) != n_xi:
        _fail(src, "crypto.xi_bounds", f"expected {n_xi} bounds for controller.kind {cfg['controller']['kind']}, got {len(b)}")
    a = cfg.get("attack")
    if a is not None:
        if a["component"] is None:
            _fail(src, "attack.component", "is required ([i, j, θ])")
        if a["t1_s"] <= a["t0_s"]:
            _fail(src, "attack.t1_s", "must be later than attack.t0_s")


def load(path, scenario: bool = False) -> dict:
    """Read and validate a YAML config file.  A file with only an ``attack:`` section is an
    attack scenario, an overlay for `--attack`: refused unless ``scenario`` (so that `run` or
    `analyze` on it says what it is instead of running the defaults)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not scenario and isinstance(data, dict) and set(data) == {"attack"}:
        raise ConfigError(f"{path}: is an attack scenario (an `attack:` section only): give it to --attack, "
                          "with --config naming a run config such as config/sim-dob-pid.yaml")
    cfg = validate(data, str(path), path.parent.resolve())  # absolute: a config written elsewhere still points here
    cfg["_source"] = str(path)
    return cfg


def xi_bounds(cfg: dict) -> list[float]:
    """Bounds on |ξ_j|: crypto.xi_bounds, or the design's defaults (`design.DEFAULT_XI_BOUNDS`)."""
    return cfg["crypto"]["xi_bounds"] or design.default_xi_bounds(cfg["controller"]["kind"])


def controller_design(cfg: dict):
    """The ControllerDesign of a validated config (one code path: design.build)."""
    c = cfg["controller"]
    return design.build(c["kind"], c["Ts"], cfg["plant"], c["gains"], c["observer"])


def describe() -> str:
    """Markdown table of every key: path, type, unit, default, meaning."""
    rows = ["| key | type | unit | default | meaning |", "| --- | --- | --- | --- | --- |"]

    def walk(section: Section, prefix: str):
        for name, spec in section.keys.items():
            path = f"{prefix}.{name}" if prefix else name
            if isinstance(spec, Section):
                if spec.open:
                    rows.append(f"| `{path}` | mapping | | | {spec.doc} |")
                walk(spec, path)
            else:
                default = "required" if spec.default is _REQUIRED else ("—" if spec.default is None else f"`{spec.default}`")
                rows.append(f"| `{path}` | {spec.type} | {spec.unit} | {default} | {spec.doc} |")

    walk(SCHEMA, "")
    return "\n".join(rows)
