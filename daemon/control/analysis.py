"""Closed-loop analysis of plant and controller, and of a falsified Φ.

With the controller in Φ form (ψ = Φξ, ξ = [x; r; y]) and the plant x_p(t+1) = A_p x_p + B_p u,
y = C_p x_p, the loop with r = 0 has state [x_p; x] and, writing Φ = [[A, B_r, B_y], [C, D_r, D_y]],

    x_p(t+1) = (A_p + B_p D_y C_p) x_p + B_p C x
    x(t+1)   = B_y C_p x_p + A x

It is stable iff the spectral radius of that matrix is below 1.  Falsifying Φ_IJ by λ (the paper's
parameter attack, multiplying the ciphertext of Φ̄_IJ^2 by λ) is modelled by Φ_IJ ← λ Φ_IJ.
"""
from __future__ import annotations

import numpy as np


def closed_loop_matrix(Phi, Ap, Bp, Cp) -> np.ndarray:
    """The (n_p + n) × (n_p + n) matrix of the loop with r = 0, for Φ of shape (n+1) × (n+2)."""
    Phi, Ap, Bp, Cp = (np.asarray(v, float) for v in (Phi, Ap, Bp, Cp))
    n = Phi.shape[0] - 1
    if Phi.shape[1] != n + 2:
        raise ValueError(f"Φ must be (n+1)×(n+2) with ξ = [x; r; y], got {Phi.shape}")
    A, By = Phi[:n, :n], Phi[:n, n + 1]
    C, Dy = Phi[n, :n], Phi[n, n + 1]
    Bp = Bp.reshape(-1, 1)
    top = np.hstack([Ap + Dy * Bp @ Cp.reshape(1, -1), Bp @ C.reshape(1, -1)])
    bottom = np.hstack([np.outer(By, Cp), A])
    return np.vstack([top, bottom])


def scaled(Phi, i: int, j: int, lam: float) -> np.ndarray:
    """Φ with component (i, j) (1-based, as Φ_ij in the paper) multiplied by λ."""
    out = np.array(Phi, dtype=float)
    if not (1 <= i <= out.shape[0] and 1 <= j <= out.shape[1]):
        raise ValueError(f"component ({i}, {j}) is outside Φ of shape {out.shape}")
    out[i - 1, j - 1] *= lam
    return out


def analyze(Phi, Ap, Bp, Cp) -> dict:
    """{'phi', 'eigenvalues_abs' (descending), 'spectral_radius', 'stable'}."""
    eig = np.linalg.eigvals(closed_loop_matrix(Phi, Ap, Bp, Cp))
    mags = sorted((float(abs(v)) for v in eig), reverse=True)
    rho = mags[0]
    return {
        "phi": np.asarray(Phi, float).tolist(),
        "eigenvalues_abs": mags,
        "spectral_radius": rho,
        "stable": bool(rho < 1.0),
    }
