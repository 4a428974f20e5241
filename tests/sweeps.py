"""What the sweep tests share: a throw-away PostgreSQL server on loopback, tiny ablation rows, and
worker subprocesses (``iomnav tune`` / ``iomnav ablate --storage``) with their logs."""

import glob
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from iomnav_sb3.experiments import rows
from iomnav_sb3.experiments.ablation import AblationSettings
from iomnav_sb3.training.trainer import TrainSettings

TINY = Path(__file__).parent / "configs" / "tiny.yml"
FAST = [
    "--fixed",
    "n_steps=64",
    "--fixed",
    "batch_size=64",
    "--fixed",
    "n_epochs=2",
    "--fixed",
    "features_dim=64",
    "--fixed",
    "lstm_hidden_size=32",
]
TINY_ROWS = ("tiny_full", "tiny_none")
# `iomnav ablate` with the tiny rows, as a worker process (see its docstring).
TINY_ABLATE = Path(__file__).parent / "tiny_ablate.py"
WORKER_TIMEOUT_S = 240
GRACE_S = 5  # the tests' grace period (heartbeat every second): a worker owns its trial for 4 s without a beat


def _pg_bin() -> Path | None:
    found = shutil.which("initdb") or next(
        iter(sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), reverse=True)), None
    )
    return Path(found).parent if found else None


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def postgres():
    """A throw-away PostgreSQL server on 127.0.0.1 (as the postgres user when run as root); yields a
    function that creates a database and returns its URL."""
    bin_dir = _pg_bin()
    if bin_dir is None:
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not found: apt-get install -y postgresql")
    as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
    root = Path(tempfile.mkdtemp(prefix="iomnav-pg-"))
    data = root / "data"
    if as_user:
        shutil.chown(root, "postgres")
    port = free_port()

    def run(*command):
        subprocess.run([*as_user, *command], check=True, capture_output=True, timeout=60)

    run(str(bin_dir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8")
    options = f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off"
    import psycopg2

    class Server:
        def __call__(self, name: str) -> str:
            connection = psycopg2.connect(
                host="127.0.0.1", port=port, user="postgres", dbname="postgres", connect_timeout=10
            )
            connection.autocommit = True
            connection.cursor().execute(f"CREATE DATABASE {name}")
            connection.close()
            return f"postgresql://postgres@127.0.0.1:{port}/{name}"

        def start(self) -> None:
            run(
                str(bin_dir / "pg_ctl"),
                "-D",
                str(data),
                "-l",
                str(root / "log"),
                "-w",
                "-t",
                "30",
                "start",
                "-o",
                options,
            )

        def stop(self) -> None:
            run(str(bin_dir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop")

    server = Server()
    server.start()
    yield server
    server.stop()
    shutil.rmtree(root, ignore_errors=True)


def start(args: list[str], log: Path, gate: Path | None = None) -> subprocess.Popen:
    """A worker process writing to ``log``; with ``gate``, its trainings wait after each checkpoint
    until that file exists (see tiny_ablate.py)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **({"IOMNAV_TEST_GATE": str(gate)} if gate else {})}
    return subprocess.Popen(args, stdout=log.open("w"), stderr=subprocess.STDOUT, env=env)


def wait_for(condition: Callable[[], bool], workers: list[subprocess.Popen], logs: list[Path]) -> None:
    """Poll ``condition`` until it holds; fail with the workers' logs if one exits or time runs out."""
    deadline = time.monotonic() + WORKER_TIMEOUT_S
    while not condition():
        alive = all(worker.poll() is None for worker in workers)
        assert alive and time.monotonic() < deadline, [log.read_text()[-2000:] for log in logs]
        time.sleep(0.2)


def finish(workers: list[subprocess.Popen], logs: list[Path]) -> list[str]:
    for worker in workers:
        try:
            worker.wait(timeout=WORKER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            worker.kill()
    outputs = [log.read_text() for log in logs]
    for worker, output in zip(workers, outputs):
        assert worker.returncode == 0, output[-3000:]
    return outputs


def ablate(rows_dir: Path, out: Path, url: str, rows: list[str], seeds: list[str], *extra: str) -> list[str]:
    return [
        sys.executable,
        str(TINY_ABLATE),
        str(rows_dir),
        "ablate",
        "--rows",
        *rows,
        "--seeds",
        *seeds,
        "--out",
        str(out),
        "--storage",
        url,
        "--study-name",
        "ablation",
        "--timesteps",
        "64",
        "--imitation-episodes",
        "0",
        "--split",
        "val",
        "--episodes",
        "1",
        "--repeats",
        "1",
        "--heartbeat-interval",
        "1",
        "--grace-period",
        str(GRACE_S),
        *extra,
    ]


@pytest.fixture
def rows_dir(tmp_path, monkeypatch):
    """Two tiny ablation rows (in the row table of this process, their files in the folder returned):
    IOM + NTMA, and no obstacle memory."""
    base = yaml.safe_load(TINY.read_text())
    entry = base["ObjectNav-IOM-v0"]
    for row, memory in zip(TINY_ROWS, ("iom", "none")):
        monkeypatch.setitem(rows.ROWS, row, rows.Row("tiny"))
        entry["policy_kwargs"] = (
            f"dict(lstm_hidden_size=32, features_extractor_kwargs=dict(obstacle_memory='{memory}', features_dim=64))"
        )
        (tmp_path / "rows").mkdir(exist_ok=True)
        (tmp_path / "rows" / f"{row}.yml").write_text(yaml.safe_dump(base))
    return tmp_path / "rows"


def tiny_ablation(out: Path, **base: object) -> AblationSettings:
    """The settings that ``ablate`` gives its workers (64 steps, no imitation, one val episode per room
    type; evaluations and checkpoints every ``--eval-freq``, 50,000 steps by default), with ``base``."""
    train = TrainSettings(str(out), timesteps=64, imitation=None, eval_freq=50_000, checkpoint_freq=50_000)
    return AblationSettings(replace(train, **base), split="val", per_room_type=1, repeats=1)
