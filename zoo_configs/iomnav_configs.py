"""rl_zoo3 hyperparameters for the IOM navigation envs, as Python objects (from
:mod:`iomnav_sb3.experiments.rows`, where they and the ablation rows are defined)::

    python -m rl_zoo3.train --algo ppo_lstm --env ObjectNav-IOM-v0 --gym-packages iomnav_sb3 \\
        --conf-file zoo_configs/iomnav_configs.py --num-threads 1
"""

from iomnav_sb3.experiments.rows import PPO_SETTINGS, ROWS, hyperparams

__all__ = ["PPO_SETTINGS", "ROWS", "hyperparams"]
