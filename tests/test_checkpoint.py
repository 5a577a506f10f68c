"""Checkpoints: a training interrupted anywhere and resumed ends with the same weights as one never interrupted."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pandas as pd
import pytest
import torch as th
from conftest import TINY_DORA, tiny_dora
from stable_baselines3.common.callbacks import BaseCallback

from sb3_dora import DORA, DoraEncoder
from sb3_dora.checkpoint import (
    Checkpointer,
    TrainingInterrupted,
    load_latest,
    previous_path,
    relogged_steps,
    resumed_logger,
)
from sb3_dora.encoders.corro import TransitionCVAE
from sb3_dora.learners.dynamics import GaussianEnsemble

ENCODER_STEPS, CQL_STEPS = 24, 30
#: Each encoder family: DORA's GRU, a transition MLP (FOCAL), CORRO (a CVAE fitted before the stage), none.
FAMILIES = {
    "dora": dict(policy_kwargs=dict(net_arch=[16])),
    "focal": dict(latent_dim=4, policy_kwargs=dict(net_arch=[16], context_encoder_class="FocalEncoder")),
    "corro": dict(
        latent_dim=4,
        policy_kwargs=dict(
            net_arch=[16], context_encoder_class="CorroEncoder", context_encoder_kwargs=dict(cvae_epochs=1)
        ),
    ),
    "cql": dict(latent_dim=0, policy_kwargs=dict(net_arch=[16], context_encoder_class="NoContextEncoder")),
}


def _model(data: Path, family: str = "dora") -> DORA:
    kwargs = {**TINY_DORA, "encoder_steps": ENCODER_STEPS, "checkpoint_every_steps": 5, **FAMILIES[family]}
    return DORA(dataset=data, **kwargs)


def _weights(model: DORA) -> dict[str, th.Tensor]:
    return {key: value.clone() for key, value in model.policy.state_dict().items()}


def _assert_same(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    different = [key for key in a if not th.equal(a[key], b[key])]
    assert not different, f"weights differ after resumption: {different}"


class _Crash(BaseCallback):
    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            raise RuntimeError("simulated crash")
        return True


def _resume(path: Path, data: Path) -> DORA:
    model, notes = load_latest(path, lambda p: DORA.load(p, device="cpu", dataset=data))
    assert model is not None and notes[-1].startswith("resuming from")
    return model.learn(CQL_STEPS - model.num_timesteps, reset_num_timesteps=False, checkpoint_path=path)


def _learn_until_a_call_fails(
    model: DORA, path: Path, owner: type, method: str, call: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Train ``model`` with checkpoints at ``path`` until the ``call``-th call of ``owner.method`` crashes it, then
    put the method back."""
    original, calls = getattr(owner, method), []

    def failing(self, *args):
        calls.append(1)
        if len(calls) == call:
            raise RuntimeError("simulated crash")
        return original(self, *args)

    monkeypatch.setattr(owner, method, failing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        model.learn(CQL_STEPS, checkpoint_path=path)
    monkeypatch.setattr(owner, method, original)


#: Every family in the CQL stage, every family with an encoder stage in it, and CORRO inside its CVAE's fit.
CRASHES = [(family, "cql") for family in sorted(FAMILIES)] + [(f, "encoder") for f in sorted(FAMILIES) if f != "cql"]
CRASHES.append(("corro", "cvae"))


@pytest.mark.parametrize(("family", "stage"), CRASHES)
def test_resume_after_a_crash_in_each_stage_is_exact(
    family: str, stage: str, random_collected: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    reference = _weights(_model(random_collected, family).learn(CQL_STEPS))
    path = tmp_path / "ckpt.zip"
    model = _model(random_collected, family)
    if stage == "encoder":  # the 18th encoder step fails: the last checkpoint is at step 15
        encoder_class = type(model.policy.context_encoder)
        _learn_until_a_call_fails(model, path, encoder_class, "representation_loss", 18, monkeypatch)
    elif stage == "cvae":  # the CVAE's 18th step fails (of 32): the last checkpoint is at its step 15
        _learn_until_a_call_fails(model, path, TransitionCVAE, "loss", 18, monkeypatch)
    else:
        with pytest.raises(RuntimeError, match="simulated crash"):
            model.learn(CQL_STEPS, callback=_Crash(at=23), checkpoint_path=path)
    saved = DORA.load(path, device="cpu")
    if stage == "encoder":
        # CORRO's CVAE fit before the stage (32 steps) counts in the checkpointer's steps too.
        assert not saved.encoder_trained and saved.encoder_steps_done == (13 if family == "corro" else 15)
    elif stage == "cvae":
        assert saved.encoder_steps_done == 0 and saved._encoder_setup_state["batches_done"] == 15
    else:
        assert saved.encoder_trained and saved.num_timesteps == 20
    _assert_same(_weights(_resume(path, random_collected)), reference)


def test_a_checkpoint_loaded_and_saved_again_before_training_keeps_its_random_states_and_encoder_buffers(
    random_collected: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    reference = _weights(_model(random_collected).learn(CQL_STEPS))
    path, copied = tmp_path / "ckpt.zip", tmp_path / "copy.zip"
    # The 18th encoder step fails: the last checkpoint is at encoder step 15.
    _learn_until_a_call_fails(_model(random_collected), path, DoraEncoder, "representation_loss", 18, monkeypatch)
    DORA.load(path, device="cpu").save(copied)  # e.g. copied elsewhere before the training goes on
    _assert_same(_weights(_resume(copied, random_collected)), reference)


def test_combo_resumes_inside_its_dynamics_fit_exactly(
    random_collected: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A fit at the paper's sizes runs for hours: it is checkpointed by the training's own rule (here every 5
    # gradient steps) and goes on from its last checkpoint, not from its start.
    combo = dict(rollout_batch_size=32, rollout_length=2, rollout_freq=5, dynamics_hidden=[16], dynamics_max_epochs=2)
    # 3,200 training transitions: 13 batches an epoch
    kwargs = tiny_dora("combo", combo, encoder_steps=10, checkpoint_every_steps=5)

    def model() -> DORA:
        return DORA(dataset=random_collected, **kwargs)

    reference = model().learn(CQL_STEPS)
    path = tmp_path / "ckpt.zip"
    # The fit's 18th step fails: its last checkpoint is at step 15, inside epoch 2.
    _learn_until_a_call_fails(model(), path, GaussianEnsemble, "loss", 18, monkeypatch)
    saved = DORA.load(path, device="cpu")
    assert saved.encoder_trained and not bool(saved.dynamics.trained) and saved.num_timesteps == 0
    progress = saved._learner_setup_state
    assert progress is not None and (progress["epoch"], progress["batches_done"]) == (1, 2)

    resumed = _resume(path, random_collected)
    _assert_same(_weights(resumed), _weights(reference))
    _assert_same(dict(resumed.dynamics.state_dict()), dict(reference.dynamics.state_dict()))
    assert resumed._learner_setup_state is None


def test_sigterm_inside_the_dynamics_fit_stops_it_at_the_next_step_with_a_checkpoint(
    random_collected: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    combo = dict(rollout_batch_size=32, rollout_length=2, dynamics_hidden=[16], dynamics_max_epochs=2)
    model = DORA(dataset=random_collected, **tiny_dora("combo", combo, encoder_steps=4))
    original, calls = GaussianEnsemble.loss, []

    def signalled(self, inputs, targets):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)  # the checkpointer's handler only records it
        return original(self, inputs, targets)

    monkeypatch.setattr(GaussianEnsemble, "loss", signalled)
    path = tmp_path / "ckpt.zip"
    with pytest.raises(TrainingInterrupted, match="SIGTERM after dynamics epoch 1, batch 3"):
        model.learn(10, checkpoint_path=path)
    assert len(calls) == 3
    assert DORA.load(path, device="cpu")._learner_setup_state["batches_done"] == 3


def test_truncated_checkpoint_falls_back_to_the_previous(random_collected: Path, tmp_path: Path) -> None:
    path = tmp_path / "ckpt.zip"
    model = _model(random_collected)
    model.learn(12, checkpoint_path=path)  # checkpoints after the encoder stage, then at CQL steps 5 and 10
    assert DORA.load(previous_path(path)).num_timesteps == 5
    path.write_bytes(path.read_bytes()[:1000])
    resumed, notes = load_latest(path, lambda p: DORA.load(p, device="cpu"))
    assert resumed is not None and resumed.num_timesteps == 5
    assert f"checkpoint {path} is damaged" in notes[0] and f"resuming from checkpoint {previous_path(path)}" in notes[1]
    previous_path(path).write_bytes(b"not a zip")
    resumed, notes = load_latest(path, lambda p: DORA.load(p, device="cpu"))
    assert resumed is None and notes[-1] == "no usable checkpoint: training starts from the beginning"


def test_checkpoint_arguments_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"ending in \.zip"):
        Checkpointer(tmp_path / "ckpt.pt", save=lambda p: None)
    with pytest.raises(ValueError, match="every_steps must be positive"):
        Checkpointer(tmp_path / "ckpt.zip", save=lambda p: None, every_steps=0)


def test_resumed_logger_keeps_the_checkpointed_rows(tmp_path: Path) -> None:
    (tmp_path / "progress.csv").write_text("a,b\n1,2\n3,4\n5,6\n")
    logger = resumed_logger(tmp_path, rows=2, formats=["csv"])
    logger.record("a", 7)
    logger.record("b", 8)
    logger.dump(step=0)
    logger.close()
    assert (tmp_path / "progress.csv").read_text() == "a,b\n1,2\n3,4\n7,8\n"


def _logging(model: DORA, folder: Path) -> DORA:
    """``model`` with the pipeline's logger in ``folder``: fresh, or going on from the checkpoint it was loaded from."""
    model.set_logger(resumed_logger(folder, model._n_dumps, ["csv", "tensorboard"], relogged_steps(model)))
    return model


def _scalars(folder: Path, purge: bool = True) -> dict[str, dict[str, list[tuple[int, float]]]]:
    """The scalar events of each stage's TensorBoard folder as TensorBoard shows them (purges applied), or all of
    them as the files hold them (``purge=False``): stage -> tag -> (step, value) in the order read."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars = {}
    for stage in ("encoder", "train"):
        events = EventAccumulator(str(folder / stage), purge_orphaned_data=purge).Reload()
        scalars[stage] = {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}
    return scalars


def test_the_steps_logged_again_start_after_the_last_dump_of_the_stage_that_runs() -> None:
    def model(**state: object) -> SimpleNamespace:
        return SimpleNamespace(**{"encoder_steps_done": 24, "encoder_trained": True, "_log_count": 0, **state})

    assert relogged_steps(model(num_timesteps=20)) == {"encoder": 25, "train": 21}
    # Saved at the last CQL step with sums not dumped: the stage's last dump, at that step, comes after it.
    assert relogged_steps(model(num_timesteps=30, _log_count=3)) == {"encoder": 25, "train": 30}
    assert relogged_steps(model(encoder_steps_done=15, encoder_trained=False, num_timesteps=0, _log_count=1)) == {
        "encoder": 15,
        "train": 1,
    }
    # Prompt-DT: no encoder stage.
    assert relogged_steps(SimpleNamespace(num_timesteps=7, _log_count=2)) == {"encoder": 1, "train": 7}


@pytest.mark.parametrize("stage", ["encoder", "cql"])
def test_tensorboard_shows_a_resumed_training_as_an_uninterrupted_one(
    stage: str, random_collected: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("tensorboard")
    reference = _logging(_model(random_collected), tmp_path / "reference").learn(CQL_STEPS, log_interval=2)
    reference.logger.close()
    path, folder = tmp_path / "ckpt.zip", tmp_path / "resumed"
    model = _logging(_model(random_collected), folder)
    if stage == "encoder":  # the 18th encoder step fails: checkpoint at step 15, dumps up to 16 written
        encoder_class = type(model.policy.context_encoder)
        original, calls = encoder_class.representation_loss, []

        def failing(self, *args):
            calls.append(1)
            if len(calls) == 18:
                raise RuntimeError("simulated crash")
            return original(self, *args)

        monkeypatch.setattr(encoder_class, "representation_loss", failing)
        with pytest.raises(RuntimeError, match="simulated crash"):
            model.learn(CQL_STEPS, log_interval=2, checkpoint_path=path)
        monkeypatch.setattr(encoder_class, "representation_loss", original)
    else:  # CQL step 23 fails: checkpoint at step 20, the dump of step 22 written
        with pytest.raises(RuntimeError, match="simulated crash"):
            model.learn(CQL_STEPS, log_interval=2, callback=_Crash(at=23), checkpoint_path=path)
    model.logger.close()
    resumed, _ = load_latest(path, lambda p: DORA.load(p, device="cpu", dataset=random_collected))
    assert relogged_steps(resumed) == (
        {"encoder": 15, "train": 1} if stage == "encoder" else {"encoder": 25, "train": 21}
    )
    _logging(resumed, folder).learn(
        CQL_STEPS - resumed.num_timesteps, log_interval=2, reset_num_timesteps=False, checkpoint_path=path
    )
    resumed.logger.close()

    expected = _scalars(tmp_path / "reference")
    assert expected["encoder"]["encoder/loss"][-1][0] == 24 and expected["train"]["train/critic_loss"][-1][0] == 30
    # The files hold the steps logged after the checkpoint twice; TensorBoard shows each (tag, step) once, with
    # the uninterrupted training's values, and none of the other stage's events lost (one folder's purge at CQL
    # step 21 would have hidden the encoder's steps 22 and 24).
    repeated = "encoder" if stage == "encoder" else "train"
    raw = _scalars(folder, purge=False)[repeated]
    assert all(len(raw[tag]) == len(expected[repeated][tag]) + 1 for tag in expected[repeated])
    assert _scalars(folder) == expected
    rows, expected_rows = (pd.read_csv(f / "progress.csv") for f in (folder, tmp_path / "reference"))
    pd.testing.assert_frame_equal(rows[sorted(rows.columns)], expected_rows[sorted(expected_rows.columns)])


#: Trains the tiny DORA in a fresh process: "full" straight through, "interrupt" slowly (the parent sends
#: SIGINT or SIGTERM once the marker file appears), "resume" from the checkpoint. Each saves its final weights.
SCRIPT = """
import sys, time
import torch as th
from pathlib import Path
from stable_baselines3.common.callbacks import BaseCallback
sys.path.insert(0, {tests!r})
from conftest import TINY_DORA
from sb3_dora import DORA
from sb3_dora.checkpoint import TrainingInterrupted, load_latest

mode, data, out = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
th.set_num_threads(1)
kwargs = {{**TINY_DORA, "encoder_steps": 24, "checkpoint_every_steps": None, "policy_kwargs": dict(net_arch=[16])}}

class Slow(BaseCallback):
    def _on_step(self):
        if self.num_timesteps == 10:
            (out / "marker").touch()
        time.sleep(0.02)
        return True

if mode == "full":
    model = DORA(dataset=data, **kwargs).learn(400)
elif mode == "interrupt":
    try:
        DORA(dataset=data, **kwargs).learn(400, callback=Slow(), checkpoint_path=out / "ckpt.zip")
    except TrainingInterrupted as interrupt:
        print(interrupt)
        sys.exit(130)
    sys.exit(1)
else:
    model, _ = load_latest(out / "ckpt.zip", lambda p: DORA.load(p, device="cpu", dataset=data))
    model.learn(400 - model.num_timesteps, reset_num_timesteps=False)
th.save(model.policy.state_dict(), out / f"{{mode}}.pt")
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_real_signal_writes_a_checkpoint_and_resumption_is_exact(
    signum: int, random_collected: Path, tmp_path: Path
) -> None:
    script = tmp_path / "train.py"
    script.write_text(SCRIPT.format(tests=str(Path(__file__).parent)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def run(mode: str) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, str(script), mode, str(random_collected), str(tmp_path)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    interrupted = run("interrupt")
    deadline = time.monotonic() + 120
    while not (tmp_path / "marker").exists():
        assert interrupted.poll() is None and time.monotonic() < deadline, interrupted.communicate()
        time.sleep(0.05)
    interrupted.send_signal(signum)
    out, err = interrupted.communicate(timeout=120)
    assert interrupted.returncode == 130, err
    assert f"{signal.Signals(signum).name} after CQL step" in out and "ckpt.zip" in out
    stopped_at = DORA.load(tmp_path / "ckpt.zip").num_timesteps
    assert 10 <= stopped_at < 400
    for mode in ("resume", "full"):
        process = run(mode)
        assert process.wait(timeout=300) == 0, process.communicate()
    _assert_same(th.load(tmp_path / "resume.pt"), th.load(tmp_path / "full.pt"))


def test_a_saved_model_keeps_its_encoder_frozen(random_collected: Path, tmp_path: Path) -> None:
    model = _model(random_collected).learn(2)
    model.save(tmp_path / "m.zip")
    loaded = DORA.load(tmp_path / "m.zip", device="cpu")
    encoder = loaded.policy.context_encoder
    assert isinstance(encoder, DoraEncoder) and not any(p.requires_grad for p in encoder.parameters())
    assert loaded._random_state is not None and model._random_state is None
