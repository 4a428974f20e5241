"""Packaging beyond setup.cfg: ship the top-level zoo_configs/ folder (where rl_zoo3 users point
--conf-file) inside the package as iomnav_sb3/zoo_configs, so an installed iomnav finds it."""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["iomnav_sb3*"]) + ["iomnav_sb3.zoo_configs", "iomnav_sb3.zoo_configs.ablations"],
    package_dir={"iomnav_sb3.zoo_configs": "zoo_configs"},
)
