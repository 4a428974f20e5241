"""Distributed tuning and ablation on Optuna: a real PostgreSQL server on loopback, worker
subprocesses sharing one study, a worker killed mid-job, storage errors."""

import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import optuna
import pytest
import yaml
from optuna.trial import TrialState

from iomnav_sb3.cli import main
from iomnav_sb3.experiments import ablation, rows
from iomnav_sb3.experiments.ablation import AblationJob, AblationSettings
from iomnav_sb3.experiments.ablation_worker import enqueue_jobs, run_ablation_worker, take_over_dead_workers
from iomnav_sb3.experiments.storage import StorageSettings, join_study, load_study, open_storage
from iomnav_sb3.experiments.tuning import TuneSettings, best_trial_command, trial_train_settings, tune
from iomnav_sb3.policies import IOMNavExtractor
from iomnav_sb3.training.trainer import TrainSettings, load_run_model, train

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
# `iomnav ablate` with the tiny rows, their files read from argv[1] (instead of zoo_configs/ablations).
ABLATE = (
    "import sys; from pathlib import Path; import iomnav_sb3.experiments.ablation as a; import iomnav_sb3.experiments.rows as r; "
    f"r.ROWS.update(dict.fromkeys({TINY_ROWS}, r.Row('tiny'))); "
    "a.ABLATION_DIR = Path(sys.argv[1]); from iomnav_sb3.cli import main; sys.exit(main(sys.argv[2:]))"
)
WORKER_TIMEOUT_S = 240
OUTAGE_S = 20  # how long the database is stopped under two training workers
GRACE_S = 5  # the tests' grace period (heartbeat every second): a worker owns its trial for 4 s without a beat


def _pg_bin() -> Path | None:
    found = shutil.which("initdb") or next(
        iter(sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), reverse=True)), None
    )
    return Path(found).parent if found else None


def _free_port() -> int:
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
    port = _free_port()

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


def _start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        args, stdout=log.open("w"), stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"}
    )


def _finish(workers: list[subprocess.Popen], logs: list[Path]) -> list[str]:
    for worker in workers:
        try:
            worker.wait(timeout=WORKER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            worker.kill()
    outputs = [log.read_text() for log in logs]
    for worker, output in zip(workers, outputs):
        assert worker.returncode == 0, output[-3000:]
    return outputs


def _ablate(rows_dir: Path, out: Path, url: str, rows: list[str], seeds: list[str], *extra: str) -> list[str]:
    return [
        sys.executable,
        "-c",
        ABLATE,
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


def test_two_tune_workers_share_a_study(postgres, tmp_path):
    url = postgres("tune")
    command = [
        "iomnav",
        "tune",
        "--conf-file",
        str(TINY),
        "--timesteps",
        "64",
        "--imitation-episodes",
        "0",
        "--episodes",
        "1",
        "--n-trials",
        "2",
        "--n-evaluations",
        "2",
        "--metric",
        "spl",
        "--out",
        str(tmp_path / "runs"),
        "--storage",
        url,
        "--study-name",
        "tiny",
        "--heartbeat-interval",
        "5",
        *FAST,
    ]
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    outputs = _finish([_start(command, log) for log in logs], logs)
    assert all("Best trial" in output for output in outputs)

    study = optuna.load_study(study_name="tiny", storage=open_storage(StorageSettings(url, "tiny")))
    trials = study.get_trials()
    assert len(trials) == 4 and all(t.state == TrialState.COMPLETE for t in trials)
    workers = [t.user_attrs["worker"] for t in trials]
    assert len(set(workers)) == 2 and all(workers.count(w) == 2 for w in workers)  # 2 trials each, none twice
    assert sorted(t.user_attrs["run_dir"] for t in trials) == sorted(
        str(tmp_path / "runs" / "tiny" / f"trial_{t.number}") for t in trials
    )
    assert all(sorted(t.intermediate_values) == [1, 2] and t.value == t.user_attrs["spl"] for t in trials)
    assert len({t.params["learning_rate"] for t in trials}) == 4 and all(t.params["n_steps"] == 64 for t in trials)

    best = study.best_trial
    model, _, _ = load_run_model(best.user_attrs["run_dir"])
    assert isinstance(model.policy.features_extractor, IOMNavExtractor)
    settings = TuneSettings(TrainSettings(str(tmp_path), conf_file=str(TINY), timesteps=64), per_room_type=1)
    rebuilt = train(trial_train_settings(settings, best.params, tmp_path / "best"), progress_bar=False)
    assert rebuilt.lr_schedule(1.0) == best.params["learning_rate"] and rebuilt.n_steps == 64
    assert rebuilt.policy.lstm_actor.hidden_size == 32 and rebuilt.policy.features_extractor.features_dim == 64


def test_two_ablation_workers_run_each_job_once(postgres, tmp_path, rows_dir, monkeypatch, capsys):
    url = postgres("ablation")
    command = _ablate(rows_dir, tmp_path / "out", url, ["tiny_full", "tiny_none"], ["0", "1"])
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    outputs = _finish([_start(command, log) for log in logs], logs)

    study = load_study(StorageSettings(url, "ablation"))
    done = [t for t in study.get_trials() if t.state == TrialState.COMPLETE]
    assert sorted(t.user_attrs["job"] for t in done) == [
        "tiny_full_seed0",
        "tiny_full_seed1",
        "tiny_none_seed0",
        "tiny_none_seed1",
    ]
    assert not [t for t in study.get_trials() if t.state in (TrialState.FAIL, TrialState.RUNNING, TrialState.WAITING)]
    assert len({t.user_attrs["worker"] for t in done}) == 2  # both workers took jobs
    table = (tmp_path / "out" / "comparison.md").read_text()
    assert all(table in output for output in outputs)  # each worker printed the full table
    assert "| tiny_full | 2 |" in table and "| tiny_none | 2 |" in table

    monkeypatch.setattr(ablation, "ABLATION_DIR", rows_dir)  # a rerun, in this process
    settings = AblationSettings(out_dir=str(tmp_path / "out"), timesteps=64, split="val", per_room_type=1, repeats=1)
    assert (
        run_ablation_worker(settings, ["tiny_full", "tiny_none"], [0, 1], StorageSettings(url, "ablation", 1, GRACE_S))
        == table
    )
    assert "queued 0 of 4 jobs" in capsys.readouterr().out
    assert len(study.get_trials()) == len(load_study(StorageSettings(url, "ablation")).get_trials())


def test_killed_worker_job_is_retried_by_another(postgres, tmp_path, rows_dir):
    url = postgres("killed")
    out = tmp_path / "out"
    command = _ablate(rows_dir, out, url, ["tiny_full"], ["0"], "--timesteps", "512", "--eval-freq", "128")
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    workers = [_start(command, log) for log in logs]
    study = load_study(StorageSettings(url, "ablation"))
    checkpoints = out / "runs" / "tiny_full_seed0" / "checkpoints"
    deadline = time.monotonic() + WORKER_TIMEOUT_S
    holder = None
    while holder is None and time.monotonic() < deadline:  # until a worker runs the job and has saved a checkpoint
        time.sleep(0.1)
        running = [t.user_attrs.get("worker", "") for t in study.get_trials(states=(TrialState.RUNNING,))]
        if running and list(checkpoints.glob("model_*[0-9].zip")):
            holder = next(w for w in workers if running[0].endswith(f":{w.pid}"))
    assert holder is not None, [log.read_text()[-2000:] for log in logs]
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    [survivor] = [w for w in workers if w is not holder]
    [output] = _finish([survivor], [logs[workers.index(survivor)]])

    trials = load_study(StorageSettings(url, "ablation")).get_trials()
    [failed] = [t for t in trials if t.state == TrialState.FAIL]
    [done] = [t for t in trials if t.state == TrialState.COMPLETE]
    assert (
        done.system_attrs["failed_trial"] == failed.number and done.user_attrs["worker"] != failed.user_attrs["worker"]
    )
    # Workers that start at once may both queue the job (one copy yields), or pick just after the queue ran dry.
    others = [t for t in trials if t not in (failed, done)]
    assert all(t.state == TrialState.PRUNED and ("duplicate" in t.user_attrs or "idle" in t.user_attrs) for t in others)
    assert "Resuming from" in output and "| tiny_full | 1 |" in output
    model, _, _ = load_run_model(out / "runs" / "tiny_full_seed0")
    assert model.num_timesteps >= 512


def _wait_for(condition, logs: list[Path]) -> None:
    deadline = time.monotonic() + WORKER_TIMEOUT_S
    while not condition():
        assert time.monotonic() < deadline, [log.read_text()[-2000:] for log in logs]
        time.sleep(0.2)


def test_workers_ride_out_a_database_outage(postgres, tmp_path, rows_dir):
    """The server stops for 20 s under two training workers (grace period 5 s): each worker stops its
    job at a checkpoint once its lease runs out, waits for the server, then the jobs are taken over
    and finish once each; no worker exits, no traceback."""
    url = postgres("outage")
    out = tmp_path / "out"
    jobs = ["tiny_full_seed0", "tiny_none_seed0"]
    command = _ablate(rows_dir, out, url, ["tiny_full", "tiny_none"], ["0"], "--timesteps", "512", "--eval-freq", "256")
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    workers = [_start(command, log) for log in logs]
    study = load_study(StorageSettings(url, "ablation"))

    def both_training() -> bool:
        running = study.get_trials(states=(TrialState.RUNNING,))
        return len(running) == 2 and all(list((out / "runs" / job / "checkpoints").glob("model_*.zip")) for job in jobs)

    _wait_for(both_training, logs)
    postgres.stop()
    time.sleep(OUTAGE_S)
    assert all(worker.poll() is None for worker in workers)  # nobody died waiting
    postgres.start()
    outputs = _finish(workers, logs)

    trials = load_study(StorageSettings(url, "ablation")).get_trials()
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    failed = [t for t in trials if t.state == TrialState.FAIL]
    assert sorted(t.user_attrs["job"] for t in done) == jobs  # each job finished exactly once
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert failed and sorted(t.number for t in failed) == sorted(t.system_attrs["failed_trial"] for t in done)
    joined = "\n".join(outputs)
    # each lost trial was stopped by its own worker (which never told its result) before it was retried
    assert joined.count("stopped, left to the worker that takes it over") == len(failed)
    assert joined.count("Resuming from") >= len(failed) and "its result is not told" not in joined
    for output in outputs:
        assert "study database unreachable, retrying: postgresql+psycopg2://postgres@127.0.0.1" in output
        assert "study database reachable again" in output and "Traceback" not in output
    for job in jobs:
        model, _, _ = load_run_model(out / "runs" / job)
        assert model.num_timesteps == 512  # the stopped rollout was done again, not counted twice
    assert "| tiny_full | 1 |" in outputs[0] and "| tiny_none | 1 |" in outputs[0]


def test_a_worker_with_other_settings_is_refused_at_start(postgres, tmp_path, rows_dir, monkeypatch, capsys):
    url = postgres("settings")
    monkeypatch.setattr(ablation, "ABLATION_DIR", rows_dir)
    out = tmp_path / "out"
    recorded = AblationSettings(out_dir=str(out), timesteps=64, split="val", per_room_type=1, repeats=1)
    join_study(StorageSettings(url, "ablation", 1, GRACE_S), recorded)  # the study's first worker
    arguments = _ablate(rows_dir, out, url, ["tiny_none"], ["0"])[4:]
    for extra, field, theirs, ours in (
        (["--timesteps", "2048"], "timesteps", 64, 2048),
        (["--episodes", "7"], "per_room_type", 1, 7),
        (["--imitation-episodes", "20"], "imitation", None, "{'episodes': 20"),
    ):
        begin = time.monotonic()
        assert main([*arguments, *extra]) == 2
        error = capsys.readouterr().err
        assert f"was started with {field}={theirs!r}, this worker has {field}={ours}" in error, error
        assert time.monotonic() - begin < 10 and not out.exists()  # nothing written, no job taken
    assert load_study(StorageSettings(url, "ablation")).get_trials() == []
    tune_settings = TuneSettings(TrainSettings(str(tmp_path), conf_file=str(TINY), timesteps=64), per_room_type=1)
    join_study(StorageSettings(url, "tune"), tune_settings)
    with pytest.raises(ValueError, match=r"base\.timesteps=64, this worker has base\.timesteps=128"):
        join_study(
            StorageSettings(url, "tune"),
            TuneSettings(TrainSettings(str(tmp_path / "b"), conf_file=str(TINY), timesteps=128), per_room_type=1),
        )
    join_study(
        StorageSettings(url, "tune"),
        replace(tune_settings, base=TrainSettings(str(tmp_path / "other"), conf_file=str(TINY), timesteps=64)),
    )  # folders may differ


def test_hostile_ablation_entries_are_refused_and_the_other_jobs_finish(
    postgres, tmp_path, rows_dir, monkeypatch, capsys
):
    url = postgres("hostile")
    monkeypatch.setattr(ablation, "ABLATION_DIR", rows_dir)
    storage = StorageSettings(url, "ablation", 1, GRACE_S)
    settings = AblationSettings(out_dir=str(tmp_path / "out"), timesteps=64, split="val", per_room_type=1, repeats=1)
    study = join_study(storage, settings)
    hostile = (
        {"job": "tiny_none_seedx", "row": "tiny_none", "seed": "x"},
        {"job": "tiny_none_seed0", "row": ["tiny_none"], "seed": 0},
        {"job": "tiny_none_seed0", "row": "tiny_none"},
        {"job": "row_seed0", "row": "../../elsewhere/row", "seed": 0},
        {"job": "tiny_none_seed1099511627776", "row": "tiny_none", "seed": 2**40},
        {"job": "tiny_full_seed1", "row": "tiny_none", "seed": 0},
    )
    for attrs in hostile:
        study.enqueue_trial({}, user_attrs=attrs)
    fake = {"mean": {key: 0.987654 for key in ("sr", "spl", "sae", "sr_long", "spl_long", "sae_long", "collisions")}}
    study.add_trial(  # a finished job that no worker ran: its figures must not reach the table
        optuna.create_trial(
            state=TrialState.COMPLETE,
            value=0.987654,
            user_attrs={"job": "tiny_full_seed0", "row": "tiny_full", "seed": 0, "evaluation": fake},
        )
    )
    table = run_ablation_worker(settings, ["tiny_full", "tiny_none"], [0], storage)
    printed = capsys.readouterr().out
    for number in range(len(hostile)):
        assert f"Trial {number} failed: InvalidEntry: trial {number} of the study storage" in printed
    assert "98.77" not in table and "| tiny_full | 1 |" in table and "| tiny_none | 1 |" in table
    trials = load_study(storage).get_trials()
    assert [t.state for t in trials[: len(hostile)]] == [TrialState.FAIL] * len(hostile)
    assert sorted(
        t.user_attrs["job"] for t in trials if t.state == TrialState.COMPLETE and "worker" in t.user_attrs
    ) == [
        "tiny_full_seed0",
        "tiny_none_seed0",
    ]


def test_a_run_folder_of_other_settings_is_refused_and_kept(tmp_path, rows_dir, monkeypatch, capsys):
    """A job whose run folder holds another run (other steps) is failed with one line naming the field;
    the folder is left as it was, and the worker exits non-zero after the table."""
    monkeypatch.setattr(ablation, "ABLATION_DIR", rows_dir)
    settings = AblationSettings(out_dir=str(tmp_path / "out"), timesteps=64, split="val", per_room_type=1, repeats=1)
    other = replace(settings.job_settings(AblationJob("tiny_none", 0)), timesteps=4096)
    run_json = Path(other.run_dir) / "run.json"
    run_json.parent.mkdir(parents=True)
    run_json.write_text(other.to_json())
    storage = StorageSettings(str(tmp_path / "journal.log"), "ablation")
    with pytest.raises(ValueError, match=r"1 of 1 jobs not finished .*\['tiny_none_seed0'\]"):
        run_ablation_worker(settings, ["tiny_none"], [0], storage)
    assert "holds a run with timesteps=4096, this job has timesteps=64: refused" in capsys.readouterr().out
    assert run_json.read_text() == other.to_json() and sorted(p.name for p in run_json.parent.iterdir()) == ["run.json"]
    [trial] = load_study(storage).get_trials()
    assert trial.state == TrialState.FAIL and "timesteps=4096" in trial.user_attrs["error"]


def test_hostile_tune_entries_are_refused_and_the_worker_goes_on(tmp_path, capsys):
    storage = StorageSettings(str(tmp_path / "journal.log"), "tiny")
    fixed = {"n_steps": 64, "batch_size": 64, "n_epochs": 2, "features_dim": 64, "lstm_hidden_size": 32}
    settings = TuneSettings(
        TrainSettings(str(tmp_path / "runs"), conf_file=str(TINY), timesteps=64), per_room_type=1, fixed=fixed
    )
    study = tune(settings, storage, 1, sampler="random")
    config = tmp_path / "runs" / "tiny" / "trial_0" / "config.yml"
    before = config.read_text()
    study.enqueue_trial({"learning_rate": 0.5, "vf_coef": 100.0})  # outside the sampled ranges
    study.enqueue_trial({"learning_rate": 1e-4}, user_attrs={"run_folder": "trial_0"})  # another trial's folder
    study.enqueue_trial({"learning_rate": "x"})
    study.add_trial(
        optuna.create_trial(state=TrialState.COMPLETE, value=99.0, user_attrs={"run_dir": "x; touch pwned; echo"})
    )
    tune(settings, storage, 4, sampler="random")
    printed = capsys.readouterr().out
    assert "Trial 1 failed: InvalidEntry: queued trial 1: learning_rate=0.5 is outside its range" in printed
    assert "Trial 2 failed: InvalidEntry: trial 2 of the study storage names the run folder 'trial_0'" in printed
    assert "Trial 3 failed: InvalidEntry: queued trial 3: learning_rate='x'" in printed
    assert config.read_text() == before
    states = [t.state for t in load_study(storage).get_trials()]
    assert states == [TrialState.COMPLETE] + [TrialState.FAIL] * 3 + [TrialState.COMPLETE] * 2
    command = best_trial_command(settings, load_study(storage), "tiny")
    assert "touch" not in command and command.split(":")[0] in ("Best trial 0", "Best trial 4", "Best trial 5")


def test_journal_storage_requeues_jobs_of_dead_local_workers(tmp_path):
    """A journal file has no heartbeats: a job whose worker process is gone is queued again."""
    storage = StorageSettings(str(tmp_path / "journal.log"), "jobs")
    settings = AblationSettings(out_dir=str(tmp_path / "out"))
    study = load_study(storage)
    jobs = [AblationJob("full", 0), AblationJob("full", 1)]
    assert enqueue_jobs(study, jobs, settings) == jobs and enqueue_jobs(study, jobs, settings) == []
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    trial = study.ask()  # the worker popped a job, then was killed
    trial.set_user_attr("worker", f"{socket.gethostname()}:{dead.pid}")
    alive = study.ask()
    alive.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
    take_over_dead_workers(study, storage, settings)
    states = [(t.state, t.user_attrs["job"]) for t in study.get_trials()]
    assert states == [
        (TrialState.FAIL, trial.user_attrs["job"]),
        (TrialState.RUNNING, alive.user_attrs["job"]),
        (TrialState.WAITING, trial.user_attrs["job"]),
    ]
    assert enqueue_jobs(study, jobs, settings) == []


def test_storage_errors_are_clear_and_quick(tmp_path, capsys):
    port = _free_port()
    begin = time.monotonic()
    with pytest.raises(
        ValueError,
        match=rf"Cannot reach the study database postgresql\+psycopg2://u:\*\*\*@127.0.0.1:{port}/db .*createdb",
    ):
        open_storage(StorageSettings(f"postgresql://u:secret@127.0.0.1:{port}/db", "s"))
    assert time.monotonic() - begin < 15
    for bad in ("postgresql:/u@host/db", "nosuchdb://host/db", "postgresql://u@host:port/db"):
        with pytest.raises(ValueError, match="Bad storage URL"):
            open_storage(StorageSettings(bad, "s"))
    assert main(["tune", "--storage", "postgresql:/u@host/db", "--timesteps", "64"]) == 2
    assert "Bad storage URL 'postgresql:/u@host/db'" in capsys.readouterr().err
    assert main(["ablate", "--rows", "nope", "--storage", str(tmp_path / "journal.log")]) == 2
    assert "Unknown ablation row 'nope'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="metric"):
        TuneSettings(TrainSettings(str(tmp_path), timesteps=64), metric="reward")


def test_rl_zoo3_optimize_keeps_the_extractor_class_but_not_its_kwargs(tmp_path, rows_dir):
    """rl_zoo3 -optimize on our storage: its ppo_lstm sampler replaces policy_kwargs, so the
    IOMLstmPolicy defaults give IOM + NTMA even for a row without obstacle memory (see docs/distributed.md)."""
    journal = str(tmp_path / "zoo.log")  # rl_zoo3 takes a journal file by its .log suffix
    study = load_study(StorageSettings(journal, "zoo"))
    study.enqueue_trial(
        {  # small values, so the trial takes seconds
            "batch_size_pow": 6,
            "n_steps_pow": 6,
            "one_minus_gamma": 0.01,
            "one_minus_gae_lambda": 0.05,
            "learning_rate": 3e-4,
            "ent_coef": 0.01,
            "clip_range": 0.2,
            "n_epochs": 1,
            "max_grad_norm": 0.5,
            "net_arch": "tiny",
            "activation_fn": "tanh",
        }
    )
    zoo = subprocess.run(
        [
            sys.executable,
            "-m",
            "rl_zoo3.train",
            "--algo",
            "ppo_lstm",
            "--env",
            "ObjectNav-IOM-v0",
            "--gym-packages",
            "iomnav_sb3",
            "--conf-file",
            str(rows_dir / "tiny_none.yml"),
            "-optimize",
            "--storage",
            journal,
            "--study-name",
            "zoo",
            "--n-trials",
            "1",
            "-n",
            "64",
            "--n-evaluations",
            "1",
            "--eval-episodes",
            "1",
            "--num-threads",
            "1",
            "--optimization-log-path",
            str(tmp_path / "trials"),
            "-f",
            str(tmp_path / "logs"),
        ],
        capture_output=True,
        text=True,
        timeout=WORKER_TIMEOUT_S,
    )
    # rl_zoo3 writes a CSV report at the end, which needs pandas (not a dependency of ours).
    assert zoo.returncode == 0 or "pandas" in zoo.stderr.splitlines()[-1], zoo.stderr[-3000:]
    assert [t.state for t in load_study(StorageSettings(journal, "zoo")).get_trials()] == [TrialState.COMPLETE]
    from sb3_contrib import RecurrentPPO

    policy = RecurrentPPO.load(tmp_path / "trials" / "trial_0" / "best_model.zip", device="cpu").policy
    assert isinstance(policy.features_extractor, IOMNavExtractor)
    assert type(policy.features_extractor.obstacle_memory).__name__ == "EgocentricIOMEncoder"  # the row asked for none
    assert policy.lstm_actor.hidden_size == 64 and policy.net_arch == {"pi": [64], "vf": [64]}  # not the row's 32
