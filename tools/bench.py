"""`khe-stage bench`: the computation time of one control period, as in the paper's Fig. "Computation time".

For the paper's 6×7 Φ, one trial times, for each implementation:

    enc_ms    Enc of the 7 ξ components, both θ (14 Enc)
    eval_ms   Eval of all 42 products Φ_ij ξ_j, both θ (84 Eval, including input verification)
    dec_ms    Dec+ of all 42 products (84 Dec, then the sums)
    total_ms  enc + eval + dec
    offline_ms (optimized only) the randomizers and Φ-side products prepared for the next period:
              work moved out of the critical path, which must still fit in the period.

Implementations, measured side by side in the same process and the same trial loop:

    textbook        khe_textbook on plain Python ints: the oracle, exactly the paper's algorithms
    textbook_gmpy2  the same code on gmpy2.mpz numbers: isolates the arithmetic library's share
    optimized       khe_fast through PlantCrypto / ControllerEngine: what the loop runs
    optimized_no_alpha  the same, with a decryption key lacking α (a key file from before α was
                    kept): Dec by the paper's six exponentiations, so dec_ms of the two shows
                    what α saves

Ratios are of medians within one run (the machine is shared; compare ratios, not absolutes).
"""
from __future__ import annotations

import dataclasses
import json
import statistics
import sys
import time

from gmpy2 import mpz

from khe_stage.daemon.encrypted import engines
from khe_stage.daemon.encrypted import matrix as ep
from khe_stage.daemon.khe import textbook as khe_textbook
from khe_stage.daemon.control.design import PAPER_PHI
from khe_stage.daemon.errors import UserError
from khe_stage.daemon.khe.types import DecryptionKey, PublicKey

GAMMA_PHI, GAMMA_XI = 10**15, 10**16
PHASES = ("enc_ms", "eval_ms", "dec_ms", "total_ms")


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
    enc_xi = [tuple(khe_textbook.enc(pk, m) for m in pair) for pair in ep.encode_vector(xi, gamma_xi, p)]
    t1 = time.perf_counter()
    psi = ep.eval_product_textbook(pk, skh, enc_phi, enc_xi)
    t2 = time.perf_counter()
    res = ep.dec_plus_textbook(pk, skd, psi, gamma_psi)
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
    engine.refill()
    t4 = time.perf_counter()
    return {"enc_ms": t1 - t0, "eval_ms": t2 - t1, "dec_ms": t3 - t2, "offline_ms": t4 - t3}, res


def _stats(samples: list[float]) -> dict:
    ms = [1e3 * s for s in samples]
    return {"median": statistics.median(ms), "min": min(ms), "max": max(ms)}


def gains_for(q: int) -> tuple[int, int]:
    """The paper's γΦ = 10^15, γξ = 10^16 where they cannot overflow (|ξ| ≤ 1); for shorter keys
    the largest equal powers of ten that fit (timing barely depends on the gains)."""
    try:
        ep.check_overflow(q, PAPER_PHI, GAMMA_PHI, GAMMA_XI, [1.0] * 7)
        return GAMMA_PHI, GAMMA_XI
    except ep.OverflowRisk:
        pass
    for k in range(15, 0, -1):
        try:
            ep.check_overflow(q, PAPER_PHI, 10**k, 10**k, [1.0] * 7)
            return 10**k, 10**k
        except ep.OverflowRisk:
            continue
    raise ep.OverflowRisk(f"no quantization gain fits a {q.bit_length() + 1}-bit key")


def bench_bits(bits: int, trials: int, progress=None) -> dict:
    """One key length: every implementation, `trials` trials each, interleaved."""
    pk, skd, skh = khe_textbook.gen(bits)
    gamma_phi, gamma_xi = gains_for(pk.q)
    enc_phi = ep.encrypt_matrix(pk, PAPER_PHI, gamma_phi)
    pkm, skdm, skhm = _as_mpz(pk, skd)
    enc_phi_m = [[tuple(type(c)(*(mpz(v) for v in c[:4]), c[4]) for c in pair) for pair in row] for row in enc_phi.cts]
    plant = engines.PlantCrypto(pk, skd, gamma_phi, gamma_xi, 7)
    plant_no_alpha = engines.PlantCrypto(pk, dataclasses.replace(skd, alpha=None), gamma_phi, gamma_xi, 7)
    engine = engines.ControllerEngine(pk, skh, enc_phi)
    for p in (plant, plant_no_alpha, engine):
        p.refill()
    gamma_psi = gamma_phi * gamma_xi
    names = ("textbook", "textbook_gmpy2", "optimized", "optimized_no_alpha")
    samples = {name: {k: [] for k in PHASES + ("offline_ms",)} for name in names}
    for k in range(trials):
        xi = _xi_for_trial(k)
        runs = {
            "textbook": _textbook_trial(pk, skd, skh, enc_phi.cts, xi, gamma_xi, gamma_psi),
            "textbook_gmpy2": _textbook_trial(pkm, skdm, skhm, enc_phi_m, xi, gamma_xi, gamma_psi),
            "optimized": _optimized_trial(plant, engine, xi),
            "optimized_no_alpha": _optimized_trial(plant_no_alpha, engine, xi),
        }
        ref = runs["textbook"][1].values
        for name, (t, res) in runs.items():
            if res.values != ref or res.bottoms:  # a benchmark of a wrong answer is worthless
                raise AssertionError(f"{name} disagrees with the textbook oracle at {bits} bits")
            t["total_ms"] = t["enc_ms"] + t["eval_ms"] + t["dec_ms"]
            for key, v in t.items():
                samples[name][key].append(v)
        if progress and (k + 1) % max(1, trials // 10) == 0:
            progress(f"  {bits} bits: {k + 1}/{trials} trials")
    out = {"bits": bits, "trials": trials, "gamma_phi": gamma_phi, "gamma_xi": gamma_xi}
    for name, s in samples.items():
        out[name] = {key: _stats(v) for key, v in s.items() if v}
    t, o = out["textbook"]["total_ms"]["median"], out["optimized"]["total_ms"]["median"]
    out["speedup_total_vs_textbook"] = t / o
    out["speedup_total_vs_textbook_gmpy2"] = out["textbook_gmpy2"]["total_ms"]["median"] / o
    out["speedup_dec_alpha"] = out["optimized_no_alpha"]["dec_ms"]["median"] / out["optimized"]["dec_ms"]["median"]
    return out


def parse_bits(spec: str) -> list[int]:
    """'120' or 'start:stop:step' (stop inclusive, as the paper's 40…200 by 20)."""
    if ":" in spec:
        a, b, c = (int(x) for x in spec.split(":"))
        if c <= 0 or b < a:
            raise ValueError(f"bad key-length range {spec!r}")
        return list(range(a, b + 1, c))
    return [int(spec)]


def plot(results: list[dict], path: str) -> None:
    try:
        import matplotlib
    except ImportError:
        raise UserError("--plot needs matplotlib: pip install 'khe-stage[plot]'") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(9, 7))
    titles = {"enc_ms": "(a) Enc", "eval_ms": "(b) Eval", "dec_ms": "(c) Dec+", "total_ms": "(d) Total time"}
    bits = [r["bits"] for r in results]
    for ax, key in zip(axes.flat, PHASES):
        for name, colour in (("textbook", "tab:blue"), ("textbook_gmpy2", "tab:green"), ("optimized", "tab:red")):
            med = [r[name][key]["median"] for r in results]
            lo = [r[name][key]["median"] - r[name][key]["min"] for r in results]
            hi = [r[name][key]["max"] - r[name][key]["median"] for r in results]
            ax.errorbar(bits, med, yerr=[lo, hi], fmt="o-", color=colour, label=name, capsize=3, ms=4)
        if key == "total_ms":
            ax.axhline(10.0, color="k", ls="--", lw=1, label="T_s = 10 ms")
        ax.set_title(titles[key])
        ax.set_xlabel("key length ℓ (bits of p)")
        ax.set_ylabel("time (ms)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes.flat[-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def add_arguments(p) -> None:
    p.add_argument("--bits", default="120", help="a key length or a range start:stop:step (e.g. 40:200:20)")
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--json", action="store_true", help="print one JSON object (a list for a range)")
    p.add_argument("--plot", help="draw the four panels to this PNG file (needs matplotlib)")


def main(args) -> int:
    bit_list = parse_bits(args.bits)
    progress = (lambda msg: print(msg, file=sys.stderr, flush=True)) if len(bit_list) > 1 or args.trials >= 200 else None
    results = []
    for bits in bit_list:
        if progress:
            progress(f"key length {bits} bits ({len(results) + 1}/{len(bit_list)})")
        results.append(bench_bits(bits, args.trials, progress))
    if args.plot:
        plot(results, args.plot)
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results, indent=1))
    else:
        for r in results:
            print(
                f"{r['bits']:4d} bits  total median: textbook {r['textbook']['total_ms']['median']:.2f} ms, "
                f"textbook_gmpy2 {r['textbook_gmpy2']['total_ms']['median']:.2f} ms, "
                f"optimized {r['optimized']['total_ms']['median']:.2f} ms "
                f"(+{r['optimized']['offline_ms']['median']:.2f} ms offline); "
                f"speed-up {r['speedup_total_vs_textbook']:.1f}x / {r['speedup_total_vs_textbook_gmpy2']:.1f}x; "
                f"Dec+ {r['optimized']['dec_ms']['median']:.2f} ms with α vs {r['optimized_no_alpha']['dec_ms']['median']:.2f} ms "
                f"without ({r['speedup_dec_alpha']:.2f}x)"
            )
    return 0
