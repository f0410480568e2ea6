"""DiLong-Crowd: a Gymnasium crowd-navigation benchmark on real pedestrians with long-horizon forecasts.

``import dilong_env`` registers ``DiLongCrowd-v0`` (idempotently, with a string entry point so
that ``gymnasium.make("dilong_env:DiLongCrowd-v0")`` also works in spawned subprocesses).
"""

from gymnasium.envs.registration import register, registry

from predictors import __version__

ENV_ID = "DiLongCrowd-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="dilong_env.env:DiLongCrowdEnv")

__all__ = ["ENV_ID", "__version__"]
