"""Shared fixtures: key sets are generated once per test session (Gen takes milliseconds)."""
import pytest

from khe_stage.daemon import khe_textbook


@pytest.fixture(scope="session")
def keyset():
    """A 120-bit key set, the paper's length: (pk, sk_d, sk_h)."""
    return khe_textbook.gen(120)


@pytest.fixture(scope="session")
def small_keyset():
    """A 64-bit key set for tests that run many Enc/Dec."""
    return khe_textbook.gen(64)
