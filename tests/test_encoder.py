"""Ecd_γ / Dcd_γ exactly as the paper defines them."""
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from khe_stage.daemon.encrypted import encoder as E


@pytest.mark.parametrize(
    "num,den,expected",
    [(0, 1, 1), (1, 4, 1), (49, 100, 1), (1, 2, 1), (3, 2, 2), (5, 2, 3), (249, 100, 2), (251, 100, 3), (7, 1, 7)],
)
def test_paper_rounding(num, den, expected):
    # ⌈σ⌋ = ⌊σ + 0.5⌋ for σ ≥ 0.5, else 1 (so zero is representable as magnitude 1)
    assert E.round_paper(num, den) == expected


def test_legendre_matches_eulers_criterion(keyset):
    pk, _, _ = keyset
    for a in list(range(1, 200)) + [pk.p - 1, pk.p - 2, pk.q]:
        euler = pow(a, (pk.p - 1) // 2, pk.p)
        assert E.legendre(a, pk.p) == (-1 if euler == pk.p - 1 else euler)


finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(x=finite)
def test_round_trip_within_one_step(keyset, x):
    pk, _, _ = keyset
    g = E.as_gain(10**12)
    x1, x2 = E.ecd(x, g, pk.p)
    assert pow(x1, pk.q, pk.p) == 1 and pow(x2, pk.q, pk.p) == 1  # both in G
    assert abs(E.dcd(x1, x2, g, pk.p) - x) <= 1 / float(g)


def test_zero_and_tiny_values_encode_as_one_step(keyset):
    pk, _, _ = keyset
    g = E.as_gain(1000)
    assert E.dcd(*E.ecd(0.0, g, pk.p), g, pk.p) == pytest.approx(1e-3)
    assert E.dcd(*E.ecd(-0.0001, g, pk.p), g, pk.p) == pytest.approx(-1e-3)


def test_sign_map_and_group_images(keyset):
    pk, _, _ = keyset
    assert E.quantize(-2.5, Fraction(1), pk.q) == (2, 3)
    assert E.quantize(2.5, Fraction(1), pk.q) == (1, 3)
    for a in (1, 2, 3, 12345):
        y = E.to_group(a, pk.p)
        assert pow(y, pk.q, pk.p) == 1 and E.from_group(y, pk.p) == a


@settings(max_examples=200, deadline=None)
@given(a=finite, b=finite)
def test_products_of_encodings_decode_to_the_product(keyset, a, b):
    pk, _, _ = keyset
    ga, gb = E.as_gain(10**6), E.as_gain(10**7)
    a1, a2 = E.ecd(a, ga, pk.p)
    b1, b2 = E.ecd(b, gb, pk.p)
    got = E.dcd(a1 * b1 % pk.p, a2 * b2 % pk.p, ga * gb, pk.p)
    qa, qb = E.dcd(a1, a2, ga, pk.p), E.dcd(b1, b2, gb, pk.p)
    assert got == pytest.approx(qa * qb, rel=1e-15, abs=1e-300)


def test_decode_error_on_an_impossible_sign(keyset):
    pk, _, _ = keyset
    with pytest.raises(E.DecodeError):
        E.dcd(E.to_group(3, pk.p), E.to_group(5, pk.p), Fraction(1), pk.p)


def test_gain_must_be_positive_and_is_exact():
    assert E.as_gain(1e15) == 10**15 and E.as_gain("1e16") == 10**16
    with pytest.raises(ValueError):
        E.as_gain(0)
    with pytest.raises(ValueError):
        E.quantize(float("nan"), Fraction(1), 101)
