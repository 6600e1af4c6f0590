"""Baseline controllers of issue 5, all with the controller interface of DESIGN §4.

Every controller has ``act(s_prev, a_prev, s, setpoint) -> a`` on ``(B, N, N)`` float32 arrays (``setpoint`` is
``sp_{t+1}``, the output wanted after this step), returning ``(B, N, N)`` float32 in [-1, 1], and
``reset(batch)`` called at the start of each batch of episodes. Those that need to know the plant have
``for_plant(plant) -> controller``, which the closed-loop runner calls once per plant; those that need the
true plant state have ``needs_state = True`` and ``observe(x)`` (x: ``(B, n_x)``), which the runner calls
before each ``act``.

- ``ZeroController``: a = 0.
- ``RandomController``: a ~ U[-1, 1], seeded.
- ``BangBangController``: a = sign(sp - s) · sign(g_k), g_k the cell's steady-state gain (the draft's
  baseline; it knows the gain's sign, nothing else).
- ``PIDController``: discrete PID per cell on the setpoint error normalised by the cell's setpoint half-range
  ``reach_k`` and signed by sign(g_k); derivative on the measurement; anti-windup by conditional integration.
  The three gains are shared by all cells and tuned per plant family by ``eval.tuning.tune``.
- ``OracleController``: the one-step model-inverse oracle of DESIGN §6 (``datagen.policies.oracle_action``);
  told of a plant switch (``plant_changed``), the only baseline that is.
- ``LQRController``: LQR tracking (python-control ``dlqr``) with steady-state feed-forward of the setpoint;
  per cell when the grid is uncoupled, on the whole grid otherwise up to 600 states, per cell with the coupling
  cancelled as a measured disturbance above that (``eval.lqr_large``).

``SetpointLead(controller, lead)`` wraps any of them (or a learned controller): it asks the inner controller for
``sp_{t+1} + lead (sp_{t+1} - sp_t)``, a first-order extrapolation of the setpoint from the two it has seen. It
needs no plant knowledge.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from datagen.errors import InputError

__all__ = [
    "ZeroController",
    "RandomController",
    "BangBangController",
    "PIDController",
    "OracleController",
    "LQRController",
    "SetpointLead",
    "check_approach",
    "check_lead",
    "check_setpoint_factors",
    "BASELINES",
]


def _out(a, shape) -> np.ndarray:
    return np.clip(np.asarray(a, dtype=np.float32).reshape(shape), -1.0, 1.0)


def _lti_gain(system) -> float:
    """DC gain of a SISO python-control LTI system (continuous or discrete; ``for_plant`` of any LTI)."""
    import control

    if not isinstance(system, control.LTI):
        raise TypeError(f"for_plant wants a datagen Plant or a python-control LTI system, got {type(system).__name__}")
    if system.ninputs != 1 or system.noutputs != 1:
        raise ValueError(f"for_plant needs a SISO system, got {system.noutputs}x{system.ninputs}")
    g = float(np.real(np.asarray(control.dcgain(system))).reshape(-1)[0])
    if not np.isfinite(g) or g == 0:
        raise ValueError(f"the system's DC gain is {g}: its reachable range is not finite and non-zero")
    return g


def _gain_sign(plant) -> np.ndarray:
    """(N, N) sign of each pixel's own steady-state gain (cells with zero gain get +1); a scalar for an LTI."""
    if not hasattr(plant, "Cbar"):
        return np.asarray(np.sign(_lti_gain(plant)))
    from datagen.setpoints import dc_gain

    g = np.diag(dc_gain(plant)).reshape(plant.N, plant.N)
    return np.where(g < 0, -1.0, 1.0)


def _reach(plant) -> np.ndarray:
    """(N, N) setpoint half-range of each cell; for a python-control LTI, |DC gain| (a scalar)."""
    if not hasattr(plant, "Cbar"):
        return np.asarray(abs(_lti_gain(plant)))
    from datagen.setpoints import reachable_range

    return np.asarray(reachable_range(plant), dtype=np.float64)


class ZeroController:
    """a_t = 0 everywhere: what the plant does on its own."""

    name = "zero"

    def reset(self, batch: int) -> None:
        pass

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        return np.zeros(np.shape(s), dtype=np.float32)


class RandomController:
    """a_t ~ U[-1, 1] per cell and step; ``seed`` makes it repeatable (re-seeded by ``for_plant``)."""

    name = "random"

    def __init__(self, seed: int = 0):
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def for_plant(self, plant) -> "RandomController":
        return RandomController(self.seed)

    def reset(self, batch: int) -> None:
        pass

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, size=np.shape(s)).astype(np.float32)


class BangBangController:
    """a_t = sign(sp_{t+1} - s_t) · sign(g_k): full action toward the setpoint (the draft's baseline).

    It knows only the sign of each cell's steady-state gain (from ``for_plant``); an exact zero error gives
    a = 0.
    """

    name = "bang-bang"

    def __init__(self, gain_sign=None):
        self.gain_sign = None if gain_sign is None else np.asarray(gain_sign, dtype=np.float64)

    def for_plant(self, plant) -> "BangBangController":
        """Bind to a ``Plant`` or to any SISO python-control LTI system (its DC gain's sign)."""
        return BangBangController(_gain_sign(plant))

    def reset(self, batch: int) -> None:
        pass

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        if self.gain_sign is None:
            raise ValueError("BangBangController needs for_plant(plant) before act (it uses the gains' signs)")
        e = np.asarray(setpoint, dtype=np.float64) - np.asarray(s, dtype=np.float64)
        return _out(np.sign(e) * self.gain_sign, np.shape(s))


class PIDController:
    """Discrete PID per cell on the normalised, gain-signed setpoint error, with anti-windup.

    With ``e_t = sign(g_k) (sp_{t+1} - s_t) / reach_k`` (a dimensionless error, 1 = the whole half-range)::

        u_t = kp e_t + ki I_t - kd sign(g_k) (s_t - s_{t-1}) / reach_k,     a_t = clip(u_t, -1, 1)
        I_t = I_{t-1} + e_t, except where u_t saturates and e_t pushes further into saturation
              (conditional integration, the usual clamping anti-windup)

    The derivative acts on the measurement (no kick when the setpoint jumps). ``reach_k`` and sign(g_k)
    come from the plant (``for_plant``); the gains are shared by all cells of a plant family.

    Parameters
    ----------
    kp, ki, kd : float
        Proportional, integral (per step) and derivative (per step) gains, ≥ 0.
    """

    name = "pid"

    def __init__(self, kp: float = 1.0, ki: float = 0.1, kd: float = 0.0, *, gain_sign=None, reach=None):
        if min(kp, ki, kd) < 0:
            raise ValueError(f"PID gains must be >= 0, got kp={kp}, ki={ki}, kd={kd}")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.gain_sign = None if gain_sign is None else np.asarray(gain_sign, dtype=np.float64)
        self.reach = None if reach is None else np.asarray(reach, dtype=np.float64)
        self._integral = None

    def params(self) -> dict:
        return {"kp": self.kp, "ki": self.ki, "kd": self.kd}

    def for_plant(self, plant) -> "PIDController":
        """Bind to a ``Plant`` or to any SISO python-control LTI system (sign and |DC gain| as the reach)."""
        return PIDController(self.kp, self.ki, self.kd, gain_sign=_gain_sign(plant), reach=_reach(plant))

    def reset(self, batch: int) -> None:
        self._integral = None

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        if self.gain_sign is None or self.reach is None:
            raise ValueError("PIDController needs for_plant(plant) before act (it uses gain signs and reach)")
        s64 = np.asarray(s, dtype=np.float64)
        scale = self.gain_sign / self.reach
        e = scale * (np.asarray(setpoint, dtype=np.float64) - s64)
        if self._integral is None or self._integral.shape != e.shape:
            self._integral = np.zeros_like(e)
        ds = scale * (s64 - np.asarray(s_prev, dtype=np.float64))
        trial = self._integral + e
        u = self.kp * e + self.ki * trial - self.kd * ds
        # clamping anti-windup: freeze the integral where the output saturates in the error's direction
        frozen = (np.abs(u) > 1.0) & (np.sign(u) == np.sign(e))
        self._integral = np.where(frozen, self._integral, trial)
        u = np.where(frozen, self.kp * e + self.ki * self._integral - self.kd * ds, u)
        return _out(u, np.shape(s))


class OracleController:
    """The one-step model-inverse oracle (DESIGN §6): least-squares a_t putting s_{t+1} on sp_{t+1}, clipped.

    Knows the true plant and its state (``needs_state``); wraps ``datagen.policies.oracle_action``.
    """

    name = "oracle"
    needs_state = True

    def __init__(self, plant=None):
        self.plant = plant
        self._x = None

    def for_plant(self, plant) -> "OracleController":
        return OracleController(plant)

    def reset(self, batch: int) -> None:
        self._x = None

    def observe(self, x) -> None:
        self._x = np.asarray(x)

    def plant_changed(self, plant) -> None:
        """The plant switched (``ClosedLoopConfig.switch_at``): invert the new one from this step on."""
        self.plant = plant

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        from datagen.policies import oracle_action

        if self.plant is None or self._x is None:
            raise ValueError("OracleController needs for_plant(plant) and observe(x) before act")
        return _out(oracle_action(self.plant, self._x, np.asarray(setpoint, dtype=np.float64)), np.shape(s))


def _tracking_feedforward(A, B, C):
    """Steady state for a constant output r: x_ss = Nx r, u_ss = Nu r from [[A - I, B], [C, 0]] (min-norm)."""
    n, m = B.shape
    q = C.shape[0]
    M = np.block([[A - np.eye(n), B], [C, np.zeros((q, m))]])
    rhs = np.vstack([np.zeros((n, q)), np.eye(q)])
    sol = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return sol[:n], sol[n:]


class LQRController:
    """LQR tracking with steady-state feed-forward (python-control ``dlqr``): needs the plant and its state.

    For a setpoint r (= sp_{t+1}) the controller applies ``u = u_ss(r) - K (x - x_ss(r))``, with K from
    ``dlqr(A, B, Q, R)``, ``Q = C^T diag(1 / reach²) C + 1e-6 I`` (output error in units of the setpoint
    half-range) and ``R = rho I``, then clips to [-1, 1]. ``x_ss, u_ss`` solve the steady-state equations
    ``x = A x + B u, C x = r`` (least squares, minimum norm).

    Uncoupled grids (W = 0: ``independent``) are solved per subsystem: cell k has its own (A_k, B_k, C_k), its
    input is the mean of the actions on its b×b patch (so the patch gets u_k), its target the mean setpoint
    of its patch. Coupled grids use the whole (Abar, Bbar, Cbar) up to ``max_states`` states; larger ones
    get per-cell LQR with the coupling cancelled as a measured disturbance (``eval.lqr_large``).

    Parameters
    ----------
    rho : float
        Action weight relative to the normalised output error (> 0); small = aggressive.
    per_cell : bool or None
        Design per subsystem (True), on the whole grid (False), or per subsystem exactly when the grid is
        uncoupled (None, the default). Per-cell design of a coupled grid ignores the coupling.
    max_states : int
        Largest n_x for a whole-grid design (dense Riccati equation, O(n_x³)); larger coupled grids get the
        decoupled per-cell design of ``eval.lqr_large``.
    """

    name = "lqr"
    needs_state = True

    def __init__(self, rho: float = 0.1, *, per_cell: bool | None = None, max_states: int = 600):
        if not rho > 0:
            raise ValueError(f"rho must be > 0, got {rho}")
        self.rho = float(rho)
        self.per_cell = per_cell
        self.max_states = int(max_states)
        self._x = None
        self._design = None

    def params(self) -> dict:
        return {"rho": self.rho}

    def for_plant(self, plant) -> "LQRController":
        ctl = LQRController(self.rho, per_cell=self.per_cell, max_states=self.max_states)
        ctl._design = ctl._design_for(plant)
        return ctl

    # -- design ---------------------------------------------------------------------------------
    def _design_for(self, plant):
        import control

        N = plant.N
        reach = _reach(plant).ravel()
        W = getattr(plant, "W", None)
        uncoupled = W is None or sp.csr_matrix(W).count_nonzero() == 0
        per_cell = (uncoupled and plant.K > 1) if self.per_cell is None else (self.per_cell and plant.K > 1)
        if per_cell:
            # batched Riccati solve over the cells (eval.lqr_large): the same gains as dlqr per cell to ~1e-12
            from .lqr_large import decoupled_design

            return decoupled_design(plant, self.rho, reach, cancel_coupling=False)
        n_x = plant.Abar.shape[0]
        if n_x > self.max_states:
            # per-cell LQR with the coupling cancelled as a measured disturbance (eval.lqr_large)
            from .lqr_large import decoupled_design

            return decoupled_design(plant, self.rho, reach)
        A = np.asarray(plant.Abar.toarray(), dtype=np.float64)
        B = np.asarray(plant.Bbar.toarray(), dtype=np.float64)
        C = np.asarray(plant.Cbar.toarray(), dtype=np.float64)
        Q = (C.T / reach**2) @ C + 1e-6 * np.eye(n_x)  # = C^T diag(1 / reach²) C
        if B.shape[1] > n_x:  # mimo: more inputs than states; exact reductions through the SVD of B
            from .lqr_large import dlqr_wide, feedforward_wide

            K = dlqr_wide(A, B, Q, self.rho)
            Nx, Nu = feedforward_wide(A, B, C)
        else:
            K, _, _ = control.dlqr(A, B, Q, self.rho * np.eye(B.shape[1]))
            K = np.asarray(K)
            Nx, Nu = _tracking_feedforward(A, B, C)
        return {"kind": "grid", "K": K, "Kr": Nu + K @ Nx, "N": N}

    # -- interface ------------------------------------------------------------------------------
    def reset(self, batch: int) -> None:
        self._x = None

    def observe(self, x) -> None:
        self._x = np.asarray(x, dtype=np.float64)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        if self._design is None or self._x is None:
            raise ValueError("LQRController needs for_plant(plant) and observe(x) before act")
        d = self._design
        shape = np.shape(s)
        B = shape[0]
        r = np.asarray(setpoint, dtype=np.float64).reshape(B, -1)
        if d["kind"] == "grid":
            u = r @ d["Kr"].T - self._x @ d["K"].T
            return _out(u, shape)
        if d["kind"] == "decoupled":
            from .lqr_large import decoupled_act

            return _out(decoupled_act(d, self._x, r), shape)
        K_cells = d["Kx"].shape[0]
        # each cell's target: the mean setpoint over its pixels
        r_cell = np.zeros((B, K_cells))
        np.add.at(r_cell.T, d["pix_cell"], r.T)
        r_cell /= d["counts"]
        x_cell = self._x.reshape(B, K_cells, d["n"])
        u_cell = d["Kr"] * r_cell - np.einsum("kn,bkn->bk", d["Kx"], x_cell)
        return _out(u_cell[:, d["pix_cell"]], shape)


def check_lead(lead: float) -> float:
    """``lead`` as a float when it is a setpoint lead ``SetpointLead`` accepts ([0, 2]), else ``InputError``."""
    if not 0.0 <= float(lead) <= 2.0:
        raise InputError(f"setpoint_lead must be in [0, 2], got {lead}")
    return float(lead)


def check_approach(approach: float, what: str = "still_approach", top: float = 1.0) -> float:
    """``approach`` as a float when ``SetpointLead`` accepts it ((0, top]), else ``InputError`` naming ``what``."""
    if not 0.0 < float(approach) <= top:
        raise InputError(f"{what} must be in (0, {top:g}], got {approach}")
    return float(approach)


def check_setpoint_factors(lead: float, approach: float = 1.0, first_approach: float | None = None) -> None:
    """``InputError`` unless ``SetpointLead(controller, lead, approach, first_approach)`` accepts all three."""
    check_lead(lead)
    check_approach(approach)
    if first_approach is not None:
        check_approach(first_approach, "first_approach", 2.0)


class SetpointLead:
    """Setpoint extrapolation around any controller: the inner one is asked for ``sp_{t+1} + lead (sp_{t+1} - sp_t)``.

    The one-step oracle puts s_{t+1} on sp_{t+1} when it can; with bounded actions and a setpoint that moves
    every step (``fast``) it saturates and falls behind, and a target a little ahead of the setpoint's motion
    keeps it closer to the band on the next steps. With the default approach factors a constant setpoint is
    passed through unchanged, and so is the first step of an episode (no earlier setpoint seen). Plant-blind: it
    uses only the setpoints the controller was given and the state it observes. ``for_plant``, ``needs_state``,
    ``observe`` and ``plant_changed`` are the inner controller's.

    Parameters
    ----------
    controller
        Anything with the controller interface.
    lead : float
        Extrapolation factor in [0, 2]; 0 is the inner controller itself.
    approach : float
        In (0, 1]. Where a cell's setpoint equals the one of the last call, and at the first call (no motion
        seen), the inner controller is asked for ``s_t + approach (sp_{t+1} - s_t)`` instead of ``sp_{t+1}``: a
        share of the remaining error per step, which damps a controller that over-corrects about a still
        setpoint. Cells whose setpoint moves get the lead target. 1 (default) is the plain target.
    first_approach : float or None
        In (0, 2]. At an episode's first call only, the inner controller is asked for ``s_t + first_approach
        (sp_{t+1} - s_t)`` in place of ``approach``'s target: above 1 a bolder first action (a target beyond the
        setpoint, not clipped to what the plant can reach), where the window has not yet shown how the plant
        responds to an action; 1 the plain target. None (default): ``approach`` applies at the first call too.
    """

    def __init__(self, controller, lead: float, approach: float = 1.0, first_approach: float | None = None):
        self.inner = controller
        self.lead = check_lead(lead)
        self.approach = check_approach(approach)
        self.first_approach = (None if first_approach is None
                               else check_approach(first_approach, "first_approach", 2.0))
        self.name = getattr(controller, "name", type(controller).__name__)
        self._sp = None

    @classmethod
    def around(cls, controller, lead: float = 0.0, approach: float = 1.0, first_approach: float | None = None):
        """``controller`` asked for these targets: itself where they change nothing (no lead, the plain target
        where the setpoint is still and at the first call), else wrapped in ``SetpointLead``."""
        check_setpoint_factors(lead, approach, first_approach)
        if not lead and approach == 1.0 and first_approach in (None, 1.0):
            return controller
        return cls(controller, lead, approach, first_approach)

    def __getattr__(self, key):
        # only reached for attributes this wrapper lacks: the inner controller's needs_state, observe, ...
        if key.startswith("_") or key == "inner":
            raise AttributeError(key)
        if key == "for_plant":
            bind = getattr(self.inner, "for_plant")
            return lambda plant: SetpointLead(bind(plant), self.lead, self.approach, self.first_approach)
        return getattr(self.inner, key)

    def reset(self, batch: int) -> None:
        self._sp = None
        if callable(getattr(self.inner, "reset", None)):
            self.inner.reset(batch)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        sp = np.asarray(setpoint, dtype=np.float64)
        first = self._sp is None or self._sp.shape != sp.shape
        if first or self.lead == 0.0:
            target = sp
        else:
            target = sp + self.lead * (sp - self._sp)
        k = self.first_approach if first and self.first_approach is not None else self.approach
        if k != 1.0:
            still = np.ones(sp.shape, dtype=bool) if first else sp == self._sp
            s_now = np.asarray(s, dtype=np.float64)
            target = np.where(still, s_now + k * (sp - s_now), target)
        self._sp = sp
        return self.inner.act(s_prev, a_prev, s, target.astype(np.asarray(setpoint).dtype, copy=False))


BASELINES = {
    "zero": ZeroController,
    "random": RandomController,
    "bang-bang": BangBangController,
    "pid": PIDController,
    "lqr": LQRController,
    "oracle": OracleController,
}
"""Name -> class of every baseline (each constructible with defaults)."""
