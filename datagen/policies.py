"""Excitation policies, the one-step model-inverse oracle, and batched rollouts (DESIGN §2, §6).

Policies (what the generator's ``--policy`` chooses):

- ``random``: actions uniform in [-1, 1], drawn on the input-block grid (``N / input_block`` per side)
  and repeated over blocks.
- ``smooth``: the same white actions Gaussian-smoothed in time, rescaled to the white noise's spread and
  clipped to [-1, 1] (the draft's smooth generator).
- ``rescale``: each step the whole grid's last action times one random factor ``λ ~ U(-2, 2)``, clipped to
  [-1, 1]; at t = 0 and with probability 0.3 per step a fresh ``random`` action instead. Plant-blind
  exploration in which the next action is a multiple of the last one: on a ``mimo`` grid that is the one
  direction whose response a controller seeing only the five channels knows (``eval.info_limit``).
- ``setpoint``: track a setpoint schedule (a DESIGN §6 scenario) with ``oracle_action`` plus Gaussian
  exploration noise (input-block grid), clipped. Episode-start convention of the contracts: ``a_0 = 0``
  (a probe step every controller shares); the controller acts from t = 1 on.

``oracle_action`` is the least-squares ``a_t`` that puts ``s_{t+1} = Cbar (Abar x_t + Bbar a_t)`` on the
setpoint, clipped to [-1, 1]. For SISO topologies with subsystem block 1, ``Cbar Bbar`` is diagonal
(coupling enters through ``Abar`` only), so it is the exact per-cell inverse; otherwise the pseudo-inverse
of ``Cbar Bbar``, computed once per plant.

Example::

    episode = draw_episode("setpoint", plant, T=50, rng=rng, scenario="constant")
    states, actions = rollout(plant, x0, 50, **stack_episodes([episode]))
"""

from __future__ import annotations

import weakref

import numpy as np
from scipy.ndimage import gaussian_filter1d

from .plant import Plant
from .errors import InputError
from .setpoints import make_setpoints

__all__ = [
    "POLICIES",
    "block_uniform",
    "random_actions",
    "smooth_actions",
    "rescale_actions",
    "oracle_action",
    "draw_episode",
    "stack_episodes",
    "rollout",
]

POLICIES: tuple[str, ...] = ("random", "smooth", "rescale", "setpoint")

RESCALE_FACTOR: float = 2.0
"""``rescale``: the factor on the last action is uniform in [-RESCALE_FACTOR, RESCALE_FACTOR]."""
RESCALE_FRESH: float = 0.3
"""``rescale``: probability per step of a fresh uniform action instead of a multiple of the last one."""

_ORACLE_CACHE: "weakref.WeakKeyDictionary[Plant, tuple]" = weakref.WeakKeyDictionary()


def block_uniform(rng: np.random.Generator, shape: tuple[int, ...], N: int, block: int, scale=None) -> np.ndarray:
    """Random values on the coarse ``(N/block)²`` grid, repeated over ``block × block`` blocks.

    Uniform in [-1, 1) when ``scale`` is None (drawn in float32, the precision actions are stored in, which
    halves the cost of the largest draw of a run), else normal float64 with standard deviation ``scale``.
    Returns ``shape + (N, N)``.
    """
    side = N // block
    size = tuple(shape) + (side, side)
    if scale is None:
        coarse = rng.random(size, dtype=np.float32)
        coarse *= 2.0
        coarse -= 1.0
    else:
        coarse = rng.normal(0.0, scale, size)
    if block == 1:
        return coarse
    return np.repeat(np.repeat(coarse, block, axis=-2), block, axis=-1)


def random_actions(rng: np.random.Generator, T: int, N: int, input_block: int = 1) -> np.ndarray:
    """``random`` policy: (T, N, N) float32 uniform in [-1, 1) on the input-block grid."""
    return block_uniform(rng, (T,), N, input_block)


def smooth_actions(rng: np.random.Generator, T: int, N: int, input_block: int = 1, sigma: float = 3.0) -> np.ndarray:
    """``smooth`` policy: uniform actions Gaussian-smoothed in time (width ``sigma`` steps), (T, N, N).

    The smoothed signal is divided by the kernel's L2 norm, which restores the standard deviation of the
    white input (1/sqrt(3)), then clipped to [-1, 1].
    """
    white = block_uniform(rng, (T,), N, input_block).astype(np.float64)
    radius = int(4.0 * sigma + 0.5)
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    kernel /= kernel.sum()
    smooth = gaussian_filter1d(white, sigma, axis=0, mode="nearest") / np.sqrt(np.sum(kernel**2))
    return np.clip(smooth, -1.0, 1.0)


def rescale_actions(rng: np.random.Generator, T: int, N: int, input_block: int = 1) -> np.ndarray:
    """``rescale`` policy: (T, N, N) float32; ``a_t = clip(λ_t a_{t-1}, -1, 1)`` with one ``λ_t ~ U(-2, 2)`` for
    the grid, or a fresh uniform action at t = 0 and with probability ``RESCALE_FRESH``."""
    fresh = block_uniform(rng, (T,), N, input_block)
    lam = rng.uniform(-RESCALE_FACTOR, RESCALE_FACTOR, T).astype(np.float32)
    new = rng.random(T) < RESCALE_FRESH
    out = np.empty_like(fresh)
    out[0] = fresh[0]
    for t in range(1, T):
        out[t] = fresh[t] if new[t] else np.clip(lam[t] * out[t - 1], -1.0, 1.0)
    return out


def _oracle_operators(plant: Plant):
    """(Cbar Abar, inverse) with inverse a (N²,) diagonal or a (N², N²) pseudo-inverse; cached per plant."""
    if plant not in _ORACLE_CACHE:
        CA = (plant.Cbar @ plant.Abar).tocsr()
        if CA.nnz > 0.25 * CA.shape[0] * CA.shape[1]:
            CA = CA.toarray()  # dense anyway (mimo): BLAS is faster
        if plant.topology != "mimo" and plant.block == 1:
            gain = (plant.cell_C @ plant.cell_B).reshape(-1)  # Cbar Bbar = diag(C_k B_k)
            inverse = 1.0 / gain
        else:
            inverse = np.linalg.pinv((plant.Cbar @ plant.Bbar).toarray())
        _ORACLE_CACHE[plant] = (CA, inverse)
    return _ORACLE_CACHE[plant]


def oracle_action(plant: Plant, x: np.ndarray, sp_next: np.ndarray, clip: bool = True) -> np.ndarray:
    """One-step model-inverse action: least-squares ``a`` with ``Cbar (Abar x + Bbar a) = sp_next``.

    Parameters
    ----------
    plant : Plant
    x : (B, n_x) current states x_t.
    sp_next : (B, N, N) setpoints for s_{t+1}.
    clip : bool
        Clip to [-1, 1] (default).

    Returns
    -------
    a : (B, N, N) float64.
    """
    CA, inverse = _oracle_operators(plant)
    x = np.asarray(x, dtype=float)
    B = x.shape[0]
    r = np.asarray(sp_next, dtype=float).reshape(B, -1) - np.asarray(CA @ x.T).T
    a = r * inverse if inverse.ndim == 1 else r @ inverse.T
    a = a.reshape(B, plant.N, plant.N)
    return np.clip(a, -1.0, 1.0) if clip else a


def draw_episode(
    policy: str,
    plant: Plant,
    T: int,
    rng: np.random.Generator,
    *,
    input_block: int = 1,
    scenario: str = "constant",
    noise: float = 0.3,
    smooth_sigma: float = 3.0,
    noise_low: float | None = None,
) -> dict[str, np.ndarray]:
    """Everything random about one episode's inputs, drawn from one run's generator.

    Returns
    -------
    episode : dict
        ``{"actions": (T, N, N)}`` for open-loop policies; ``{"setpoints": (T+1, N, N), "noise": (T, N, N)}``
        for ``setpoint`` (noise is Gaussian with standard deviation ``noise`` on the input-block grid; with
        ``noise_low``, scaled by ``level / noise`` for a level drawn uniform in [``noise_low``, ``noise``] after
        the other draws, so the earlier draws are those of a run without it).
    """
    N = plant.N
    if policy == "random":
        return {"actions": random_actions(rng, T, N, input_block)}
    if policy == "smooth":
        return {"actions": smooth_actions(rng, T, N, input_block, smooth_sigma)}
    if policy == "rescale":
        return {"actions": rescale_actions(rng, T, N, input_block)}
    if policy == "setpoint":
        sp = make_setpoints(scenario, plant, 1, T, rng)[0]
        eps = block_uniform(rng, (T,), N, input_block, scale=noise)
        if noise_low is not None and noise > 0:
            eps = eps * (rng.uniform(noise_low, noise) / noise)
        return {"setpoints": sp, "noise": eps}
    raise InputError(f"unknown policy {policy!r}; choose one of {', '.join(POLICIES)}")


def stack_episodes(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack per-run episode dicts into batch arrays (leading axis B)."""
    return {key: np.stack([ep[key] for ep in episodes]) for key in episodes[0]}


def rollout(
    plant: Plant,
    x0: np.ndarray,
    T: int,
    *,
    actions: np.ndarray | None = None,
    setpoints: np.ndarray | None = None,
    noise: np.ndarray | None = None,
    dtype=np.float64,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate a batch of runs for T steps, open loop or tracking setpoints with the oracle.

    Parameters
    ----------
    plant : Plant
    x0 : (B, n_x) initial states.
    T : int
        Steps; actions ``a_0 … a_{T-1}``, outputs ``s_0 … s_T``.
    actions : (B, T, N, N), optional
        Open-loop actions in [-1, 1].
    setpoints : (B, T+1, N, N), optional
        Schedule to track: ``a_0 = 0``, then ``a_t = clip(oracle(x_t, sp_{t+1}) + noise_t, -1, 1)``.
    noise : (B, T, N, N), optional
        Exploration noise added to the oracle's action (zero when None).
    dtype : numpy dtype
        Of the returned arrays (the simulation itself is float64; ``float32`` saves a copy when storing).

    Returns
    -------
    states : (B, T+1, N, N), ``s_0 … s_T``.
    actions : (B, T, N, N), ``a_0 … a_{T-1}`` (the given array when open loop and of ``dtype``).
    """
    x = np.asarray(x0, dtype=float)
    B, N = x.shape[0], plant.N
    NN = N * N
    states = np.empty((B, T + 1, N, N), dtype=dtype)
    closed = actions is None
    if closed:
        if setpoints is None:
            raise InputError("rollout needs either actions or setpoints")
        actions = np.zeros((B, T, N, N), dtype=dtype)
    flat_a = actions.reshape(B, T, NN)
    flat_s = states.reshape(B, T + 1, NN)
    # the state batch is kept as (n_x, B), C-contiguous: CSR @ contiguous dense is the fast sparse product
    X = np.ascontiguousarray(x.T)
    Aop, Bop, Cop = plant.ops
    flat_s[:, 0] = (Cop @ X).T
    for t in range(T):
        if closed and t >= 1:
            a = oracle_action(plant, X.T, setpoints[:, t + 1], clip=False)
            if noise is not None:
                a = a + noise[:, t]
            actions[:, t] = np.clip(a, -1.0, 1.0)
        X = Aop @ X + Bop @ np.asarray(flat_a[:, t], dtype=float).T
        flat_s[:, t + 1] = (Cop @ X).T
    return states, actions
