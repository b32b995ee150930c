"""The group G of the KHE scheme and its byte encoding.

p = 2q + 1 is a safe prime, q prime.  G is the subgroup of quadratic residues modulo p; it has
prime order q, so every element other than 1 generates it.

**Key length.** Throughout khe-stage the key length ℓ ("bits") is the bit length of p, as in the
paper ("the ℓ-bit prime number p").  Some libraries count the bits of q instead; q has ℓ − 1 bits.

**Encoding.** A group element is encoded as exactly ``element_bytes(p) = ceil(ℓ / 8)`` bytes,
big-endian, zero-padded.  The fixed width makes the hash inputs of Γ and f unambiguous (no
length-extension or concatenation ambiguity between components).

Membership: x ∈ G ⇔ 1 ≤ x < p and (x/p)_L = 1.  Because p ≡ 3 (mod 4) for a safe prime p > 7,
−1 is a non-residue, so for every 1 ≤ z < p exactly one of z and p − z lies in G; the encoder
(`encoder.py`) relies on this.
"""
from __future__ import annotations

import secrets
import gmpy2

# Smallest and largest key length the generator accepts.  Below 16 bits the encoder has no
# room for any value; above 4096 bits generation is too slow to be useful for a 10 ms loop.
MIN_BITS = 16
MAX_BITS = 4096


def element_bytes(p: int) -> int:
    """Width in bytes of one encoded group element (ceil(bitlen(p) / 8))."""
    return (int(p).bit_length() + 7) // 8


def is_safe_prime(p: int) -> bool:
    """True when p and (p − 1)/2 are both (probable) primes, with 25 Miller–Rabin rounds."""
    p = gmpy2.mpz(p)
    return p > 7 and p % 2 == 1 and gmpy2.is_prime(p, 25) and gmpy2.is_prime((p - 1) // 2, 25)


def generate_safe_prime(bits: int) -> int:
    """Return a uniformly drawn ``bits``-bit safe prime p = 2q + 1 (q prime).

    Candidates q are drawn with the top bit of p set; the cheap Miller–Rabin test on p rules out
    most candidates before q is tested more thoroughly.  For ℓ ≤ 200 this takes milliseconds.
    """
    if not MIN_BITS <= bits <= MAX_BITS:
        raise ValueError(f"key length must be between {MIN_BITS} and {MAX_BITS} bits, got {bits}")
    while True:
        # q has bits-1 bits with its top bit set, so p = 2q+1 has exactly `bits` bits.
        q = gmpy2.next_prime(secrets.randbits(bits - 2) | (1 << (bits - 2)))
        p = 2 * q + 1
        if p.bit_length() != bits:
            continue
        if gmpy2.is_prime(p, 25) and gmpy2.is_prime(q, 25):
            return int(p)


def _rfc3526_prime(bits: int, offset: int) -> int:
    """p = 2^b − 2^(b−64) − 1 + 2^64 · (⌊2^(b−130) π⌋ + offset), the RFC 2409/3526 MODP primes."""
    with gmpy2.context(precision=bits + 64):
        pi_part = int(gmpy2.floor(gmpy2.const_pi() * gmpy2.mpz(2) ** (bits - 130)))
    return 2**bits - 2 ** (bits - 64) - 1 + 2**64 * (pi_part + offset)


# Well-known published safe primes (RFC 3526 MODP groups), for key lengths of 1024 bits and more
# where generating a fresh safe prime would take minutes.  `tests/test_group.py` checks each one is
# a safe prime of the stated length.
PUBLISHED_GROUPS = {
    "rfc3526-1536": (1536, 741804),
    "rfc3526-2048": (2048, 124476),
    "rfc3526-3072": (3072, 1690314),
}


def published_safe_prime(name: str) -> int:
    """The safe prime of a published group, by name (see ``PUBLISHED_GROUPS``)."""
    try:
        bits, offset = PUBLISHED_GROUPS[name]
    except KeyError:
        raise ValueError(f"unknown published group {name!r}; known: {', '.join(PUBLISHED_GROUPS)}") from None
    return _rfc3526_prime(bits, offset)


def random_generator(p: int) -> int:
    """A uniformly random generator of G (a quadratic residue other than 1)."""
    while True:
        h = 2 + secrets.randbelow(p - 3)  # h in [2, p-2]
        g = h * h % p
        if g != 1:
            return g


def random_exponent(q: int) -> int:
    """A uniform element of Z_q."""
    return secrets.randbelow(q)
