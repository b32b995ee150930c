"""The sign/magnitude quantizer Ecd_γ / Dcd_γ of the paper (section "Notations").

A real x becomes a pair of group elements x̄ = (x̄¹, x̄²) ∈ G²:

    A_γ : x ↦ (ζ, z),  ζ = 1 if x ≥ 0 else 2,  z = ⌈γ|x|⌋ mod q
    C   : (ζ, z) ↦ ((ζ/p)_L ζ mod p, (z/p)_L z mod p)          (into G: ±a, whichever is a residue)
    D   : (x̄¹, x̄²) ↦ (|x̄¹ Mod p|, |x̄² Mod p|)                 (minimal residue, absolute value)
    B_γ : (ζ, z) ↦ (ζ/3)_L · z / γ

with ⌈σ⌋ = ⌊σ + 0.5⌋ for σ ≥ 0.5 and ⌈σ⌋ = 1 otherwise, so 0 encodes as magnitude 1 (the paper's
choice: 0 is not in G, and 1/γ is below the quantization step).  Ecd = C ∘ A_γ, Dcd = B_γ ∘ D.

The sign survives multiplication because (ζ1 ζ2 / 3)_L = (ζ1/3)_L (ζ2/3)_L, with ζ1 ζ2 ∈ {1, 2, 4};
the magnitude survives as long as the product of magnitudes stays below q (see
`encrypted_product.check_overflow`).

Exactness: γ is kept as an exact rational (10^15 is exact), and ⌈γ|x|⌋ is computed from the exact
binary value of the float x, so the encoding has no floating-point rounding of its own.
"""
from __future__ import annotations

from fractions import Fraction
from numbers import Real

import gmpy2


class DecodeError(ValueError):
    """A decrypted pair that no encoding (or product of encodings) can produce."""


def as_gain(gamma) -> Fraction:
    """A quantization gain γ > 0 as an exact rational (accepts int, float, str such as '1e15')."""
    g = Fraction(gamma) if not isinstance(gamma, str) else Fraction(gamma.strip())
    if g <= 0:
        raise ValueError(f"quantization gain must be positive, got {gamma!r}")
    return g


def legendre(a: int, p: int) -> int:
    """(a/p)_L ∈ {1, −1} (0 when p divides a).

    The paper defines it by Euler's criterion a^((p−1)/2) Mod p; gmpy2's quadratic-reciprocity
    algorithm gives the same value far faster (tests check the two agree).
    """
    return int(gmpy2.legendre(a, p))


def round_paper(num: int, den: int) -> int:
    """⌈σ⌋ for σ = num/den ≥ 0: ⌊σ + 0.5⌋ if σ ≥ 0.5, else 1."""
    if 2 * num < den:
        return 1
    return (2 * num + den) // (2 * den)


def quantize(x: Real, gamma: Fraction, q: int) -> tuple[int, int]:
    """A_γ(x) = (ζ, z)."""
    if x != x or x in (float("inf"), float("-inf")):
        raise ValueError(f"cannot encode {x!r}")
    n, d = Fraction(abs(x)).as_integer_ratio()
    z = round_paper(n * gamma.numerator, d * gamma.denominator) % q
    return (1 if x >= 0 else 2), z


def to_group(a: int, p: int) -> int:
    """(a/p)_L · a mod p: a or p − a, whichever is a quadratic residue."""
    return a % p if legendre(a, p) == 1 else (-a) % p


def from_group(x: int, p: int) -> int:
    """|x Mod p|: the absolute value of the minimal residue."""
    b = x % p
    return b if b < p - b else p - b


def ecd(x: Real, gamma: Fraction, p: int) -> tuple[int, int]:
    """Ecd_γ(x) = C(A_γ(x)) = (x̄¹, x̄²) ∈ G²."""
    zeta, z = quantize(x, gamma, (p - 1) // 2)
    return to_group(zeta, p), to_group(z, p)


_SIGN_OF_ZETA = {1: 1, 2: -1, 4: 1}  # (ζ/3)_L for the ζ a value or a product of two can have


def signed_magnitude(x1: int, x2: int, p: int) -> int:
    """(ζ/3)_L · z for D(x̄¹, x̄²) = (ζ, z): the integer γ·x̌."""
    zeta = from_group(x1, p)
    sign = _SIGN_OF_ZETA.get(zeta)
    if sign is None:
        raise DecodeError(f"sign component decodes to {zeta}, not 1, 2 or 4")
    return sign * from_group(x2, p)


def dcd(x1: int, x2: int, gamma: Fraction, p: int) -> float:
    """Dcd_γ(x̄¹, x̄²) = B_γ(D(x̄¹, x̄²)) = (ζ/3)_L z / γ, correctly rounded to a float."""
    v = signed_magnitude(x1, x2, p) * gamma.denominator
    return v / gamma.numerator  # int / int is correctly rounded in Python
