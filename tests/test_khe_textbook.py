"""The oracle against the paper's two correctness conditions and its integrity claims."""
import secrets

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from khe_stage.daemon.khe import textbook as T
from khe_stage.daemon.khe.types import BOTTOM, Ciphertext


def element(pk, k):
    """g0^k: an arbitrary element of G."""
    return pow(pk.g0, k % pk.q or 1, pk.p)


exponents = st.integers(min_value=1, max_value=2**200)


@settings(max_examples=40, deadline=None)
@given(k=exponents)
def test_dec_enc_is_identity(keyset, k):
    pk, skd, _ = keyset
    m = element(pk, k)
    assert T.dec(pk, skd, T.enc(pk, m)) == m


@settings(max_examples=40, deadline=None)
@given(a=exponents, b=exponents)
def test_dec_eval_is_the_product(keyset, a, b):
    pk, skd, skh = keyset
    ma, mb = element(pk, a), element(pk, b)
    c = T.eval_(pk, skh, T.enc(pk, ma), T.enc(pk, mb))
    assert c is not BOTTOM
    assert T.dec(pk, skd, c) == ma * mb % pk.p


def test_eval_output_is_a_valid_input_to_eval(keyset):
    pk, skd, skh = keyset
    m = element(pk, 7)
    c = T.eval_(pk, skh, T.eval_(pk, skh, T.enc(pk, m), T.enc(pk, m)), T.enc(pk, m))
    assert T.dec(pk, skd, c) == pow(m, 3, pk.p)


def test_encryption_is_randomized(keyset):
    pk, _, _ = keyset
    m = element(pk, 3)
    assert T.enc(pk, m) != T.enc(pk, m)


def _tamper_variants(pk, c):
    """Every single-component change: each group element multiplied by a random λ ∈ G, λ ≠ 1,
    and each byte of η flipped."""
    out = []
    for name in ("x0", "x1", "eps", "pi_hat"):
        lam = element(pk, secrets.randbelow(pk.q - 2) + 2)
        out.append((name, c._replace(**{name: getattr(c, name) * lam % pk.p})))
    for i in range(32):
        eta = bytearray(c.eta)
        eta[i] ^= 1 << (i % 8)
        out.append((f"eta[{i}]", c._replace(eta=bytes(eta))))
    return out


def test_every_single_component_change_is_caught_by_dec_and_eval(keyset):
    pk, skd, skh = keyset
    c = T.enc(pk, element(pk, 11))
    other = T.enc(pk, element(pk, 5))
    for name, bad in _tamper_variants(pk, c):
        assert T.dec(pk, skd, bad) is BOTTOM, name
        # Eval checks the inputs' tags: a changed x0, x1, ε, π̂ changes δ; a changed η is wrong.
        assert T.eval_(pk, skh, bad, other) is BOTTOM, name
        assert T.eval_(pk, skh, other, bad) is BOTTOM, name


@settings(max_examples=30, deadline=None)
@given(k=st.integers(min_value=1))
def test_the_papers_attack_epsilon_times_lambda_is_caught(keyset, k):
    pk, skd, skh = keyset
    lam = element(pk, k)
    if lam == 1:
        return
    c = T.enc(pk, element(pk, 99))
    attacked = c._replace(eps=c.eps * lam % pk.p)
    assert T.dec(pk, skd, attacked) is BOTTOM
    assert T.eval_(pk, skh, attacked, c) is BOTTOM


@pytest.mark.parametrize(
    "mutate",
    [
        lambda pk, c: c._replace(x0=0),
        lambda pk, c: c._replace(x1=pk.p),
        lambda pk, c: c._replace(eps=pk.p - 1),  # −1 is not a quadratic residue
        lambda pk, c: c._replace(pi_hat=-c.pi_hat),
        lambda pk, c: c._replace(x0=c.x0 + pk.p),  # same residue, out of range
        lambda pk, c: c._replace(eta=c.eta[:31]),
        lambda pk, c: c._replace(eta=c.eta + b"\0"),
        lambda pk, c: c._replace(eta="not bytes"),
        lambda pk, c: c._replace(x0=1.5),
        lambda pk, c: c._replace(x0=None),
        lambda pk, c: c._replace(x0=True),
        lambda pk, c: tuple(c)[:4],
        lambda pk, c: "garbage",
        lambda pk, c: None,
    ],
)
def test_malformed_ciphertexts_are_bottom_never_an_exception(keyset, mutate):
    pk, skd, skh = keyset
    c = T.enc(pk, element(pk, 4))
    bad = mutate(pk, c)
    assert T.dec(pk, skd, bad) is BOTTOM
    assert T.eval_(pk, skh, bad, c) is BOTTOM
    assert T.eval_(pk, skh, c, bad) is BOTTOM


def test_enc_refuses_a_plaintext_outside_the_group(keyset):
    pk, _, _ = keyset
    with pytest.raises(ValueError):
        T.enc(pk, pk.p - 1)


def test_bottom_is_falsy_and_prints_as_the_error_symbol():
    assert not BOTTOM and repr(BOTTOM) == "⊥"


def test_keys_never_print_their_values(keyset):
    _, skd, skh = keyset
    assert str(skd.k0) not in repr(skd) and str(skh.k_tilde00) not in repr(skh)


def test_ciphertext_is_the_papers_five_tuple(keyset):
    pk, _, _ = keyset
    c = T.enc(pk, element(pk, 2))
    assert isinstance(c, Ciphertext) and len(c) == 5 and len(c.eta) == 32
