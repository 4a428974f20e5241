"""The iomnav command line as a user meets it: checks at parse time, help, default output folders."""

import json
import os
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import pytest
from PIL import Image

from iomnav_sb3.cli import COMMANDS, build_parser, home_of, main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Run in an empty folder: nothing a refused command writes can hide among other files."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["train", "--timesteps", "-5", "--imitation-episodes", "0"], "--timesteps"),
        (["train", "--timesteps", "many"], "--timesteps"),
        (["train", "--imitation-episodes", "-1"], "--imitation-episodes"),
        (["train", "--imitation-epochs", "0"], "--imitation-epochs"),
        (["train", "--exploration", "1.5"], "--exploration"),
        (["train", "--done-weight", "0"], "--done-weight"),
        (["ablate", "--done-weight", "x"], "--done-weight"),
        (["train", "--dagger-rounds", "-1"], "--dagger-rounds"),
        (["ablate", "--dagger-episodes", "0"], "--dagger-episodes"),
        (["train", "--n-envs", "0"], "--n-envs"),
        (["train", "--checkpoint-freq", "0"], "--checkpoint-freq"),
        (["train", "--torch-threads", "0"], "--torch-threads"),
        (["train", "--seed", "-1"], "--seed"),
        (["train", "--evaluate", "-2"], "--evaluate"),
        (["evaluate", "oracle", "--episodes", "-1"], "--episodes"),
        (["evaluate", "oracle", "--repeats", "0"], "--repeats"),
        (["ablate", "--seeds", "0", "-1"], "--seeds"),
        (["tune", "--n-trials", "0"], "--n-trials"),
        (["tune", "--grace-period", "0"], "--grace-period"),
        (["plot", "trajectory", "oracle", "--count", "0"], "--count"),
        (["plot", "trajectory", "oracle", "--min-length", "0"], "--min-length"),
    ],
)
def test_bad_numbers_are_refused_at_parse_time_naming_the_flag(argv, flag, in_tmp, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert f"argument {flag}" in error and any(word in error for word in ("at least", "expected", "[0, 1)", "(0, 1]"))
    assert not any(in_tmp.iterdir())  # refused before anything ran


def test_training_nothing_is_refused(in_tmp, capsys):
    with pytest.raises(SystemExit):
        main(["train", "--timesteps", "0", "--imitation-episodes", "0"])
    assert "--imitation-episodes N above 0" in capsys.readouterr().err and not any(in_tmp.iterdir())


def test_dagger_without_imitation_is_refused(in_tmp, capsys):
    with pytest.raises(SystemExit):
        main(["ablate", "--imitation-episodes", "0", "--dagger-rounds", "2"])
    assert "--dagger-rounds needs imitation" in capsys.readouterr().err and not any(in_tmp.iterdir())


def test_every_option_explains_itself_and_shows_its_default():
    for name, (help_text, add_options, _) in COMMANDS.items():
        assert help_text and "see" not in help_text.split()[0]
        if add_options is None:
            continue
        command = build_parser(name)._subparsers._group_actions[0].choices[name]
        parsers = [command]
        if command._subparsers is not None:  # plot's kinds
            parsers = list(command._subparsers._group_actions[0].choices.values())
        for parser in parsers:
            text = parser.format_help()
            assert "``" not in text
            for action in parser._actions:
                assert action.help, f"iomnav {name} {action.option_strings or action.dest} has no help"
    train_help = build_parser("train")._subparsers._group_actions[0].choices["train"].format_help()
    assert (
        "(default: 8000)" in train_help  # the headline recipe
        and "(default: 3, none without imitation; 0: none)" in " ".join(train_help.split())
        and "(default: runs/default)" in train_help
        and "episodes (default: 0)" in train_help
    )


def test_top_level_help_and_light_commands_load_no_torch():
    script = (
        "import sys\nfrom iomnav_sb3.cli import main\n"
        "for argv in (['--help'], ['evaluate', '--help'], ['plot', 'trajectory', '--help']):\n"
        "    try:\n        main(argv)\n    except SystemExit as e:\n        assert e.code == 0\n"
        "print('torch' in sys.modules, 'matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert "export-offline" in out and "(default: 250)" in out and out.strip().endswith("False False")


def test_pass_through_commands_have_their_own_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["export-offline", "--help"])
    assert exit_info.value.code == 0 and "--scenes" in capsys.readouterr().out


def test_outputs_default_beside_the_run_never_in_results(in_tmp, capsys):
    assert home_of("runs/quick") == Path("runs/quick") and home_of("runs/quick/model.zip") == Path("runs/quick")
    assert home_of("random") == Path("runs/random") and home_of("runs/a/a.json") == Path("runs/a")
    assert main(["evaluate", "oracle", "--episodes", "1", "--repeats", "1", "--split", "val"]) == 0
    printed = capsys.readouterr().out
    assert (
        "**oracle** on the val split" in printed
        and "1 run on the episode list of seed 0" in printed
        and "±" not in printed
    )
    report = in_tmp / "runs" / "oracle" / "evaluation.json"
    assert json.loads(report.read_text())["split"] == "val"
    assert (in_tmp / "runs" / "oracle" / "evaluation.md").read_text().startswith("**oracle** on the val split")
    assert main(["plot", "trajectory", "oracle", "--count", "1", "--room-type", "kitchen", "--gif"]) == 0
    pictures = sorted((in_tmp / "runs" / "oracle" / "plots").iterdir())
    assert [p.suffix for p in pictures] == [".gif", ".png"] and pictures[0].stem == pictures[1].stem
    with Image.open(pictures[0]) as gif:
        frames = gif.n_frames
    assert frames >= 1 + 5  # the start, then one frame a step; the episode's L* is at least --min-length 5
    assert main(["plot", "collisions", str(report)]) == 0
    assert (in_tmp / "runs" / "oracle" / "plots" / "collisions_by_room_type.png").exists()
    assert not (in_tmp / "results").exists()


def test_tune_without_optuna_says_which_extra_to_install(in_tmp, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "optuna", None)  # import optuna fails as if not installed
    monkeypatch.delitem(sys.modules, "iomnav_sb3.experiments.tuning", raising=False)
    assert main(["tune", "--n-trials", "1", "--timesteps", "64", "--imitation-episodes", "0"]) == 2
    assert "pip install 'iomnav-sb3[distributed]'" in capsys.readouterr().err


def test_installed_wheel_trains_outside_the_repository(tmp_path):
    """A wheel holds zoo_configs/ as iomnav_sb3/zoo_configs, and iomnav train finds them there."""
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(ROOT),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
        ],
        check=True,
        capture_output=True,
        cwd=tmp_path,
    )
    (wheel,) = tmp_path.glob("iomnav_sb3-*.whl")
    shipped = {name for name in zipfile.ZipFile(wheel).namelist() if name.startswith("iomnav_sb3/zoo_configs/")}
    expected = {
        f"iomnav_sb3/zoo_configs/{p.relative_to(ROOT / 'zoo_configs').as_posix()}"
        for p in (ROOT / "zoo_configs").rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    }
    assert shipped == expected
    models = {name for name in zipfile.ZipFile(wheel).namelist() if name.startswith("iomnav_sb3/pretrained/")}
    assert {"iomnav_sb3/pretrained/models.json", "iomnav_sb3/pretrained/full.zip"} <= models
    venv = tmp_path / "venv"
    python = _venv_seeing_these_packages(venv)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(python),
            "install",
            "--no-deps",
            "--ignore-installed",
            "-q",
            str(wheel),
        ],
        check=True,
        capture_output=True,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the wheel's iomnav_sb3, not this tree's
    where = subprocess.run(
        [str(python), "-c", "import iomnav_sb3.training.zoo_config as z; print(z.PACKAGE_CONFIGS)"],
        cwd=elsewhere,
        check=True,
        capture_output=True,
        text=True,
        env=env,
    ).stdout.strip()
    assert (
        Path(where)
        == venv
        / "lib"
        / f"python{sys.version_info.major}.{sys.version_info.minor}"
        / "site-packages"
        / "iomnav_sb3"
        / "zoo_configs"
    )
    subprocess.run(
        [
            str(venv / "bin" / "iomnav"),
            "train",
            "--out",
            "run",
            "--timesteps",
            "64",
            "--n-envs",
            "1",
            "--imitation-episodes",
            "0",
            "--no-progress",
        ],
        cwd=elsewhere,
        check=True,
        capture_output=True,
        env=env,
    )
    assert (elsewhere / "run" / "model.zip").exists()
    evaluated = subprocess.run(
        [str(venv / "bin" / "iomnav"), "evaluate", "pretrained:full", "--episodes", "1", "--repeats", "1"],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        env=env,
    )
    assert evaluated.returncode == 0, evaluated.stderr
    assert "**pretrained_full** on the test split" in evaluated.stdout
    assert (elsewhere / "runs" / "pretrained_full" / "evaluation.json").exists()


@pytest.mark.parametrize("command", ["train", "ablate"])
def test_no_flags_train_the_headline_recipe(command):
    from iomnav_sb3.cli import _imitation
    from iomnav_sb3.training.imitation import RECIPE, RECIPE_TIMESTEPS, ImitationConfig

    args = build_parser(command).parse_args([command])
    assert args.timesteps == RECIPE_TIMESTEPS
    assert _imitation(args) == RECIPE
    assert RECIPE.dagger_rounds > 0
    no_dagger = build_parser(command).parse_args([command, "--dagger-rounds", "0"])
    sizes_unused = dict(dagger_episodes=ImitationConfig.dagger_episodes, dagger_epochs=ImitationConfig.dagger_epochs)
    assert _imitation(no_dagger) == replace(RECIPE, dagger_rounds=0, **sizes_unused)  # DAgger's sizes mean nothing
    assert _imitation(build_parser(command).parse_args([command, "--imitation-episodes", "0"])) is None


def test_dagger_sizes_need_dagger_rounds(capsys):
    from iomnav_sb3.cli import _check

    parser = build_parser("train")
    _check(parser, parser.parse_args(["train", "--dagger-episodes", "500"]))  # the default recipe has DAgger rounds
    for off in (["--dagger-rounds", "0"], ["--imitation-episodes", "0"]):
        with pytest.raises(SystemExit):
            _check(parser, parser.parse_args(["train", "--dagger-episodes", "500", *off]))
        assert "--dagger-episodes has no effect without DAgger rounds" in capsys.readouterr().err


def _venv_seeing_these_packages(venv: Path) -> Path:
    """A new virtualenv whose own site-packages comes first and then the packages this interpreter
    sees (from a venv too: ``--system-site-packages`` would see the base interpreter's instead);
    returns its python."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    (own,) = (venv / "lib").glob("python*/site-packages")
    seen = [p for p in sys.path if Path(p).name in ("site-packages", "dist-packages") and Path(p).is_dir()]
    (own / "these_packages.pth").write_text("".join(f"{p}\n" for p in seen))
    return venv / "bin" / "python"


def test_every_trajectory_episode_has_its_own_file(in_tmp, capsys):
    assert main(["plot", "trajectory", "oracle", "--count", "3", "--room-type", "bathroom"]) == 0
    written = [line.removeprefix("Wrote ") for line in capsys.readouterr().out.splitlines() if line.startswith("Wrote")]
    assert len(written) == len(set(written)) == 3 and all(Path(p).exists() for p in written)
    assert [Path(p).name[:14] for p in written] == ["trajectory_000", "trajectory_001", "trajectory_002"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--dagger-episodes", "5", "--dagger-rounds", "0"], "--dagger-episodes has no effect"),
        (["ablate", "--dagger-epochs", "2", "--dagger-rounds", "0"], "--dagger-epochs has no effect"),
        (["plot", "trajectory", "oracle", "--episode", "100000"], "--episode plus --count must be at most 1000"),
        (["train", "--seed", str(2**32)], "must be below 4294967296"),
        (["evaluate", "oracle", "--device", "tpu"], "invalid choice: 'tpu'"),
    ],
)
def test_options_that_would_be_ignored_or_run_for_minutes_are_refused_at_once(argv, message, in_tmp, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err and not any(in_tmp.iterdir())


def test_evaluate_refuses_an_env_kwarg_that_would_choose_the_scenes(in_tmp, capsys):
    assert main(["evaluate", "oracle", "--env-kwarg", "scenes=[FloorPlan1]", "--episodes", "1"]) == 2
    assert "--env-kwarg scenes: the evaluation protocol chooses the scenes by --split" in capsys.readouterr().err
    assert not any(in_tmp.iterdir())


TINY = str(ROOT / "tests" / "configs" / "tiny.yml")


def test_no_progress_means_no_bars_and_run_folders_hold_no_machine_paths(in_tmp, capsys):
    argv = ["train", "--conf-file", TINY, "--out", str(in_tmp / "run"), "--timesteps", "64", "--no-progress"]
    argv += ["--imitation-episodes", "2", "--imitation-epochs", "1", "--dagger-rounds", "1", "--dagger-episodes", "2"]
    assert main(argv) == 0
    printed = capsys.readouterr()
    assert "expert episodes" not in printed.err and "DAgger rounds" not in printed.err and "it/s" not in printed.err
    run = in_tmp / "run"
    assert "run_dir" not in json.loads((run / "run.json").read_text())
    for model in [run / "model.zip", run / "imitation.zip", *(run / "checkpoints").iterdir()]:
        data = zipfile.ZipFile(model).read("data").decode()
        assert "tensorboard_log" not in data and str(in_tmp) not in data, model
    moved = in_tmp / "moved"
    (run).rename(moved)  # a run folder moved elsewhere goes on there
    assert main([*argv[:4], str(moved), *argv[5:6], "128", *argv[7:]]) == 0
    assert json.loads((moved / "run.json").read_text())["timesteps"] == 128


@pytest.mark.skipif(not (ROOT / "results").is_dir(), reason="no results/ in this tree")
def test_no_committed_run_folder_holds_an_absolute_path():
    for settings in (ROOT / "results").rglob("run.json"):
        text = settings.read_text()
        assert '": "/' not in text and "run_dir" not in text, settings
    for model in (ROOT / "results").rglob("model.zip"):
        assert b"tensorboard_log" not in zipfile.ZipFile(model).read("data"), model


def test_a_model_trained_on_one_device_loads_on_another(in_tmp):
    import torch as th

    from iomnav_sb3.training.trainer import check_device, load_run_model

    run = in_tmp / "run"
    argv = ["train", "--conf-file", TINY, "--out", str(run), "--timesteps", "64", "--imitation-episodes", "0"]
    assert main([*argv, "--no-progress", "--device", "cpu"]) == 0
    assert main(["evaluate", str(run), "--episodes", "1", "--repeats", "1", "--device", "auto"]) == 0
    assert load_run_model(run, "auto")[0].device.type == ("cuda" if th.cuda.is_available() else "cpu")
    if not th.cuda.is_available():
        with pytest.raises(ValueError, match="--device cuda: torch sees no CUDA GPU here; give --device cpu"):
            check_device("cuda")


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="no CUDA GPU here")
def test_a_model_trained_on_the_gpu_plays_the_same_on_the_cpu(in_tmp):
    import numpy as np

    from iomnav_sb3.envs import ObjectNavEnv
    from iomnav_sb3.training.trainer import load_run_model

    run = in_tmp / "run"
    argv = ["train", "--conf-file", TINY, "--out", str(run), "--timesteps", "128", "--no-progress"]
    assert (
        main(
            [*argv, "--imitation-episodes", "2", "--imitation-epochs", "1", "--dagger-rounds", "0", "--device", "cuda"]
        )
        == 0
    )
    on_gpu, _, _ = load_run_model(run, "cuda")
    on_cpu, _, _ = load_run_model(run, "cpu")
    assert on_gpu.device.type == "cuda" and on_cpu.device.type == "cpu"

    env = ObjectNavEnv(scenes=["FloorPlan401"])
    observation, _ = env.reset(seed=0)
    states, starts = [None, None], np.ones(1, dtype=bool)
    for _ in range(20):  # the same actions, step after step (the LSTM state carried on each device)
        batch = {key: value[None] for key, value in observation.items()}
        played = []
        for index, model in enumerate((on_gpu, on_cpu)):
            action, states[index] = model.predict(batch, states[index], starts, deterministic=True)
            played.append(int(action[0]))
        assert played[0] == played[1]
        starts[:] = False
        observation, _, terminated, truncated, _ = env.step(played[0])
        if terminated or truncated:
            break


def test_pretrained_models_by_name(in_tmp, capsys):
    from sb3_contrib import RecurrentPPO

    import iomnav_sb3
    from iomnav_sb3.pretrained import pretrained_models

    assert main(["pretrained"]) == 0
    listed = capsys.readouterr().out
    names = set(pretrained_models())
    assert {"full", "baseline", "robothor_full", "robothor_baseline"} <= names
    for name, entry in pretrained_models().items():
        assert f"| {name} | {entry['env_id']} | {100 * entry['figures']['sr']:.2f} |" in listed
        assert entry["command"].startswith("iomnav ") and entry["figures"]["split"] == "test"
    model = iomnav_sb3.load_pretrained("full")
    assert isinstance(model, RecurrentPPO)
    source = ROOT / pretrained_models()["full"]["source"] / "model.zip"
    if source.exists():  # the shipped weights are the run's
        shipped = model.policy.state_dict()
        original = RecurrentPPO.load(source, device="cpu").policy.state_dict()
        assert shipped.keys() == original.keys() and all((shipped[k] == original[k]).all() for k in shipped)
    with pytest.raises(ValueError, match="No pretrained model 'fuller'; the shipped ones are"):
        iomnav_sb3.load_pretrained("fuller")
    assert main(["plot", "trajectory", "pretrained:robothor_full", "--count", "1"]) == 0
    assert len(list((in_tmp / "runs" / "pretrained_robothor_full" / "plots").glob("*.png"))) == 1


def test_ablate_table_only_writes_the_finished_rows_and_trains_nothing(in_tmp, capsys):
    run = Path("abl/runs/full_seed0")
    run.mkdir(parents=True)
    committed = ROOT / "results/dagger/runs/full_seed0/evaluation.json"
    (run / "evaluation.json").write_text(committed.read_text())
    main(["ablate", "--out", "abl", "--rows", "full", "baseline", "--table-only"])
    table = Path("abl/comparison.md").read_text()
    assert "| full | 1 | 87.87 [82.99] |" in table and "| baseline |" not in table
    assert sorted(p.name for p in Path("abl").rglob("*")) == [
        "comparison.json",
        "comparison.md",
        "evaluation.json",
        "full_seed0",
        "runs",
    ]
