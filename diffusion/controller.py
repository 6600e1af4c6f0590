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

from datagen.schema import InputError
from datagen.threads import resolve_threads, torch_threads

from .run import load_run
from .sample import SamplerConfig, make_scheduler, resolve_conditioning, sample

__all__ = ["DiffusionController"]


def _with_threads(act):
    """Run ``act`` with the controller's torch thread count for k × B × N² pixels per UNet call (CPU only)."""

    @functools.wraps(act)
    def wrapped(self, s_prev, *args, **kwargs):
        if self.device.type != "cpu":
            return act(self, s_prev, *args, **kwargs)
        pixels = self.samples * int(np.shape(s_prev)[0]) * self.grid * self.grid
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
        k samples per call; the action is their median per cell (the lower middle one for even k).
    seed : int
        Seeds the controller's ``torch.Generator``; ``reset`` reseeds it, so the same seed and the same
        inputs give the same actions.
    governor : bool
        Reference governor (DESIGN §8): request ``s + clip(setpoint - s, -step_p95, step_p95)``, a step
        toward the setpoint no larger than the training data's 95th-percentile one-step change.
    device : str
    eta, jump_length, resample, unet_dtype : see ``SamplerConfig`` (``unet_dtype="bfloat16"`` for speed).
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
        seed: int = 0,
        governor: bool = False,
        device: str = "cpu",
        eta: float = 0.0,
        jump_length: int = 1,
        resample: int = 1,
        unet_dtype: str = "float32",
        threads: int | str = "auto",
    ):
        cfg = run.config
        self.threads = threads
        resolve_threads(threads, 1)  # bad values fail here, not at the first act()
        self.run = run
        self.channels = tuple(cfg["channels"])
        if "a" not in self.channels or "s_next" not in self.channels:
            raise InputError(f"model channels {self.channels} lack 'a' or 's_next'; not a controller model")
        self.grid = int(cfg["grid"])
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
        self.seed = int(seed)
        self.governor = bool(governor)
        self.step_p95 = cfg.get("step_p95")
        if self.governor and not self.step_p95:
            raise InputError("governor=True needs run.json's step_p95, which this model lacks")
        self.sampler_config = SamplerConfig(
            sampler=sampler, steps=steps, eta=eta, jump_length=jump_length, resample=resample, unet_dtype=unet_dtype
        )
        self._sampling_scheduler = make_scheduler(dict(run.scheduler.config), self.sampler_config)
        self.device = torch.device(device)
        self.unet = run.unet.to(self.device).eval()
        mask = torch.tensor([c in self.known for c in self.channels])
        self._mask = mask
        self._a = self.channels.index("a")
        self.reset()

    @classmethod
    def from_pretrained(
        cls,
        run_dir,
        sampler: str = "ddim",
        steps: int | None = None,
        conditioning: str = "auto",
        samples: int = 1,
        seed: int = 0,
        governor: bool = False,
        device: str = "cpu",
        **kwargs,
    ) -> "DiffusionController":
        """Load ``run_dir`` (DESIGN §4 layout) and build a controller; see the class for the arguments.

        ``steps=None`` (default) is 10 steps for DDIM and the full training schedule for DDPM.
        """
        return cls(
            load_run(run_dir, device=device),
            sampler=sampler,
            steps=steps,
            conditioning=conditioning,
            samples=samples,
            seed=seed,
            governor=governor,
            device=device,
            **kwargs,
        )

    # -- state -------------------------------------------------------------------------------------
    def reset(self, batch: int | None = None) -> None:
        """Start a new episode: clear the history buffer and reseed the generator."""
        self.generator = torch.Generator(self.device).manual_seed(self.seed)
        self._past: list[tuple[np.ndarray, np.ndarray]] = []  # (s_prev, a_prev) of earlier calls, newest last
        self._batch = batch

    # -- acting ------------------------------------------------------------------------------------
    def _check(self, name: str, x) -> np.ndarray:
        arr = np.asarray(x)
        if arr.dtype.kind != "f":
            raise InputError(f"{name} must be a float array, got dtype {arr.dtype}")
        if arr.ndim != 3:
            raise InputError(f"{name} must have shape (B, N, N), got {arr.shape}")
        if arr.shape[1:] != (self.grid, self.grid):
            raise InputError(f"{name} has grid {arr.shape[1]}x{arr.shape[2]}; the model was trained on {self.grid}x{self.grid}")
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
        out = np.zeros((B, len(self.channels), self.grid, self.grid), np.float32)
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

        Each argument is a (B, N, N) float array in raw units. With ``samples`` k > 1 the action is the
        per-cell median of k samples.
        """
        win = self.window(s_prev, a_prev, s, setpoint)
        B = win.shape[0]
        x0 = self.run.normalize(torch.from_numpy(win).to(self.device))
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
        a = self.run.denormalize(gen)[:, self._a].reshape(self.samples, B, self.grid, self.grid)
        a = a.median(dim=0).values if self.samples > 1 else a[0]
        return a.clamp_(-1.0, 1.0).cpu().numpy().astype(np.float32)
