"""The run's settings as one frozen value: nothing downstream can change them, and their JSON form round-trips."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import pytest

from sb3_dora import pipeline
from sb3_dora.pipeline import RunSettings, thaw


def _settings() -> RunSettings:
    return RunSettings(
        env_id="DoraPendulumGravity-v0",
        preset="tiny",
        seeds=[0, 1],
        methods={"dora": {"policy_kwargs": {"net_arch": [16, 16]}}},
        collect={"tasks": [0, 1], "transitions": 300},
        dora={"batch_size": 32},
        n_timesteps=20,
        evaluate={"protocols": ["iid"], "n_episodes": 1},
    )


def test_settings_are_frozen_all_the_way_down() -> None:
    settings = _settings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.seeds = (2,)  # type: ignore[misc]
    with pytest.raises(TypeError):
        settings.dora["batch_size"] = 64  # type: ignore[index]
    with pytest.raises(TypeError):
        settings.methods["dora"]["policy_kwargs"]["net_arch"][0] = 8  # type: ignore[index]
    assert settings.seeds == (0, 1) and settings.methods["dora"]["policy_kwargs"]["net_arch"] == (16, 16)
    # What a constructor gets is a fresh plain copy: changing it leaves the settings as they were.
    kwargs = thaw(settings.methods["dora"])
    kwargs["policy_kwargs"]["net_arch"].append(32)
    assert kwargs["policy_kwargs"]["net_arch"] == [16, 16, 32]
    assert settings.methods["dora"]["policy_kwargs"]["net_arch"] == (16, 16)


def test_replace_makes_a_new_value() -> None:
    settings = _settings()
    fewer = settings.replace(seeds=[1])
    assert fewer.seeds == (1,) and settings.seeds == (0, 1) and fewer.dora == settings.dora


def test_the_json_form_round_trips_and_pickles() -> None:
    settings = _settings()
    data = settings.to_dict()
    assert data["seeds"] == [0, 1] and data["methods"]["dora"]["policy_kwargs"]["net_arch"] == [16, 16]
    assert "curve" not in data  # a run without curves keeps the identity it had before curves existed
    assert RunSettings.from_dict(json.loads(json.dumps(data))) == settings
    assert pickle.loads(pickle.dumps(settings)) == settings  # the backends' jobs carry it to other processes


def test_a_run_file_of_before_checkpoints_loads_with_the_defaults(tmp_path: Path) -> None:
    data = _settings().to_dict()
    del data["checkpoint"]
    (tmp_path / "run.json").write_text(json.dumps(data))
    settings = pipeline.read_settings(tmp_path)
    assert dict(settings.checkpoint) == pipeline.DEFAULT_CHECKPOINT


def test_a_run_file_that_is_not_settings_is_named(tmp_path: Path) -> None:
    data = _settings().to_dict()
    del data["env_id"]
    data["colect"] = {}
    (tmp_path / "run.json").write_text(json.dumps(data))
    with pytest.raises(
        ValueError,
        match=r"run\.json's settings are not a run's settings \(it lacks env_id; it has "
        r"unknown keys colect\)",
    ):
        pipeline.read_settings(tmp_path)
