"""``UNet2DModel`` presets for C-channel N×N windows (C = 5 by default; history adds channels).

    from diffusion.presets import make_unet
    unet = make_unet("tiny", channels=5, grid=16)   # (B, 5, 16, 16) in, (B, 5, 16, 16) noise prediction out

| preset | block_out_channels | layers_per_block | attention | grid must divide by | params (C=5) |
|---|---|---|---|---|---|
| `tiny` | (32, 64) | 1 | none | 2 | 0.65 M |
| `small` | (32, 64, 128) | 2 | lowest level | 4 | 3.9 M |
| `paper` | (32, 32, 64, 64, 128, 128) | 2 | second-lowest level | 32 | 7.1 M |
| `cell` | (128,): per-cell MLP | 3 hidden | none | 1 | 0.10 M |
| `cell-global` | (128,): per-cell MLP + grid moments | 3 hidden | none | 1 | 0.10 M |

``cell`` is not a UNet: ``diffusion.cellnet.CellMLPDenoiser``, 1 x 1 convolutions only, so each cell sees
only its own channels (for ``independent`` grids; it cannot see a coupling). ``paper`` is the draft's network (the block layout of diffusers' unconditional-training example at a
quarter of its width). Each down block but the last halves the grid, so N must divide by
``2 ** (len(block_out_channels) - 1)``; ``check_grid`` says which preset fits otherwise.
"""

from __future__ import annotations

from datagen.errors import InputError

__all__ = ["PRESETS", "downsampling", "check_grid", "make_unet", "unet_class"]

PRESETS: dict[str, dict] = {
    "tiny": dict(
        block_out_channels=(32, 64),
        layers_per_block=1,
        down_block_types=("DownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "UpBlock2D"),
    ),
    "small": dict(
        block_out_channels=(32, 64, 128),
        layers_per_block=2,
        down_block_types=("DownBlock2D", "DownBlock2D", "AttnDownBlock2D"),
        up_block_types=("AttnUpBlock2D", "UpBlock2D", "UpBlock2D"),
    ),
    "paper": dict(
        block_out_channels=(32, 32, 64, 64, 128, 128),
        layers_per_block=2,
        down_block_types=("DownBlock2D",) * 4 + ("AttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "AttnUpBlock2D") + ("UpBlock2D",) * 4,
    ),
    "cell": dict(block_out_channels=(128,), hidden=128, layers=3),
    "cell-nbr": dict(block_out_channels=(128,), hidden=128, layers=3, neighbours=True),
    "cell-global": dict(block_out_channels=(128,), hidden=128, layers=3, moments=True),
}
"""``UNet2DModel`` keyword arguments of each preset (besides sample_size, in_channels, out_channels)."""

CELL_PRESETS = ("cell", "cell-nbr", "cell-global")
"""Presets built as ``diffusion.cellnet.CellMLPDenoiser`` (``cell-nbr``: with the 4-neighbour means;
``cell-global``: with the grid's first and second moments, for ``mimo`` grids)."""


def downsampling(preset: str) -> int:
    """Factor by which ``preset`` shrinks the grid at its lowest level; N must be a multiple of it."""
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}; presets are {','.join(PRESETS)}")
    return 2 ** (len(PRESETS[preset]["block_out_channels"]) - 1)


def check_grid(preset: str, grid: int) -> None:
    """Raise ``InputError`` when ``preset`` cannot take an N×N grid, naming the presets that can."""
    factor = downsampling(preset)
    if grid < 1 or grid % factor:
        fits = [p for p in PRESETS if grid >= 1 and grid % downsampling(p) == 0]
        hint = f"use --preset {' or '.join(fits)}" if fits else "no preset fits; use an even grid size"
        raise InputError(f"preset {preset!r} needs a grid size divisible by {factor}, got N={grid}; {hint}")


def make_unet(preset: str, channels: int, grid: int):
    """A freshly initialised ``diffusers.UNet2DModel`` (``cell``: ``CellMLPDenoiser``; uses torch's global RNG:
    seed it first)."""
    check_grid(preset, grid)
    if preset in CELL_PRESETS:
        from .cellnet import CellMLPDenoiser

        return CellMLPDenoiser(sample_size=grid, in_channels=channels, out_channels=channels, **PRESETS[preset])
    from diffusers import UNet2DModel  # imported here: the CLI answers --help and bad input without it

    return UNet2DModel(sample_size=grid, in_channels=channels, out_channels=channels, **PRESETS[preset])


def unet_class(config: dict):
    """The model class of a saved ``unet/config.json`` (its ``_class_name``): ``UNet2DModel`` or
    ``CellMLPDenoiser``."""
    if config.get("_class_name") == "CellMLPDenoiser":
        from .cellnet import CellMLPDenoiser

        return CellMLPDenoiser
    from diffusers import UNet2DModel

    return UNet2DModel
