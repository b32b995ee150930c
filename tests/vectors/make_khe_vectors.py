"""Writes khe_v1.json: frozen test vectors of the scheme's encoding (run once; never on CI).

    python tests/vectors/make_khe_vectors.py > tests/vectors/khe_v1.json

A throwaway 120-bit key set (a test fixture, not a secret of any deployment), a few plaintexts
Ecd(x) with fixed ω, and the exact bytes of Enc, of Γ's and f's inputs, of Eval with a fixed ω
and of Dec, as the textbook oracle computes them.  `test_vectors.py` checks both the oracle and
the optimised path against the file, so a change of encoding cannot pass unnoticed.
"""
import json
import sys
from fractions import Fraction

from khe_stage.daemon.encrypted import encoder
from khe_stage.daemon.khe import textbook
from khe_stage.daemon.khe.types import F_DOMAIN, GAMMA_DOMAIN, gamma_hash


def hx(v, width):
    return int(v).to_bytes(width, "big").hex()


def ct(c, w):
    return {"x0": hx(c.x0, w), "x1": hx(c.x1, w), "eps": hx(c.eps, w), "pi_hat": hx(c.pi_hat, w), "eta": bytes(c.eta).hex()}


def main():
    pk, skd, skh = textbook.gen(120)
    w = pk.width
    q = pk.q
    gx = Fraction(10) ** 16
    values = [0.0123, -0.5, 3.25e-3]
    cases = []
    for n, x in enumerate(values):
        m1, m2 = encoder.ecd(x, gx, pk.p)
        for theta, m in ((1, m1), (2, m2)):
            omega = (0x1234567 * (n + 1) * theta + 99) % q
            c = textbook.enc(pk, m, omega)
            delta = gamma_hash(pk, c.x0, c.x1, c.eps, c.pi_hat)
            z = pow(pk.s_tilde0 * pow(pk.s_tilde1, delta, pk.p) % pk.p, omega, pk.p)
            cases.append({"x": x, "theta": theta, "m": hx(m, w), "omega": hx(omega, w), "enc": ct(c, w),
                          "gamma_input": (GAMMA_DOMAIN + b"".join(int(v).to_bytes(w, "big") for v in c[:4])).hex(),
                          "delta": hx(delta, w), "f_input": (F_DOMAIN + int(z).to_bytes(w, "big")).hex()})
    evals = []
    for a, b in ((0, 2), (1, 3), (4, 5)):
        omega = (0xABCDEF * (a + 7) + b) % q
        c1, c2 = (textbook.enc(pk, int(cases[i]["m"], 16), int(cases[i]["omega"], 16)) for i in (a, b))
        e = textbook.eval_(pk, skh, c1, c2, omega)
        evals.append({"left": a, "right": b, "omega": hx(omega, w), "eval": ct(e, w), "dec": hx(textbook.dec(pk, skd, e), w)})
    keys = {"p": hx(pk.p, w), "g0": hx(pk.g0, w), "g1": hx(pk.g1, w), "s": hx(pk.s, w), "s_hat": hx(pk.s_hat, w),
            "s_tilde0": hx(pk.s_tilde0, w), "s_tilde1": hx(pk.s_tilde1, w), "fingerprint": pk.fingerprint(),
            "skd": {k: hx(getattr(skd, k), w) for k in ("k0", "k1", "k_hat0", "k_hat1", "k_tilde00", "k_tilde01", "k_tilde10", "k_tilde11", "alpha")}}
    json.dump({"format": "khe-stage/test-vectors/v1", "note": "throwaway test key set; never used for anything else",
               "gamma_xi": str(gx), "keys": keys, "enc": cases, "eval": evals}, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
