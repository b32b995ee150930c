"""The optimised KHE path: the same scheme as `khe.textbook`, arranged for a 10 ms loop.

Every function here gives the same plaintexts as the oracle and produces ciphertexts whose tags
the oracle's Dec and Eval accept (`tests/test_khe_fast.py`).  What changes is where work happens:

1. **Randomizers ahead of time.**  Enc and Eval only use ω through g0^ω, g1^ω, s^ω, ŝ^ω, s̃0^ω,
   s̃1^ω.  `randomizers(n)` computes them in idle time; the online step is a few multiplications.
   Enc's tag base (s̃0 s̃1^δ)^ω becomes s̃0^ω · (s̃1^ω)^δ: one exponentiation, since δ depends on
   the ciphertext and cannot be precomputed.
2. **Tag bases.**  For a ciphertext c verified with sk_h, T0(c) = x0^k̃00 x1^k̃01 and
   T1(c) = x0^k̃10 x1^k̃11, and its tag is f(T0 · T1^δ).  Eval's output has x0 = x10 x20 g0^ω,
   x1 = x11 x21 g1^ω, so its bases are T0 = T0(c1) T0(c2) s̃0^ω and T1 = T1(c1) T1(c2) s̃1^ω:
   the output tag costs one exponentiation (T1^δ) instead of two full ones.
3. **Verify once.**  An input is verified once (`verify`) and the result (`Verified`, holding the
   tag bases) is reused for every product it enters: Enc(ξ̄_j) enters six products a period,
   Enc(Φ̄_ij) enters one product every period.
4. **Left operand folded into the randomizer** (`prepare`): for a fixed, verified left operand
   (an Enc(Φ̄) component), x10·g0^ω, ε1·s^ω, ... are formed offline, leaving two multiplications
   per component online.
5. **Batched exponentiations** with gmpy2 (`powmod_base_list`) where one exponent serves many
   bases (Dec's k0, k1, k̂0, k̂1; the tag-base exponents), and π^(−1) computed directly as
   x0^(q−k0) x1^(q−k1) (elements of G have order q), saving the modular inversion.

6. **Dec with α = log_g0 g1** (kept in sk_d by Gen, see `DecryptionKey`): for a DH pair
   x1 = x0^α, π̂' = x0^κ̂, η' = f(x0^(τ0 + δτ1)) and π^(−1) = x0^(q−κ) with the exponents folded
   once (κ = k0 + αk1, ...): four exponentiations per ciphertext instead of six, exactly the same
   values.  A non-DH pair falls back to the paper's formulas.

Membership in G is checked with gmpy2.legendre (same answer as Euler's criterion, far cheaper),
on the integer values of fields that passed `validate.ciphertext` (the compiled kernel's rule too:
no float, bool or str is ever taken for an integer).

Timing: Dec of a DH pair computes all its exponentiations and both checks, whichever check fails,
so a wrong π̂ and a wrong η take the same time as an acceptance.  What remains, a non-DH pair
against a DH pair, is measured in docs/scheme.md ("Cost and timing side channels").
"""
from __future__ import annotations

import hmac
import secrets
from typing import NamedTuple, Sequence

import gmpy2
from gmpy2 import mpz

from khe_stage.daemon.khe import validate
from khe_stage.daemon.khe.types import BOTTOM, F_DOMAIN, GAMMA_DOMAIN, Ciphertext, DecryptionKey, HomomorphicKey, PublicKey

_sha256 = __import__("hashlib").sha256


class Randomizer(NamedTuple):
    """(g0^ω, g1^ω, s^ω, ŝ^ω, s̃0^ω, s̃1^ω) for one fresh ω; used once, never reused.

    ``omega`` is kept by the compiled kernel (khe.kernel), whose Enc computes (s̃1^ω)^δ as
    s̃1^(ωδ mod q) from a fixed-base table; it stays in the process that drew it."""

    r0: mpz
    r1: mpz
    rs: mpz
    rs_hat: mpz
    rt0: mpz
    rt1: mpz
    omega: int | None = None


class Verified(NamedTuple):
    """A ciphertext whose η has been checked with sk_h, with its tag bases T0, T1."""

    c: Ciphertext
    t0: mpz
    t1: mpz


class Prepared(NamedTuple):
    """A verified left operand combined with a randomizer: the offline half of one Eval."""

    source: Ciphertext  # the exact ciphertext this was prepared from (to detect later tampering)
    x0: mpz
    x1: mpz
    eps: mpz
    pi_hat: mpz
    t0: mpz
    t1: mpz


class FastKHE:
    """Enc / Eval / Dec of one key set.  Give ``skh`` for Eval, ``skd`` for Dec (it implies skh)."""

    batch_width = 1  # ciphertexts a batched call computes at once (the IFMA lanes: 8)
    arith = "gmpy2"  # the products this key set gets (KernelKHE: "ifma", "mulx" or "mpn"); in a run's summary

    def __init__(self, pk: PublicKey, skh: HomomorphicKey | None = None, skd: DecryptionKey | None = None):
        self.pk = pk
        self.p = mpz(pk.p)
        self.q = mpz(pk.q)
        self.width = pk.width
        self._bases = [mpz(v) for v in (pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1)]
        self._alpha = None
        if skd is not None:
            skh = skd.homomorphic_key
            q = self.q
            self._k_hat = (mpz(skd.k_hat0), mpz(skd.k_hat1))
            # π^(−1) = x0^(−k0) x1^(−k1) = x0^(q−k0) x1^(q−k1) in a group of order q.
            self._k_inv = ((q - skd.k0) % q, (q - skd.k1) % q)
            if skd.alpha is not None:
                if gmpy2.powmod(self._bases[0], skd.alpha, self.p) != self._bases[1]:
                    raise ValueError("the decryption key's alpha does not belong to this public key")
                # For a DH pair (x1 = x0^α): x0^a x1^b = x0^(a + αb).  Exponents of Dec, folded:
                a = mpz(skd.alpha)
                self._alpha = a
                self._kappa_hat = (skd.k_hat0 + a * skd.k_hat1) % q  # π̂' = x0^κ̂
                self._kappa_inv = (q - (skd.k0 + a * skd.k1) % q) % q  # π^(−1) = x0^(q − κ)
                # η' = f(x0^(τ0 + δ τ1)), τ0 = k̃00 + α k̃01, τ1 = k̃10 + α k̃11
                self._tau = ((skd.k_tilde00 + a * skd.k_tilde01) % q, (skd.k_tilde10 + a * skd.k_tilde11) % q)
        self._has_skd = skd is not None
        if skh is not None:
            self._kt = tuple(mpz(v) for v in (skh.k_tilde00, skh.k_tilde01, skh.k_tilde10, skh.k_tilde11))
        self._has_skh = skh is not None

    def __repr__(self) -> str:
        return f"FastKHE(bits={self.pk.bits}, eval={self._has_skh}, dec={self._has_skd})"

    # ---- hashing, byte-for-byte the same as khe_types.gamma_hash / f_hash -------------------
    def _gamma(self, x0, x1, eps, pi_hat) -> mpz:
        w8 = 8 * self.width
        packed = ((((x0 << w8) | x1) << w8 | eps) << w8) | pi_hat
        digest = _sha256(GAMMA_DOMAIN + packed.to_bytes(4 * self.width, "big")).digest()
        return mpz.from_bytes(digest, "big") % self.q

    def _f(self, z) -> bytes:
        return _sha256(F_DOMAIN + z.to_bytes(self.width, "big")).digest()

    # ---- shape checks ------------------------------------------------------------------------
    def parse(self, c):
        """c as (x0, x1, ε, π̂, η) with four mpz in G and 32 bytes, or None: the shape by
        `validate.ciphertext` (as the kernel's), then 1 ≤ x < p and Legendre symbol 1 for each."""
        v = validate.ciphertext(c)
        if v is None:
            return None
        x0, x1, eps, pi_hat, eta = v
        p = self.p
        legendre = gmpy2.legendre
        if (1 <= x0 < p and 1 <= x1 < p and 1 <= eps < p and 1 <= pi_hat < p
                and legendre(x0, p) == 1 and legendre(x1, p) == 1 and legendre(eps, p) == 1 and legendre(pi_hat, p) == 1):
            return mpz(x0), mpz(x1), mpz(eps), mpz(pi_hat), eta
        return None

    def well_formed(self, c) -> bool:
        """Four elements of G (1 ≤ x < p, Legendre symbol 1) and a 32-byte η (`parse`)."""
        return self.parse(c) is not None

    def _well_formed_subset(self, cts: Sequence):
        """(all-⊥ result list, indices of the well-formed ciphertexts, their parsed fields)."""
        parsed = [self.parse(c) for c in cts]
        idx = [i for i, v in enumerate(parsed) if v is not None]
        return [BOTTOM] * len(cts), idx, [parsed[i] for i in idx]

    # ---- randomizers (offline) ------------------------------------------------------------
    def randomizers(self, n: int) -> list[Randomizer]:
        """n fresh randomizers; 6 exponentiations each (one batched call per base), for idle time."""
        if n <= 0:
            return []
        q, p = int(self.q), self.p
        ws = [mpz(secrets.randbelow(q)) for _ in range(n)]
        per_base = [gmpy2.powmod_exp_list(b, ws, p) for b in self._bases]
        return [Randomizer(*vals) for vals in zip(*per_base)]

    def randomizer_from_omega(self, omega: int) -> Randomizer:
        """The randomizer of a given ω (for equality tests against the oracle only)."""
        return Randomizer(*[gmpy2.powmod(b, mpz(omega), self.p) for b in self._bases])

    # ---- Enc ---------------------------------------------------------------------------------
    def enc(self, m, rnd: Randomizer) -> Ciphertext:
        """Enc with a precomputed randomizer: one exponentiation online.  m must lie in G."""
        p = self.p
        eps = mpz(m) * rnd.rs % p
        delta = self._gamma(rnd.r0, rnd.r1, eps, rnd.rs_hat)
        eta = self._f(rnd.rt0 * gmpy2.powmod(rnd.rt1, delta, p) % p)
        return Ciphertext(rnd.r0, rnd.r1, eps, rnd.rs_hat, eta)

    # ---- verification with sk_h --------------------------------------------------------------
    def verify_many(self, cts: Sequence) -> list:
        """For each ciphertext, a `Verified` (tag correct) or ⊥ (malformed or tag wrong)."""
        if not self._has_skh:
            raise PermissionError("this key holder has no homomorphic-operation key")
        p = self.p
        kt00, kt01, kt10, kt11 = self._kt
        out, idx, parsed = self._well_formed_subset(cts)
        if not idx:
            return out
        x0s, x1s = [v[0] for v in parsed], [v[1] for v in parsed]
        a00 = gmpy2.powmod_base_list(x0s, kt00, p)
        a01 = gmpy2.powmod_base_list(x1s, kt01, p)
        a10 = gmpy2.powmod_base_list(x0s, kt10, p)
        a11 = gmpy2.powmod_base_list(x1s, kt11, p)
        for k, i in enumerate(idx):
            x0, x1, eps, pi_hat, eta = parsed[k]
            t0 = a00[k] * a01[k] % p
            t1 = a10[k] * a11[k] % p
            delta = self._gamma(x0, x1, eps, pi_hat)
            if hmac.compare_digest(eta, self._f(t0 * gmpy2.powmod(t1, delta, p) % p)):
                out[i] = Verified(Ciphertext(x0, x1, eps, pi_hat, eta), t0, t1)
        return out

    def verify(self, c):
        return self.verify_many([c])[0]

    # ---- Eval --------------------------------------------------------------------------------
    def prepare(self, left: Verified, rnd: Randomizer) -> Prepared:
        """Offline half of Eval(left, ·): fold the left operand into a randomizer."""
        p = self.p
        c = left.c
        return Prepared(
            c,
            c.x0 * rnd.r0 % p,
            c.x1 * rnd.r1 % p,
            c.eps * rnd.rs % p,
            c.pi_hat * rnd.rs_hat % p,
            left.t0 * rnd.rt0 % p,
            left.t1 * rnd.rt1 % p,
        )

    def prepare_many(self, lefts: Sequence[Verified], omegas: Sequence[int] | None = None) -> list[Prepared]:
        """`prepare` for each left operand with a fresh randomizer of its own (or of the given ω,
        for equality tests).  The compiled kernel does the powers and products in one call."""
        rnds = self.randomizers(len(lefts)) if omegas is None else [self.randomizer_from_omega(w) for w in omegas]
        return [self.prepare(v, r) for v, r in zip(lefts, rnds)]

    def eval_prepared(self, prep: Prepared, right: Verified) -> Ciphertext:
        """Online half of Eval: the product ciphertext with a fresh tag (one exponentiation)."""
        p = self.p
        c = right.c
        x0 = prep.x0 * c.x0 % p
        x1 = prep.x1 * c.x1 % p
        eps = prep.eps * c.eps % p
        pi_hat = prep.pi_hat * c.pi_hat % p
        delta = self._gamma(x0, x1, eps, pi_hat)
        t1 = prep.t1 * right.t1 % p
        eta = self._f(prep.t0 * right.t0 % p * gmpy2.powmod(t1, delta, p) % p)
        return Ciphertext(x0, x1, eps, pi_hat, eta)

    def eval_prepared_many(self, jobs: Sequence[tuple[Prepared, Verified]]) -> list[Ciphertext]:
        """`eval_prepared` for each (prepared, right) pair, in order (the compiled kernel runs
        them as one batch)."""
        return [self.eval_prepared(prep, right) for prep, right in jobs]

    def eval_(self, left: Verified, right: Verified, rnd: Randomizer) -> Ciphertext:
        """Eval of two verified inputs (verification is `verify`; a failed one is ⊥ there)."""
        return self.eval_prepared(self.prepare(left, rnd), right)

    # ---- Dec ---------------------------------------------------------------------------------
    def dec_many(self, cts: Sequence) -> list:
        """Dec of each ciphertext: the plaintext (an mpz in G) or ⊥, in input order.

        With α in sk_d, a ciphertext whose (x0, x1) is a DH pair (x1 = x0^α, one batched
        exponentiation to find out) is decrypted with four exponentiations instead of six, each
        x0^a x1^b being x0^(a + αb) exactly.  Any other well-formed ciphertext (never produced by
        Enc or Eval, but an attacker may send one) goes through the general six-exponentiation
        path, so the result equals the oracle's on every input.
        """
        if not self._has_skd:
            raise PermissionError("this key holder has no decryption key")
        if self._alpha is None:
            out, idx, parsed = self._well_formed_subset(cts)
            if idx:
                self._dec_general(out, idx, parsed)
            return out
        # Shape (`validate.ciphertext`), ranges, and membership of x0 and ε only: a DH pair's
        # x1 = x0^α and an accepted π̂ = x0^κ̂ are in G because x0 is.  Anything else goes to the
        # general path, which checks the full shape as the oracle does.
        out = [BOTTOM] * len(cts)
        idx, parsed = [], []
        p, q = self.p, self.q
        legendre = gmpy2.legendre
        for i, c in enumerate(cts):
            v = validate.ciphertext(c)
            if v is None:
                continue
            x0, x1, eps, pi_hat, eta = v
            if (1 <= x0 < p and 1 <= x1 < p and 1 <= eps < p and 1 <= pi_hat < p
                    and legendre(x0, p) == 1 and legendre(eps, p) == 1):
                idx.append(i)
                parsed.append((mpz(x0), mpz(x1), mpz(eps), mpz(pi_hat), eta))
        if not idx:
            return out
        tau0, tau1 = self._tau
        x0s = [v[0] for v in parsed]
        dh = gmpy2.powmod_base_list(x0s, self._alpha, p)
        ph = gmpy2.powmod_base_list(x0s, self._kappa_hat, p)
        inv = gmpy2.powmod_base_list(x0s, self._kappa_inv, p)  # for all: a rejection costs what an acceptance does
        general = []
        for k, i in enumerate(idx):
            x0, x1, eps, pi_hat, eta = parsed[k]
            if dh[k] != x1:  # not a DH pair: the general path if the whole shape holds, else ⊥
                if legendre(x1, p) == 1 and legendre(pi_hat, p) == 1:
                    general.append(k)
                continue
            delta = self._gamma(x0, x1, eps, pi_hat)
            z = gmpy2.powmod(x0, (tau0 + delta * tau1) % q, p)
            # both checks whatever the first says (`&`, not `and`): the time does not tell which failed
            if (ph[k] == pi_hat) & hmac.compare_digest(eta, self._f(z)):
                out[i] = eps * inv[k] % p
        if general:
            self._dec_general(out, [idx[k] for k in general], [parsed[k] for k in general])
        return out

    def _dec_general(self, out: list, idx: list, parsed: list) -> None:
        """Dec by the paper's formulas (six exponentiations, the fixed-exponent ones batched) of
        the well-formed ciphertexts ``parsed`` (as `parse` gives them), writing the plaintext of
        each accepted one into ``out`` at its index in ``idx``.

        Unlike the DH path this one stops at a wrong π̂.  It runs for non-DH pairs only (and for
        keys without α), which no honest party makes; for such a pair π̂' = x0^k̂0 x1^k̂1 is
        unpredictable without sk_d, so a sender without it fails here whatever it does and the
        time tells it nothing, while the early stop keeps the cost of such junk down (equal work
        would make each 2.4× dearer: docs/scheme.md, "Cost and timing side channels")."""
        p, q = self.p, self.q
        kt00, kt01, kt10, kt11 = self._kt
        x0s, x1s = [v[0] for v in parsed], [v[1] for v in parsed]
        ph0 = gmpy2.powmod_base_list(x0s, self._k_hat[0], p)
        ph1 = gmpy2.powmod_base_list(x1s, self._k_hat[1], p)
        good = []
        for k, i in enumerate(idx):
            x0, x1, eps, pi_hat, eta = parsed[k]
            if ph0[k] * ph1[k] % p != pi_hat:
                continue
            delta = self._gamma(x0, x1, eps, pi_hat)
            e0 = (kt00 + delta * kt10) % q
            e1 = (kt01 + delta * kt11) % q
            z = gmpy2.powmod(x0, e0, p) * gmpy2.powmod(x1, e1, p) % p
            if hmac.compare_digest(eta, self._f(z)):
                good.append(k)
        if not good:
            return
        inv0 = gmpy2.powmod_base_list([x0s[k] for k in good], self._k_inv[0], p)
        inv1 = gmpy2.powmod_base_list([x1s[k] for k in good], self._k_inv[1], p)
        for n, k in enumerate(good):
            out[idx[k]] = parsed[k][2] * inv0[n] % p * inv1[n] % p

    def dec(self, c):
        return self.dec_many([c])[0]
