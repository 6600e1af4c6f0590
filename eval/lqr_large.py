"""LQR for grids too large for a dense Riccati solve (issue 12, item 3).

Two exact reductions and one decoupling design, used by ``eval.baselines.LQRController`` when a whole-grid
design would exceed ``max_states``:

- ``batched_dare``: the discrete algebraic Riccati equation of K small independent systems at once, by the
  structure-preserving doubling algorithm (SDA; Chu, Fan, Lin, Wang 2004, "Structure-preserving algorithms
  for periodic discrete-time algebraic Riccati equations", eq. (2.3)): quadratic convergence, one batched
  ``numpy.linalg.solve`` per iteration over (K, n, n) stacks. It equals python-control's ``dlqr`` per cell to
  ~1e-12 (tests) and takes milliseconds for 4096 cells, where 4096 ``dlqr`` calls take seconds.
- ``dlqr_wide`` (with ``feedforward_wide``): LQR of a system with more inputs than states (``mimo`` at N = 32 has 128 states and 1024
  inputs) with ``R = rho I``. With the thin SVD ``B = U S V^T`` (rank r <= n) the Riccati equation depends on
  B only through ``B B^T = (U S)(U S)^T``, so P solves the DARE of ``(A, U S, Q, rho I_r)`` and the gain is
  ``K = V K_r`` (push-through identity ``(rho I + V M V^T)^-1 V = V (rho I + M)^-1``). Exact; the pencil
  shrinks from 2n + m to 2n + r.
- ``decoupled_design`` (**per-cell LQR with the coupling as a measured disturbance**): each subsystem k has
  input ``u_k = a_k + d_k``, ``d = W y`` (DESIGN §2) with y the subsystem outputs, which a state-feedback
  controller knows. The controller applies ``a_k = u*_k - d_k``, ``u*_k`` the per-cell LQR tracking law of
  the uncoupled cell ``(A_k, B_k, C_k)``; before clipping, this makes the coupled grid behave exactly as the
  uncoupled grid under per-cell LQR (tests check this to 1e-9). It is not the whole-grid optimum: it spends
  action cancelling coupling that a joint design could exploit; on small grids, where both run, tests
  compare its closed-loop band reward with the dense design's.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["batched_dare", "batched_dlqr", "dlqr_wide", "feedforward_wide", "batched_feedforward", "decoupled_design", "decoupled_act"]


def batched_dare(A, B, Q, R, *, tol: float = 1e-13, max_iter: int = 100) -> np.ndarray:
    """Stabilising solutions P (K, n, n) of ``P = A^T P A - A^T P B (R + B^T P B)^-1 B^T P A + Q``.

    Parameters
    ----------
    A (K, n, n), B (K, n, m), Q (K, n, n) symmetric >= 0, R (K, m, m) symmetric > 0 : float64 stacks.

    The doubling iteration (A_0 = A, G_0 = B R^-1 B^T, H_0 = Q)::

        W_k = I + G_k H_k
        A_{k+1} = A_k W_k^-1 A_k,  G_{k+1} = G_k + A_k W_k^-1 G_k A_k^T,  H_{k+1} = H_k + A_k^T H_k W_k^-1 A_k

    has H_k -> P quadratically for stabilisable, detectable systems. Raises ``ArithmeticError`` when it has
    not converged after ``max_iter`` doublings.
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    n = A.shape[-1]
    eye = np.broadcast_to(np.eye(n), A.shape)
    Ak, Hk = A.copy(), Q.copy()
    Gk = B @ np.linalg.solve(R, np.swapaxes(B, -1, -2))
    for _ in range(max_iter):
        Wk = eye + Gk @ Hk
        WA = np.linalg.solve(Wk, Ak)  # W^-1 A
        WG = np.linalg.solve(Wk, Gk)  # W^-1 G
        AT = np.swapaxes(Ak, -1, -2)
        H_new = Hk + AT @ Hk @ WA
        Gk = Gk + Ak @ WG @ AT
        Ak = Ak @ WA
        H_new = 0.5 * (H_new + np.swapaxes(H_new, -1, -2))
        done = np.abs(H_new - Hk).max() <= tol * max(1.0, np.abs(H_new).max())
        Hk = H_new
        if done:
            return Hk
    raise ArithmeticError(f"batched DARE: no convergence after {max_iter} doublings")


def batched_dlqr(A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """Gains K (K, m, n) and Riccati solutions P (K, n, n) of K independent discrete LQR problems.

    ``u = -K x`` minimises ``sum x^T Q x + u^T R u`` per system; the same K as ``control.dlqr`` per system.
    """
    P = batched_dare(A, B, Q, R)
    BT = np.swapaxes(B, -1, -2)
    K = np.linalg.solve(np.asarray(R, dtype=np.float64) + BT @ P @ B, BT @ P @ A)
    return K, P


def dlqr_wide(A, B, Q, rho: float) -> np.ndarray:
    """``control.dlqr(A, B, Q, rho I)`` gain K (m, n) for a wide B (m > n), through the thin SVD of B.

    A (n, n), B (n, m), Q (n, n) dense float64. See the module docstring for why it is exact.
    """
    U, S, Vt = np.linalg.svd(np.asarray(B, dtype=np.float64), full_matrices=False)
    keep = S > S.max() * 1e-12
    Br = U[:, keep] * S[keep]
    Kr, _ = batched_dlqr(np.asarray(A, np.float64)[None], Br[None], np.asarray(Q, np.float64)[None],
                         rho * np.eye(Br.shape[1])[None])
    return Vt[keep].T @ Kr[0]


def feedforward_wide(A, B, C) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-norm steady state of one system with a wide B: x_ss = Nx r (n, q), u_ss = Nu r (m, q).

    The same as ``eval.baselines._tracking_feedforward`` (least squares of ``[[A - I, B], [C, 0]]``), through
    the thin SVD ``B = U S V^T``: only ``w = V^T u`` moves the state, so the minimum-norm u is ``V w`` with
    (x, w) the minimum-norm solution of ``[[A - I, U S], [C, 0]]`` (an (n + q) x (n + r) problem).
    """
    A, B, C = (np.asarray(M, dtype=np.float64) for M in (A, B, C))
    n, q = A.shape[0], C.shape[0]
    U, S, Vt = np.linalg.svd(B, full_matrices=False)
    keep = S > S.max() * 1e-12
    Br = U[:, keep] * S[keep]
    M = np.block([[A - np.eye(n), Br], [C, np.zeros((q, Br.shape[1]))]])
    sol = np.linalg.pinv(M)[:, n:]  # = pinv(M) @ [0; I], the minimum-norm least-squares solution
    return sol[:n], Vt[keep].T @ sol[n:]


def batched_feedforward(A, B, C) -> tuple[np.ndarray, np.ndarray]:
    """Steady state for a constant output r per system: x_ss = Nx r (K, n, q), u_ss = Nu r (K, m, q).

    Minimum-norm least squares of ``[[A - I, B], [C, 0]] [x; u] = [0; r]`` (a batched pseudo-inverse), as
    ``eval.baselines._tracking_feedforward`` does for one system.
    """
    A, B, C = (np.asarray(M, dtype=np.float64) for M in (A, B, C))
    Kc, n, m = B.shape
    q = C.shape[1]
    top = np.concatenate([A - np.eye(n), B], axis=2)
    bot = np.concatenate([C, np.zeros((Kc, q, m))], axis=2)
    M = np.concatenate([top, bot], axis=1)
    rhs = np.concatenate([np.zeros((n, q)), np.eye(q)], axis=0)
    sol = np.linalg.pinv(M) @ rhs
    return sol[:, :n], sol[:, n:]


def decoupled_design(plant, rho: float, reach: np.ndarray, *, cancel_coupling: bool = True) -> dict:
    """Per-cell LQR tracking gains plus the coupling to cancel, for SISO-celled grids (not ``mimo``).

    ``reach`` (N, N) or (N²,): per-pixel setpoint half-range; cell k's output error is weighted by
    1 / (mean reach of its patch)², as in ``LQRController``. Returns the design dict ``decoupled_act`` uses
    (``kind`` "decoupled"); with ``cancel_coupling=False`` the plain per-cell design (``kind`` "cell",
    coupling ignored), which ``LQRController`` uses on uncoupled grids.
    """
    if plant.cell_B.shape[2] != 1 or plant.cell_C.shape[1] != 1:
        raise ValueError("decoupled LQR needs single-input single-output cells (not mimo)")
    Bbar = sp.csc_matrix(plant.Bbar)
    A, B, C = (np.asarray(M, dtype=np.float64) for M in (plant.cell_A, plant.cell_B, plant.cell_C))
    K_cells, n = A.shape[0], A.shape[1]
    pix_cell = np.asarray(abs(Bbar).argmax(axis=0)).ravel() // n
    counts = np.bincount(pix_cell, minlength=K_cells)
    rk = np.bincount(pix_cell, weights=np.asarray(reach, dtype=np.float64).ravel(), minlength=K_cells) / counts
    CT = np.swapaxes(C, 1, 2)
    Q = CT @ C / rk[:, None, None] ** 2 + 1e-6 * np.eye(n)
    R = np.full((K_cells, 1, 1), float(rho))
    Kx, _ = batched_dlqr(A, B, Q, R)
    Nx, Nu = batched_feedforward(A, B, C)
    Kr = (Nu + Kx @ Nx)[:, 0, 0]
    d = {"kind": "cell", "n": n, "pix_cell": pix_cell, "counts": counts, "Kx": Kx[:, 0, :], "Kr": Kr}
    if cancel_coupling:
        d.update(kind="decoupled", C=C[:, 0, :], W=sp.csr_matrix(plant.W))
    return d


def decoupled_act(d: dict, x: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Pixel actions (B, N²), unclipped, of the decoupled design for states x (B, n_x) and setpoints r (B, N²).

    ``u*_k = Kr_k r_k - Kx_k x_k`` (r_k: the mean setpoint of cell k's patch), ``a_k = u*_k - (W y)_k``.
    """
    Bn = x.shape[0]
    K_cells = d["Kx"].shape[0]
    r_cell = np.zeros((Bn, K_cells))
    np.add.at(r_cell.T, d["pix_cell"], r.T)
    r_cell /= d["counts"]
    x_cell = x.reshape(Bn, K_cells, d["n"])
    y_cell = np.einsum("kn,bkn->bk", d["C"], x_cell)
    coupling = np.asarray((d["W"] @ y_cell.T).T)
    u_cell = d["Kr"] * r_cell - np.einsum("kn,bkn->bk", d["Kx"], x_cell) - coupling
    return u_cell[:, d["pix_cell"]]
