"""W&B tracking (``--track``): trainings sent to offline W&B runs, read back from their ``.wandb`` files."""

from __future__ import annotations

import importlib.util
import json
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import torch as th
from conftest import TINY_DORA
from stable_baselines3.common.callbacks import BaseCallback

from sb3_dora import DORA, pipeline
from sb3_dora.checkpoint import load_latest, resumed_logger
from sb3_dora.cli import _tracking, build_parser, main
from sb3_dora.tracking import STATE_FILE, Tracking, read_state, tracked_training

wandb = pytest.importorskip("wandb")


@pytest.fixture
def offline_wandb(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """W&B in offline mode, its files in ``tmp_path / "wandb"`` (nothing leaves the machine)."""
    settings = {"WANDB_MODE": "offline", "WANDB_DIR": str(tmp_path), "WANDB_SILENT": "true", "WANDB_CONSOLE": "off"}
    for name, value in settings.items():
        monkeypatch.setenv(name, value)
    for name in ("WANDB_PROJECT", "WANDB_ENTITY", "WANDB_RUN_ID"):
        monkeypatch.delenv(name, raising=False)
    wandb.teardown()  # W&B reads its settings (WANDB_DIR) once a process, at its first run: read them again
    yield tmp_path / "wandb"
    wandb.teardown()


def _chunks(path: Path) -> Iterator[bytes]:
    """The records of a ``.wandb`` file: W&B's header (``:W&B``, 0xBEE1, version), then LevelDB's log format
    (32 KiB blocks of chunks: CRC32, length, type FULL / FIRST / MIDDLE / LAST, data)."""
    data = path.read_bytes()
    assert data[:4] == b":W&B", f"{path} is not a W&B transaction log"
    position, pending, block = 7, b"", 32768
    while position + 7 <= len(data):
        left = block - position % block
        _, length, kind = struct.unpack("<IHB", data[position : position + 7])
        if left < 7 or (kind == 0 and length == 0):  # the block's zero padding
            position += left
            continue
        chunk, position = data[position + 7 : position + 7 + length], position + 7 + length
        if kind == 1:
            yield chunk
        elif kind == 2:
            pending = chunk
        elif kind == 3:
            pending += chunk
        else:
            yield pending + chunk
            pending = b""


def _offline_runs(folder: Path) -> list[dict[str, Any]]:
    """Every offline run under a W&B folder, in the order they started: its run record, config, metric
    definitions, history rows and exit code, read back from its ``run-*.wandb`` file."""
    from wandb.proto import wandb_internal_pb2

    wandb.teardown()  # a finished run's file may still be buffered in W&B's service until it stops
    runs = []
    for path in sorted(folder.glob("offline-run-*/run-*.wandb")):
        run: dict[str, Any] = {"config": {}, "metrics": {}, "history": [], "exit_code": None}
        for chunk in _chunks(path):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(chunk)
            kind = record.WhichOneof("record_type")
            if kind == "run":
                run.update(id=record.run.run_id, name=record.run.display_name, group=record.run.run_group)
                run.update(project=record.run.project, start=record.run.start_time.ToNanoseconds())
                run["config"].update({i.key: json.loads(i.value_json) for i in record.run.config.update})
            elif kind == "config":
                run["config"].update({i.key: json.loads(i.value_json) for i in record.config.update})
            elif kind == "metric":
                run["metrics"][record.metric.name or record.metric.glob_name] = record.metric.step_metric
            elif kind == "history":
                run["history"].append(
                    {i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in record.history.item}
                )
            elif kind == "exit":
                run["exit_code"] = record.exit.exit_code
        runs.append(run)
    return sorted(runs, key=lambda run: run["start"])


def _run_folder(root: Path, data: Path) -> Path:
    root.mkdir()
    (root / "data").symlink_to(data)
    return root


def test_a_tracked_training_sends_its_losses_and_trains_the_same_weights(
    tiny_config: Path, random_collected: Path, tmp_path: Path, offline_wandb: Path
) -> None:
    settings = pipeline.resolve_settings(preset="tiny", seeds=[0], config=tiny_config)
    tracked, plain = (_run_folder(tmp_path / name, random_collected) for name in ("tracked", "plain"))
    track = pipeline.tracking_of(tracked, Tracking(project="sb3-dora-test"))
    assert track == Tracking(project="sb3-dora-test", entity=None, group="tracked")
    for out, tracking in ((tracked, track), (plain, None)):
        pipeline.train_stage(out, settings, "dora", 0, progress_bar=False, track=tracking)
    # Tracking only watches: the same weights, bit for bit.
    weights = [DORA.load(out / "models/dora/seed_0.zip").policy.state_dict() for out in (tracked, plain)]
    assert all(th.equal(weights[0][key], weights[1][key]) for key in weights[1])
    assert not list((plain / "logs").rglob(STATE_FILE))

    (run,) = _offline_runs(offline_wandb)
    assert (run["name"], run["group"], run["project"]) == (
        "DoraPendulumGravity-v0__dora__0",
        "tracked",
        "sb3-dora-test",
    )
    assert run["config"]["method"] == "dora" and run["config"]["seed"] == 0 and run["config"]["encoder_steps"] == 40
    assert run["config"]["n_timesteps"] == 20 and run["exit_code"] == 0
    # Each stage plotted against its own step, since the CQL stage counts from 1 again.
    assert run["metrics"]["encoder/*"] == "encoder/step" and run["metrics"]["train/*"] == "train/step"
    encoder, train = run["history"]  # one dump per stage at the tiny preset's sizes
    assert encoder["encoder/step"] == 40 and {"encoder/loss", "encoder/debias_loss"} <= set(encoder)
    assert train["train/step"] == 20 and {"train/critic_loss", "train/actor_loss", "train/cql_penalty"} <= set(train)
    # The values of progress.csv.
    rows = pd.read_csv(tracked / "logs/dora/seed_0/progress.csv")
    assert train["train/critic_loss"] == pytest.approx(rows["train/critic_loss"].dropna().item(), rel=1e-6)
    assert read_state(tracked / "logs/dora/seed_0") == {"id": run["id"], "sent": {"encoder": 40, "train": 20}}


class _Crash(BaseCallback):
    def _on_step(self) -> bool:
        if self.num_timesteps == 23:
            raise RuntimeError("simulated crash")
        return True


def test_a_resumed_training_goes_on_in_its_wandb_run_and_sends_no_step_twice(
    random_collected: Path, tmp_path: Path, offline_wandb: Path
) -> None:
    folder, checkpoint = tmp_path / "logs", tmp_path / "ckpt.zip"
    kwargs = {**TINY_DORA, "encoder_steps": 24, "checkpoint_every_steps": 5, "policy_kwargs": dict(net_arch=[16])}
    track = Tracking(project="sb3-dora-test", group="g")

    def train(model: DORA, resume: bool, **learn: Any) -> None:
        model.set_logger(resumed_logger(folder, model._n_dumps, ["csv"]))
        with tracked_training(model.logger, folder, track, "run", {}, resume=resume):
            model.learn(30 - model.num_timesteps, log_interval=2, checkpoint_path=checkpoint, **learn)

    with pytest.raises(RuntimeError, match="simulated crash"):  # checkpoint at CQL step 20, step 22 sent
        train(DORA(dataset=random_collected, **kwargs), resume=False, callback=_Crash())
    assert read_state(folder)["sent"] == {"encoder": 24, "train": 22}
    model, _ = load_latest(checkpoint, lambda p: DORA.load(p, device="cpu", dataset=random_collected))
    train(model, resume=True, reset_num_timesteps=False)

    first, second = _offline_runs(offline_wandb)
    assert first["id"] == second["id"] == read_state(folder)["id"]
    assert (first["exit_code"], second["exit_code"]) == (1, 0)
    history = first["history"] + second["history"]
    for stage, last in (("encoder", 24), ("train", 30)):
        steps = [row[f"{stage}/step"] for row in history if f"{stage}/step" in row]
        assert steps == list(range(2, last + 1, 2)), stage  # each step once, none lost
    # What W&B holds is what progress.csv holds: the uninterrupted training's values.
    sent = [row["train/critic_loss"] for row in history if "train/critic_loss" in row]
    logged = pd.read_csv(folder / "progress.csv")["train/critic_loss"].dropna().tolist()
    assert sent == pytest.approx(logged, rel=1e-6)
    assert read_state(folder)["sent"] == {"encoder": 24, "train": 30}


def test_track_without_wandb_stops_before_any_work(
    tiny_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else find_spec(name, *a))
    out = tmp_path / "run"
    for command in (
        ["run", "--preset", "tiny", "--config", str(tiny_config)],
        ["train", "--preset", "tiny", "--config", str(tiny_config)],
        ["experiment", "beta", "--preset", "tiny", "--config", str(tiny_config)],
    ):
        assert main([*command, "--out", str(out), "--track", "--no-progress"]) == 1
        assert (
            'needs Weights & Biases, which is not installed: pip install "sb3-dora[track]"' in capsys.readouterr().err
        )
        assert not out.exists()  # nothing collected, trained or written
    with pytest.raises(ValueError, match=r"pip install \"sb3-dora\[track\]\""):
        pipeline.run(out, preset="tiny", config=tiny_config, track=Tracking())
    assert not out.exists()


def test_the_track_options_reach_the_trainings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    parser = build_parser()
    out = str(tmp_path / "my-run")
    monkeypatch.setenv("WANDB_PROJECT", "from-the-environment")
    monkeypatch.delenv("WANDB_ENTITY", raising=False)
    assert _tracking(parser.parse_args(["run", "--out", out])) is None
    assert _tracking(parser.parse_args(["run", "--out", out, "--track"])) == Tracking(
        project="from-the-environment", entity=None, group="my-run"
    )
    given = ["--track", "--wandb-project-name", "p", "--wandb-entity", "team"]
    assert _tracking(parser.parse_args(["experiment", "beta", "--out", out, *given])) == Tracking("p", "team", "my-run")
    with pytest.raises(ValueError, match="add --track"):
        _tracking(parser.parse_args(["train", "--out", out, "--wandb-entity", "team"]))
    jobs = pipeline.stage_jobs(tmp_path, pipeline.resolve_settings(preset="quickstart"), ["train"], track=Tracking("p"))
    assert jobs and all(job.args[-1] == Tracking("p") for job in jobs)  # sent to each job's process with its args
