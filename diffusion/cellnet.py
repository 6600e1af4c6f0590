"""A per-cell denoiser: the preset ``cell`` (``--preset cell``), for grids whose cells do not see each other.

    from diffusion.presets import make_unet
    net = make_unet("cell", channels=5, grid=8)      # same call, input and output as a UNet2DModel preset
    net(x_t, t).sample                                # (B, C, N, N): each cell's prediction from its own channels

Every layer is a 1 x 1 convolution, so cell (i, j)'s output depends only on cell (i, j)'s C channels and the
timestep: an MLP applied to every cell at once (hidden width ``hidden``, ``layers`` hidden layers, SiLU), with the
sinusoidal timestep embedding of diffusers' UNets (``Timesteps`` + ``TimestepEmbedding``) added to every hidden
layer. On an ``independent`` grid this is the right inductive bias: a cell's next state depends on its own
action only. On held-out plants it closes the gap between the UNet DDPM and a per-cell regression MLP, most of
all for per-cell and fast setpoints (README, issue 12).

The preset ``cell-nbr`` (``neighbours=True``) also feeds each cell the mean of its 4 neighbours' channels (a fixed
stencil, ``neighbour_padding`` ``circular`` for periodic grids, ``replicate`` for zero-flux ones). On a
``diffusion`` grid that is what the coupling is made of: the coupling input of cell k is the Laplacian row
``c (sum_j y_j - 4 y_k) = 4 c (mean_j y_j - y_k)``, so the cell sees it (``neighbour_mean``; tested against the
plant's W). It is still fully convolutional and takes any N, but a cell's output now depends on its neighbours.

The preset ``cell-global`` (``moments=True``) also feeds every cell the grid's first and second moments: the
mean over the grid of each channel and of each product of two channels (C + C (C + 1) / 2 numbers, the same for
every cell; ``grid_moments``). On a ``mimo`` grid no cell's own channels say what its action does: the response
to the last action is the whole grid's ``s_t - e^{-dt} s_{t-1}``, and the best plant-blind action is a multiple of
the last action fixed by inner products of such grid vectors (``eval.info_limit``), which are sums of these
moments. A cell's output then depends on the whole grid; it still takes any N.

It is a diffusers ``ModelMixin``/``ConfigMixin``, so ``save_pretrained``/``from_pretrained``, the EMA, the
samplers and ``DiffusionController`` treat it as they treat ``UNet2DModel``; ``diffusion.run.load_run`` picks the
class from ``unet/config.json``'s ``_class_name``. ``block_out_channels = (hidden,)`` records that it does not
down-sample, so it takes any N (``from_pretrained(..., grid=None)``) and its output at N = 32 is exactly its
output on each 8 x 8 tile (``cell``; ``cell-nbr`` only away from the tile edges).
"""

from __future__ import annotations

import torch
from diffusers.configuration_utils import ConfigMixin, register_to_config
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from diffusers.models.modeling_utils import ModelMixin
from diffusers.models.unets.unet_2d import UNet2DOutput
from torch import nn

__all__ = ["CellMLPDenoiser", "neighbour_mean", "grid_moments", "PADDINGS"]

PADDINGS = ("circular", "replicate")
"""Grid boundaries of the neighbour stencil: periodic (``circular``) or zero-flux (``replicate``)."""


def neighbour_mean(x: torch.Tensor, padding: str = "circular") -> torch.Tensor:
    """(B, C, H, W) -> the mean of each cell's 4 neighbours, per channel (``padding``: see ``PADDINGS``).

    With ``replicate`` a missing neighbour counts as the cell itself, so ``4 (mean - x)`` is the zero-flux
    Laplacian; with ``circular`` it is the periodic one.
    """
    if padding not in PADDINGS:
        raise ValueError(f"unknown neighbour padding {padding!r}; choose one of {', '.join(PADDINGS)}")
    p = nn.functional.pad(x, (1, 1, 1, 1), mode=padding)
    return 0.25 * (p[:, :, :-2, 1:-1] + p[:, :, 2:, 1:-1] + p[:, :, 1:-1, :-2] + p[:, :, 1:-1, 2:])


def grid_moments(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, C + C (C + 1) / 2, H, W): per sample, the grid mean of each channel and of each product
    x_i x_j (i <= j), broadcast to every cell."""
    B, C, H, W = x.shape
    flat = x.reshape(B, C, H * W)
    i, j = torch.triu_indices(C, C, device=x.device)
    second = torch.einsum("bin,bjn->bij", flat, flat)[:, i, j] / (H * W)
    m = torch.cat([flat.mean(dim=2), second], dim=1)
    return m[:, :, None, None].expand(B, m.shape[1], H, W)


class CellMLPDenoiser(ModelMixin, ConfigMixin):
    """The same MLP on every cell, conditioned on the diffusion timestep (module docstring)."""

    @register_to_config
    def __init__(self, sample_size: int = 8, in_channels: int = 5, out_channels: int = 5, hidden: int = 128,
                 layers: int = 3, time_channels: int = 32, block_out_channels: tuple[int, ...] | None = None,
                 neighbours: bool = False, neighbour_padding: str = "circular", moments: bool = False):
        super().__init__()
        if neighbour_padding not in PADDINGS:
            raise ValueError(f"unknown neighbour padding {neighbour_padding!r}; choose one of {', '.join(PADDINGS)}")
        self.time_proj = Timesteps(time_channels, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embedding = TimestepEmbedding(time_channels, hidden)
        features = in_channels * (2 if neighbours else 1) + (in_channels + in_channels * (in_channels + 1) // 2
                                                             if moments else 0)
        self.inp = nn.Conv2d(features, hidden, 1)
        self.blocks = nn.ModuleList(nn.Conv2d(hidden, hidden, 1) for _ in range(layers - 1))
        self.temb = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(layers))
        self.out = nn.Conv2d(hidden, out_channels, 1)
        self.act = nn.SiLU()

    def _embedding(self, sample: torch.Tensor, timestep) -> torch.Tensor:
        """(B, hidden): the timestep embedding of every sample of the batch."""
        t = timestep if torch.is_tensor(timestep) else torch.tensor([timestep], device=sample.device)
        t = t.reshape(-1).to(sample.device).expand(sample.shape[0])
        return self.time_embedding(self.time_proj(t).to(sample.dtype))

    def _features(self, sample: torch.Tensor) -> torch.Tensor:
        """The network's per-cell input: the channels, then with ``neighbours`` their 4-neighbour means, then with
        ``moments`` the grid's moments (``grid_moments``)."""
        parts = [sample]
        if self.config.neighbours:
            parts.append(neighbour_mean(sample, self.config.neighbour_padding))
        if self.config.moments:
            parts.append(grid_moments(sample))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)

    def forward(self, sample: torch.Tensor, timestep, return_dict: bool = True):
        emb = self._embedding(sample, timestep)
        C_out = sample.shape[1]
        sample = self._features(sample)
        # The 1 x 1 convolutions as one batched GEMM per layer on (B, N*N, C) rows, with the layer's bias and
        # timestep projection folded into the GEMM's addend: 1.4-3x faster than Conv2d at B = 64, N = 32 on
        # CPU, the same values to float rounding (tests/test_controller_grid.py).
        B, C, H, W = sample.shape
        h = sample.permute(0, 2, 3, 1).reshape(B, H * W, C)
        inplace = not torch.is_grad_enabled()
        for conv, proj in zip((self.inp, *self.blocks), self.temb):
            addend = (proj(emb) + conv.bias)[:, None, :]
            h = torch.baddbmm(addend, h, conv.weight[:, :, 0, 0].t().expand(B, -1, -1))
            h = nn.functional.silu(h, inplace=inplace)
        out = torch.baddbmm(self.out.bias.expand(B, 1, -1), h, self.out.weight[:, :, 0, 0].t().expand(B, -1, -1))
        out = out.reshape(B, H, W, C_out).permute(0, 3, 1, 2)
        return UNet2DOutput(sample=out) if return_dict else (out,)

    def forward_conv(self, sample: torch.Tensor, timestep) -> torch.Tensor:
        """The reference path: the same network as 1 x 1 ``Conv2d`` layers (what :meth:`forward` must equal)."""
        emb = self._embedding(sample, timestep)
        h = self.act(self.inp(self._features(sample)) + self.temb[0](emb)[:, :, None, None])
        for conv, proj in zip(self.blocks, self.temb[1:]):
            h = self.act(conv(h) + proj(emb)[:, :, None, None])
        return self.out(h)
