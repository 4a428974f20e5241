"""Test session set-up: a private scene cache, so tests never read or write the user's."""

import os
import sys
import tempfile
from pathlib import Path

os.environ["IOMNAV_CACHE_DIR"] = tempfile.mkdtemp(prefix="iomnav-test-cache-")
sys.path.insert(0, str(Path(__file__).parent))
