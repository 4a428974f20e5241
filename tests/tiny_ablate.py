"""``iomnav ablate`` with the sweep tests' tiny rows, as a worker process: ``argv[1]`` is the folder of
the rows' files (instead of ``zoo_configs/ablations``), the rest are the command's arguments.

With ``IOMNAV_TEST_GATE`` set to a path, each training waits after every checkpoint it saves until
that file exists, so a test can hold two workers in the middle of their jobs however long each
took to start."""

import os
import sys
import time
from pathlib import Path

from sweeps import TINY_ROWS, WORKER_TIMEOUT_S

import iomnav_sb3.experiments.ablation as ablation
import iomnav_sb3.experiments.rows as rows
import iomnav_sb3.training.callbacks as callbacks
from iomnav_sb3.cli import main


def gated(save_checkpoint, gate: Path):
    """``save_checkpoint``, then a wait until ``gate`` exists."""

    def save_then_wait(*args, **kwargs):
        path = save_checkpoint(*args, **kwargs)
        deadline = time.monotonic() + WORKER_TIMEOUT_S
        while not gate.exists():
            if time.monotonic() > deadline:
                raise TimeoutError(f"the test never opened the gate {gate}")
            time.sleep(0.05)
        return path

    return save_then_wait


if __name__ == "__main__":
    rows.ROWS.update(dict.fromkeys(TINY_ROWS, rows.Row("tiny")))
    ablation.ABLATION_DIR = Path(sys.argv[1])
    if "IOMNAV_TEST_GATE" in os.environ:
        callbacks.save_checkpoint = gated(callbacks.save_checkpoint, Path(os.environ["IOMNAV_TEST_GATE"]))
    sys.exit(main(sys.argv[2:]))
