"""The compiled kernel's primitives, each against an independent reference (hashlib, pow, the
oracle), and the build itself: where a compiler and GMP's headers exist, it must be there."""
import hashlib
import os
import shutil
import sysconfig
import threading
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from khe_stage.daemon.khe import kernel
from khe_stage.daemon.khe import textbook as T
from khe_stage.daemon.khe.types import BOTTOM, F_DOMAIN, GAMMA_DOMAIN, f_hash, gamma_hash


def _could_build() -> bool:
    """A C compiler, Python's headers and GMP's headers: what setup.py needs."""
    include = Path(sysconfig.get_paths()["include"]) / "Python.h"
    gmp = any(Path(d, "gmp.h").exists() for d in ("/usr/include", "/usr/local/include", f"/usr/include/{os.uname().machine}-linux-gnu"))
    return bool(shutil.which("cc") or shutil.which("gcc")) and include.exists() and gmp


def test_the_kernel_is_built_wherever_it_can_be():
    # So that the c-gmp half of the equality tests never skips silently on CI.
    if _could_build():
        assert kernel.compiled_available(), kernel.name()
        assert kernel.name(kernel.Choice("c")).startswith("c-gmp ")
    else:
        assert kernel.name().startswith("gmpy2 (")
    assert kernel.name(kernel.GMPY2).startswith("gmpy2")


needs_kernel = pytest.mark.skipif(not kernel.compiled_available(), reason=kernel.name())


@needs_kernel
@settings(max_examples=200, deadline=None)
@given(data=st.one_of(st.binary(max_size=300), st.integers(0, 200).map(lambda n: b"a" * n)))
def test_sha256_is_hashlibs(data):
    assert kernel._kernel.sha256(data) == hashlib.sha256(data).digest()


@pytest.fixture(scope="module")
def group(keyset):
    pk, _, _ = keyset
    bases = [pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1]
    return pk, {w: kernel._kernel.Group(pk.p, bases, GAMMA_DOMAIN, F_DOMAIN, w) for w in (1, 3, 8)}


@needs_kernel
@settings(max_examples=60, deadline=None)
@given(e=st.integers(min_value=0, max_value=2**200))
def test_fixed_base_powers_are_pow(group, e):
    pk, groups = group
    bases = [pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1]
    for g in groups.values():
        for k in (0, 5):
            assert g.pow_fixed(k, e % pk.p) == pow(bases[k], e % pk.p % pk.q, pk.p)


@needs_kernel
def test_fixed_base_powers_at_the_edges(group):
    pk, groups = group
    for g in groups.values():
        for e in (0, 1, 2, pk.q - 1, pk.q, pk.q + 1, pk.p - 1):
            assert g.pow_fixed(0, e) == pow(pk.g0, e % pk.q, pk.p)


@needs_kernel
@settings(max_examples=40, deadline=None)
@given(xs=st.lists(st.integers(min_value=0), min_size=4, max_size=4))
def test_gamma_and_f_are_the_types_hashes(group, xs):
    pk, groups = group
    xs = [x % pk.p for x in xs]
    g = groups[8]
    assert g.gamma(*xs) == gamma_hash(pk, *xs)
    assert g.f(xs[0]) == f_hash(pk, xs[0])


@needs_kernel
def test_bad_arguments_are_errors_not_crashes(group):
    pk, groups = group
    g = groups[8]
    for bad in (-1, pk.p << 8, "x", 1.5, None):
        with pytest.raises(ValueError):
            g.pow_fixed(0, bad)
        with pytest.raises(ValueError):
            g.dec_dh([], bad, 1, 1, 1, 1)
    with pytest.raises(ValueError):
        g.pow_fixed(6, 1)
    with pytest.raises(TypeError):
        g.enc(1, 2, 3)
    with pytest.raises(TypeError):
        g.verify(5, 1, 1, 1, 1)  # not a sequence
    with pytest.raises(ValueError, match="not an element of G"):
        kernel._kernel.Group(pk.p, [pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.p - 1], GAMMA_DOMAIN, F_DOMAIN)
    with pytest.raises(ValueError, match="window"):
        kernel._kernel.Group(pk.p, None, GAMMA_DOMAIN, F_DOMAIN, 0)


@needs_kernel
def test_batches_from_two_threads_at_once_give_the_oracles_plaintexts(keyset):
    # Two threads using one key holder at once (the kernel keeps the GIL per call, and its scratch
    # is per call): every batch still gets the oracle's plaintexts.
    pk, skd, _ = keyset
    khe = kernel.KernelKHE(pk, skd=skd)
    ms = [pow(pk.g0, k, pk.p) for k in range(2, 42)]
    cts = [T.enc(pk, m) for m in ms]
    results = [None, None]

    def work(n):
        results[n] = [khe.dec_many(cts) for _ in range(20)]

    threads = [threading.Thread(target=work, args=(n,)) for n in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(r == ms for rs in results for r in rs)


REPO = Path(__file__).resolve().parent.parent


def _build_ext(tmp_path, **env):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--build-temp", str(tmp_path / "t"),
                           "--build-lib", str(tmp_path / "lib")], cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, **env}, timeout=120)


def test_a_machine_without_a_compiler_still_installs_and_says_why(tmp_path):
    pytest.importorskip("setuptools")  # setup.py's fall-back is what is tested; pip brings setuptools
    r = _build_ext(tmp_path, CC="false", LDSHARED="false")
    assert r.returncode == 0, r.stderr
    assert "the compiled KHE kernel was not built" in r.stderr and "libgmp-dev" in r.stderr
    assert not list((tmp_path / "lib").rglob("_kernel*.so"))
    # ... unless the build was asked to be required
    r = _build_ext(tmp_path, CC="false", LDSHARED="false", KHE_STAGE_REQUIRE_KERNEL="1")
    assert r.returncode != 0


def _python(code, **env):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, **env}, timeout=60)


def test_without_the_kernel_the_pure_path_runs_and_is_named():
    code = (
        "import sys; sys.modules['khe_stage.daemon.khe._kernel'] = None\n"  # as if it had not been built
        "from khe_stage.daemon.khe import kernel, textbook as T\n"
        "pk, skd, skh = T.gen(64)\n"
        "k = kernel.make(pk, skd=skd)\n"
        "m = pow(pk.g0, 5, pk.p)\n"
        "assert k.dec(T.enc(pk, m)) == m\n"
        "print(type(k).__name__, '|', kernel.name())\n"
    )
    r = _python(code)
    assert r.returncode == 0, r.stderr
    impl, name = (s.strip() for s in r.stdout.split("|"))
    assert impl == "FastKHE" and name.startswith("gmpy2 (compiled kernel not built")


@needs_kernel
def test_the_pure_path_can_be_chosen_and_an_unknown_choice_is_refused():
    from khe_stage.daemon.khe import textbook

    pk, skd, _ = textbook.gen(64)
    assert type(kernel.make(pk, skd=skd, choice=kernel.GMPY2)).__name__ == "FastKHE"
    assert type(kernel.make(pk, skd=skd, choice=kernel.Choice("c", "mpn"))).__name__ == "KernelKHE"
    assert kernel.make(pk, skd=skd, choice=kernel.Choice("c", "mpn")).arith == "mpn"
    assert "crypto.kernel: gmpy2" in kernel.name(kernel.GMPY2)
    for bad in ({"kernel": "fast"}, {"arith": "avx"}):
        with pytest.raises(ValueError, match="unknown"):
            kernel.Choice(**bad)


def test_the_config_chooses_the_kernel_and_refuses_an_unknown_one(tmp_path, keyset, caplog):
    import logging

    from helpers import write_config
    from khe_stage.daemon.ops import config
    from khe_stage.daemon.plant.service import make_plant_loop

    with pytest.raises(config.ConfigError, match="crypto.kernel: expected one of auto, c, gmpy2"):
        config.validate({"crypto": {"kernel": "fast"}})
    with pytest.raises(config.ConfigError, match="crypto.arith"):
        config.validate({"crypto": {"arith": "avx512"}})
    cfg = write_config(tmp_path, keyset=keyset, crypto={"kernel": "gmpy2"})
    with caplog.at_level(logging.INFO, logger="khe_stage.daemon"):
        loop, _ = make_plant_loop(config.load(cfg))
    assert type(loop.crypto.khe).__name__ == "FastKHE"
    assert "KHE kernel: gmpy2" in caplog.text and loop.summary()["kernel"].startswith("gmpy2")


def test_the_daemon_names_its_kernel_at_start_up(tmp_path, keyset, caplog):
    import logging

    from helpers import write_config
    from khe_stage.daemon.ops import config
    from khe_stage.daemon.plant.service import make_plant_loop

    cfg = write_config(tmp_path, keyset=keyset)
    with caplog.at_level(logging.INFO, logger="khe_stage.daemon"):
        loop, _ = make_plant_loop(config.load(cfg))
    assert f"KHE kernel: {kernel.name()}" in caplog.text
    assert type(loop.crypto.khe).__name__ == ("KernelKHE" if kernel.compiled_available() else "FastKHE")


def _element_or_junk(pk):
    big = st.integers(min_value=-(2**300), max_value=2**300)
    near = st.sampled_from([0, 1, 2, pk.p - 1, pk.p, pk.p + 1, -1, 2 ** (8 * pk.width), 2 ** (8 * pk.width) - 1])
    member = st.integers(min_value=1, max_value=pk.q - 1).map(lambda k: pow(pk.g0, k, pk.p))
    return st.one_of(big, near, member, st.just(True), st.just(1.0), st.just("7"), st.none())


@needs_kernel
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_kernel_and_pure_path_agree_on_arbitrary_ciphertexts(keyset, data):
    # What an adversary can put on the wire, and what a buggy caller can pass: both paths, and the
    # oracle, give the same answer for each, and neither raises.
    from khe_stage.daemon.khe.fast import FastKHE

    pk, skd, skh = keyset
    honest = T.enc(pk, pow(pk.g0, 9, pk.p))
    eta = st.one_of(st.binary(min_size=0, max_size=40), st.just(honest.eta), st.just(bytearray(honest.eta)), st.integers())
    fields = st.tuples(_element_or_junk(pk), _element_or_junk(pk), _element_or_junk(pk), _element_or_junk(pk), eta)
    mutated = st.builds(lambda i, v: honest._replace(**{("x0", "x1", "eps", "pi_hat", "eta")[i]: v}),
                        st.integers(0, 3), _element_or_junk(pk))
    cts = data.draw(st.lists(st.one_of(fields, mutated, st.just(honest), st.none(), st.just((1, 2))), min_size=1, max_size=6))
    k_plant, f_plant = kernel.KernelKHE(pk, skd=skd), FastKHE(pk, skd=skd)
    k_ctrl, f_ctrl = kernel.KernelKHE(pk, skh=skh), FastKHE(pk, skh=skh)
    oracle = [T.dec(pk, skd, c) for c in cts]
    assert k_plant.dec_many(cts) == f_plant.dec_many(cts) == oracle
    kv, fv = k_ctrl.verify_many(cts), f_ctrl.verify_many(cts)
    assert [v is BOTTOM for v in kv] == [v is BOTTOM for v in fv]
    assert [(v.t0, v.t1) for v in kv if v is not BOTTOM] == [(v.t0, v.t1) for v in fv if v is not BOTTOM]


@pytest.fixture(scope="module")
def groups_by_length():
    """Kernel groups at several key lengths (limb counts 1 to 6), with their public keys."""
    out = []
    for bits in (40, 64, 120, 200, 320, 384):
        pk, _, _ = T.gen(bits)
        bases = [pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1]
        out.append((pk, kernel._kernel.Group(pk.p, bases, GAMMA_DOMAIN, F_DOMAIN, 8)))
    return out


@needs_kernel
@settings(max_examples=120, deadline=None)
@given(data=st.data())
def test_decs_shared_squaring_chain_gives_pows_results(groups_by_length, data):
    # dec_dh raises one x0 to four exponents over one squaring chain (Yao's method); exponents up to
    # the argument limit 2^(8·width) also cover the mpz_powm fallback beyond the chain's range.
    pk, g = data.draw(st.sampled_from(groups_by_length))
    p, q, top = pk.p, pk.q, 2 ** (8 * pk.width) - 1
    exponent = st.one_of(st.integers(0, q - 1), st.integers(0, top), st.sampled_from([0, 1, 2, 15, 16, q - 1, q, top]))
    x0 = pow(pk.g0, data.draw(st.integers(1, q - 1)), p)
    eps = pow(pk.g0, data.draw(st.integers(1, q - 1)), p)
    alpha, kappa_hat, tau0, tau1, kappa_inv = (data.draw(exponent) for _ in range(5))
    x1, pi_hat = pow(x0, alpha, p), pow(x0, kappa_hat, p)
    delta = g.gamma(x0, x1, eps, pi_hat)
    eta = g.f(pow(x0, (tau0 + delta * tau1) % q, p))
    ct = T.Ciphertext(x0, x1, eps, pi_hat, eta)
    assume_dh = x1 in range(1, p) and pow(x1, q, p) == 1 and pow(pi_hat, q, p) == 1
    got = g.dec_dh([ct], alpha, kappa_hat, tau0, tau1, kappa_inv)[0]
    if assume_dh:
        assert got == eps * pow(x0, kappa_inv, p) % p
    wrong = g.dec_dh([ct._replace(x1=x1 * pk.g0 % p)], alpha, kappa_hat, tau0, tau1, kappa_inv)[0]
    assert wrong is False  # not a DH pair under α: the caller's general path


def _cpu_flags() -> set:
    """The CPU's feature flags as /proc/cpuinfo lists them (empty where it does not)."""
    try:
        return set(next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")).split())
    except (OSError, StopIteration):
        return set()


@needs_kernel
@pytest.mark.parametrize("flags, constant, arith, refusal", [({"bmi2", "adx"}, "MULX", "mulx", "BMI2 and ADX"),
                                                             ({"avx512f", "avx512ifma"}, "IFMA", "ifma", "AVX512IFMA")])
def test_each_fast_product_runs_wherever_the_cpu_has_it(flags, constant, arith, refusal):
    # So that their equality tests below never skip silently on an x86-64 CI machine.
    if flags <= _cpu_flags() and os.uname().machine == "x86_64":
        assert getattr(kernel._kernel, constant) == 1
    p = 2**255 - 19  # four 64-bit limbs, five 52-bit ones: both products apply
    if getattr(kernel._kernel, constant):
        assert kernel._kernel.Group(p, None, GAMMA_DOMAIN, F_DOMAIN, 8, arith=arith).arith == arith
    else:
        with pytest.raises(ValueError, match=refusal):
            kernel._kernel.Group(p, None, GAMMA_DOMAIN, F_DOMAIN, 8, arith=arith)


@needs_kernel
def test_the_default_is_the_fastest_product_and_the_lanes_end_at_258_bits():
    default = kernel._kernel.Group(2**255 - 19, None, GAMMA_DOMAIN, F_DOMAIN, 8).arith
    assert default == ("ifma" if kernel._kernel.IFMA else "mulx" if kernel._kernel.MULX else "mpn")
    with pytest.raises(ValueError, match="at most 258 bits"):  # five 52-bit limbs with 4p < 2^260
        kernel._kernel.Group(2**258 + 1, None, GAMMA_DOMAIN, F_DOMAIN, 8, arith="ifma")  # 259 bits


def _groups_on(moduli, ariths) -> list:
    """(p, bases, {arith: Group}) for each modulus, with six squares as bases (in G for any odd prime p)."""
    out = []
    for p in moduli:
        bases = [pow(3 + k, 2, p) for k in range(6)]
        out.append((p, bases, {a: kernel._kernel.Group(p, bases, GAMMA_DOMAIN, F_DOMAIN, 4, arith=a) for a in ariths}))
    return out


def _draw_group(data, fixture):
    """One of a fixture's (p, bases, groups), drawn, with strategies for elements of G (the
    squares of 1 … p − 1, the extremes among them) and for exponents below q (0, 1, digit
    boundaries and q − 1 among them)."""
    p, bases, groups = data.draw(st.sampled_from(fixture))
    q = (p - 1) // 2
    element = st.one_of(st.integers(1, p - 1), st.sampled_from([1, 2, p - 2, p - 1])).map(lambda v: pow(v, 2, p))
    exponent = st.one_of(st.integers(0, q - 1), st.sampled_from([0, 1, 2, 15, 16, 17, q - 2, q - 1]))
    return p, q, bases, groups, element, exponent


@pytest.fixture(scope="module")
def mulx_width_groups():
    """Both Montgomery products on moduli of 2 to 6 limbs (the MULX product's widths), each at
    the edges of its size, where the carries of t < 2p differ: just above 2^(64(n−1)), the keys'
    own lengths (120, 160, 200, 320, 384 bits), and just below 2^(64n − 1) and 2^(64n)."""
    import gmpy2

    moduli = [int(gmpy2.next_prime(2**64)), T.gen(120)[0].p, int(gmpy2.prev_prime(2**127)), int(gmpy2.prev_prime(2**128)),
              int(gmpy2.next_prime(2**128)), T.gen(160)[0].p, int(gmpy2.prev_prime(2**191)), int(gmpy2.prev_prime(2**192)),
              int(gmpy2.next_prime(2**192)), T.gen(200)[0].p, int(gmpy2.prev_prime(2**255)), int(gmpy2.prev_prime(2**256)),
              int(gmpy2.next_prime(2**256)), T.gen(320)[0].p, int(gmpy2.prev_prime(2**319)), int(gmpy2.prev_prime(2**320)),
              int(gmpy2.next_prime(2**320)), T.gen(384)[0].p, int(gmpy2.prev_prime(2**383)), int(gmpy2.prev_prime(2**384))]
    return _groups_on(moduli, ("mpn", "mulx") if kernel._kernel.MULX else ("mpn",))


@pytest.fixture(scope="module")
def lane_groups():
    """The mpn product and the eight IFMA lanes on moduli at the lanes' edges: L limbs of 52 bits
    hold p < 2^(52L − 2), so just below 2^(52L − 2) and just above 2^(52(L−1) − 2) for L = 1 … 5,
    and the keys' own lengths (120, 160, 200 bits)."""
    import gmpy2

    moduli = [int(gmpy2.prev_prime(2**50))]
    for L in range(2, 6):
        moduli += [int(gmpy2.next_prime(2 ** (52 * (L - 1) - 2))), int(gmpy2.prev_prime(2 ** (52 * L - 2)))]
    moduli += [T.gen(120)[0].p, T.gen(160)[0].p, T.gen(200)[0].p]
    return _groups_on(moduli, ("mpn", "ifma") if kernel._kernel.IFMA else ("mpn",))


@needs_kernel
def test_lane_groups_use_the_lanes(lane_groups):
    assert all(g.arith == a for _p, _bases, groups in lane_groups for a, g in groups.items())


@needs_kernel
@settings(max_examples=120, deadline=None)
@given(data=st.data())
def test_batches_on_the_lanes_equal_pow_and_the_scalar_path(lane_groups, data):
    # Batches of 1 to 19 (whole and part-filled vectors of eight), every lane with its own base and
    # δ, some ciphertexts falsified in each way Dec and verify tell apart: each result against
    # Python's pow, and the lanes' whole answer equal to the scalar path's.
    p, q, _bases, groups, element, exponent = _draw_group(data, lane_groups)
    alpha, kappa_hat, tau0, tau1, kappa_inv = (data.draw(exponent) for _ in range(5))
    kt = [data.draw(exponent) for _ in range(4)]
    n = data.draw(st.integers(1, 19))
    g0 = groups["mpn"]
    cts, want_dec = [], []
    for _ in range(n):
        x0, eps = data.draw(element), data.draw(element)
        x1, pi_hat = pow(x0, alpha, p), pow(x0, kappa_hat, p)
        delta = g0.gamma(x0, x1, eps, pi_hat)
        eta = g0.f(pow(x0, (tau0 + delta * tau1) % q, p))
        how = data.draw(st.sampled_from(["good", "good", "good", "eta", "pi_hat", "x1", "shape"]))
        if how == "good":
            cts.append((x0, x1, eps, pi_hat, eta))
            want_dec.append(eps * pow(x0, kappa_inv, p) % p)
        elif how == "eta":
            cts.append((x0, x1, eps, pi_hat, bytes(32)))
            want_dec.append(None)
        elif how == "pi_hat":
            cts.append((x0, x1, eps, pi_hat * 4 % p, eta))
            want_dec.append(None if pi_hat * 4 % p != pi_hat else eps * pow(x0, kappa_inv, p) % p)
        elif how == "x1":  # not a DH pair: the caller's general path (False) unless it is one after all
            cts.append((x0, x1 * 4 % p, eps, pi_hat, eta))
            want_dec.append(False if x1 * 4 % p != x1 else eps * pow(x0, kappa_inv, p) % p)
        else:
            cts.append((0, x1, eps, pi_hat, eta))
            want_dec.append(None)
    for name, g in groups.items():
        assert g.dec_dh(cts, alpha, kappa_hat, tau0, tau1, kappa_inv) == want_dec, name
    # verify: η = f(T0 T1^δ) under k̃ for the ciphertexts drawn to carry it, Dec's η for the others
    tagged, want_ver = [], []
    for c in cts:
        t0 = pow(c[0], kt[0], p) * pow(c[1], kt[1], p) % p
        t1 = pow(c[0], kt[2], p) * pow(c[1], kt[3], p) % p
        if c[0] and data.draw(st.booleans()):
            c = c[:4] + (g0.f(t0 * pow(t1, g0.gamma(*c[:4]), p) % p),)
        tagged.append(c)
        want_ver.append((t0, t1) if c[0] and g0.f(t0 * pow(t1, g0.gamma(*c[:4]), p) % p) == c[4] else None)
    for name, g in groups.items():
        assert g.verify(tagged, *kt) == want_ver, name
    # Eval's online half on a batch: each item against pow, and against one `eval` at a time
    items = [[data.draw(element) for _ in range(12)] for _ in range(n)]
    want = []
    for it in items:
        xs = [a * b % p for a, b in zip(it[:4], it[6:10])]
        d = g0.gamma(*xs)
        want.append((*xs, g0.f(it[4] * it[10] % p * pow(it[5] * it[11] % p, d, p) % p)))
    for name, g in groups.items():
        assert g.eval_many(items) == want, name
        assert [g.eval(*it) for it in items[:2]] == want[:2], name


@needs_kernel
def test_mulx_width_groups_use_the_product_asked_for(mulx_width_groups):
    for _p, _bases, groups in mulx_width_groups:
        assert {a: g.arith for a, g in groups.items()} == {a: a for a in groups}
    # five and six limbs: MULX by default where the CPU has it, except where the lanes still apply
    # (257 and 258 bits are five limbs of 64 bits but fit the lanes: an IFMA host gave ifma here)
    for p in (2**257 - 93, 2**320 - 197, 2**383 - 187):
        lanes = kernel._kernel.IFMA and p.bit_length() <= 258
        want = "ifma" if lanes else ("mulx" if kernel._kernel.MULX else "mpn")
        assert kernel._kernel.Group(p, None, GAMMA_DOMAIN, F_DOMAIN, 8).arith == want, p.bit_length()
    for p in (T.gen(64)[0].p, 2**384 + 231):  # one limb, seven limbs: the general path only (and the lanes)
        assert kernel._kernel.Group(p, None, GAMMA_DOMAIN, F_DOMAIN, 8, arith="mpn").arith == "mpn"
        lanes = kernel._kernel.IFMA and p.bit_length() <= 258
        assert kernel._kernel.Group(p, None, GAMMA_DOMAIN, F_DOMAIN, 8).arith == ("ifma" if lanes else "mpn")
        with pytest.raises(ValueError, match="2 to 6 limbs"):
            kernel._kernel.Group(p, None, GAMMA_DOMAIN, F_DOMAIN, 8, arith="mulx")


@needs_kernel
@settings(max_examples=160, deadline=None)
@given(data=st.data())
def test_every_operation_at_2_to_6_limbs_equals_pow_with_either_product(mulx_width_groups, data):
    # Fixed-base powers (randomizers, Enc), the shared chain (Dec), the two chains of verify and
    # the windowed power of Eval, each against Python's pow, on both Montgomery products.
    p, q, bases, groups, element, exponent = _draw_group(data, mulx_width_groups)
    e, x0, eps = data.draw(exponent), data.draw(element), data.draw(element)
    k = data.draw(st.sampled_from([0, 5]))
    alpha, kappa_hat, tau0, tau1, kappa_inv = (data.draw(exponent) for _ in range(5))
    kt = [data.draw(exponent) for _ in range(4)]
    x1, pi_hat = pow(x0, alpha, p), pow(x0, kappa_hat, p)
    prepared = [data.draw(element) for _ in range(6)]
    right = [data.draw(element) for _ in range(6)]
    for g in groups.values():
        assert g.pow_fixed(k, e) == pow(bases[k], e % q, p)
        # Dec over the shared chain
        delta = g.gamma(x0, x1, eps, pi_hat)
        eta = g.f(pow(x0, (tau0 + delta * tau1) % q, p))
        assert g.dec_dh([(x0, x1, eps, pi_hat, eta)], alpha, kappa_hat, tau0, tau1, kappa_inv) == [eps * pow(x0, kappa_inv, p) % p]
        # verify: T0 = x0^k̃00 x1^k̃01, T1 = x0^k̃10 x1^k̃11, and η = f(T0 T1^δ)
        t0 = pow(x0, kt[0], p) * pow(x1, kt[1], p) % p
        t1 = pow(x0, kt[2], p) * pow(x1, kt[3], p) % p
        good = (x0, x1, eps, pi_hat, g.f(t0 * pow(t1, delta, p) % p))
        assert g.verify([good, good[:4] + (bytes(32),)], *kt) == [(t0, t1), None]
        # Eval's online half: products, then η = f(T0 T0' (T1 T1')^δ)
        xs = [a * b % p for a, b in zip(prepared[:4], right[:4])]
        d = g.gamma(*xs)
        eta = g.f(prepared[4] * right[4] % p * pow(prepared[5] * right[5] % p, d, p) % p)
        assert g.eval(*prepared, *right) == (*xs, eta)


@pytest.fixture(scope="module")
def keysets_past_256_bits():
    """Key sets of five and six limbs (320 and 384 bits, the widest MULX products) and the kernel of
    each arithmetic it has for them here."""
    from test_kernel_sanitizers import kernels_for

    out = []
    for bits in (320, 384):
        pk, skd, skh = T.gen(bits)
        out.append((pk, skd, skh, kernels_for(pk, skd=skd), kernels_for(pk, skh=skh)))
    return out


@needs_kernel
def test_five_and_six_limbs_equal_the_oracle_on_the_same_inputs(keysets_past_256_bits):
    # Enc and Eval with the oracle's ω give the oracle's ciphertexts, bit for bit, on every arithmetic;
    # Dec gives its plaintexts, and a tampered ciphertext is ⊥ on each.
    import secrets

    for pk, skd, skh, plants, ctrls in keysets_past_256_bits:
        if kernel._kernel.MULX:
            assert "mulx" in plants and "mulx" in ctrls, pk.bits
        p, q = pk.p, pk.q
        for arith, plant in plants.items():
            ctrl = ctrls[arith]
            ms = [pow(pk.g0, 1 + secrets.randbelow(q - 1), p) for _ in range(3)]
            ws = [secrets.randbelow(q) for _ in range(5)]
            cts = [plant.enc(m, plant.randomizer_from_omega(w)) for m, w in zip(ms, ws)]
            assert [tuple(c) for c in cts] == [tuple(T.enc(pk, m, w)) for m, w in zip(ms, ws)], (pk.bits, arith)
            ver = ctrl.verify_many(cts)
            product = ctrl.eval_prepared(ctrl.prepare(ver[0], ctrl.randomizer_from_omega(ws[3])), ver[1])
            many = ctrl.eval_prepared_many([(ctrl.prepare(ver[1], ctrl.randomizer_from_omega(ws[4])), ver[2])])[0]
            assert tuple(product) == tuple(T.eval_(pk, skh, cts[0], cts[1], ws[3])), (pk.bits, arith)
            assert tuple(many) == tuple(T.eval_(pk, skh, cts[1], cts[2], ws[4])), (pk.bits, arith)
            want = ms + [ms[0] * ms[1] % p, ms[1] * ms[2] % p]
            assert plant.dec_many(cts + [product, many]) == want == [T.dec(pk, skd, c) for c in cts + [product, many]], (pk.bits, arith)
            bad = [cts[0]._replace(eta=bytes(32)), cts[0]._replace(pi_hat=cts[0].pi_hat * pk.g0 % p),
                   cts[0]._replace(x1=cts[0].x1 * pk.g0 % p), cts[0]._replace(x0=p - cts[0].x0)]
            assert plant.dec_many(bad) == [BOTTOM] * 4 == [T.dec(pk, skd, c) for c in bad], (pk.bits, arith)
            assert ctrl.verify_many(bad) == [BOTTOM] * 4, (pk.bits, arith)


@needs_kernel
def test_prepare_many_is_randomizers_then_prepare_at_every_width(keyset, keysets_past_256_bits):
    # Eval's offline half in one kernel call equals the pure path's randomizer-then-prepare for the
    # same ω, on every arithmetic, and its Evals are the oracle's ciphertexts.
    import secrets

    from khe_stage.daemon.khe.fast import FastKHE
    from test_kernel_sanitizers import kernels_for

    pk120, skd120, skh120 = keyset
    sets = [(pk120, skd120, skh120, None, kernels_for(pk120, skh=skh120))] + list(keysets_past_256_bits)
    for pk, _skd, skh, _plants, ctrls in sets:
        p, q = pk.p, pk.q
        pure = FastKHE(pk, skh=skh)
        cts = [T.enc(pk, pow(pk.g0, 1 + secrets.randbelow(q - 1), p)) for _ in range(3)]
        ws = [secrets.randbelow(q) for _ in range(5)] + [0, q - 1]
        lefts = [pure.verify(cts[k % 3]) for k in range(len(ws))]
        want = [tuple(pure.prepare(v, pure.randomizer_from_omega(w))) for v, w in zip(lefts, ws)]
        assert [tuple(x) for x in pure.prepare_many(lefts, ws)] == want
        for arith, ctrl in ctrls.items():
            got = ctrl.prepare_many(ctrl.verify_many([v.c for v in lefts]), ws)
            assert [tuple(x) for x in got] == want, (pk.bits, arith)
            product = ctrl.eval_prepared(got[0], ctrl.verify(cts[1]))
            assert tuple(product) == tuple(T.eval_(pk, skh, cts[0], cts[1], ws[0])), (pk.bits, arith)
            fresh = ctrl.prepare_many(lefts[:2])  # its own ω: different randomizers, the same operand
            assert fresh[0].source is lefts[0].c and fresh[0].x0 != fresh[1].x0
            assert ctrl.prepare_many([]) == []


@needs_kernel
def test_prepared_refuses_what_is_not_its_input(group):
    pk, groups = group
    g = groups[8]
    ok = (pk.g0, pk.g1, pk.s, pk.s_hat, pk.g0, pk.g1)
    with pytest.raises(ValueError, match="one left operand for each"):
        g.prepared([1, 2], [ok])
    with pytest.raises(ValueError, match="x0, x1"):
        g.prepared([1], [ok[:5]])
    for bad in (-1, pk.p << 8, "x", 1.5, None, True):
        with pytest.raises(ValueError):
            g.prepared([1], [ok[:2] + (bad,) + ok[3:]])
        with pytest.raises(ValueError):
            g.prepared([bad], [ok])
    with pytest.raises(TypeError):
        g.prepared(5, [ok])
    with pytest.raises(TypeError):
        g.prepared([1], [5])

    class Shrinks:  # an ω whose __index__ empties the lists being read
        def __index__(self):
            ws.clear()
            lefts.clear()
            return 3

    ws, lefts = [Shrinks(), 4], [ok, ok]
    out = g.prepared(ws, lefts)
    assert out == [tuple(b * pow(base, e, pk.p) % pk.p for b, base in zip(ok, (pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1)))
                   for e in (3, 4)]


@needs_kernel
def test_the_arith_argument_is_checked():
    with pytest.raises(ValueError, match="arith"):
        kernel._kernel.Group(2**255 - 19, None, GAMMA_DOMAIN, F_DOMAIN, 8, arith="fast")


@pytest.fixture(scope="module")
def keyset40():
    """A 40-bit key set: every element is exactly a float too (53-bit mantissa), so a float field
    holds the right value and only the field rule can refuse it."""
    return T.gen(40)


def _representations(v: int) -> dict:
    """v written as each kind of object a caller might pass, with whether it counts as an integer."""
    import decimal
    from fractions import Fraction

    import gmpy2
    import numpy as np

    class Index:  # an integer type of a caller's own: has __index__
        def __index__(self):
            return v

    return {"int": (v, True), "mpz": (gmpy2.mpz(v), True), "numpy.int64": (np.int64(v), True), "__index__": (Index(), True),
            "float": (float(v), False), "numpy.float64": (np.float64(v), False), "Fraction": (Fraction(v), False),
            "Decimal": (decimal.Decimal(v), False), "str": (str(v), False)}


def test_one_field_rule_on_the_pure_path_and_in_the_kernel(keyset40):
    # A float, Fraction, Decimal or str field holding exactly the right value is refused (⊥) by the
    # oracle, the pure path and the kernel alike; int, mpz, numpy and __index__ integers are taken.
    from khe_stage.daemon.khe import validate
    from khe_stage.daemon.khe.fast import FastKHE

    pk, skd, skh = keyset40
    m = pow(pk.g0, 77, pk.p)
    honest = T.enc(pk, m)
    paths = {"gmpy2": (FastKHE(pk, skd=skd), FastKHE(pk, skh=skh))}
    if kernel.compiled_available():
        paths["c-gmp"] = (kernel.KernelKHE(pk, skd=skd), kernel.KernelKHE(pk, skh=skh))
    for field in ("x0", "x1", "eps", "pi_hat"):
        for kind, (value, integer) in _representations(getattr(honest, field)).items():
            c = honest._replace(**{field: value})
            want = m if integer else BOTTOM
            assert (validate.ciphertext(c) is not None) == integer, (field, kind)
            assert T.dec(pk, skd, c) == want, (field, kind, "oracle")
            for name, (plant, ctrl) in paths.items():
                assert plant.dec_many([c]) == [want], (field, kind, name)
                assert plant.well_formed(c) == integer, (field, kind, name)
                assert (ctrl.verify(c) is not BOTTOM) == integer, (field, kind, name)


def test_bool_fields_are_never_elements(keyset40):
    # True == 1 is an element of G, but a bool is never a ciphertext's field: refused by every path
    from khe_stage.daemon.khe.fast import FastKHE

    pk, skd, skh = keyset40
    eta = T.enc(pk, pow(pk.g0, 5, pk.p)).eta
    c = (True, True, True, True, eta)
    assert not T.well_formed(pk, c) and not FastKHE(pk, skd=skd).well_formed(c)
    assert not FastKHE(pk, skd=skd).well_formed((1, True, 1, 1, eta)) and FastKHE(pk, skd=skd).well_formed((1, 1, 1, 1, eta))
    if kernel.compiled_available():
        assert kernel.KernelKHE(pk, skh=skh).verify_many([c, (1, True, 1, 1, eta)]) == [BOTTOM, BOTTOM]
