"""Environments: ``ObjectNavEnv`` and what it is made of (scenes, memories, rewards, metrics)."""

from iomnav_sb3.envs.objectnav_env import ObjectNavEnv

__all__ = ["ObjectNavEnv"]
