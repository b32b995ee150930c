"""ψ̌ = Dcd(Dec+(Eval(Enc(Φ̄), Enc(ξ̄)))) against plaintext Φξ and between the two implementations."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from khe_stage.daemon.encrypted import engines
from khe_stage.daemon.encrypted import matrix
from khe_stage.daemon.khe import textbook as T
from khe_stage.daemon.control.design import PAPER_PHI

GP, GX = 10**15, 10**16


@pytest.fixture(scope="module")
def paper_setup(keyset):
    pk, skd, skh = keyset
    enc_phi = matrix.encrypt_matrix(pk, PAPER_PHI, GP)
    return pk, skd, skh, enc_phi


def run_fast(pk, skd, skh, enc_phi, xi, rows=None):
    plant = engines.PlantCrypto(pk, skd, GP, GX, len(xi))
    engine = engines.ControllerEngine(pk, skh, enc_phi)
    engine.refill()
    enc_xi = plant.encrypt_xi(xi)
    vxi = engine.verify_xi(enc_xi)
    psi = {i: engine.evaluate_row(i, vxi) for i in (rows or range(engine.m))}
    return plant.dec_plus(psi), enc_xi, psi, engine, plant


xis = st.lists(st.floats(min_value=-1.0, max_value=1.0, allow_nan=False), min_size=7, max_size=7)


@settings(max_examples=15, deadline=None)
@given(xi=xis)
def test_paper_phi_encrypted_matches_plaintext_within_the_quantization_bound(paper_setup, xi):
    pk, skd, skh, enc_phi = paper_setup
    res, *_ = run_fast(pk, skd, skh, enc_phi, xi)
    assert res.ok
    exact = np.array(PAPER_PHI) @ np.array(xi)
    bound = matrix.quantization_bound(PAPER_PHI, xi, GP, GX)
    for i in range(6):
        # quantization, plus the float rounding of the plaintext product itself
        assert abs(res.values[i] - exact[i]) <= bound[i] + 1e-15 * (1 + abs(exact[i])) * 8


@settings(max_examples=10, deadline=None)
@given(
    phi=st.lists(st.lists(st.floats(min_value=-500, max_value=500, allow_nan=False), min_size=3, max_size=3), min_size=2, max_size=4),
    xi=st.lists(st.floats(min_value=-10, max_value=10, allow_nan=False), min_size=3, max_size=3),
)
def test_random_phi_and_xi(keyset, phi, xi):
    pk, skd, skh = keyset
    matrix.check_overflow(pk.q, phi, 10**8, 10**8, [10.0] * 3)  # this configuration cannot overflow
    enc_phi = matrix.encrypt_matrix(pk, phi, 10**8)
    plant = engines.PlantCrypto(pk, skd, 10**8, 10**8, 3)
    engine = engines.ControllerEngine(pk, skh, enc_phi)
    vxi = engine.verify_xi(plant.encrypt_xi(xi))
    res = plant.dec_plus({i: engine.evaluate_row(i, vxi) for i in range(len(phi))})
    exact = np.array(phi) @ np.array(xi)
    bound = matrix.quantization_bound(phi, xi, 10**8, 10**8)
    for i in range(len(phi)):
        assert abs(res.values[i] - exact[i]) <= bound[i] + 1e-12 * (1 + abs(exact[i]))


def test_fast_and_textbook_decrypt_to_identical_values(paper_setup):
    pk, skd, skh, enc_phi = paper_setup
    xi = [0.003, -0.01, 0.05, -0.2, 0.07, 0.05, 0.047]
    fast, enc_xi, psi_fast, *_ = run_fast(pk, skd, skh, enc_phi, xi)
    psi_text = matrix.eval_product_textbook(pk, skh, enc_phi.cts, enc_xi)
    oracle = matrix.dec_plus_textbook(pk, skd, psi_text, GP * GX)
    assert fast.values == oracle.values and not fast.bottoms and not oracle.bottoms
    # and the oracle's Dec+ accepts every product the optimised Eval made
    assert matrix.dec_plus_textbook(pk, skd, [psi_fast[i] for i in range(6)], GP * GX).values == oracle.values


@pytest.mark.parametrize("i,j,t", [(6, 1, 2), (5, 5, 2), (1, 6, 1), (3, 7, 2)])
def test_a_falsified_phi_component_is_named_by_eval(paper_setup, i, j, t):
    pk, skd, skh, enc_phi = paper_setup
    xi = [0.0] * 7
    plant = engines.PlantCrypto(pk, skd, GP, GX, 7)
    engine = engines.ControllerEngine(pk, skh, matrix.EncryptedMatrix([list(r) for r in enc_phi.cts], enc_phi.gamma, enc_phi.fingerprint))
    engine.refill()
    engine.phi = [[list(pair) for pair in row] for row in engine.phi]
    c = engine.phi[i - 1][j - 1][t - 1]
    engine.phi[i - 1][j - 1][t - 1] = c._replace(eps=c.eps * 4 % pk.p)  # λ = 4 ∈ G
    vxi = engine.verify_xi(plant.encrypt_xi(xi))
    res = plant.dec_plus({r: engine.evaluate_row(r, vxi) for r in range(6)})
    assert res.bottoms == [(i, j, t, "eval")]
    assert res.values[i - 1] is None
    assert all(res.values[r] is not None for r in range(6) if r != i - 1)
    # and the textbook agrees on the component
    psi = matrix.eval_product_textbook(pk, skh, engine.phi, plant.encrypt_xi(xi))
    assert matrix.dec_plus_textbook(pk, skd, psi, GP * GX).bottoms == [(i, j, t, "eval")]


def test_restoring_the_component_restores_the_product(paper_setup):
    pk, skd, skh, enc_phi = paper_setup
    engine = engines.ControllerEngine(pk, skh, matrix.EncryptedMatrix([[list(p) for p in r] for r in enc_phi.cts], enc_phi.gamma, enc_phi.fingerprint))
    plant = engines.PlantCrypto(pk, skd, GP, GX, 7)
    good = engine.phi[4][4][1]
    engine.phi[4][4][1] = good._replace(eps=good.eps * 9 % pk.p)
    vxi = engine.verify_xi(plant.encrypt_xi([0.1] * 7))
    assert plant.dec_plus({4: engine.evaluate_row(4, vxi)}).bottoms == [(5, 5, 2, "eval")]
    engine.phi[4][4][1] = good
    vxi = engine.verify_xi(plant.encrypt_xi([0.1] * 7))
    assert plant.dec_plus({4: engine.evaluate_row(4, vxi)}).ok


def test_a_falsified_psi_component_is_named_by_dec(paper_setup):
    pk, skd, skh, enc_phi = paper_setup
    res, enc_xi, psi, engine, plant = run_fast(pk, skd, skh, enc_phi, [0.01] * 7)
    row = list(psi[5])
    c = row[2][0]
    row[2] = (c._replace(eps=c.eps * 4 % pk.p), row[2][1])
    psi[5] = row
    res = plant.dec_plus(psi)
    assert res.bottoms == [(6, 3, 1, "dec")]


def test_a_falsified_xi_component_fails_every_product_it_enters(paper_setup):
    pk, skd, skh, enc_phi = paper_setup
    plant = engines.PlantCrypto(pk, skd, GP, GX, 7)
    engine = engines.ControllerEngine(pk, skh, enc_phi)
    enc_xi = plant.encrypt_xi([0.02] * 7)
    c = enc_xi[6][1]
    enc_xi[6] = (enc_xi[6][0], c._replace(eps=c.eps * 4 % pk.p))
    vxi = engine.verify_xi(enc_xi)
    res = plant.dec_plus({i: engine.evaluate_row(i, vxi) for i in range(6)})
    assert sorted(res.bottoms) == [(i, 7, 2, "eval") for i in range(1, 7)]


def test_overflow_check_accepts_the_paper_and_names_the_breaking_component(keyset):
    pk, _, _ = keyset
    used = matrix.check_overflow(pk.q, PAPER_PHI, GP, GX, [2.0] * 7)
    assert 0 < used < 1
    with pytest.raises(matrix.OverflowRisk, match=r"Φ_53 · ξ_3"):
        matrix.check_overflow(pk.q, PAPER_PHI, GP, GX, [1.0, 1.0, 1e6, 1.0, 1.0, 1.0, 1.0])
    with pytest.raises(matrix.OverflowRisk, match="ξ_1"):
        matrix.check_overflow(2**50, PAPER_PHI, GP, GX, [1.0] * 7)


def test_overflow_bound_is_tight(keyset):
    # For a 40-bit key, find the largest bound the check accepts and show a value just past it wraps.
    pk, skd, skh = T.gen(40)
    phi = [[3.0]]
    gp, gx = 10, 10
    b = 1.0
    while True:
        try:
            matrix.check_overflow(pk.q, phi, gp, gx, [b * 2])
            b *= 2
        except matrix.OverflowRisk:
            break
    enc_phi = matrix.encrypt_matrix(pk, phi, gp)
    plant = engines.PlantCrypto(pk, skd, gp, gx, 1)
    engine = engines.ControllerEngine(pk, skh, enc_phi)
    ok = plant.dec_plus({0: engine.evaluate_row(0, engine.verify_xi(plant.encrypt_xi([b])))})
    assert ok.values[0] == pytest.approx(3.0 * b)
    too_big = pk.q / (30 * 10) * 1.5  # z(Φ)·z(ξ) = 30 · 10·x > q
    wrapped = plant.dec_plus({0: engine.evaluate_row(0, engine.verify_xi(plant.encrypt_xi([too_big])))})
    assert wrapped.values[0] != pytest.approx(3.0 * too_big)


def test_enc_phi_file_round_trip_and_key_set_check(tmp_path, paper_setup, small_keyset):
    pk, skd, skh, enc_phi = paper_setup
    path = tmp_path / "phi.enc.json"
    enc_phi.save(path)
    back = matrix.EncryptedMatrix.load(path, pk)
    assert back.cts == [[tuple(p) for p in r] for r in enc_phi.cts] and back.gamma == enc_phi.gamma
    with pytest.raises(ValueError, match="key set"):
        matrix.EncryptedMatrix.load(path, small_keyset[0])
    path.write_text("{not json")
    with pytest.raises(ValueError, match="cannot load"):
        matrix.EncryptedMatrix.load(path, pk)


def test_refill_finishes_while_a_component_is_falsified(paper_setup):
    # The controller refills in idle time until refill() says it is done; a falsified component
    # (nothing to prepare) must not keep it busy forever.
    pk, skd, skh, enc_phi = paper_setup
    engine = engines.ControllerEngine(pk, skh, matrix.EncryptedMatrix([[list(p) for p in r] for r in enc_phi.cts], enc_phi.gamma, enc_phi.fingerprint))
    assert engine.refill()
    c = engine.phi[4][4][1]
    engine.phi[4][4][1] = c._replace(eps=c.eps * 4 % pk.p)
    engine.evaluate_row(4, engine.verify_xi(engines.PlantCrypto(pk, skd, GP, GX, 7).encrypt_xi([0.1] * 7)))
    calls = 0
    while not engine.refill(budget=4):
        calls += 1
        assert calls < 10


def _sums_by(engine, plant, rows, cols, enc_xi, by_column):
    """Per-row exact sums of one answer, its parts' ⊥ lists, and the parts' shapes."""
    acc, lists, shapes = {}, [], []
    for part, last, bottoms, out in engine.answer(rows, cols, enc_xi, by_column=by_column):
        part_cols = [cols[part]] if by_column else cols
        res = plant.dec_plus(out, part_cols)
        for i, v in res.acc.items():
            acc[i] = v if i not in acc else (None if v is None or acc[i] is None else acc[i] + v)
        lists.append(sorted(bottoms))
        shapes.append((part, last, sorted(out), [len(p) for p in out.values()]))
    return acc, lists, shapes


def test_an_answer_by_column_sums_to_the_answer_by_row_and_to_the_oracle(paper_setup):
    # The pre-evaluation's reply order (protocol: EVAL order 1): a part per column, every row in
    # it; the rows' sums over the parts are the sums by row, exactly, and the oracle's.
    pk, skd, skh, enc_phi = paper_setup
    plant = engines.PlantCrypto(pk, skd, GP, GX, 7)
    engine = engines.ControllerEngine(pk, skh, enc_phi)
    xi = [0.011, -0.02, 0.3, 0.0, -0.7, 0.05, 0.012]
    rows, cols = [5, 0, 1, 2, 3, 4], [0, 1, 2, 3, 4, 5]
    enc_xi = plant.encrypt_xi([xi[j] for j in cols])
    by_row, _, row_shapes = _sums_by(engine, plant, rows, cols, enc_xi, False)
    by_col, _, col_shapes = _sums_by(engine, plant, rows, cols, enc_xi, True)
    assert by_col == by_row and None not in by_col.values()
    oracle = matrix.dec_plus_textbook(pk, skd, [[pair for q, pair in enumerate(r) if q in cols] for r in enc_phi.cts], 1)  # shape only
    assert set(oracle.acc) == set(by_col)
    want = {i: sum(PAPER_PHI[i][j] * xi[j] for j in cols) for i in rows}
    assert all(abs(plant.value(by_col[i]) - want[i]) < 1e-6 for i in rows)
    assert col_shapes == [(q, q == 5, sorted(rows), [1] * 6) for q in range(6)]  # all rows, one pair, per part
    if engine.group_rows:  # the IFMA kernel: u alone, then the other rows together
        assert row_shapes == [(0, False, [5], [6]), (1, True, [0, 1, 2, 3, 4], [6] * 5)]
    else:
        assert row_shapes == [(q, q == 5, [i], [6]) for q, i in enumerate(rows)]
    engine.group_rows = False
    _, _, single = _sums_by(engine, plant, rows, cols, plant.encrypt_xi([xi[j] for j in cols]), False)
    assert single == [(q, q == 5, [i], [6]) for q, i in enumerate(rows)]


def test_by_column_a_falsified_xi_is_named_from_its_own_part_on(paper_setup):
    # Each column's ξ is verified just before its products: the parts before it cannot know, the
    # ⊥ list grows from its part on, and only its products fail.
    pk, skd, skh, enc_phi = paper_setup
    plant = engines.PlantCrypto(pk, skd, GP, GX, 7)
    engine = engines.ControllerEngine(pk, skh, enc_phi)
    cols = [0, 1, 2, 3, 4, 5]
    enc_xi = plant.encrypt_xi([0.02] * 6)
    c = enc_xi[3][0]
    enc_xi[3] = (c._replace(eps=c.eps * 4 % pk.p), enc_xi[3][1])
    acc, lists, _ = _sums_by(engine, plant, list(range(6)), cols, enc_xi, True)
    named = sorted((i, 4, 1) for i in range(1, 7))
    assert lists[:3] == [[], [], []] and lists[3:] == [named] * 3
    assert all(v is None for v in acc.values())  # every row has a product of column 4 in it


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_the_loops_dec_plus_is_the_oracles_on_every_kind_of_failure(paper_setup, data):
    # The plant's Dec+ (sum_row written out for the loop) against the oracle's, whole results
    # compared: values, exact sums, plaintexts and every ⊥ in order, with ⊥ from Eval, ⊥ from Dec,
    # a sign component that decodes to neither 1, 2 nor 4, and column subsets.
    from khe_stage.daemon.khe.types import BOTTOM

    pk, skd, skh, enc_phi = paper_setup
    xi = data.draw(st.lists(st.floats(min_value=-1.0, max_value=1.0, allow_nan=False), min_size=7, max_size=7))
    _, _, psi, _, plant = run_fast(pk, skd, skh, enc_phi, xi)
    cols = sorted(data.draw(st.sets(st.integers(0, 6), min_size=1, max_size=7)))
    rows = sorted(data.draw(st.sets(st.integers(0, 5), min_size=1, max_size=6)))
    sign_of_8 = T.enc(pk, pow(8, 1, pk.p) if pow(8, (pk.p - 1) // 2, pk.p) == 1 else pk.p - 8)  # |ζ| = 8: a decoding failure
    part = {}
    for i in rows:
        row = []
        for j in cols:
            pair = list(psi[i][j])
            for t in range(2):
                kind = data.draw(st.sampled_from(["ok"] * 6 + ["eval", "dec", "decode"]))
                if kind == "eval":
                    pair[t] = BOTTOM
                elif kind == "dec":
                    pair[t] = pair[t]._replace(eta=bytes(32))
                elif kind == "decode" and t == 0:
                    pair[t] = sign_of_8
            row.append(tuple(pair))
        part[i] = row
    got = plant.dec_plus(part, cols)
    full = [[(BOTTOM, BOTTOM)] * 7 for _ in range(6)]
    for i in rows:
        for q, j in enumerate(cols):
            full[i][j] = part[i][q]
    want = matrix.dec_plus_textbook(pk, skd, [[full[i][j] for j in cols] for i in range(6)], GP * GX, rows=rows)
    relabel = {q + 1: j + 1 for q, j in enumerate(cols)}  # the oracle numbers the given columns 1, 2, …
    assert got.bottoms == [(i, relabel[j], t, w) for i, j, t, w in want.bottoms]
    assert got.values == want.values and got.acc == want.acc
    assert got.plains == {(i, j, t): BOTTOM if part[i][q][t] is BOTTOM else T.dec(pk, skd, part[i][q][t])
                          for i in rows for q, j in enumerate(cols) for t in range(2)}
