"""The training checkpoint: what ``--resume`` needs to continue a run exactly (no pickle).

    <run>/checkpoint/unet.safetensors     training (non-EMA) weights
    <run>/checkpoint/ema.safetensors      EMAModel shadow parameters, by parameter name
    <run>/checkpoint/optimizer.pt         AdamW state_dict (tensors and numbers: torch.load(weights_only=True))
    <run>/checkpoint/state.pt             step, seconds, cpu_seconds, world_size, lr-scheduler and EMA scalars,
                                          SHA-256 of the three files above (checked on resume)
    <run>/checkpoint/rng_rank<r>.pt       process r's noise generator and torch RNG states

The data order needs nothing: it is a function of (seed, step) (``diffusion.data.StepBatchSampler``).
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from datagen.outputs import write_failure
from datagen.errors import InputError

from .run import _sha256, recover_dir, replace_dir

__all__ = ["save_checkpoint", "load_checkpoint", "write_error", "HASHED"]

HASHED = ("unet.safetensors", "ema.safetensors", "optimizer.pt")
"""Checkpoint files whose SHA-256 state.pt records and ``load_checkpoint`` checks."""


def save_checkpoint(accelerator, ckpt: Path, unet, ema, optimizer, lr_sched, gen, step, seconds, cpu_seconds) -> None:
    """Write ``ckpt`` (via a temporary folder): every process its RNG, the main process the rest."""
    tmp = ckpt.with_name(f".{ckpt.name}.tmp")
    if accelerator.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    accelerator.wait_for_everyone()
    try:
        torch.save({"generator": gen.get_state(), "torch": torch.get_rng_state()}, tmp / f"rng_rank{accelerator.process_index}.pt")
        if accelerator.is_main_process:
            model = accelerator.unwrap_model(unet)
            names = [n for n, _ in model.named_parameters()]
            save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, tmp / "unet.safetensors")
            save_file({n: s.detach().cpu().contiguous() for n, s in zip(names, ema.shadow_params)}, tmp / "ema.safetensors")
            torch.save(optimizer.state_dict(), tmp / "optimizer.pt")
            ema_state = {k: v for k, v in ema.state_dict().items() if k != "shadow_params"}
            hashes = {n: _sha256(tmp / n) for n in HASHED}  # safetensors would load flipped bytes silently
            torch.save({"step": step, "seconds": seconds, "cpu_seconds": cpu_seconds, "world_size": accelerator.num_processes,
                        "lr_scheduler": lr_sched.state_dict(), "ema": ema_state, "sha256": hashes}, tmp / "state.pt")
    except Exception as exc:
        shutil.rmtree(tmp, ignore_errors=True)  # a partial checkpoint must not fill the disk; checkpoint/ is intact
        raise write_error(exc, ckpt, 4 * sum(p.numel() * p.element_size() for p in unet.parameters())) from None
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        replace_dir(tmp, ckpt)
    accelerator.wait_for_everyone()


def write_error(exc: Exception, path: Path, need: int) -> Exception:
    """The error to raise when writing ``path`` failed: torch.save and safetensors report a full disk or a
    file-size limit (``ulimit -f``) as a RuntimeError / SafetensorError without errno, so
    ``datagen.outputs.write_failure`` recognises them and says ``OSError(ENOSPC | EFBIG)``, one line."""
    free = shutil.disk_usage(path.parent if path.parent.exists() else ".").free
    note = (f"{free / 2**20:.1f} MiB free, about {need / 2**20:.1f} MiB needed; the last complete checkpoint and "
            f"run files are kept")
    return write_failure(exc, path, need, note)


def _load(path: Path, **kw):
    """``torch.load(weights_only=True)``; a file holding other Python objects is refused in one line."""
    try:
        return torch.load(path, weights_only=True, **kw)
    except Exception as exc:
        if type(exc).__name__ == "UnpicklingError" or "weights_only" in str(exc):
            raise InputError(f"{path}: not a checkpoint file this toolkit wrote (it holds Python objects that a "
                             f"safe load refuses); delete the checkpoint folder or train anew") from None
        raise


def _check_state(ckpt: Path, state) -> None:
    """InputError unless state.pt holds a plausible step, times and world size."""
    ok = isinstance(state, dict) and all(k in state for k in ("step", "seconds", "world_size", "lr_scheduler", "ema"))
    ok = ok and isinstance(state["step"], int) and state["step"] >= 0 and isinstance(state["world_size"], int)
    ok = ok and state["world_size"] >= 1 and all(
        isinstance(state.get(k, 0.0), (int, float)) and math.isfinite(state.get(k, 0.0)) and state.get(k, 0.0) >= 0
        for k in ("seconds", "cpu_seconds"))
    if not ok:
        raise InputError(f"{ckpt / 'state.pt'}: not a valid checkpoint state (step, times or world size missing, "
                         f"negative or not numbers); cannot resume from this checkpoint")


def load_checkpoint(accelerator, ckpt: Path, unet, ema, optimizer, lr_sched, gen) -> tuple[int, float, float]:
    """Restore everything ``save_checkpoint`` wrote into the live objects; returns (step, seconds, cpu_seconds)."""
    if accelerator.is_main_process:
        recover_dir(ckpt)  # killed between replace_dir's renames: the previous checkpoint is complete
    accelerator.wait_for_everyone()
    needed = ["unet.safetensors", "ema.safetensors", "optimizer.pt", "state.pt", f"rng_rank{accelerator.process_index}.pt"]
    missing = [n for n in needed if not (ckpt / n).is_file()]
    if missing:
        raise InputError(f"{ckpt}: cannot resume, missing {missing[0]}")
    try:
        state = _load(ckpt / "state.pt")
        _check_state(ckpt, state)
        for name, digest in state.get("sha256", {}).items():
            if _sha256(ckpt / name) != digest:
                raise InputError(f"{ckpt / name}: does not match the sha256 in state.pt (modified or truncated); "
                                 f"cannot resume from this checkpoint")
        if state["world_size"] != accelerator.num_processes:
            raise InputError(f"{ckpt}: written by {state['world_size']} processes, resumed with "
                             f"{accelerator.num_processes}; resume with the same number")
        model = accelerator.unwrap_model(unet)
        model.load_state_dict(load_file(ckpt / "unet.safetensors"))
        shadow = load_file(ckpt / "ema.safetensors")
        ema.load_state_dict({**state["ema"], "shadow_params": [shadow[n] for n, _ in model.named_parameters()]})
        ema.to(accelerator.device)
        optimizer.load_state_dict(_load(ckpt / "optimizer.pt", map_location="cpu"))
        lr_sched.load_state_dict(state["lr_scheduler"])
        rng = _load(ckpt / f"rng_rank{accelerator.process_index}.pt")
        gen.set_state(rng["generator"])
        torch.set_rng_state(rng["torch"])
    except InputError:
        raise
    except Exception as exc:  # a damaged checkpoint: say so in one line
        raise InputError(f"{ckpt}: cannot resume from this checkpoint ({' '.join(str(exc).split())[:200]})") from None
    return int(state["step"]), float(state["seconds"]), float(state.get("cpu_seconds", 0.0))
