"""`khe-stage bench`: the computation time of one control period, as in the paper's Fig. "Computation time".

For the paper's 6×7 Φ, one trial times, for each implementation:

    enc_ms    Enc of the 7 ξ components, both θ (14 Enc)
    eval_ms   Eval of all 42 products Φ_ij ξ_j, both θ (84 Eval, including input verification)
    dec_ms    Dec+ of all 42 products (84 Dec, then the sums)
    total_ms  enc + eval + dec
    offline_ms (optimised only) the randomizers and Φ-side products prepared for the next period:
              work moved out of the critical path, which must still fit in the period.

Implementations, measured side by side in the same process and the same trial loop:

    textbook        khe.textbook on plain Python ints: the oracle, exactly the paper's algorithms
    textbook_gmpy2  the same code on gmpy2.mpz numbers: isolates the arithmetic library's share
    optimized       PlantCrypto / ControllerEngine with the kernel in use (`kernel`): what the loop runs
    optimized_gmpy2 the same engines on the pure gmpy2 path (khe.fast), the compiled kernel's fall-back
    optimized_no_alpha  the pure path with a decryption key lacking α (a key file from before α
                    was kept): Dec by the paper's six exponentiations

Per side, for `optimized` (and `optimized_gmpy2`): ``plant.{online_ms, offline_ms, floor_ms}``
(online = Enc + Dec+, offline = Enc's randomizers) and ``controller.{…}`` (online = verification
+ Eval, offline = Eval's randomizers and Φ-side products).  The floor is a fixed yardstick:
FLOOR_EXPS exponentiations per period × ``exp_us``, one full-length variable-base exponentiation
at this key length, batched as the optimised path batches (gmpy2.powmod_base_list over 84
bases), timed in the same trials.  Cleverness (fixed-base tables) can go below it.

**What key length this machine can run.** Per key length, each side's per-period crypto plus the
loop's overhead against the period T_s: ``fit.{plant_ms, controller_ms, fits}``, and the answer,
the largest measured length at which both sides fit ("this machine can run keys up to N bits:
plant X ms, controller Y ms of the 10 ms period").  The overhead is measured, not assumed:
``--loop-summary PATH`` reads a run's summary.json (`khe-stage run`) and takes its cycle busy time
(``cycle_ms`` p50) minus the plant's per-period crypto at the run's key length (``key_bits``; the
bench measures that length too if it is not among ``--bits``), and T_s from its ``period_s``.  That
difference is what a cycle spends beyond the plant's own crypto — the loop's Python, the framing,
the link, and the wait for the controller's share of the critical path — measured under the
machine's load and the loop's real data layout.  The same figure is added to the controller's side
(its process has its own Python around the crypto, not measured apart).  The wait for the
controller is taken at the run's length, so for longer keys the answer leaves out its growth: run
the loop at the answer's length to confirm it.  A run that zeroed more than 10 % of its cycles is
refused (a zeroed cycle lasts until its reply deadline, whatever the work, and with more the median
cycle is no longer one that did its work): the overhead comes from a length the loop keeps.
``--overhead-ms X`` takes a figure measured before instead; with neither, the overhead is 0 and
the answer is an upper bound, and says so.

Every trial's Dec+ result is compared with the textbook oracle's for the same ξ; a benchmark of a
wrong answer raises.  `optimized` runs on every trial; the reference implementations (textbook,
textbook_gmpy2, optimized_gmpy2, optimized_no_alpha) are slow and run, interleaved with it, on
``--reference-trials`` trials spread evenly (default 20), plus any trial whose ξ (7 distinct
values) has no oracle answer yet.  Ratios are of medians within one run (the machine is shared).
"""
from __future__ import annotations

import dataclasses
import json
import secrets
import statistics
import sys
import time

import gmpy2
from gmpy2 import mpz

from khe_stage.daemon.encrypted import engines
from khe_stage.daemon.encrypted import matrix
from khe_stage.daemon.khe import kernel
from khe_stage.daemon.khe import textbook
from khe_stage.daemon.control.design import PAPER_PHI
from khe_stage.daemon.errors import UserError
from khe_stage.daemon.khe.types import DecryptionKey, PublicKey

GAMMA_PHI, GAMMA_XI = 10**15, 10**16
PHASES = ("enc_ms", "eval_ms", "dec_ms", "total_ms")
PAPER_TOTAL_120_MS = 6.806  # the paper's measured total at 120 bits (its Fig. "Computation time")
M, N = len(PAPER_PHI), len(PAPER_PHI[0])
N_ENC, N_PRODUCTS = 2 * N, 2 * M * N  # 14 Enc, 84 Eval and 84 Dec per period
# The yardstick's exponentiation counts per period (each input verified once, Dec with α):
#   plant      4 per Dec (DH check, π̂, tag, π^−1) + 7 per Enc (6 randomizer powers, 1 tag power)
#   controller 5 per verified input (4 for the tag bases, 1 tag power) + 7 per Eval (6 + 1)
FLOOR_EXPS = {"plant": 4 * N_PRODUCTS + 7 * N_ENC, "controller": 5 * N_ENC + 7 * N_PRODUCTS}
FLOOR_TEXT = (f"floor = exps × exp_us, plant {FLOOR_EXPS['plant']} = {N_PRODUCTS} Dec × 4 + {N_ENC} Enc × 7, "
              f"controller {FLOOR_EXPS['controller']} = {N_ENC} verifications × 5 + {N_PRODUCTS} Eval × 7")


def _xi_for_trial(k: int) -> list[float]:
    # Plausible magnitudes for ξ = [e(t−1), w(t−1), x̂p1, x̂p2, d̂, r, y], varying per trial.
    s = 1 + (k % 7) / 7
    return [0.004 * s, -0.002 * s, 0.05 * s, -0.01 * s, 0.08 * s, 0.05, 0.046 * s]


def _as_mpz(pk, skd):
    pkm = PublicKey(*(mpz(getattr(pk, f)) for f in ("p", "g0", "g1", "s", "s_hat", "s_tilde0", "s_tilde1")))
    skdm = DecryptionKey(*(None if v is None else mpz(v) for v in vars(skd).values()))
    return pkm, skdm, skdm.homomorphic_key


def _textbook_trial(pk, skd, skh, enc_phi, xi, gamma_xi, gamma_psi):
    p = pk.p
    t0 = time.perf_counter()
    enc_xi = [tuple(textbook.enc(pk, m) for m in pair) for pair in matrix.encode_vector(xi, gamma_xi, p)]
    t1 = time.perf_counter()
    psi = matrix.eval_product_textbook(pk, skh, enc_phi, enc_xi)
    t2 = time.perf_counter()
    res = matrix.dec_plus_textbook(pk, skd, psi, gamma_psi)
    t3 = time.perf_counter()
    return {"enc_ms": t1 - t0, "eval_ms": t2 - t1, "dec_ms": t3 - t2}, res


def _optimized_trial(plant: engines.PlantCrypto, engine: engines.ControllerEngine, xi):
    t0 = time.perf_counter()
    enc_xi = plant.encrypt_xi(xi)
    t1 = time.perf_counter()
    vxi = engine.verify_xi(enc_xi)
    rows = {i: engine.evaluate_row(i, vxi) for i in range(engine.m)}
    t2 = time.perf_counter()
    res = plant.dec_plus(rows)
    t3 = time.perf_counter()
    plant.refill()
    t4 = time.perf_counter()
    engine.refill()
    t5 = time.perf_counter()
    return {"enc_ms": t1 - t0, "eval_ms": t2 - t1, "dec_ms": t3 - t2, "offline_ms": t5 - t3,
            "plant_online_ms": (t1 - t0) + (t3 - t2), "plant_offline_ms": t4 - t3,
            "controller_online_ms": t2 - t1, "controller_offline_ms": t5 - t4}, res


def _exp_trial(xs, q, p) -> float:
    """Seconds per exponentiation: len(xs) bases, one full-length exponent, batched."""
    e = mpz(secrets.randbelow(int(q) - 1) + 1)
    t0 = time.perf_counter()
    gmpy2.powmod_base_list(xs, e, p)
    return (time.perf_counter() - t0) / len(xs)


def _stats(samples: list[float]) -> dict:
    ms = [1e3 * s for s in samples]
    return {"median": statistics.median(ms), "min": min(ms), "max": max(ms)}


def gains_for(q: int) -> tuple[int, int]:
    """The paper's γΦ = 10^15, γξ = 10^16 where they cannot overflow (|ξ| ≤ 1); for shorter keys
    the largest equal powers of ten that fit (timing barely depends on the gains)."""
    try:
        matrix.check_overflow(q, PAPER_PHI, GAMMA_PHI, GAMMA_XI, [1.0] * 7)
        return GAMMA_PHI, GAMMA_XI
    except matrix.OverflowRisk:
        pass
    for k in range(15, 0, -1):
        try:
            matrix.check_overflow(q, PAPER_PHI, 10**k, 10**k, [1.0] * 7)
            return 10**k, 10**k
        except matrix.OverflowRisk:
            continue
    raise matrix.OverflowRisk(f"no quantization gain fits a {q.bit_length() + 1}-bit key")


def bench_bits(bits: int, trials: int, progress=None, reference_trials: int | None = None, arith: str = "auto") -> dict:
    """One key length, trial by trial: `optimized` (the kernel in use, its products ``arith`` as
    crypto.arith takes it) on every trial; the
    reference implementations (the textbook oracle, its gmpy2 twin, the pure and the α-less
    optimised paths) interleaved with it on ``reference_trials`` trials spread evenly (default:
    all), and wherever a trial's ξ has no oracle answer yet."""
    reference_trials = trials if reference_trials is None else max(1, min(trials, reference_trials))
    pk, skd, skh = textbook.gen(bits)
    gamma_phi, gamma_xi = gains_for(pk.q)
    enc_phi = matrix.encrypt_matrix(pk, PAPER_PHI, gamma_phi)
    pkm, skdm, skhm = _as_mpz(pk, skd)
    enc_phi_m = [[tuple(type(c)(*(mpz(v) for v in c[:4]), c[4]) for c in pair) for pair in row] for row in enc_phi.cts]
    gamma_psi = gamma_phi * gamma_xi
    sides = {
        "optimized": (engines.PlantCrypto(pk, skd, gamma_phi, gamma_xi, N, choice=kernel.Choice(arith=arith)),
                      engines.ControllerEngine(pk, skh, enc_phi, choice=kernel.Choice(arith=arith))),
        "optimized_gmpy2": (engines.PlantCrypto(pk, skd, gamma_phi, gamma_xi, N, choice=kernel.GMPY2),
                            engines.ControllerEngine(pk, skh, enc_phi, choice=kernel.GMPY2)),
        "optimized_no_alpha": (engines.PlantCrypto(pk, dataclasses.replace(skd, alpha=None), gamma_phi, gamma_xi, N, choice=kernel.GMPY2),
                               engines.ControllerEngine(pk, skh, enc_phi, choice=kernel.GMPY2)),
    }
    for plant, engine in sides.values():
        plant.refill()
        engine.refill()
    oracle: dict[int, list] = {}  # the oracle's Dec+ values for each of the 7 distinct ξ of the loop
    exp_bases = [mpz(pow(pk.g0, secrets.randbelow(pk.q - 1) + 1, pk.p)) for _ in range(N_PRODUCTS)]
    every = trials / reference_trials
    names = ("textbook", "textbook_gmpy2") + tuple(sides)
    samples = {name: {} for name in names}
    exp_s = []
    next_reference = 0.0
    for k in range(trials):
        xi = _xi_for_trial(k)
        reference = k >= next_reference or k % 7 not in oracle
        if k >= next_reference:
            next_reference += every
        runs = {"optimized": _optimized_trial(*sides["optimized"], xi)}
        if reference:
            for name in ("optimized_gmpy2", "optimized_no_alpha"):
                runs[name] = _optimized_trial(*sides[name], xi)
            runs["textbook"] = _textbook_trial(pk, skd, skh, enc_phi.cts, xi, gamma_xi, gamma_psi)
            runs["textbook_gmpy2"] = _textbook_trial(pkm, skdm, skhm, enc_phi_m, xi, gamma_xi, gamma_psi)
            oracle.setdefault(k % 7, runs["textbook"][1].values)
        exp_s.append(_exp_trial(exp_bases, pkm.q, pkm.p))
        for name, (t, res) in runs.items():
            if res.values != oracle[k % 7] or res.bottoms:  # a benchmark of a wrong answer is worthless
                raise AssertionError(f"{name} disagrees with the textbook oracle at {bits} bits")
            t["total_ms"] = t["enc_ms"] + t["eval_ms"] + t["dec_ms"]
            for key, v in t.items():
                samples[name].setdefault(key, []).append(v)
        if progress and (k + 1) % max(1, trials // 10) == 0:
            progress(f"  {bits} bits: {k + 1}/{trials} trials")
    exp_us = 1e6 * statistics.median(exp_s)
    out = {"bits": bits, "trials": trials, "reference_trials": len(samples["textbook"]["total_ms"]),
           "gamma_phi": gamma_phi, "gamma_xi": gamma_xi, "kernel": kernel.name(kernel.Choice(arith=arith)),
           "arith": sides["optimized"][0].arith,  # the Montgomery product at this length
           "exp_us": exp_us, "floor_exps": dict(FLOOR_EXPS), "floor": FLOOR_TEXT}
    for name, s in samples.items():
        out[name] = {key: _stats(v) for key, v in s.items() if not key.startswith(("plant_", "controller_"))}
        if name.startswith("optimized"):
            for side in ("plant", "controller"):
                floor_ms = FLOOR_EXPS[side] * exp_us / 1e3
                online = _stats(s[f"{side}_online_ms"])
                offline = _stats(s[f"{side}_offline_ms"])
                per_period = statistics.median(a + b for a, b in zip(s[f"{side}_online_ms"], s[f"{side}_offline_ms"])) * 1e3
                out[name][side] = {"online_ms": online, "offline_ms": offline, "floor_ms": floor_ms,
                                   "per_period_ms": per_period, "per_period_over_floor": per_period / floor_ms}
    t, o = out["textbook"]["total_ms"]["median"], out["optimized"]["total_ms"]["median"]
    out["speedup_total_vs_textbook"] = t / o
    out["speedup_total_vs_textbook_gmpy2"] = out["textbook_gmpy2"]["total_ms"]["median"] / o
    out["speedup_kernel_vs_gmpy2"] = {
        side: out["optimized_gmpy2"][side]["per_period_ms"] / out["optimized"][side]["per_period_ms"] for side in ("plant", "controller")}
    out["speedup_dec_alpha"] = out["optimized_no_alpha"]["dec_ms"]["median"] / out["optimized_gmpy2"]["dec_ms"]["median"]
    return out


def parse_bits(spec: str) -> list[int]:
    """'120' or 'start:stop:step' (stop inclusive, as the paper's 40…200 by 20)."""
    try:
        if ":" in spec:
            a, b, c = (int(x) for x in spec.split(":"))
            bits = list(range(a, b + 1, c)) if c > 0 and b >= a else []
        else:
            bits = [int(spec)]
    except ValueError:
        bits = []
    if not bits or not all(16 <= b <= 4096 for b in bits):
        raise UserError(f"--bits {spec!r}: give a key length or start:stop:step (stop inclusive, step > 0), "
                        "each between 16 and 4096 bits (e.g. 120 or 40:200:20)")
    return bits


def plot(results: list[dict], path: str) -> None:
    """Per operation: textbook, optimised (online + its offline share) and the floor, against ℓ."""
    try:
        import matplotlib
    except ImportError:
        raise UserError("--plot needs matplotlib: pip install 'khe-stage[plot]'") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    titles = {"enc_ms": "(a) Enc (14 per period)", "eval_ms": "(b) Eval (84, with verification)",
              "dec_ms": "(c) Dec+ (84 Dec, then sums)", "total_ms": "(d) Total per period"}
    bits = [r["bits"] for r in results]
    # Optimised: each operation with the offline work that belongs to it (Enc's randomizers, Eval's
    # randomizers and Φ-side products), so that the bars compare whole costs.
    offline_of = {"enc_ms": ("plant",), "eval_ms": ("controller",), "dec_ms": (), "total_ms": ("plant", "controller")}
    floor_exps = {"enc_ms": 7 * N_ENC, "eval_ms": FLOOR_EXPS["controller"], "dec_ms": 4 * N_PRODUCTS,
                  "total_ms": FLOOR_EXPS["plant"] + FLOOR_EXPS["controller"]}
    for ax, key in zip(axes.flat, PHASES):
        for name, colour in (("textbook", "tab:blue"), ("optimized", "tab:red"), ("optimized_gmpy2", "tab:orange")):
            med = [r[name][key]["median"] + sum(r[name][side]["offline_ms"]["median"] for side in offline_of[key])
                   if name != "textbook" else r[name][key]["median"] for r in results]
            lo = [m - (r[name][key]["min"] + sum(r[name][s]["offline_ms"]["min"] for s in offline_of[key] if name != "textbook"))
                  for m, r in zip(med, results)]
            hi = [(r[name][key]["max"] + sum(r[name][s]["offline_ms"]["max"] for s in offline_of[key] if name != "textbook")) - m
                  for m, r in zip(med, results)]
            label = {"textbook": "textbook (oracle)", "optimized": f"optimised ({results[0]['kernel'].split(' (')[0]})",
                     "optimized_gmpy2": "optimised, pure gmpy2"}[name]
            ax.errorbar(bits, med, yerr=[[max(0, v) for v in lo], [max(0, v) for v in hi]], fmt="o-", color=colour,
                        label=label, capsize=3, ms=4)
        ax.plot(bits, [floor_exps[key] * r["exp_us"] / 1e3 for r in results], "k:", label=f"floor ({floor_exps[key]} exps)")
        if key == "total_ms":
            ax.axhline(10.0, color="k", ls="--", lw=1, label="T_s = 10 ms")
            ax.plot([120], [PAPER_TOTAL_120_MS], "k*", ms=12, label=f"paper, 120 bits ({PAPER_TOTAL_120_MS} ms)")
        ax.set_title(titles[key])
        ax.set_xlabel("key length ℓ (bits of p)")
        ax.set_ylabel("time per period (ms)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    r0 = results[0]
    fig.suptitle(f"Markers: medians of {r0['trials']} trials (reference implementations: {r0['reference_trials']}), bars min–max. "
                 "Optimised includes its offline work\n(randomizers and Φ-side products made in idle time for the next "
                 "period). Floor: full-length exponentiations × measured exp time.", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=120)


PERIOD_S = 0.01  # T_s of the paper's loop, where no run's summary says otherwise
MAX_ZEROED_FRACTION = 0.1  # past this share of zeroed cycles (each as long as its deadline) the median one is no longer one that did its work


def loop_overhead(summary: dict, plant_per_period_ms: float) -> float:
    """The loop's overhead per period: the run's cycle busy time (p50) minus the plant's per-period
    crypto (the bench's median at the run's key length): the work of a cycle that is not the
    plant's crypto, with the wait for the controller's share of the critical path in it."""
    return summary["cycle_ms"]["p50"] - plant_per_period_ms


def fit(results: list[dict], overhead_ms: float, period_ms: float, overhead_from: str) -> dict | None:
    """Each result's ``fit`` (side's per-period crypto + the overhead, and whether it is within the
    period), and the answer: the largest length at which both sides fit, or None."""
    best = None
    for r in results:
        o = r["optimized"]
        ms = {side: o[side]["per_period_ms"] + overhead_ms for side in ("plant", "controller")}
        r["fit"] = {"overhead_ms": overhead_ms, "overhead_from": overhead_from, "period_ms": period_ms,
                    "plant_ms": ms["plant"], "controller_ms": ms["controller"],
                    "fits": {side: v <= period_ms for side, v in ms.items()}}
        if all(r["fit"]["fits"].values()) and (best is None or r["bits"] > best["bits"]):
            best = r
    return best


def fit_sentence(results: list[dict], best: dict | None) -> str:
    f = results[0]["fit"]
    how = (f"the loop's overhead {f['overhead_ms']:.2f} ms added to each side, from {f['overhead_from']}" if f["overhead_from"]
           else "no loop overhead given (--loop-summary or --overhead-ms): crypto alone, an upper bound")
    if best is None:
        shortest = min(results, key=lambda r: r["bits"])
        return (f"this machine can run none of the measured key lengths: at {shortest['bits']} bits plant "
                f"{shortest['fit']['plant_ms']:.2f} ms, controller {shortest['fit']['controller_ms']:.2f} ms "
                f"of the {f['period_ms']:g} ms period ({how})")
    return (f"this machine can run keys up to {best['bits']} bits: plant {best['fit']['plant_ms']:.2f} ms, controller "
            f"{best['fit']['controller_ms']:.2f} ms of the {f['period_ms']:g} ms period ({how}; the largest of the "
            f"measured lengths {', '.join(str(r['bits']) for r in results)})")


def _check_products(path: str, summary: dict, at: dict) -> dict:
    """``at`` (the bench at the run's key length), if it got the products the run got.  The overhead
    is the run's cycle minus the plant's crypto *as the run did it*: the lanes' crypto set against a
    MULX run's cycle would count their difference as the loop's.  Checked as soon as that length is
    measured, so that a mismatch does not cost the whole sweep first."""
    if summary.get("arith", at["arith"]) != at["arith"]:
        raise UserError(f"--loop-summary {path}: the run's products at {at['bits']} bits were {summary['arith']}, "
                        f"this bench's are {at['arith']}; give --arith as the run's crypto.arith")
    return at


def add_arguments(p) -> None:
    p.add_argument("--bits", default="120", help="a key length or a range start:stop:step (e.g. 40:200:20)")
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--reference-trials", type=int, default=20,
                   help="how many of the trials also run the reference implementations, the textbook oracle among them (default 20; at least the first 7, one per distinct ξ)")
    p.add_argument("--json", action="store_true", help="print one JSON object (a list for a range)")
    p.add_argument("--plot", help="draw the four panels to this PNG file (needs matplotlib)")
    p.add_argument("--arith", choices=kernel.ARITHS, default="auto",
                   help="the compiled kernel's products, as crypto.arith takes them (default auto; e.g. mulx to "
                        "measure without the AVX-512 lanes on a CPU that has them)")
    over = p.add_mutually_exclusive_group()
    over.add_argument("--loop-summary", metavar="PATH",
                      help="a run's summary.json: the loop's overhead is its cycle_ms p50 minus the plant's per-period crypto "
                           "at its key length, added to each side's crypto to say which key lengths fit in its period")
    over.add_argument("--overhead-ms", type=float, metavar="MS",
                      help="the loop's overhead per period in ms, measured before (instead of --loop-summary)")


def main(args) -> int:
    bit_list = parse_bits(args.bits)
    progress = (lambda msg: print(msg, file=sys.stderr, flush=True)) if len(bit_list) > 1 or args.trials >= 200 else None
    print(f"kernel: {kernel.name(kernel.Choice(arith=args.arith))}", file=sys.stderr)
    summary = None
    if args.loop_summary:
        try:
            with open(args.loop_summary) as fh:
                summary = json.load(fh)
        except (OSError, ValueError) as exc:
            raise UserError(f"--loop-summary {args.loop_summary}: {exc}") from None
        if not (isinstance(summary, dict) and isinstance(summary.get("cycle_ms"), dict)
                and isinstance(summary["cycle_ms"].get("p50"), (int, float)) and isinstance(summary.get("key_bits"), int)):
            raise UserError(f"--loop-summary {args.loop_summary}: not the summary.json of a run with cycles (cycle_ms p50 and key_bits)")
        zeroed, cycles = summary.get("zeroed_cycles") or 0, summary.get("cycles") or 0
        if zeroed > MAX_ZEROED_FRACTION * cycles:
            # a zeroed cycle ends at its reply deadline, not when its work is done: such a run's
            # cycle time is the deadline's, and measures no overhead
            raise UserError(f"--loop-summary {args.loop_summary}: the run zeroed {zeroed} of {cycles} cycles, so its cycle "
                            "time is its deadlines', not its work's; give a run at a key length the loop keeps "
                            f"(at most {100 * MAX_ZEROED_FRACTION:g} % zeroed)")
    run_bits = int(summary["key_bits"]) if summary is not None else None
    results, at = [], None
    if run_bits is not None and run_bits not in bit_list:  # the run's length, for its overhead alone; first, as below
        if progress:
            progress(f"key length {run_bits} bits (the run's, for its overhead)")
        at = _check_products(args.loop_summary, summary, bench_bits(run_bits, args.trials, progress, args.reference_trials, args.arith))
    for bits in bit_list:
        if progress:
            progress(f"key length {bits} bits ({len(results) + 1}/{len(bit_list)})")
        results.append(bench_bits(bits, args.trials, progress, args.reference_trials, args.arith))
        if bits == run_bits:
            at = _check_products(args.loop_summary, summary, results[-1])
    period_ms, overhead_ms, overhead_from = 1e3 * PERIOD_S, 0.0, ""
    if summary is not None:
        overhead_ms = loop_overhead(summary, at["optimized"]["plant"]["per_period_ms"])
        if overhead_ms < 0:
            raise UserError(f"--loop-summary {args.loop_summary}: its cycle p50 {summary['cycle_ms']['p50']:.2f} ms is below the "
                            f"plant's crypto measured now at {run_bits} bits ({at['optimized']['plant']['per_period_ms']:.2f} ms): "
                            "the machine is not as fast now as during the run; measure both in one quiet hour")
        period_ms = 1e3 * float(summary.get("period_s") or PERIOD_S)
        overhead_from = (f"the cycle p50 {summary['cycle_ms']['p50']:.2f} ms of {args.loop_summary} at {run_bits} bits minus the "
                         f"plant's crypto {at['optimized']['plant']['per_period_ms']:.2f} ms there")
    elif args.overhead_ms is not None:
        overhead_ms, overhead_from = args.overhead_ms, "--overhead-ms"
    best = fit(results, overhead_ms, period_ms, overhead_from)
    answer = fit_sentence(results, best)
    if args.plot:
        plot(results, args.plot)
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results, indent=1))
        print(answer, file=sys.stderr)
    else:
        print(FLOOR_TEXT)
        for r in results:
            o = r["optimized"]
            sides = "; ".join(
                f"{side} {o[side]['online_ms']['median']:.2f} online + {o[side]['offline_ms']['median']:.2f} offline "
                f"= {o[side]['per_period_over_floor']:.2f}× floor {o[side]['floor_ms']:.2f}" for side in ("plant", "controller"))
            print(
                f"{r['bits']:4d} bits  exp {r['exp_us']:.2f} µs; total median: textbook {r['textbook']['total_ms']['median']:.2f} ms, "
                f"optimized {o['total_ms']['median']:.2f} ms (+{o['offline_ms']['median']:.2f} ms offline), "
                f"pure gmpy2 {r['optimized_gmpy2']['total_ms']['median']:.2f} ms (+{r['optimized_gmpy2']['offline_ms']['median']:.2f}); "
                f"{sides} ms; kernel vs pure per period: plant {r['speedup_kernel_vs_gmpy2']['plant']:.2f}x, "
                f"controller {r['speedup_kernel_vs_gmpy2']['controller']:.2f}x"
            )
        print(answer)
    return 0
