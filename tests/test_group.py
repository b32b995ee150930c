import gmpy2
import pytest

from khe_stage.daemon.khe import group


@pytest.mark.parametrize("bits", [16, 40, 64, 120, 200])
def test_generated_safe_prime_has_exactly_the_key_length(bits):
    p = group.generate_safe_prime(bits)
    assert p.bit_length() == bits  # ℓ counts the bits of p, not of q
    assert gmpy2.is_prime(p) and gmpy2.is_prime((p - 1) // 2)
    assert p % 4 == 3  # −1 is a non-residue: the encoder depends on it


def test_key_length_out_of_range_is_refused():
    with pytest.raises(ValueError, match="between"):
        group.generate_safe_prime(8)


@pytest.mark.parametrize("name", sorted(group.PUBLISHED_GROUPS))
def test_published_groups_are_safe_primes_of_their_length(name):
    p = group.published_safe_prime(name)
    assert p.bit_length() == group.PUBLISHED_GROUPS[name][0]
    assert group.is_safe_prime(p)


def test_rfc3526_2048_known_prefix_and_suffix():
    # RFC 3526 section 3 begins "FFFFFFFF FFFFFFFF C90FDAA2 2168C234" and ends "FFFFFFFF FFFFFFFF".
    h = format(group.published_safe_prime("rfc3526-2048"), "X")
    assert h.startswith("FFFFFFFFFFFFFFFFC90FDAA22168C234") and h.endswith("FFFFFFFFFFFFFFFF")


def test_random_generator_is_a_nontrivial_residue():
    p = group.generate_safe_prime(64)
    q = (p - 1) // 2
    for _ in range(50):
        g = group.random_generator(p)
        assert g != 1 and pow(g, q, p) == 1


def test_element_width():
    assert group.element_bytes(2**119 + 1) == 15
    assert group.element_bytes(2**120 - 1) == 15
    assert group.element_bytes(2**120 + 1) == 16
