"""Cell family ``random``: seeded random stable SISO systems of order 1-3, DC gain of either sign (issue 18).

Each cell is drawn the way python-control's ``rss`` draws a system (random real poles and complex pole pairs,
random ``B`` and ``C``), but from an explicit ``numpy.random.Generator`` (``rss`` cannot be seeded):

- order ``n_k ~ U{1, ..., max_order}``; poles filled in turn: a complex pair with probability 1/2 while two or
  more states are left (natural frequency log-uniform in [0.5, 5] rad/s, damping U(0.15, 0.9)), else a real
  pole ``-p``, ``p`` log-uniform in [0.3, 5] rad/s. ``A`` is the real block-diagonal (real Schur) form.
- ``B, C ~ N(0, 1)``, redrawn while the DC gain of the draw is below 1/5 of its peak frequency gain (a
  cell whose steady state is nearly blind to its input has an almost empty reachable range).
- DC gain: ``|g|`` log-uniform over ``gain_range``, sign ``+`` (``sign="positive"``) or ``±`` with equal
  odds (``"mixed"``); ``C`` (and ``D``) are scaled so the cell's total DC gain is exactly ``g``. That is the
  only normalisation: the reachable range of the cell is ``|g|``, finite because the cell is stable.
- feedthrough: with probability ``feedthrough`` the cell gets ``D = d g``, ``d = ±U(0.1, 0.5)``, the dynamic
  part carrying ``(1 - d) g``.

States are padded to ``max_order`` with inert states (``x' = -x``, no input, no output) so every cell has
the same size and the family stacks as ``(K, n, n)`` arrays.

Feedthrough and the causal convention (DESIGN §2 assumes D = 0)
----------------------------------------------------------------
python-control samples ``y_t = C x_t + D u_t``: the action chosen at t would act on ``s_t`` and ``s_{t+1}``,
so a controller would need ``a_t`` to see the ``s_t`` it chooses ``a_t`` from (an algebraic loop), and
a coupling ``u = M a + W y`` would be one too. We therefore sample the output at the *end* of each hold
interval, with the held action still applied:

    s_{t+1} = C x_{t+1} + D a_t            (x_{t+1} = A_d x_t + B_d a_t, ZOH)

so ``a_t`` reaches ``s_{t+1}`` through ``C B_d + D`` and every later output through the state, and
``s_t = C x_t + D a_{t-1}`` holds the previous action's direct share. Windows keep their meaning
``[s_{t-1}, a_{t-1}, s_t, a_t, s_{t+1}]`` with ``s_t`` the output observed before choosing ``a_t``. This is
realised exactly as a strictly proper discrete cell with one more state, the held input ``h_t = a_{t-1}``::

    [x; h]_{t+1} = [[A_d, 0], [0, 0]] [x; h]_t + [B_d; 1] a_t,     s_t = [C, D] [x; h]_t

so the plant, the oracle (``C B_d + D``), steady states, DC gains and couplings need no special case. In
python-control terms the sampled sequence is ``y_t - D (a_t - a_{t-1})`` of ``forced_response`` of
``c2d(ss(A, B, C, D))``, equal to the parallel connection of ``ss(A_d, B_d, C, 0)`` and the delay
``D z^-1`` (``tests/test_random_cells.py`` checks both to 1e-9). With D = 0 it is DESIGN §2's convention.

Example::

    opts = RandomCellOptions(max_order=3, gain_range=(0.07, 20.0), sign="mixed", feedthrough=1 / 6)
    cells = random_continuous(64, np.random.default_rng(0), opts)     # stacked continuous (A, B, C, D)
    Ad, Bd, Cd, Dd = discretise(cells, dt=0.1)                       # (64, 4, 4), (64, 4, 1), ... Dd = 0
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.linalg import expm

from .errors import InputError

__all__ = ["SIGNS", "RandomCellOptions", "ContinuousCells", "random_continuous", "discretise",
           "random_cell_systems"]

SIGNS: tuple[str, ...] = ("positive", "mixed")

_MAX_REDRAWS = 50
_FREQS = np.logspace(-2, 2, 41)  # rad/s, for the peak gain of the redraw rule


@dataclass(frozen=True)
class RandomCellOptions:
    """Options of the ``random`` cell family (``--max-order``, ``--gain-range``, ``--sign``, ``--feedthrough``)."""

    max_order: int = 3
    """Largest cell order; each cell's order is uniform over 1 … max_order."""
    gain_range: tuple[float, float] = (0.07, 20.0)
    """Range of |DC gain|, sampled log-uniformly (the draft's environment spans about 0.07 to 20)."""
    sign: str = "mixed"
    """``positive``: every gain > 0; ``mixed``: each cell's sign ± with equal odds."""
    feedthrough: float = 0.0
    """Share of cells with direct feedthrough D != 0 (the draft's environment: about 1/6)."""

    def __post_init__(self):
        lo, hi = (float(v) for v in self.gain_range)
        object.__setattr__(self, "gain_range", (lo, hi))
        if int(self.max_order) != self.max_order or not 1 <= self.max_order <= 6:
            raise InputError(f"max order must be an integer in 1..6, got {self.max_order}")
        if not 0 < lo <= hi or not np.isfinite(hi):
            raise InputError(f"gain range must be 0 < low <= high, got {self.gain_range}")
        if self.sign not in SIGNS:
            raise InputError(f"unknown gain sign {self.sign!r}; choose one of {', '.join(SIGNS)}")
        if not 0.0 <= float(self.feedthrough) <= 1.0:
            raise InputError(f"feedthrough share must be in [0, 1], got {self.feedthrough}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["gain_range"] = list(self.gain_range)
        return d


@dataclass(frozen=True)
class ContinuousCells:
    """K continuous-time SISO cells stacked: ``x' = A x + B u``, ``y = C x + D u``."""

    A: np.ndarray
    """(K, n, n) float64, n = max_order (inert padding states beyond each cell's order)."""
    B: np.ndarray
    """(K, n, 1) float64."""
    C: np.ndarray
    """(K, 1, n) float64."""
    D: np.ndarray
    """(K, 1, 1) float64, zero unless the cell has feedthrough."""
    order: np.ndarray
    """(K,) int, each cell's true order."""
    gain: np.ndarray
    """(K,) float64, the DC gain ``D - C A^-1 B`` (sign included)."""


def _loguniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _draw_A(rng: np.random.Generator, order: int, n: int) -> np.ndarray:
    A = -np.eye(n)  # inert padding states decay and are never excited
    i = 0
    while i < order:
        if order - i >= 2 and rng.random() < 0.5:
            w, z = _loguniform(rng, 0.5, 5.0), rng.uniform(0.15, 0.9)
            wd = w * np.sqrt(1.0 - z * z)
            A[i:i + 2, i:i + 2] = [[-z * w, wd], [-wd, -z * w]]
            i += 2
        else:
            A[i, i] = -_loguniform(rng, 0.3, 5.0)
            i += 1
    return A


def random_continuous(K: int, rng: np.random.Generator, options: RandomCellOptions | None = None) -> ContinuousCells:
    """Draw ``K`` random stable continuous-time cells (see the module docstring for the distribution).

    Parameters
    ----------
    K : int
    rng : numpy.random.Generator
    options : RandomCellOptions, optional

    Returns
    -------
    ContinuousCells
    """
    opts = options or RandomCellOptions()
    n = int(opts.max_order)
    lo, hi = opts.gain_range
    A = np.zeros((K, n, n))
    B, C, D = np.zeros((K, n, 1)), np.zeros((K, 1, n)), np.zeros((K, 1, 1))
    order = np.zeros(K, dtype=np.int64)
    gain = np.zeros(K)
    s = 1j * _FREQS
    for k in range(K):
        order[k] = m = int(rng.integers(1, n + 1))
        Ak = _draw_A(rng, m, n)
        Am = Ak[:m, :m]
        for _ in range(_MAX_REDRAWS):
            b, c = rng.standard_normal((m, 1)), rng.standard_normal((1, m))
            dc = float(-(c @ np.linalg.solve(Am, b))[0, 0])
            resp = np.abs([(c @ np.linalg.solve(si * np.eye(m) - Am, b))[0, 0] for si in s])
            if abs(dc) >= 0.2 * resp.max():
                break
        g = _loguniform(rng, lo, hi) * (1.0 if opts.sign == "positive" or rng.random() < 0.5 else -1.0)
        d = 0.0
        if rng.random() < opts.feedthrough:
            d = rng.uniform(0.1, 0.5) * rng.choice([-1.0, 1.0])
        A[k], B[k, :m], D[k, 0, 0] = Ak, b, d * g
        C[k, :, :m] = c * ((1.0 - d) * g / dc)
        gain[k] = g
    return ContinuousCells(A=A, B=B, C=C, D=D, order=order, gain=gain)


def discretise(cells: ContinuousCells, dt: float, held_input: bool | None = None):
    """ZOH discretisation of stacked cells, with the held-input state when any cell has feedthrough.

    One batched ``scipy.linalg.expm`` of the stacked ``[[A, B], [0, 0]] dt`` (no loop over cells).

    Parameters
    ----------
    cells : ContinuousCells
    dt : float
        Sampling time, seconds.
    held_input : bool, optional
        Append the held-input state ``h_t = a_{t-1}`` (module docstring); default: when any ``D != 0``.

    Returns
    -------
    Ad (K, m, m), Bd (K, m, 1), Cd (K, 1, m), Dd (K, 1, 1) : float64, strictly proper (``Dd = 0``);
        ``m = n + 1`` with the held input, else ``n``.
    """
    K, n, _ = cells.A.shape
    M = np.zeros((K, n + 1, n + 1))
    M[:, :n, :n], M[:, :n, n:] = cells.A, cells.B
    E = expm(M * float(dt))
    Ad, Bd = E[:, :n, :n], E[:, :n, n:]
    hold = bool(np.any(cells.D != 0)) if held_input is None else bool(held_input)
    if not hold:
        return Ad, Bd, cells.C.copy(), np.zeros((K, 1, 1))
    Aa = np.zeros((K, n + 1, n + 1))
    Aa[:, :n, :n] = Ad
    Ba = np.concatenate([Bd, np.ones((K, 1, 1))], axis=1)
    Ca = np.concatenate([cells.C, cells.D], axis=2)
    return Aa, Ba, Ca, np.zeros((K, 1, 1))


def random_cell_systems(K: int, dt: float, rng: np.random.Generator, options: RandomCellOptions | None = None):
    """``K`` discrete python-control cells of the ``random`` family (strictly proper, see ``discretise``).

    Every cell carries the held-input state when ``options.feedthrough > 0`` (so all plants drawn with one set
    of options have the same state size), none otherwise.
    """
    import control

    opts = options or RandomCellOptions()
    Ad, Bd, Cd, Dd = discretise(random_continuous(K, rng, opts), dt, held_input=opts.feedthrough > 0)
    return [control.ss(Ad[k], Bd[k], Cd[k], Dd[k], float(dt)) for k in range(K)]
