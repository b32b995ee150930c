"""EXPERIMENT ONLY: Eval and Dec with their integrity checks switched off.

The paper shows what falsification does when detection is ignored (case 2 destabilizes the
stage, case 1 degrades tracking).  Reproducing that needs the products the checks refuse, so
this module computes them: `eval_unchecked` is Eval without the input-tag checks, `dec_unchecked`
is m = ε / π without the π̂ and η checks.  Nothing here is reachable unless a config sets
``experiment.ignore_detection: true``, and the loop logs every cycle that used it.
"""
from __future__ import annotations

import secrets

import gmpy2
from gmpy2 import mpz

from khe_stage.daemon.encrypted import encoder
from khe_stage.daemon.khe.fast import FastKHE
from khe_stage.daemon.khe.types import BOTTOM, Ciphertext


def eval_unchecked(khe: FastKHE, c1, c2) -> Ciphertext:
    """The product ciphertext with a fresh, valid tag, whatever the inputs' tags say."""
    p, q = khe.p, khe.q
    g0, g1, s, s_hat = khe._bases[:4]
    w = mpz(secrets.randbelow(int(q)))
    x0 = mpz(c1[0]) * c2[0] * gmpy2.powmod(g0, w, p) % p
    x1 = mpz(c1[1]) * c2[1] * gmpy2.powmod(g1, w, p) % p
    eps = mpz(c1[2]) * c2[2] * gmpy2.powmod(s, w, p) % p
    pi_hat = mpz(c1[3]) * c2[3] * gmpy2.powmod(s_hat, w, p) % p
    kt00, kt01, kt10, kt11 = khe._kt
    delta = khe._gamma(x0, x1, eps, pi_hat)
    z = gmpy2.powmod(x0, (kt00 + delta * kt10) % q, p) * gmpy2.powmod(x1, (kt01 + delta * kt11) % q, p) % p
    return Ciphertext(x0, x1, eps, pi_hat, khe._f(z))


def dec_unchecked(khe: FastKHE, c) -> mpz:
    """ε / π with no integrity check (x0, x1 need only be units mod p)."""
    p = khe.p
    pi = gmpy2.powmod(mpz(c[0]), khe.q - khe._k_inv[0], p) * gmpy2.powmod(mpz(c[1]), khe.q - khe._k_inv[1], p) % p
    return mpz(c[2]) * gmpy2.invert(pi, p) % p


def dec_plus_unchecked(crypto, rows: dict, forced: dict) -> dict:
    """Σ_j (ζ/3)_L z for each row (the exact accumulator of Dec+), decrypting falsified
    ciphertexts as if they were genuine; ``forced`` holds what the controller computed anyway."""
    out = {}
    for i, pairs in rows.items():
        acc = 0
        for j, pair in enumerate(pairs):
            ms = []
            for t, c in enumerate(pair):
                if c is BOTTOM:
                    c = forced.get((i, j, t))
                    if c is None:
                        raise ValueError(f"component ({i + 1}, {j + 1}, {t + 1}) was not computed")
                ms.append(int(dec_unchecked(crypto.khe, c)))
            try:
                acc += encoder.signed_magnitude(ms[0], ms[1], crypto.pk.p)
            except encoder.DecodeError:
                acc += 0  # a sign that decodes to nothing contributes nothing
        out[i] = acc
    return out


def compute_anyway(engine, out: dict, cols, enc_xi) -> dict:
    """Controller hook (`ControllerServer.compute_anyway`): the products Eval refused in ``out``,
    computed without checks, as {(row, position in the column list, θ): ciphertext}."""
    forced = {}
    for i, pairs in out.items():
        for q, pair in enumerate(pairs):
            for t, c in enumerate(pair):
                if c is BOTTOM:
                    forced[(i, q, t)] = eval_unchecked(engine.khe, engine.phi[i][cols[q]][t], enc_xi[q][t])
    return forced


class IgnoreDetection:
    """Plant hook (`PlantLoop(detection=…)`): ⊥ is recorded but not acted on, and a row with a
    falsified product is summed from what the falsified ciphertexts decrypt to.  The ξ and ǔ
    bounds stay active: they are the simulated emergency stop of the paper's case 2."""

    ignores = True

    def latches_on(self, fault) -> bool:
        """Only the bounds stop latches (the paper's stage stayed stopped after its E-stop); a
        late reply must not end the experiment before the attack shows its effect."""
        from khe_stage.daemon.plant.record import FaultKind

        return fault.kind is FaultKind.BOUNDS

    def row_sum(self, crypto, ex, i: int):
        if i not in ex.rows:
            return None
        if ex.acc.get(i) is not None:
            return ex.acc[i]
        forced = {key: c for key, c in ex.forced.items() if key[0] == i}
        return dec_plus_unchecked(crypto, {i: ex.rows[i]}, forced)[i]
