"""The arithmetic kernel in use: the compiled one (`_kernel.c`, on the system's GMP) or pure gmpy2.

    make(pk, skh=None, skd=None) -> KernelKHE if the compiled kernel is importable, else FastKHE
    NAME                         "c-gmp <version>" or "gmpy2 (compiled kernel not built: …)"

`KernelKHE` is `FastKHE` with its per-ciphertext loops (Enc, verification, Eval, Dec) and the
randomizers moved into C; it computes the same values (tests/test_khe_fast.py runs every
equality test on both against the textbook oracle).  Two things differ in *how*:

- the randomizers come from fixed-base tables of g0, g1, s, ŝ, s̃0, s̃1 (``window`` bits per
  row: |q|/w multiplications per power, no squarings), and Enc's tag power (s̃1^ω)^δ is
  s̃1^(ωδ mod q) from the same table, so Enc costs no general exponentiation at all;
- numbers are Python ints (the C side converts them to its own GMP's numbers; gmpy2's wheels
  carry another GMP, and the two never share a number).

The config's ``crypto.kernel: gmpy2`` runs the pure path on a machine that has the compiled one
(``c`` insists on the compiled one).  By default the compiled kernel uses the best products that apply:

- batches (Dec, verification, Eval's tags) run eight ciphertexts at a time on AVX-512 IFMA lanes
  (keys of at most 258 bits, CPUs with AVX512F and AVX512IFMA; `arith` "ifma");
- single products use MULX/ADX (keys of 65–384 bits, two to six limbs, x86-64 with BMI2 and ADX;
  "mulx"), else GMP's general mpn calls ("mpn").

``crypto.arith: mulx`` gives up the lanes and ``crypto.arith: mpn`` both, e.g. to compare them
(`khe-stage bench-kernel` does that side by side).
"""
from __future__ import annotations

import operator
import secrets
from dataclasses import dataclass
from typing import Sequence

from gmpy2 import mpz

from khe_stage.daemon.khe import validate
from khe_stage.daemon.khe.fast import FastKHE, Prepared, Randomizer, Verified
from khe_stage.daemon.khe.types import BOTTOM, F_DOMAIN, GAMMA_DOMAIN, Ciphertext, DecryptionKey, HomomorphicKey, PublicKey

try:
    from khe_stage.daemon.khe import _kernel
except ImportError as exc:  # not built: no compiler or no GMP headers where it was installed
    _kernel = None
    _WHY_NOT = f"compiled kernel not built: {exc}"
else:
    _WHY_NOT = ""

KERNELS = ("auto", "c", "gmpy2")  # crypto.kernel
ARITHS = ("auto", "mulx", "mpn")  # crypto.arith
WINDOW_BITS = 8


@dataclass(frozen=True)
class Choice:
    """Which implementation `make` gives (``kernel``, one of `KERNELS`) and, for the compiled one,
    which products (``arith``, one of `ARITHS`): the config's crypto.kernel and crypto.arith."""

    kernel: str = "auto"
    arith: str = "auto"

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise ValueError(f"unknown KHE kernel {self.kernel!r} (expected one of {', '.join(KERNELS)})")
        if self.arith not in ARITHS:
            raise ValueError(f"unknown kernel arithmetic {self.arith!r} (expected one of {', '.join(ARITHS)})")
        if self.kernel == "c" and _kernel is None:
            raise RuntimeError(f"crypto.kernel is c, but the {_WHY_NOT}")

    @property
    def pure(self) -> bool:
        """True when `make` gives the gmpy2 path."""
        return self.kernel == "gmpy2" or _kernel is None


AUTO = Choice()
GMPY2 = Choice("gmpy2")


def compiled_available() -> bool:
    return _kernel is not None


def compiled_group(pk: PublicKey, arith: str, window: int = WINDOW_BITS):
    """A bare compiled group (`_kernel.Group`) of ``pk`` with the products ``arith``: for the
    side-by-side benchmark of the arithmetics (`khe-stage bench-kernel`).  ValueError where
    ``arith`` does not apply at this length or on this CPU."""
    if _kernel is None:
        raise RuntimeError(name())
    bases = [pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1]
    return _kernel.Group(pk.p, bases, GAMMA_DOMAIN, F_DOMAIN, window, arith=arith)


def ifma_available() -> bool:
    """Whether this CPU runs the compiled kernel's AVX-512 IFMA lanes."""
    return _kernel is not None and bool(_kernel.IFMA)


def name(choice: Choice = AUTO) -> str:
    """What `make` gives for this choice: "c-gmp 6.2.1 (…)" or "gmpy2 (…why…)"."""
    if _kernel is None:
        return f"gmpy2 ({_WHY_NOT})"
    if choice.kernel == "gmpy2":
        return "gmpy2 (crypto.kernel: gmpy2)"
    if choice.arith != "auto":
        return f"c-gmp {_kernel.GMP_VERSION} (crypto.arith: {choice.arith})"
    extras = (["MULX products at 65–384 bits"] if _kernel.MULX else []) + (
        ["batches on eight AVX-512 IFMA lanes up to 258 bits"] if _kernel.IFMA else [])
    return f"c-gmp {_kernel.GMP_VERSION}" + (f" ({'; '.join(extras)})" if extras else "")


def make(pk: PublicKey, skh: HomomorphicKey | None = None, skd: DecryptionKey | None = None, choice: Choice = AUTO):
    """The implementation ``choice`` names (by default the fastest available here)."""
    if choice.pure:
        return FastKHE(pk, skh=skh, skd=skd)
    return KernelKHE(pk, skh=skh, skd=skd, arith=choice.arith)


class KernelKHE(FastKHE):
    """FastKHE with the loops in C (`_kernel.Group`); same interface, Python-int values."""

    kernel = "c-gmp"

    def __init__(self, pk: PublicKey, skh: HomomorphicKey | None = None, skd: DecryptionKey | None = None,
                 window: int = WINDOW_BITS, arith: str = "auto"):
        if _kernel is None:
            raise RuntimeError(name())
        super().__init__(pk, skh=skh, skd=skd)
        bases = [pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1]
        try:
            self._group = _kernel.Group(pk.p, bases, GAMMA_DOMAIN, F_DOMAIN, window, arith=arith)
        except ValueError:  # arith mulx where the MULX product does not apply
            self._group = _kernel.Group(pk.p, bases, GAMMA_DOMAIN, F_DOMAIN, window, arith="mpn")
        self.arith = self._group.arith  # "ifma", "mulx" or "mpn": the products this key length gets
        self.batch_width = 8 if self.arith == "ifma" else 1
        self._p_int, self._q_int = int(pk.p), int(pk.q)
        if self._has_skh:
            self._kt_int = tuple(int(v) for v in self._kt)
        if self._alpha is not None:
            self._dec_exponents = tuple(int(v) for v in (self._alpha, self._kappa_hat, *self._tau, self._kappa_inv))

    @property
    def dec_exponents(self) -> tuple:
        """Dec's folded exponents (α, κ̂, τ0, τ1, κ⁻¹) as the group's dec_dh takes them (bench-kernel)."""
        return self._dec_exponents

    @property
    def tag_exponents(self) -> tuple:
        """sk_h's k̃00, k̃01, k̃10, k̃11 as the group's verify takes them (bench-kernel)."""
        return self._kt_int

    def __repr__(self) -> str:
        return f"KernelKHE(bits={self.pk.bits}, eval={self._has_skh}, dec={self._has_skd})"

    def randomizers(self, n: int) -> list[Randomizer]:
        if n <= 0:
            return []
        q = self._q_int
        ws = [secrets.randbelow(q) for _ in range(n)]
        return [Randomizer(*r, omega=w) for r, w in zip(self._group.randomizers(ws), ws)]

    def randomizer_from_omega(self, omega: int) -> Randomizer:
        w = int(omega) % self._q_int
        return Randomizer(*self._group.randomizers([w])[0], omega=w)

    def enc(self, m, rnd: Randomizer) -> Ciphertext:
        if rnd.omega is None:  # a randomizer made without its ω (FastKHE's): the general formula
            return super().enc(m, rnd)
        eps, eta = self._group.enc(int(m), int(rnd.r0), int(rnd.r1), int(rnd.rs), int(rnd.rs_hat), int(rnd.rt0), rnd.omega)
        return Ciphertext(int(rnd.r0), int(rnd.r1), eps, int(rnd.rs_hat), eta)

    def verify_many(self, cts: Sequence) -> list:
        if not self._has_skh:
            raise PermissionError("this key holder has no homomorphic-operation key")
        tags = self._group.verify(list(cts), *self._kt_int)
        out = []
        index = operator.index  # the kernel's conversion (int() could differ from __index__ on an odd object)
        for c, t in zip(cts, tags):
            if t is None:
                out.append(BOTTOM)
            else:
                x0, x1, eps, pi_hat, eta = c
                out.append(Verified(Ciphertext(index(x0), index(x1), index(eps), index(pi_hat), bytes(eta)), t[0], t[1]))
        return out

    def prepare(self, left: Verified, rnd: Randomizer) -> Prepared:
        p = self._p_int
        c = left.c
        return Prepared(c, int(c.x0) * int(rnd.r0) % p, int(c.x1) * int(rnd.r1) % p, int(c.eps) * int(rnd.rs) % p,
                        int(c.pi_hat) * int(rnd.rs_hat) % p, int(left.t0) * int(rnd.rt0) % p, int(left.t1) * int(rnd.rt1) % p)

    def prepare_many(self, lefts: Sequence[Verified], omegas: Sequence[int] | None = None) -> list[Prepared]:
        if not lefts:
            return []
        ws = [secrets.randbelow(self._q_int) for _ in lefts] if omegas is None else list(omegas)
        folded = self._group.prepared(ws, [(v.c.x0, v.c.x1, v.c.eps, v.c.pi_hat, v.t0, v.t1) for v in lefts])
        return [Prepared(v.c, *f) for v, f in zip(lefts, folded)]

    def eval_prepared(self, prep: Prepared, right: Verified) -> Ciphertext:
        c = right.c
        return Ciphertext(*self._group.eval(prep.x0, prep.x1, prep.eps, prep.pi_hat, prep.t0, prep.t1,
                                            c.x0, c.x1, c.eps, c.pi_hat, right.t0, right.t1))

    def eval_prepared_many(self, jobs) -> list[Ciphertext]:
        items = [(prep.x0, prep.x1, prep.eps, prep.pi_hat, prep.t0, prep.t1, right.c.x0, right.c.x1, right.c.eps, right.c.pi_hat,
                  right.t0, right.t1) for prep, right in jobs]
        return [Ciphertext(*c) for c in self._group.eval_many(items)]

    def dec_many(self, cts: Sequence) -> list:
        if not self._has_skd:
            raise PermissionError("this key holder has no decryption key")
        if self._alpha is None:
            return [v if v is BOTTOM else int(v) for v in super().dec_many(cts)]
        cts = list(cts)
        res = self._group.dec_dh(cts, *self._dec_exponents)
        out = [BOTTOM if r is None or r is False else r for r in res]
        general = [i for i, r in enumerate(res) if r is False]
        if general:  # not a DH pair (only an insider makes one): the paper's formulas, as FastKHE
            # the kernel found each well formed (all four in G): only the values are needed again
            parsed = [validate.ciphertext(cts[i]) for i in general]
            keep = [k for k, v in enumerate(parsed) if v is not None]
            self._dec_general(out, [general[k] for k in keep],
                              [(*(mpz(x) for x in parsed[k][:4]), parsed[k][4]) for k in keep])
            for i in general:
                if out[i] is not BOTTOM:
                    out[i] = int(out[i])
        return out
