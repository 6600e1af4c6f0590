"""The DDPM controller: a trained window model asked for ``a_t`` given the other channels (DESIGN §1, §4, §8).

    from diffusion import DiffusionController
    ctrl = DiffusionController.from_pretrained("runs/x", sampler="ddim", steps=10, samples=5, governor=True)
    ctrl.reset(batch)
    a = ctrl.act(s_prev, a_prev, s, setpoint)      # (B, N, N) float32 in, (B, N, N) float32 in [-1, 1] out

The setpoint goes into the ``s_next`` channel; the known channels are every model channel but ``a``
(history channels ``s_prev2``, ``a_prev2``, ... come from an internal buffer that ``reset`` clears).
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import torch

from datagen.errors import InputError
from datagen.threads import resolve_threads, torch_threads

from .run import load_run
from .conditioning import resolve_conditioning
from .sample import SamplerConfig, make_scheduler, sample

__all__ = ["DiffusionController", "COMBINES", "check_combine", "combine_samples"]


def _with_threads(act):
    """Run ``act`` with the controller's torch thread count for k × B × N² pixels per UNet call (CPU only)."""

    @functools.wraps(act)
    def wrapped(self, s_prev, *args, **kwargs):
        if self.device.type != "cpu":
            return act(self, s_prev, *args, **kwargs)
        shape = np.shape(s_prev)  # (B, N, N): the grid acted on (may exceed the trained one, issue 12)
        pixels = self.samples * int(np.prod(shape))
        with torch_threads(resolve_threads(self.threads, pixels)):
            return act(self, s_prev, *args, **kwargs)

    return wrapped


class DiffusionController:
    """Choose ``a_t`` by sampling the ``a`` channel of a window whose ``s_next`` channel is the setpoint.

    Parameters
    ----------
    run : object from ``diffusion.run.load_run``
        ``.unet``, ``.scheduler``, ``.config`` (run.json), ``.normalize``, ``.denormalize``.
    sampler : {"ddim", "ddpm"}
    steps : int or None
        Denoising steps; None: 10 for DDIM, the full schedule for DDPM.
    conditioning : {"auto", "trained", "replacement"}
        ``auto``: as the model was trained (fixed-target, noisy-target), by replacement for ``full``.
    samples : int
        k samples per call, combined per cell by ``combine``.
    combine : {"median", "cautious"}
        How k > 1 samples make the action. ``median`` (default): their median (the lower middle one for even k).
        ``cautious``: their mean weighted by ``1 / (a_i^2 + 1e-6)``, i.e. ``sum a_i^-1 / sum a_i^-2``: the action
        that minimises the expected squared error of ``b a - d`` when the samples' spread is that of ``d / b`` over
        an unknown gain ``b`` (``E[b] / E[b^2]`` times ``d``), bolder samples counting less.
    seed : int
        Seeds the controller's ``torch.Generator``; ``reset`` reseeds it, so the same seed and the same
        inputs give the same actions.
    governor : bool
        Reference governor (DESIGN §8): request ``s + clip(setpoint - s, -step_p95, step_p95)``, a step
        toward the setpoint no larger than the training data's 95th-percentile one-step change.
    device : str
    eta, jump_length, resample, unet_dtype, init_noise : see ``SamplerConfig`` (``unet_dtype="bfloat16"`` for
        speed; ``init_noise=0``: deterministic DDIM from the prior's mean, a point estimate of a).
    grid : int, None or "trained"
        Grid sizes ``act`` accepts. ``"trained"`` (default): only run.json's grid. ``None``: any N the UNet's
        down-sampling allows (a multiple of ``2 ** (levels - 1)``): train small, control large (issue 12).
        An int: exactly that N.
    tiling : bool
        On a grid larger than the trained one, cut it into tiles of the trained size and sample each tile as
        its own window (a batch of tiles): exactly the model's behaviour at its own N, tile by tile, with no
        information across tile borders. False (default): the fully convolutional UNet sees the whole grid.
    channels_last : bool
        Hold the UNet's weights in channels-last memory format (``torch.channels_last``); the same values to
        float tolerance (``tests/test_distill.py``), faster or not depending on the CPU (``eval bench``).
    compile : bool
        Wrap the UNet in ``torch.compile`` (the first ``act`` pays the compilation; needs a C compiler).
    threads : int or "auto"
        torch threads while sampling on CPU; ``"auto"``: ``datagen.threads.torch_threads_for`` of the pixels
        of one UNet call (k × B × N²), one thread for the batches of a closed-loop evaluation on 2 cores.
        The previous thread count is restored after each call.
    """

    def __init__(
        self,
        run,
        *,
        sampler: str = "ddim",
        steps: int | None = None,
        conditioning: str = "auto",
        samples: int = 1,
        combine: str = "median",
        seed: int = 0,
        governor: bool = False,
        device: str = "cpu",
        eta: float = 0.0,
        jump_length: int = 1,
        resample: int = 1,
        unet_dtype: str = "float32",
        init_noise: float = 1.0,
        grid: int | None | str = "trained",
        tiling: bool = False,
        channels_last: bool = False,
        compile: bool = False,
        threads: int | str = "auto",
    ):
        cfg = run.config
        self.threads = threads
        resolve_threads(threads, 1)  # bad values fail here, not at the first act()
        self.run = run
        self.channels = tuple(cfg["channels"])
        if "a" not in self.channels or "s_next" not in self.channels:
            raise InputError(f"model channels {self.channels} lack 'a' or 's_next'; not a controller model")
        self.trained_grid = int(cfg["grid"])
        self.grid = self.trained_grid if grid == "trained" else (None if grid is None else int(grid))
        self.tiling = bool(tiling)
        self.factor = 2 ** (len(run.unet.config.block_out_channels) - 1)  # each down block but the last halves N
        if self.grid is not None:
            self._check_grid(self.grid)
        self.mode = cfg.get("mode", "full")
        self.history = int(cfg.get("history", 0))
        self.known = tuple(c for c in self.channels if c != "a")
        self.conditioning = resolve_conditioning(conditioning, self.mode, self.known, tuple(cfg.get("known", ())))
        if self.conditioning == "replacement" and self.mode != "full":
            warnings.warn(
                f"{self.mode} model sampled by replacement: its known channels were trained clean", stacklevel=2
            )
        if int(samples) < 1:
            raise InputError(f"samples must be >= 1, got {samples}")
        self.samples = int(samples)
        self.combine = check_combine(combine)
        self.seed = int(seed)
        self.governor = bool(governor)
        self.step_p95 = cfg.get("step_p95")
        if self.governor and not self.step_p95:
            raise InputError("governor=True needs run.json's step_p95, which this model lacks")
        self.sampler_config = SamplerConfig(
            sampler=sampler, steps=steps, eta=eta, jump_length=jump_length, resample=resample, unet_dtype=unet_dtype,
            init_noise=init_noise,
        )
        self._sampling_scheduler = make_scheduler(dict(run.scheduler.config), self.sampler_config)
        self.device = torch.device(device)
        self.unet = run.unet.to(self.device).eval()
        if channels_last:
            self.unet = self.unet.to(memory_format=torch.channels_last)
        if compile:
            self.unet = torch.compile(self.unet)
        mask = torch.tensor([c in self.known for c in self.channels])
        self._mask = mask
        self._a = self.channels.index("a")
        self.reset()

    @classmethod
    def from_pretrained(cls, run_dir, sampler: str | None = None, steps: int | None = None,
                        samples: int | None = None, device: str = "cpu", **kwargs) -> "DiffusionController":
        """Load ``run_dir`` (DESIGN §4 layout) and build a controller; ``kwargs`` as for the class.

        ``sampler``, ``steps`` and ``samples`` left as None take the run's defaults: run.json ``sampling``
        when it has one (a distilled student: DDIM, 1 step, 1 sample; ``diffusion.distill``), else DDIM,
        ``steps=None`` (10 steps for DDIM, the full training schedule for DDPM) and 1 sample. A run whose
        run.json says ``complete: false`` (training stopped or still running) loads with a warning.
        """
        run = load_run(run_dir, device=device)
        if run.config.get("complete") is False:
            warnings.warn(f"{run_dir}: an incomplete run (run.json complete: false, step {run.config.get('step')} "
                          f"of {run.config.get('config', {}).get('steps')}); its training did not finish", stacklevel=2)
        sampler, steps, samples = _run_defaults(run.config, sampler, steps, samples)
        return cls(run, sampler=sampler, steps=steps, samples=samples, device=device, **kwargs)

    # -- state -------------------------------------------------------------------------------------
    def reset(self, batch: int | None = None) -> None:
        """Start a new episode: clear the history buffer and reseed the generator."""
        self.generator = torch.Generator(self.device).manual_seed(self.seed)
        self._past: list[tuple[np.ndarray, np.ndarray]] = []  # (s_prev, a_prev) of earlier calls, newest last
        self._batch = batch

    # -- acting ------------------------------------------------------------------------------------
    def _check_grid(self, n: int) -> None:
        if self.grid is not None and n != self.grid:
            raise InputError(f"grid {n}x{n}; the model was trained on {self.trained_grid}x{self.trained_grid}"
                             + ("" if self.grid == self.trained_grid else f" and the controller set to {self.grid}")
                             + " (from_pretrained(..., grid=None) takes other sizes)")
        step = self.trained_grid if self.tiling else self.factor
        if n < 1 or n % step:
            raise InputError(f"grid {n}x{n} is not a multiple of {step} "
                             + ("(the trained grid, for tiling)" if self.tiling else "(the UNet's down-sampling)"))

    def _check(self, name: str, x) -> np.ndarray:
        arr = np.asarray(x)
        if arr.dtype.kind != "f":
            raise InputError(f"{name} must be a float array, got dtype {arr.dtype}")
        if arr.ndim != 3:
            raise InputError(f"{name} must have shape (B, N, N), got {arr.shape}")
        if arr.shape[1] != arr.shape[2]:
            raise InputError(f"{name} must be square (B, N, N), got {arr.shape}")
        if self.grid == self.trained_grid and arr.shape[1] != self.grid:
            raise InputError(f"{name} has grid {arr.shape[1]}x{arr.shape[2]}; the model was trained on {self.grid}x{self.grid}")
        self._check_grid(arr.shape[1])
        if not np.isfinite(arr).all():
            raise InputError(f"{name} contains NaN or inf")
        return arr.astype(np.float32, copy=False)

    def window(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        """The raw-unit window (B, C, N, N) the model is conditioned on (``a`` is 0, ignored)."""
        arrs = {n: self._check(n, v) for n, v in (("s_prev", s_prev), ("a_prev", a_prev), ("s", s), ("setpoint", setpoint))}
        shapes = {a.shape for a in arrs.values()}
        if len(shapes) != 1:
            raise InputError(f"s_prev, a_prev, s and setpoint must have one shape, got {sorted(shapes)}")
        B = arrs["s"].shape[0]
        if self._batch is not None and B != self._batch:
            raise InputError(f"batch {B} differs from reset({self._batch}); call reset({B}) first")
        if self._past and self._past[-1][0].shape[0] != B:
            raise InputError(f"batch {B} differs from the previous call's; call reset({B}) first")
        sp = arrs["setpoint"]
        if self.governor:
            lim = float(self.step_p95)
            sp = arrs["s"] + np.clip(sp - arrs["s"], -lim, lim)
        vals = {"s_prev": arrs["s_prev"], "a_prev": arrs["a_prev"], "s": arrs["s"], "s_next": sp}
        # History k >= 2: s_{t-k}, a_{t-k} from earlier calls; before the episode start, the earliest
        # known state and a zero action (a plant at rest, as the episode-start convention of DESIGN).
        oldest_s = self._past[0][0] if self._past else arrs["s_prev"]
        for k in range(2, self.history + 2):
            idx = len(self._past) - (k - 1)
            s_k, a_k = self._past[idx] if idx >= 0 else (oldest_s, np.zeros_like(oldest_s))
            vals[f"s_prev{k}"], vals[f"a_prev{k}"] = s_k, a_k
        n = arrs["s"].shape[1]
        out = np.zeros((B, len(self.channels), n, n), np.float32)
        for i, c in enumerate(self.channels):
            if c == "a":
                continue
            if c not in vals:
                raise InputError(f"model channel {c!r} is not one the controller can fill")
            out[:, i] = vals[c]
        if self.history:
            self._past.append((arrs["s_prev"].copy(), arrs["a_prev"].copy()))
            del self._past[: -self.history]
        return out

    @_with_threads
    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        """The action a_t, (B, N, N) float32 in [-1, 1], for s_{t-1}, a_{t-1}, s_t and the setpoint sp_{t+1}.

        Each argument is a (B, N, N) float array in raw units. With ``samples`` k > 1 the action combines k
        samples per cell (``combine``).
        """
        win = self.window(s_prev, a_prev, s, setpoint)
        B, n = win.shape[0], win.shape[-1]
        g = self.trained_grid
        tiled = self.tiling and n != g
        if tiled:  # (B, C, n, n) -> (B * nt * nt, C, g, g), tile (i, j) of window b at row b * nt² + i * nt + j
            nt = n // g
            C = win.shape[1]
            win = win.reshape(B, C, nt, g, nt, g).transpose(0, 2, 4, 1, 3, 5).reshape(B * nt * nt, C, g, g)
        x0 = self.run.normalize(torch.from_numpy(np.ascontiguousarray(win)).to(self.device))
        if self.samples > 1:
            x0 = x0.repeat(self.samples, 1, 1, 1)  # sample-major: rows j*B .. (j+1)*B-1 are sample j
        gen = sample(
            self.unet,
            self.run.scheduler,
            x0,
            self._mask,
            config=self.sampler_config,
            conditioning=self.conditioning,
            mode=self.mode,
            generator=self.generator,
            sampling_scheduler=self._sampling_scheduler,
        )
        Bw, m = win.shape[0], win.shape[-1]
        a = self.run.denormalize(gen)[:, self._a].reshape(self.samples, Bw, m, m)
        a = combine_samples(a, self.combine) if self.samples > 1 else a[0]
        a = a.clamp_(-1.0, 1.0).cpu().numpy().astype(np.float32)
        if tiled:
            a = a.reshape(B, nt, nt, g, g).transpose(0, 1, 3, 2, 4).reshape(B, n, n)
        return a


COMBINES = ("median", "cautious")
"""``DiffusionController(combine=...)`` values."""


def check_combine(how: str) -> str:
    """``how`` if it is one of ``COMBINES``, else ``InputError``."""
    if how not in COMBINES:
        raise InputError(f"unknown combine {how!r}; use {' or '.join(COMBINES)}")
    return how


def combine_samples(a: torch.Tensor, how: str = "median") -> torch.Tensor:
    """One action per cell from ``a`` (k, ...) samples: their median, or (``cautious``) their mean weighted by
    ``1 / (a_i^2 + 1e-6)`` (see ``DiffusionController``)."""
    if check_combine(how) == "median":
        return a.median(dim=0).values
    w = 1.0 / (a.double() ** 2 + 1e-6)
    return ((w * a.double()).sum(dim=0) / w.sum(dim=0)).to(a.dtype)


def _run_defaults(config: dict, sampler, steps, samples) -> tuple[str, int | None, int]:
    """Fill the sampler settings not given from run.json ``sampling`` (a distilled student's defaults).

    A student predicts x0 in one pass from t = T - 1 (``prediction_type="sample"``); sampled with other
    settings than its own it is outside what it was trained for, which gets a warning.
    """
    own = config.get("sampling") or {}
    given = {"sampler": sampler, "steps": steps, "samples": samples}
    out = {k: (v if v is not None else own.get(k)) for k, v in given.items()}
    if own and any(v is not None and v != own.get(k) for k, v in given.items() if k != "samples"):
        warnings.warn(f"{config.get('teacher', {}).get('path', 'this')} student was distilled for "
                      f"{own.get('sampler')}-{own.get('steps')}; sampling it with {out['sampler']}-{out['steps']} "
                      f"leaves what it was trained for", stacklevel=3)
    return (out["sampler"] if out["sampler"] is not None else "ddim", out["steps"],
            int(out["samples"]) if out["samples"] is not None else 1)
