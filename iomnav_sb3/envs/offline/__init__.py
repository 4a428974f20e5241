"""Offline AI2-THOR data backend: read (and write) the per-scene folders of ``AI2Thor_offline_data_2.0.2``."""

from iomnav_sb3.envs.offline.loader import OfflineDataError, load_offline_scene, make_offline_loader

__all__ = ["OfflineDataError", "load_offline_scene", "make_offline_loader"]
