"""Offline AI2-THOR data backend: read (and write) the per-scene folders of ``AI2Thor_offline_data_2.0.2``."""

from iomnav_sb3.envs.offline.export import export_scene, write_offline_scene
from iomnav_sb3.envs.offline.loader import OfflineDataError, load_offline_scene, make_offline_loader

__all__ = ["OfflineDataError", "export_scene", "load_offline_scene", "make_offline_loader", "write_offline_scene"]
