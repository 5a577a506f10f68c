"""rl-zoo3 trains and replays DORA through sb3_dora.zoo; a missing dataset says how to collect it."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("rl_zoo3", reason='the rl-zoo3 integration is an extra: pip install "sb3-dora[zoo]"')

from sb3_dora import DORA
from sb3_dora.zoo import main, prepare_train_arguments

ENV = "DoraPendulumGravity-v0"


def test_zoo_train_then_enjoy(random_collected: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    logs = tmp_path / "logs"
    params = [
        f"dataset:'{random_collected}'",
        "encoder_steps:20",
        "batch_size:32",
        "learner_kwargs:dict(cql_n_actions=2)",
    ]
    argv = ["train", "--env", ENV, "--preset", "quickstart", "-n", "10", "-f", str(logs), "--eval-freq", "-1"]
    main([*argv, "--seed", "0", "--device", "cpu", "-params", *params])
    saved = logs / "dora" / f"{ENV}_1" / f"{ENV}.zip"
    model = DORA.load(saved)
    assert model.num_timesteps == 10 and model.policy.net_arch == [64, 64]  # the preset's network
    capsys.readouterr()
    main(["enjoy", "--env", ENV, "-f", str(logs), "--no-render", "-n", "60", "--device", "cpu"])
    assert "Mean reward" in capsys.readouterr().out


def test_a_preset_is_merged_key_by_key_as_the_pipeline_merges_it(random_collected: Path, tmp_path: Path) -> None:
    import yaml

    config = tmp_path / "dora.yml"
    env_entry = {"dataset": str(random_collected), "n_timesteps": 10, "beta": 0.5}
    env_entry["policy_kwargs"] = {"net_arch": [32], "context_encoder_kwargs": {"hidden": 8}}
    preset = {"dora": {"policy_kwargs": {"net_arch": [16, 16]}, "learner_kwargs": {"cql_n_actions": 2}}}
    config.write_text(yaml.safe_dump({ENV: env_entry, "presets": {"small": preset}}))
    argv = prepare_train_arguments(["--env", ENV, "--conf-file", str(config), "--preset", "small"], str(tmp_path))
    merged = yaml.safe_load(Path(argv[argv.index("--conf-file") + 1]).read_text())[ENV]
    assert merged["policy_kwargs"] == {"net_arch": [16, 16], "context_encoder_kwargs": {"hidden": 8}}
    assert merged["learner_kwargs"] == {"cql_n_actions": 2} and merged["beta"] == 0.5


def test_zoo_train_without_dataset_says_how_to_collect(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match=f"sb3-dora collect --env {ENV} --out data/{ENV}"):
        main(["train", "--env", ENV, "-n", "10", "-f", str(tmp_path)])
    with pytest.raises(SystemExit, match="Unknown preset 'huge'"):
        main(["train", "--env", ENV, "--preset", "huge", "-f", str(tmp_path)])


def test_zoo_trained_agent_goes_on_from_a_checkpoint(random_collected: Path, tmp_path: Path) -> None:
    import torch as th

    params = [
        f"dataset:'{random_collected}'",
        "encoder_steps:20",
        "batch_size:32",
        "learner_kwargs:dict(cql_n_actions=2)",
    ]
    common = ["--env", ENV, "--preset", "quickstart", "--eval-freq", "-1", "--seed", "0", "--device", "cpu"]
    full, parts = tmp_path / "full", tmp_path / "parts"
    main(["train", *common, "-n", "10", "-f", str(full), "-params", *params])
    main(["train", *common, "-n", "10", "-f", str(parts), "--save-freq", "4", "-params", *params])
    checkpoint = parts / "dora" / f"{ENV}_1" / "rl_model_4_steps.zip"
    # rl-zoo3 counts the steps anew: -n is what remains.
    main(["train", *common, "-n", "6", "-f", str(parts), "--trained-agent", str(checkpoint), "-params", *params])
    resumed = DORA.load(parts / "dora" / f"{ENV}_2" / f"{ENV}.zip").policy.state_dict()
    reference = DORA.load(full / "dora" / f"{ENV}_1" / f"{ENV}.zip").policy.state_dict()
    assert all(th.equal(resumed[k], reference[k]) for k in reference)
