"""The optimised paths are the oracle, arranged differently: same inputs, same outputs.

Every test runs on both implementations: `FastKHE` (pure gmpy2) and `KernelKHE` (the compiled
kernel; tests/test_kernel.py fails where it could have been built and was not)."""
import dataclasses
import secrets

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from khe_stage.daemon.khe import textbook as T
from khe_stage.daemon.khe import kernel
from khe_stage.daemon.khe.fast import FastKHE
from khe_stage.daemon.khe.types import BOTTOM, Ciphertext, f_hash, gamma_hash

omegas = st.integers(min_value=0, max_value=2**130)


def element(pk, k):
    return pow(pk.g0, k % pk.q or 1, pk.p)


IMPLS = ["gmpy2", pytest.param("c-gmp", marks=pytest.mark.skipif(not kernel.compiled_available(), reason=kernel.name()))]


@pytest.fixture(scope="module", params=IMPLS)
def impl(request):
    """The class under test: FastKHE or KernelKHE."""
    return FastKHE if request.param == "gmpy2" else kernel.KernelKHE


@pytest.fixture(scope="module")
def fast(keyset, impl):
    pk, skd, skh = keyset
    return impl(pk, skd=skd), impl(pk, skh=skh)


@settings(max_examples=30, deadline=None)
@given(k=st.integers(min_value=1), w=omegas)
def test_enc_with_the_same_omega_is_bit_identical(keyset, fast, k, w):
    pk, _, _ = keyset
    plant, _ = fast
    w %= pk.q
    m = element(pk, k)
    assert plant.enc(m, plant.randomizer_from_omega(w)) == T.enc(pk, m, omega=w)


@settings(max_examples=30, deadline=None)
@given(a=st.integers(min_value=1), b=st.integers(min_value=1), w=omegas)
def test_eval_with_the_same_omega_is_bit_identical(keyset, fast, a, b, w):
    pk, _, skh = keyset
    _, ctrl = fast
    w %= pk.q
    c1, c2 = T.enc(pk, element(pk, a)), T.enc(pk, element(pk, b))
    v1, v2 = ctrl.verify_many([c1, c2])
    assert ctrl.eval_(v1, v2, ctrl.randomizer_from_omega(w)) == T.eval_(pk, skh, c1, c2, omega=w)


def test_fast_outputs_are_accepted_by_the_oracle(keyset, fast):
    pk, skd, skh = keyset
    plant, ctrl = fast
    m1, m2 = element(pk, 123), element(pk, 456)
    c1 = plant.enc(m1, plant.randomizers(1)[0])
    c2 = plant.enc(m2, plant.randomizers(1)[0])
    assert T.dec(pk, skd, c1) == m1
    v1, v2 = ctrl.verify_many([c1, c2])
    prod = ctrl.eval_(v1, v2, ctrl.randomizers(1)[0])
    assert T.dec(pk, skd, prod) == m1 * m2 % pk.p
    assert T.eval_(pk, skh, prod, c1) is not BOTTOM  # its tag is one the oracle's Eval accepts
    assert plant.dec(prod) == m1 * m2 % pk.p


def _variants(pk, c):
    yield c
    for name in ("x0", "x1", "eps", "pi_hat"):
        lam = element(pk, secrets.randbelow(pk.q - 2) + 2)
        yield c._replace(**{name: getattr(c, name) * lam % pk.p})
        yield c._replace(**{name: pk.p - 1})
        yield c._replace(**{name: 0})
        yield c._replace(**{name: pk.p})
        yield c._replace(**{name: -getattr(c, name)})
        yield c._replace(**{name: getattr(c, name) + (pk.p << 64)})  # wider than an element
        yield c._replace(**{name: float(getattr(c, name))})
        yield c._replace(**{name: True})
    yield c._replace(eta=bytes(32))
    yield c._replace(eta=bytearray(c.eta))  # the same η as bytearray: as valid as bytes
    yield list(c)  # any 5-element iterable unpacks, in the oracle as here
    yield c._replace(eta=c.eta[:16])
    yield "garbage"
    yield None
    yield (1, 2, 3)


@pytest.mark.parametrize("with_alpha", [True, False], ids=["alpha", "no-alpha"])
def test_dec_and_verify_agree_with_the_oracle_on_valid_falsified_and_malformed(keyset, fast, impl, with_alpha):
    pk, skd, skh = keyset
    _, ctrl = fast
    assert skd.alpha is not None  # Gen keeps α; the other case is a key file written without it
    plant = impl(pk, skd=skd if with_alpha else dataclasses.replace(skd, alpha=None))
    base = [T.enc(pk, element(pk, k)) for k in (2, 3, 5)]
    base.append(T.eval_(pk, skh, base[0], base[1]))
    cases = [v for c in base for v in _variants(pk, c)]
    fast_plain = plant.dec_many(cases)
    fast_verified = ctrl.verify_many(cases)
    for c, fp, fv in zip(cases, fast_plain, fast_verified):
        oracle = T.dec(pk, skd, c)
        assert fp == oracle or (fp is BOTTOM and oracle is BOTTOM)
        # The oracle's Eval fails exactly when an input tag fails.
        oracle_eval = T.eval_(pk, skh, c, base[0])
        assert (fv is BOTTOM) == (oracle_eval is BOTTOM)


def test_a_key_without_skd_cannot_decrypt(keyset, impl):
    pk, _, skh = keyset
    with pytest.raises(PermissionError):
        impl(pk, skh=skh).dec(T.enc(pk, element(pk, 2)))
    with pytest.raises(PermissionError):
        impl(pk).verify(T.enc(pk, element(pk, 2)))


def _insider_non_dh_ciphertext(pk, skd, m):
    """A ciphertext with x1 ≠ x0^α whose π̂ and η are right: only a holder of sk_d can make one.
    The oracle's Dec accepts it (the paper's Dec never asks whether (x0, x1) is a DH pair)."""
    p, q = pk.p, pk.q
    a, b = 3 + secrets.randbelow(q - 4), 3 + secrets.randbelow(q - 4)
    x0, x1 = pow(pk.g0, a, p), pow(pk.g1, b, p)
    eps = m * pow(x0, skd.k0, p) * pow(x1, skd.k1, p) % p
    pi_hat = pow(x0, skd.k_hat0, p) * pow(x1, skd.k_hat1, p) % p
    d = gamma_hash(pk, x0, x1, eps, pi_hat)
    z = pow(x0, (skd.k_tilde00 + d * skd.k_tilde10) % q, p) * pow(x1, (skd.k_tilde01 + d * skd.k_tilde11) % q, p) % p
    return Ciphertext(x0, x1, eps, pi_hat, f_hash(pk, z))


def test_a_non_dh_pair_takes_the_general_path_and_still_equals_the_oracle(keyset, fast):
    pk, skd, _ = keyset
    plant, _ = fast
    m = element(pk, 77)
    odd = _insider_non_dh_ciphertext(pk, skd, m)
    assert pow(odd.x0, skd.alpha, pk.p) != odd.x1  # the α shortcut does not apply to it
    honest = T.enc(pk, element(pk, 5))
    assert T.dec(pk, skd, odd) == m
    # Mixed in one batch with honest ciphertexts, in both orders: each gets the oracle's answer.
    assert plant.dec_many([honest, odd, honest]) == [element(pk, 5), m, element(pk, 5)]
    assert plant.dec_many([odd, odd._replace(eta=bytes(32))]) == [m, BOTTOM]


def test_an_alpha_of_another_key_is_refused(keyset, impl):
    pk, skd, _ = keyset
    with pytest.raises(ValueError, match="alpha"):
        impl(pk, skd=dataclasses.replace(skd, alpha=skd.alpha + 1))


def test_batched_randomizers_are_six_powers_of_one_fresh_omega(keyset, fast):
    pk, skd, _ = keyset
    plant, _ = fast
    p, q, a = pk.p, pk.q, skd.alpha
    rnds = plant.randomizers(5)
    assert len(rnds) == 5 and len({r.r0 for r in rnds}) == 5  # a fresh ω each
    for r in rnds:
        # every base is g0 to a known power, so each component is r0 = g0^ω to that power
        assert r.r1 == pow(r.r0, a, p)
        assert r.rs == pow(r.r0, (skd.k0 + a * skd.k1) % q, p)
        assert r.rs_hat == pow(r.r0, (skd.k_hat0 + a * skd.k_hat1) % q, p)
        assert r.rt0 == pow(r.r0, (skd.k_tilde00 + a * skd.k_tilde01) % q, p)
        assert r.rt1 == pow(r.r0, (skd.k_tilde10 + a * skd.k_tilde11) % q, p)
    assert plant.randomizers(0) == []
