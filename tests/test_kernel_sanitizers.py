"""The kernel built with AddressSanitizer and UndefinedBehaviorSanitizer, run on real work.

Where gcc can build and run ``-fsanitize=address,undefined`` code (else the tests skip and say
why), `_kernel.c` is compiled into a temporary directory, and three things run in a subprocess
with the sanitizer runtime preloaded (Python itself is not instrumented; ``PYTHONMALLOC=malloc``
sends the kernel's PyMem_Malloc blocks through ASan's allocator, so that their edges are watched
too):

1. the kernel's known-answer vectors (`tests/test_vectors.py`: every key length, every arithmetic,
   the must-fail cases);
2. `workload`: at key lengths from 40 to 3072 bits (each limb count of the MULX products and of
   the IFMA lanes, both sides of each edge, the first lengths past the lanes' 258 bits, the
   published 1536-, 2048- and 3072-bit groups), with every arithmetic the kernel offers at that
   length, Enc/verify/Eval/Dec of honest ciphertexts against the textbook oracle and the pure
   gmpy2 path, and each kind of tampering (η, each element, outside G, non-DH pairs, wrong π̂,
   wrong types and lengths) answered alike by all paths;
3. the misuse cases of `tests/test_kernel_misuse.py`.

Any sanitizer report fails the test (``halt_on_error``, and its stderr is searched as well).
Run by hand:

    python tests/test_kernel_sanitizers.py --kernel PATH/_kernel…so workload [BITS…]
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

HERE = Path(__file__).resolve()
REPO = HERE.parent.parent

# (key length, trials): many where a trial is cheap, one where the oracle takes seconds.
SIZES = [(40, 6), (64, 6), (65, 4), (120, 6), (128, 4), (129, 4), (192, 4), (193, 3), (200, 4), (256, 4), (257, 3),
         (258, 3), (259, 3), (262, 3), (320, 3), (321, 2), (384, 2), (385, 2), (512, 2), ("rfc3526-1536", 1),
         ("rfc3526-2048", 1), ("rfc3526-3072", 1)]
REPORT_MARKS = ("ERROR: AddressSanitizer", "ERROR: LeakSanitizer", "runtime error:", "SUMMARY: UndefinedBehaviorSanitizer")


# ---- the workload (runs in the sanitized subprocess) ----------------------------------------------
def kernels_for(pk, skd=None, skh=None) -> dict:
    """A KernelKHE per arithmetic the kernel has for this key here ("mpn" always; "mulx" at 2–6
    limbs with BMI2/ADX; "ifma" up to 258 bits with AVX-512 IFMA), each on its own Group.  Above
    512 bits the fixed-base tables have 4-bit windows, not 8: the same code, built 8× faster."""
    import copy

    from khe_stage.daemon.khe import kernel
    from khe_stage.daemon.khe.types import F_DOMAIN, GAMMA_DOMAIN

    window = kernel.WINDOW_BITS if pk.bits <= 512 else 4
    first = kernel.KernelKHE(pk, skh=skh, skd=skd, window=window)
    out = {first.arith: first}
    bases = [pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1]
    for arith in ("mpn", "mulx", "ifma"):
        if arith in out:
            continue
        try:
            group = kernel._kernel.Group(pk.p, bases, GAMMA_DOMAIN, F_DOMAIN, window, arith=arith)
        except ValueError:
            continue  # this product does not apply at this length or on this CPU
        k = copy.copy(first)
        k._group, k.arith, k.batch_width = group, group.arith, 8 if group.arith == "ifma" else 1
        out[arith] = k
    return out


ACCEPTED = 3  # the one variant below that is the same ciphertext (η as a bytearray)


def tampered(pk, c) -> list:
    """Each way a ciphertext can be wrong, all ⊥ on every path but `ACCEPTED`."""
    p, w = pk.p, pk.width
    flip = bytes([c.eta[0] ^ 1]) + c.eta[1:]
    return [
        c._replace(eta=flip), c._replace(eta=c.eta[:31]), c._replace(eta=c.eta + b"\0"), c._replace(eta=bytearray(c.eta)),
        c._replace(eps=c.eps * pk.g0 % p), c._replace(pi_hat=c.pi_hat * pk.g0 % p),  # wrong π̂ (a DH pair still)
        c._replace(x1=c.x1 * pk.g0 % p),                                            # not a DH pair
        c._replace(x0=p - c.x0), c._replace(x1=p - c.x1), c._replace(eps=p - c.eps), c._replace(pi_hat=p - c.pi_hat),  # outside G
        c._replace(x0=0), c._replace(x0=p), c._replace(x1=p + c.x1), c._replace(pi_hat=1 << (8 * w)), c._replace(eps=-c.eps),
        c._replace(x1=float(c.x1) if c.x1 < 2**1000 else 2.0**1000), c._replace(pi_hat=True), c._replace(x0=str(c.x0)), c[:4], None,
    ]


def workload_at(pk, skd, skh, trials: int, oracle_trials: int) -> int:
    """Interop and tamper trials at one key set; returns the number of checks made."""
    import secrets

    from khe_stage.daemon.khe import textbook as T
    from khe_stage.daemon.khe.fast import FastKHE
    from khe_stage.daemon.khe.types import BOTTOM

    plants, ctrls = kernels_for(pk, skd=skd), kernels_for(pk, skh=skh)
    f_plant, f_ctrl = FastKHE(pk, skd=skd), FastKHE(pk, skh=skh)
    p, checks = pk.p, 0
    for trial in range(trials):
        oracle = trial < oracle_trials
        ms = [pow(pk.g0, 1 + secrets.randbelow(pk.q - 1), p) for _ in range(3)]
        for arith, plant in plants.items():
            ctrl = ctrls[arith]
            cts = [plant.enc(m, r) for m, r in zip(ms, plant.randomizers(len(ms)))]
            small = pk.bits <= 512  # above, the oracle runs once per check, not on every ciphertext (seconds each)
            cts.append(T.enc(pk, ms[0]) if oracle and small else f_plant.enc(ms[0], f_plant.randomizer_from_omega(secrets.randbelow(pk.q))))
            want = ms + ms[:1]
            assert plant.dec_many(cts) == want, arith
            if oracle:
                assert [T.dec(pk, skd, c) for c in cts[:2 if small else 1]] == want[:2 if small else 1], arith
            ver = ctrl.verify_many(cts)
            fver = f_ctrl.verify_many(cts)
            assert all(v is not BOTTOM for v in ver) and [(v.t0, v.t1) for v in ver] == [(v.t0, v.t1) for v in fver], arith
            product = ctrl.eval_(ver[0], ver[1], ctrl.randomizers(1)[0])
            many = ctrl.eval_prepared_many([(ctrl.prepare_many([ver[1]])[0], ver[2])])[0]  # the engines' offline call
            assert plant.dec_many([product, many]) == [ms[0] * ms[1] % p, ms[1] * ms[2] % p], arith
            if oracle:
                assert T.dec(pk, skd, product) == ms[0] * ms[1] % p, arith
            # tampering: every path the same answer; the oracle's where it runs
            bad = tampered(pk, cts[trial % len(cts)])
            got = plant.dec_many(bad)
            assert got == f_plant.dec_many(bad), arith
            m = want[trial % len(cts)]
            assert got == [m if k == ACCEPTED else BOTTOM for k in range(len(bad))], arith
            if oracle and small:  # (above, the expected answers stand in for the oracle's)
                assert got == [T.dec(pk, skd, b) for b in bad], arith
            assert [v is BOTTOM for v in ctrl.verify_many(bad)] == [v is BOTTOM for v in f_ctrl.verify_many(bad)], arith
            # batches of every length up to 19 (whole and part-filled vectors of eight on the lanes)
            n = 1 + (trial * 7 + len(arith)) % 19
            mix = [(cts + bad)[k % (len(cts) + len(bad))] for k in range(n)]
            assert plant.dec_many(mix) == f_plant.dec_many(mix), arith
            checks += 8 + len(bad)
    return checks


def _key(size):
    """A key set: generated (a key length) or on a published group (its name).  The oracle's Gen
    runs on gmpy2 numbers for the published groups (its pow on Python ints takes seconds at 3072
    bits); the keys are then made plain ints, for the oracle's Dec to run on."""
    import dataclasses

    import gmpy2

    from khe_stage.daemon.khe import group
    from khe_stage.daemon.khe import textbook as T

    if not isinstance(size, str):
        return T.gen(size)
    pk, skd, _ = T.gen(p=gmpy2.mpz(group.published_safe_prime(size)))
    pk = dataclasses.replace(pk, **{k: int(v) for k, v in vars(pk).items()})
    skd = dataclasses.replace(skd, **{k: int(v) for k, v in vars(skd).items()})
    return pk, skd, skd.homomorphic_key


def workload(sizes) -> None:
    import time

    for size, trials in sizes:
        t0 = time.perf_counter()
        pk, skd, skh = _key(size)
        oracle = trials if pk.bits <= 512 else 1
        checks = workload_at(pk, skd, skh, trials, oracle)
        print(f"{pk.bits} bits ({size}): {checks} checks in {time.perf_counter() - t0:.1f} s", flush=True)


# ---- the tests ---------------------------------------------------------------------------------
def _sanitizer_env(tmp_path_factory):
    """(path of the sanitized kernel, the environment to run it in), or pytest.skip with the reason."""
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("no gcc: the sanitizer build needs it")
    include = sysconfig.get_paths()["include"]
    if not Path(include, "Python.h").exists():
        pytest.skip(f"no Python.h in {include}")
    runtimes = []
    for lib in ("libasan.so", "libubsan.so"):
        found = subprocess.run([gcc, f"-print-file-name={lib}"], capture_output=True, text=True).stdout.strip()
        if not os.path.isabs(found) or not os.path.exists(found):
            pytest.skip(f"gcc has no {lib} (install libasan and libubsan for gcc)")
        runtimes.append(found)
    out = tmp_path_factory.mktemp("asan") / f"_kernel{sysconfig.get_config_var('EXT_SUFFIX')}"
    build = subprocess.run([gcc, "-shared", "-fPIC", "-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=address,undefined",
                            "-fno-sanitize-recover=undefined", f"-I{include}", str(REPO / "daemon/khe/_kernel.c"), "-lgmp",
                            "-o", str(out)], capture_output=True, text=True)
    if build.returncode != 0:
        if "gmp.h" in build.stderr or "-lgmp" in build.stderr or "sanitize" in build.stderr:
            pytest.skip(f"the sanitizer build is not possible here: {build.stderr.strip()[-300:]}")
        pytest.fail(f"the kernel does not build with the sanitizers:\n{build.stderr[-3000:]}")
    env = {**os.environ, "LD_PRELOAD": " ".join(runtimes), "PYTHONMALLOC": "malloc",
           "ASAN_OPTIONS": "detect_leaks=0:halt_on_error=1:detect_stack_use_after_return=1",
           "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}
    probe = subprocess.run([sys.executable, "-c", "pass"], env=env, capture_output=True, text=True, timeout=60)
    if probe.returncode != 0:
        pytest.skip(f"Python does not start with the sanitizer runtime preloaded: {probe.stderr.strip()[-300:]}")
    return out, env


@pytest.fixture(scope="module")
def sanitized(tmp_path_factory):
    return _sanitizer_env(tmp_path_factory)


def _run_sanitized(sanitized, args, timeout=300):
    kernel_path, env = sanitized
    r = subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    reports = [m for m in REPORT_MARKS if m in r.stderr]
    assert r.returncode == 0 and not reports, f"exit {r.returncode}, {reports}\n{r.stdout[-2000:]}\n{r.stderr[-6000:]}"
    return r


def test_the_known_answer_vectors_under_the_sanitizers(sanitized):
    code = (f"import sys; sys.path.insert(0, {str(HERE.parent)!r})\n"
            "from test_kernel_misuse import load_kernel\n"
            f"load_kernel({str(sanitized[0])!r})\n"
            "from khe_stage.daemon.khe import kernel\n"
            f"assert kernel._kernel.__file__ == {str(sanitized[0])!r}, kernel._kernel.__file__\n"
            "import pytest\n"
            # the kernel's cases only (the textbook and gmpy2 ones do not run the kernel)
            "sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', 'tests/test_vectors.py', '-k', 'c-gmp']))\n")
    r = _run_sanitized(sanitized, ["-c", code])
    assert " passed" in r.stdout and "skipped" not in r.stdout, r.stdout[-2000:]


def test_interop_and_tampering_from_40_to_3072_bits_under_the_sanitizers(sanitized):
    r = _run_sanitized(sanitized, [str(HERE), "--kernel", str(sanitized[0]), "workload"])
    assert [line.split(" bits")[0] for line in r.stdout.splitlines()] == [
        str(s if isinstance(s, int) else int(s.split("-")[1])) for s, _ in SIZES], r.stdout


def test_the_misuse_cases_under_the_sanitizers(sanitized):
    r = _run_sanitized(sanitized, [str(HERE.parent / "test_kernel_misuse.py"), "--kernel", str(sanitized[0]), "all"])
    assert r.stdout.count(": survived") >= 10, r.stdout


def main(argv) -> int:
    sys.path.insert(0, str(HERE.parent))
    from test_kernel_misuse import load_kernel

    if argv[:1] == ["--kernel"]:
        load_kernel(argv[1])
        argv = argv[2:]
    if argv[:1] == ["workload"]:
        sizes = [(int(b) if b.isdigit() else b, 2) for b in argv[1:]] or SIZES
        workload(sizes)
        return 0
    print(__doc__)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
