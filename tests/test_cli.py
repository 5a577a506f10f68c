"""The sb3-dora command line: inspect's table and its exit code on invalid data."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from sb3_dora.cli import main
from sb3_dora.data import load_task_datasets
from sb3_dora.data.storage import checksum


def test_inspect_prints_a_row_per_task(collected: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspect", str(collected)]) == 0
    out = capsys.readouterr().out
    assert "DoraPendulumGravity-v0, 2 task(s), storage minari, collected by SAC" in out
    rows = [line.split() for line in out.splitlines()[2:]]
    for row, task in zip(rows, load_task_datasets(collected), strict=True):
        returns = task.meta["episode_returns"]
        assert int(row[0]) == task.task_index
        assert float(row[2]) == pytest.approx(task.meta["task"]["multiplier"], abs=1e-3)
        assert int(row[3]) == 300 and int(row[4]) == len(returns)
        assert float(row[5]) == pytest.approx(min(returns), abs=0.1)
        assert float(row[6]) == pytest.approx(max(returns), abs=0.1)
        assert row[7] == checksum(task.arrays)[:16]


def test_inspect_fails_with_a_clear_message(
    collected: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["inspect", str(tmp_path)]) == 1
    assert "holds no task dataset" in capsys.readouterr().err
    broken = tmp_path / "broken"
    shutil.copytree(collected, broken)
    data = broken / "task_01" / "data" / "main_data.hdf5"
    data.write_bytes(data.read_bytes()[:1000])
    assert main(["inspect", str(broken)]) == 1
    err = capsys.readouterr().err
    assert "sb3-dora inspect: error:" in err and "task_01" in err and "truncated or damaged" in err


@pytest.mark.parametrize(
    "command",
    [
        ["collect", "--env", "DoraPendulumGravity-v0", "--out", "x", "--tasks", "a,b"],
        ["collect", "--env", "DoraPendulumGravity-v0", "--out", "x", "--tasks", "1,-3"],
        ["run", "--out", "x", "--seeds", "-1"],
        ["experiment", "no-debias", "--out", "x", "--seeds", ","],
    ],
    ids=["not-integers", "negative-task", "negative-seed", "empty"],
)
def test_bad_task_and_seed_lists_are_refused(
    command: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        main(command)
    assert "expected comma-separated integers >= 0 such as 0,1,2" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
    with pytest.raises(SystemExit):
        main(["collect", "--env", "DoraPendulumGravity-v0", "--out", "x", "--seed", "-1"])
    assert "argument --seed: expected an integer >= 0, got '-1'" in capsys.readouterr().err


def test_version_names_the_package_and_its_main_dependencies(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    printed = capsys.readouterr().out
    assert printed.startswith(f"sb3-dora {version('sb3-dora')} (")
    assert f"torch {version('torch')}" in printed and f"stable-baselines3 {version('stable-baselines3')}" in printed


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("presets: {quick: [1, 2}\n", r"is not valid YAML at line 1, column \d+: .*Fix the file"),
        ("- a\n- b\n", r"holds a list, not a mapping"),
        ("presets: [1, 2]\nmethods: [1, 2]\n", r"(presets|methods): must be a mapping"),
    ],
    ids=["syntax", "a-list", "a-list-of-presets"],
)
def test_a_bad_config_file_is_a_clear_error(
    content: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "dora.yml"
    config.write_text(content)
    for command in (["run", "--preset", "quickstart"], ["experiment", "no-debias", "--preset", "quickstart"]):
        assert main([*command, "--config", str(config), "--out", str(tmp_path / "run")]) == 1
        err = capsys.readouterr().err
        assert str(config) in err and re.search(message, err), err
    assert not (tmp_path / "run").exists()  # refused before any work


def test_a_missing_config_or_a_damaged_run_file_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.yml"
    assert main(["run", "--preset", "quickstart", "--config", str(missing), "--out", str(tmp_path / "r")]) == 1
    assert f"The config {missing} does not exist" in capsys.readouterr().err
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text("{'env_id': ")
    assert main(["report", "--out", str(run)]) == 1
    err = capsys.readouterr().err
    assert f"{run / 'run.json'} is damaged" in err and "delete the run folder" in err


@pytest.mark.parametrize("name", ["../../../tmp/x", "/tmp/x", ".hidden", "a/b"])
def test_a_config_name_that_would_leave_the_run_folder_is_refused(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import yaml

    config = tmp_path / "dora.yml"
    content = {"DoraPendulumGravity-v0": {"n_timesteps": 10}, "methods": {name: {}}, "presets": {"p": {}}}
    config.write_text(yaml.safe_dump(content))
    command = ["run", "--preset", "p", "--env", "DoraPendulumGravity-v0", "--config", str(config)]
    assert main([*command, "--out", str(tmp_path / "run")]) == 1
    assert f"the method name {name!r} cannot be a folder name of a run" in capsys.readouterr().err
    experiments = tmp_path / "experiments.yml"
    experiments.write_text(yaml.safe_dump({"experiments": {name: {"variants": ["dora"]}}}))
    assert main(["experiment", "--list", "--experiments", str(experiments)]) == 1
    assert f"the experiment name {name!r} cannot be a folder name" in capsys.readouterr().err
    assert not (tmp_path / "run").exists() and not list(tmp_path.parent.glob("x"))


def test_bad_arguments_are_refused_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for command in (
        ["run", "--checkpoint-every-minutes", "-1", "--out", str(tmp_path / "run")],
        ["collect", "--env", "DoraPendulumGravity-v0", "--checkpoint-every-steps", "0", "--out", str(tmp_path / "c")],
        ["experiment", "no-debias", "--checkpoint-every-steps", "x", "--out", str(tmp_path / "e")],
    ):
        with pytest.raises(SystemExit) as refused:
            main(command)
        assert refused.value.code == 2
        assert "expected a positive" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "--out", str(empty), "--preset", "quickstart"]) == 1
    assert f"No data in {empty / 'data'}" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"] and not list(empty.iterdir())  # nothing written


def test_an_out_that_is_a_file_or_a_gpu_that_is_not_there_is_refused_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    afile = tmp_path / "afile"
    afile.write_text("mine")
    for command in (["run", "--out", str(afile)], ["collect", "--env", "DoraPendulumGravity-v0", "--out", str(afile)]):
        assert main(command) == 1
        assert f"--out {afile} is a file, not a folder" in capsys.readouterr().err
    assert afile.read_text() == "mine"
    for command in (["run", "--out", str(tmp_path / "r")], ["experiment", "no-debias", "--out", str(tmp_path / "e")]):
        assert main([*command, "--device", "cuda:99"]) == 1
        assert "--device cuda:99: this machine has" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_presets_checkpoint_frequency_is_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    config = tmp_path / "dora.yml"
    preset = {"env": "DoraPendulumGravity-v0", "checkpoint": {"every_steps": 0}}
    config.write_text(yaml.safe_dump({"DoraPendulumGravity-v0": {"n_timesteps": 10}, "presets": {"p": preset}}))
    assert main(["run", "--preset", "p", "--config", str(config), "--out", str(tmp_path / "run")]) == 1
    assert "Preset 'p': checkpoint every_steps must be a positive number or null, got 0" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
