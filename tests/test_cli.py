"""The iomnav command line as a user meets it: checks at parse time, help, default output folders."""

import json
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
    assert f"argument {flag}" in error and ("at least" in error or "expected" in error or "[0, 1)" in error)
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
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)],
        check=True,
        capture_output=True,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = subprocess.run(
        [str(python), "-c", "import iomnav_sb3.training.zoo_config as z; print(z.PACKAGE_CONFIGS)"],
        cwd=elsewhere,
        check=True,
        capture_output=True,
        text=True,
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
    )
    assert (elsewhere / "run" / "model.zip").exists()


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
