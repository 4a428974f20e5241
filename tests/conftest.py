"""Test session set-up: a private scene cache, so tests never read or write the user's, and one
torch thread (small networks on a small CPU: faster, and immune to oversubscription); the policy
tests' ``env`` and ``batch`` fixtures, and the sweep tests' ``postgres`` and ``rows_dir`` (in sweeps.py)."""

import os
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import pytest
import torch as th

os.environ["IOMNAV_CACHE_DIR"] = tempfile.mkdtemp(prefix="iomnav-test-cache-")
sys.path.insert(0, str(Path(__file__).parent))
th.set_num_threads(1)


from helpers import make_env, random_motion_batch  # noqa: E402  (after the cache is set)
from sweeps import postgres, rows_dir  # noqa: E402, F401  (fixtures)


@pytest.fixture(scope="module")
def env() -> gym.Env:
    return make_env()


@pytest.fixture(scope="module")
def batch(env: gym.Env) -> dict[str, th.Tensor]:
    return random_motion_batch(env)
