"""Stage 1: N×N grids of LTI subsystems, the fast batched simulator, HDF5 datasets (DESIGN §1-§3)."""

from .plant import Plant, make_plant
from .schema import CHANNELS, SCHEMA_VERSION
from .errors import InputError

__all__ = ["CHANNELS", "SCHEMA_VERSION", "InputError", "Plant", "make_plant"]

from importlib.util import find_spec as _find_spec

if _find_spec("gymnasium") is not None:  # Gymnasium setpoint environments (optional extra `gym`)
    from .envs import register_envs

    register_envs()
