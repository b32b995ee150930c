"""The compiled kernel's header promises that no input makes it crash.  Here is every misuse that
once did, each answered by a Python exception or a Python answer:

- a list (of ciphertexts, ω, Eval items, bases) emptied by an ``__index__`` that the kernel runs
  while it converts the list's items: the kernel reads a snapshot (a tuple) taken first;
- a ``bytearray`` η resized by such an ``__index__``: η is copied before any integer is converted;
- a ``Group`` made by ``Group.__new__`` without ``__init__``, and one whose ``__init__`` failed:
  every method raises RuntimeError instead of using half-set numbers (p = 0, no tables);
- ``__init__`` called again, on a ready Group or from inside its own ``__init__``: refused.

Each case runs in its own Python process, so that a crash fails that case instead of killing
pytest.  The same cases run under AddressSanitizer in `test_kernel_sanitizers.py`, which also
catches a read of freed memory that happens not to crash.

    python tests/test_kernel_misuse.py [--kernel PATH/_kernel…so] CASE|all
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve()
CASES = {}


def case(fn):
    CASES[fn.__name__] = fn
    return fn


def load_kernel(path: str) -> None:
    """Make `khe.kernel` use the kernel built at ``path`` (a sanitizer build) instead of the installed one."""
    import importlib.util

    import khe_stage.daemon.khe as package

    spec = importlib.util.spec_from_file_location("khe_stage.daemon.khe._kernel", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    package._kernel = module


class Meddler:
    """An integer whose ``__index__`` (which the kernel calls to convert it) first empties every
    list and resizes every bytearray in ``victims``: what a buggy or hostile caller can do."""

    def __init__(self, value: int, *victims):
        self.value = value
        self.victims = victims

    def __index__(self):
        for v in self.victims:
            if isinstance(v, bytearray):
                v.extend(bytes(1 << 16))  # grows: the buffer moves and the old one is freed
                del v[:]
            else:
                v.clear()
        return self.value


def _setup(bits: int = 64):
    from khe_stage.daemon.khe import kernel
    from khe_stage.daemon.khe import textbook as T

    pk, skd, skh = T.gen(bits)
    plant = kernel.KernelKHE(pk, skd=skd)
    return pk, skd, skh, plant, plant._group, plant._dec_exponents, plant._kt_int


def _honest(pk, n: int):
    from khe_stage.daemon.khe import textbook as T

    ms = [pow(pk.g0, 3 + k, pk.p) for k in range(n)]
    return ms, [T.enc(pk, m) for m in ms]


@case
def dec_list_emptied_while_parsed():
    pk, skd, skh, plant, g, exps, kt = _setup()
    ms, cts = _honest(pk, 6)
    cts = list(cts)
    x0 = cts[0][0]
    cts[0] = (Meddler(x0, cts), *cts[0][1:])  # empties the list the kernel is reading
    got = g.dec_dh(cts, *exps)
    assert len(got) == 6 and got[1:] == ms[1:] and got[0] == ms[0], got  # the snapshot's answers


@case
def verify_list_emptied_while_parsed():
    pk, skd, skh, plant, g, exps, kt = _setup()
    ms, cts = _honest(pk, 6)
    cts = [list(c) for c in cts]  # lists inside a list: both are copied before conversion
    inner = cts[2]
    cts[2][1] = Meddler(cts[2][1], cts, inner)
    got = g.verify(cts, *kt)
    assert len(got) == 6 and all(t is not None for t in got), got


@case
def bytearray_eta_resized_while_parsed():
    pk, skd, skh, plant, g, exps, kt = _setup()
    ms, cts = _honest(pk, 3)
    eta = bytearray(cts[0].eta)
    c = (Meddler(cts[0].x0, eta), cts[0].x1, cts[0].eps, cts[0].pi_hat, eta)
    assert g.dec_dh([c, *cts[1:]], *exps) == ms  # η as it was when it was read
    eta2 = bytearray(cts[1].eta)
    c2 = (cts[1].x0, Meddler(cts[1].x1, eta2), cts[1].eps, cts[1].pi_hat, eta2)
    assert g.verify([c2], *kt)[0] is not None


@case
def randomizers_list_emptied_while_parsed():
    pk, skd, skh, plant, g, exps, kt = _setup()
    omegas = [5, 6, 7, 8]
    omegas[1] = Meddler(6, omegas)
    got = g.randomizers(omegas)
    assert [r[0] for r in got] == [pow(pk.g0, w, pk.p) for w in (5, 6, 7, 8)]


@case
def prepared_lists_emptied_while_parsed():
    pk, skd, skh, plant, g, exps, kt = _setup()
    lefts = [[pow(pk.g0, k + j, pk.p) for j in range(6)] for k in range(1, 5)]
    omegas = [5, 6, 7, 8]
    want = g.prepared(list(omegas), [list(v) for v in lefts])
    inner = lefts[2]
    lefts[2][4] = Meddler(lefts[2][4], lefts, inner, omegas)  # empties both outer lists and the item itself
    assert g.prepared(omegas, lefts) == want
    omegas2 = [5, 6, 7, 8]
    omegas2[3] = Meddler(8, omegas2)
    assert g.prepared(omegas2, [list(v) for v in want]) == [tuple(b * r % pk.p for b, r in zip(w, rnd))
                                                           for w, rnd in zip(want, g.randomizers([5, 6, 7, 8]))]


@case
def eval_items_emptied_while_parsed():
    pk, skd, skh, plant, g, exps, kt = _setup()
    items = [[pow(pk.g0, k + j, pk.p) for j in range(12)] for k in range(1, 5)]
    want = g.eval_many([list(it) for it in items])
    inner = items[1]
    items[1][3] = Meddler(items[1][3], items, inner)  # empties the outer list and the item itself
    assert g.eval_many(items) == want
    xs = [pow(pk.g0, k, pk.p) for k in range(1, 6)]
    xs[0] = Meddler(xs[0], xs)
    assert g.powmod_list(xs, 3) == [pow(pow(pk.g0, k, pk.p), 3, pk.p) for k in range(1, 6)]


@case
def group_bases_emptied_while_parsed():
    from khe_stage.daemon.khe import kernel
    from khe_stage.daemon.khe.types import F_DOMAIN, GAMMA_DOMAIN

    pk, *_ = _setup()
    bases = [pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1]
    bases[0] = Meddler(pk.g0, bases)
    g = kernel._kernel.Group(pk.p, bases, GAMMA_DOMAIN, F_DOMAIN, 4)
    assert g.pow_fixed(5, 3) == pow(pk.s_tilde1, 3, pk.p)


def _every_method_refuses(g) -> None:
    calls = [lambda: g.randomizers([1]), lambda: g.prepared([1], [[1] * 6]), lambda: g.pow_fixed(0, 1), lambda: g.enc(1, 1, 1, 1, 1, 1, 1),
             lambda: g.verify([(1, 1, 1, 1, bytes(32))], 1, 1, 1, 1), lambda: g.eval(*[1] * 12),
             lambda: g.eval_many([[1] * 12]), lambda: g.dec_dh([(1, 1, 1, 1, bytes(32))], 1, 1, 1, 1, 1),
             lambda: g.powmod_list([1], 1), lambda: g.gamma(0, 0, 0, 0), lambda: g.f(0)]
    for call in calls:
        try:
            call()
        except RuntimeError as exc:
            assert "not initialised" in str(exc), exc
        else:
            raise AssertionError("a Group that was never initialised answered")


@case
def group_made_without_init():
    from khe_stage.daemon.khe import kernel

    _every_method_refuses(kernel._kernel.Group.__new__(kernel._kernel.Group))


@case
def group_whose_init_failed():
    from khe_stage.daemon.khe import kernel
    from khe_stage.daemon.khe.types import F_DOMAIN, GAMMA_DOMAIN

    pk, *_ = _setup(200)
    bad = [pk.g0, pk.g1, pk.s, pk.p - 1, pk.s_tilde0, pk.s_tilde1]  # p − 1 is not in G: fails at base 3
    g = kernel._kernel.Group.__new__(kernel._kernel.Group)
    for args in ((pk.p, bad, GAMMA_DOMAIN, F_DOMAIN), (pk.p, None, GAMMA_DOMAIN, F_DOMAIN, 0), (pk.p - 1, None, GAMMA_DOMAIN, F_DOMAIN),
                 (-pk.p, None, GAMMA_DOMAIN, F_DOMAIN), (pk.p, None, GAMMA_DOMAIN, F_DOMAIN, 8, "mulx" if pk.bits > 256 else "x")):
        try:
            g.__init__(*args)
        except ValueError:
            pass
        else:
            raise AssertionError(f"__init__{args!r} succeeded")
        _every_method_refuses(g)
    # what a failed __init__ leaves is clean: a good one may follow
    g.__init__(pk.p, [pk.g0, pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1], GAMMA_DOMAIN, F_DOMAIN, 4)
    assert g.pow_fixed(0, 7) == pow(pk.g0, 7, pk.p)


@case
def init_again_is_refused():
    from khe_stage.daemon.khe import kernel
    from khe_stage.daemon.khe.types import F_DOMAIN, GAMMA_DOMAIN

    pk, skd, skh, plant, g, exps, kt = _setup()
    small = kernel._kernel.Group.__new__(kernel._kernel.Group)
    small.__init__(7, None, GAMMA_DOMAIN, F_DOMAIN)
    try:
        g.__init__(7, None, GAMMA_DOMAIN, F_DOMAIN)  # a 3-bit p under a 64-bit group's tables
    except RuntimeError:
        pass
    else:
        raise AssertionError("a second __init__ was accepted")
    ms, cts = _honest(pk, 2)
    assert g.dec_dh(cts, *exps) == ms  # unchanged

    # and from inside __init__ (a base's __index__ calls it again): the inner call is refused, the
    # outer one goes on
    g2 = kernel._kernel.Group.__new__(kernel._kernel.Group)
    seen = []

    class Reenter:
        def __index__(self):
            try:
                g2.__init__(7, None, GAMMA_DOMAIN, F_DOMAIN)
            except RuntimeError as exc:
                seen.append(str(exc))
            return pk.g0

    g2.__init__(pk.p, [Reenter(), pk.g1, pk.s, pk.s_hat, pk.s_tilde0, pk.s_tilde1], GAMMA_DOMAIN, F_DOMAIN, 4)
    assert seen and "initialised once" in seen[0]
    assert g2.pow_fixed(0, 9) == pow(pk.g0, 9, pk.p)


@case
def odd_fields_are_bottom():
    # what the header lists: wrong types, negative or too-wide integers, a short η — ⊥, not an error
    pk, skd, skh, plant, g, exps, kt = _setup()
    ms, cts = _honest(pk, 1)
    c = cts[0]

    class Raises:
        def __index__(self):
            raise KeyError("no")

    junk = [None, (1, 2), "abcde", b"abcde", 5, c._replace(eta=c.eta[:31]), c._replace(x0=-c.x0), c._replace(x0=1 << 4096),
            c._replace(x1=float(c.x1)), c._replace(eps=True), c._replace(pi_hat=Raises()), iter([1, 2, 3, 4, 5])]
    assert g.dec_dh(junk, *exps) == [None] * len(junk)
    assert g.verify(junk, *kt) == [None] * len(junk)


def _run(args, env=None, timeout=120):
    return subprocess.run([sys.executable, str(HERE), *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


@pytest.mark.parametrize("name", sorted(CASES))
def test_misuse_is_an_exception_or_an_answer_never_a_crash(name):
    # (imported here, not at the top: run as a script, `--kernel` must load its kernel first)
    from khe_stage.daemon.khe import kernel

    if not kernel.compiled_available():
        pytest.skip(kernel.name())
    r = _run([name])
    assert r.returncode == 0 and r.stdout.strip().endswith(f"{name}: survived"), (
        f"exit {r.returncode} (a negative one is the signal that killed it)\n{r.stdout}\n{r.stderr[-3000:]}")


def main(argv) -> int:
    if argv[:1] == ["--kernel"]:
        load_kernel(argv[1])
        argv = argv[2:]
    names = sorted(CASES) if argv == ["all"] else argv
    for name in names:
        CASES[name]()
        print(f"{name}: survived", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
