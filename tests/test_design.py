"""Φ from parameters, against the numbers the paper prints."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from khe_stage.daemon.control import analysis
from khe_stage.daemon.ops import config
from khe_stage.daemon.control import design

CONFIG = Path(__file__).resolve().parents[1] / "config"

# The paper's printed Φ (section "Positioning Control System for Linear Stage"), four decimals.
PRINTED_PHI = [
    [0, 0, 0, 0, 0, 1, -1],
    [0, 1, 0, 0, 0, 0.01, -0.01],
    [-0.0039, 0.0003, -1.7118, 0.0085, 0, 0.0195, 2.6923],
    [-0.7194, 0.0600, -199.2800, 0.7118, 0, 3.5976, 195.6824],
    [0, 0, 380.4456, 0, 1, 0, -380.4456],
    [-3, 0.25, 0, 0, 1, 15.0025, -15.0025],
]


def test_built_phi_equals_the_printed_phi_to_four_decimals():
    Phi = config.controller_design(config.load(CONFIG / "sim-dob-pid.yaml")).Phi
    assert Phi.shape == (6, 7)
    assert np.array_equal(np.round(Phi, 4), np.array(PRINTED_PHI, dtype=float))


def test_the_printed_c_d_formula_would_not_give_the_printed_phi():
    # Without L_x in C_d's y column (as the paper's C_d formula reads), Φ_37 and Φ_47 change.
    P = design.PAPER_PARAMETERS
    k = P["Kp"] + P["Ki"] * P["Ts"] + P["Kd"] / P["Ts"]
    as_printed = -np.array(P["Bp"]) * k
    assert not np.allclose(np.round(as_printed, 4), [2.6923, 195.6824])


def test_zoh_reproduces_the_printed_plant_matrices():
    Ap, Bp, Cp = design.zoh_plant(28.288, 34.0, 0.01)
    assert np.array_equal(np.round(Ap, 4), [[1, 0.0085], [0, 0.7118]])
    assert np.array_equal(np.round(Bp, 4), [0.0013, 0.2398])
    assert list(Cp) == [1, 0]


def test_zoh_matches_a_fine_numerical_integration():
    # Integrate the continuous plant for one period with a constant current and compare.
    K, a, T = 28.288, 34.0, 0.01
    Ap, Bp, _ = design.zoh_plant(K, a, T)
    x, v, h = 0.01, 0.2, T / 100000
    for _ in range(100000):
        x, v = x + v * h, v + (-a * v + K * 0.7) * h
    assert np.allclose(Ap @ [0.01, 0.2] + Bp * 0.7, [x, v], rtol=1e-4)


def test_conventional_pid_phi_is_3_by_4():
    d = design.paper_pid()
    assert np.allclose(d.Phi, [[0, 0, 1, -1], [0, 1, 0.01, -0.01], [-3, 0.25, 15.0025, -15.0025]])


def test_phi_runs_the_pid_law():
    # u = Kp e + Ki w + Kd (e − e(t−1))/Ts.  The printed matrices integrate w(t) = w(t−1) + Ts e(t)
    # (D_c's Ki·Ts term), although the paper's prose says e(t−1): the matrices are followed.
    d = design.paper_pid()
    x = np.zeros(2)
    e_prev, w = 0.0, 0.0
    for r, y in [(1.0, 0.0), (1.0, 0.2), (0.5, 0.4), (0.0, 0.1)]:
        psi = d.Phi @ np.concatenate([x, [r, y]])
        e = r - y
        w_now = w + 0.01 * e
        assert psi[2] == pytest.approx(12 * e + 0.25 * w_now + 0.03 * (e - e_prev) / 0.01)
        x, e_prev, w = psi[:2], e, w_now


def analyze(*extra):
    out = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "analyze", "--config", str(CONFIG / "sim-dob-pid.yaml"), "--json", *extra],
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out)


def test_analyze_nominal_case1_case2():
    nominal = analyze()
    assert len(nominal["eigenvalues_abs"]) == 7 and nominal["stable"]
    assert np.round(nominal["phi"], 4).tolist() == np.array(PRINTED_PHI, float).tolist()
    assert not analyze("--scale", "5,5,2")["stable"]  # case 2: Φ55 × 2 destabilizes
    assert analyze("--scale", "6,1,12")["stable"]  # case 1: Φ61 × 12 stays stable


def test_closed_loop_matrix_by_hand_for_a_scalar_loop():
    # Plant x+ = x + u, y = x; controller u = −0.5 y (no state: a 1×2 Φ has n = 0 ... use n = 1
    # with a dead state): Φ = [[0, 0, 0], [0, 0, −0.5]] → loop eigenvalues {0.5, 0}.
    Phi = [[0.0, 0.0, 0.0], [0.0, 0.0, -0.5]]
    M = analysis.closed_loop_matrix(Phi, [[1.0]], [1.0], [1.0])
    assert sorted(abs(np.linalg.eigvals(M))) == pytest.approx([0.0, 0.5])
    assert not analysis.analyze(analysis.scaled(Phi, 2, 3, 5.0), [[1.0]], [1.0], [1.0])["stable"]  # 1 − 2.5


def test_scale_outside_phi_is_a_clear_error():
    r = subprocess.run([sys.executable, "-m", "khe_stage.tools.cli", "analyze", "--config", str(CONFIG / "sim-dob-pid.yaml"), "--scale", "9,1,2"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "outside" in r.stderr
