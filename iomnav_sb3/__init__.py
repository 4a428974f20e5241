"""iomnav-sb3: object-goal navigation with an implicit obstacle map (IOM) and non-local target
memory aggregation (NTMA) for Stable-Baselines3."""

from gymnasium.envs.registration import register, registry

from iomnav_sb3.envs import ObjectNavEnv
from iomnav_sb3.pretrained import load_pretrained

__version__ = "0.1.0"
__all__ = ["ObjectNavEnv", "__version__", "load_pretrained"]

ENV_IDS = {"ObjectNav-IOM-v0": {"dataset": "ithor"}, "ObjectNav-IOM-RoboTHOR-v0": {"dataset": "robothor"}}
for _env_id, _kwargs in ENV_IDS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point="iomnav_sb3.envs.objectnav_env:ObjectNavEnv", kwargs=_kwargs)
