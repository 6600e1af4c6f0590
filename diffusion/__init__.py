"""Stage 2: UNet DDPMs on 5-channel windows: training, sampling, the DDPM controller (DESIGN §5).

``from diffusion import DiffusionController`` is resolved lazily, so ``import diffusion`` stays light
(no torch or diffusers until a name that needs them is used).
"""

__all__ = ["DiffusionController"]


def __getattr__(name):
    if name == "DiffusionController":
        from .controller import DiffusionController

        return DiffusionController
    raise AttributeError(f"module 'diffusion' has no attribute {name!r}")
