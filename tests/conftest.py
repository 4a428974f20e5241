"""Test session set-up: a private scene cache, so tests never read or write the user's, and one
torch thread (small networks on a small CPU: faster, and immune to oversubscription)."""

import os
import sys
import tempfile
from pathlib import Path

import torch as th

os.environ["IOMNAV_CACHE_DIR"] = tempfile.mkdtemp(prefix="iomnav-test-cache-")
sys.path.insert(0, str(Path(__file__).parent))
th.set_num_threads(1)
