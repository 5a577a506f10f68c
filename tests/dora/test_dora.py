"""sb3_dora.DORA: the two training stages, save/load, SB3 evaluation tools, logging, and clear errors."""

from __future__ import annotations

import csv
import json
import warnings
import zipfile
from pathlib import Path
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY_DORA, tiny_dora
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv
from torch.utils._python_dispatch import TorchDispatchMode

import nonstationary_envs
from sb3_dora import DORA, ContextEncoder, DoraEncoder
from sb3_dora.data import MultiTaskDataset
from sb3_dora.data.collect import TransitionRecorder, record_rollouts
from sb3_dora.data.storage import TaskDataset, build_meta
from sb3_dora.diagnostics import linear_probe_r2
from sb3_dora.dora.dora import upgrade_dora_arguments, upgrade_encoder_arguments
from sb3_dora.offline import PRECISIONS, upload

ENV_ID = "DoraPendulumGravity-v0"


def _rollout_dataset(split: str, task: int, n: int, seed: int) -> MultiTaskDataset:
    env = gym.make(ENV_ID, split=split, task=task)
    arrays = record_rollouts(env, n, seed=seed)
    info = nonstationary_envs.task_set(ENV_ID, split)[task].to_dict()
    meta = build_meta(arrays, ENV_ID, {}, info, env.observation_space, env.action_space, {})
    return MultiTaskDataset([TaskDataset(arrays, meta)])


def test_encoder_separates_held_out_tasks(trained_dora: DORA) -> None:
    encoder = trained_dora.policy.context_encoder
    assert isinstance(encoder, DoraEncoder) and not any(p.requires_grad for p in encoder.parameters())
    z, u = [], []
    for task in range(10):  # IID test tasks: other tasks, other episodes than the training data
        data = _rollout_dataset("iid", task, 200, seed=100 + task)
        t = np.flatnonzero(np.arange(len(data)) - data.episode_start >= 3)  # windows with some history
        with th.no_grad():
            z.append(encoder(th.as_tensor(data.windows(t))).numpy())
        u.append(np.full(len(t), data.log_scales[0]))
    r2 = linear_probe_r2(np.concatenate(z), np.concatenate(u))
    assert r2 > 0.4, f"linear-probe R2 of the log-gravity from z is {r2:.2f}"


def test_losses_are_logged(random_collected: Path, tmp_path: Path) -> None:
    model = DORA(dataset=random_collected, **{**TINY_DORA, "encoder_steps": 20})
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(30, log_interval=10)
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    columns = set(rows[0])
    expected = {
        "encoder/distortion_loss",
        "encoder/debias_loss",
        "train/critic_loss",
        "train/actor_loss",
        "train/cql_penalty",
        "train/ent_coef",
        "train/td_loss",
    }
    assert expected <= columns
    train_rows = [r for r in rows if r["train/critic_loss"]]
    assert len(train_rows) == 3 and all(np.isfinite(float(r["train/critic_loss"])) for r in train_rows)
    assert model.num_timesteps == 30 and model.encoder_trained


def test_save_load_round_trip(trained_dora: DORA, tmp_path: Path) -> None:
    path = tmp_path / "dora.zip"
    trained_dora.save(path)
    loaded = DORA.load(path, device="cpu")  # no dataset needed
    assert loaded.dataset is None and loaded.encoder_trained
    assert loaded.history_len == trained_dora.history_len and loaded.beta == trained_dora.beta
    obs = np.random.default_rng(0).normal(size=(20, 9))
    state_a = state_b = None
    for step in range(20):  # the same actions along a trajectory, state included
        start = np.array([step == 0])
        a, state_a = trained_dora.predict(obs[step], state_a, start)
        b, state_b = loaded.predict(obs[step], state_b, start)
        np.testing.assert_array_equal(a, b)
    for p, q in zip(trained_dora.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True):
        assert th.equal(p, q)


def test_online_window_equals_offline_window(trained_dora: DORA) -> None:
    # Pendulum episodes under random-ish play are short: the 150 steps cross many episode starts and task changes.
    recorder = TransitionRecorder(gym.make(ENV_ID, split="nonstationary", change_every=10), 150)
    obs, _ = recorder.reset(seed=3)
    state, start, online = None, True, []
    while recorder.size < 150:
        action, state = trained_dora.predict(obs, state, np.array([start]), deterministic=False)
        online.append(state[0][0].copy())
        obs, _, terminated, truncated, _ = recorder.step(action)
        start = terminated or truncated
        if start:
            obs, _ = recorder.reset()
    arrays = recorder.recorded()
    assert arrays["terminated"].sum() >= 3
    info = {"index": 0, "split": "nonstationary", "log_scale": 0.0, "multiplier": 1.0, "parameter": "gravity"}
    meta = build_meta(arrays, ENV_ID, {}, info, recorder.observation_space, recorder.action_space, {})
    offline = MultiTaskDataset([TaskDataset(arrays, meta)], history_len=trained_dora.history_len)
    np.testing.assert_array_equal(np.array(online), offline.windows(np.arange(150)))


def test_vecenv_batch_matches_single_predictions(trained_dora: DORA) -> None:
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(12, 3, 9))
    starts = rng.random((12, 3)) < 0.2
    starts[0] = True
    batch_state, single_states = None, [None, None, None]
    for step in range(12):
        batch_actions, batch_state = trained_dora.predict(obs[step], batch_state, starts[step])
        assert batch_actions.shape == (3, 1)
        for env in range(3):
            action, single_states[env] = trained_dora.predict(obs[step, env], single_states[env], starts[step, [env]])
            assert action.shape == (1,)
            np.testing.assert_allclose(batch_actions[env], action, atol=1e-6)
            np.testing.assert_allclose(batch_state[0][env], single_states[env][0][0], atol=1e-6)


def test_evaluate_policy_and_eval_callback(random_collected: Path, tmp_path: Path) -> None:
    eval_env = gym.make(ENV_ID, split="nonstationary")
    model = DORA(env=gym.make(ENV_ID), dataset=random_collected, **{**TINY_DORA, "encoder_steps": 10})
    callback = EvalCallback(eval_env, n_eval_episodes=2, eval_freq=10, log_path=str(tmp_path), verbose=0)
    model.learn(20, callback=callback, progress_bar=True)
    evaluations = np.load(tmp_path / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [10, 20]
    mean, _ = evaluate_policy(
        model, DummyVecEnv([lambda: gym.make(ENV_ID, split="nonstationary")] * 2), n_eval_episodes=4
    )
    assert np.isfinite(mean) and mean > 0


class MeanPoolEncoder(ContextEncoder):
    """A user's encoder: mean of the tokens through a linear layer, trained to regress nothing but its task id."""

    def __init__(self, observation_space, action_space, history_len=8, latent_dim=2, width=8):
        super().__init__(observation_space, action_space, history_len, latent_dim)
        self.net = th.nn.Sequential(th.nn.Linear(self.token_dim, width), th.nn.Tanh(), th.nn.Linear(width, latent_dim))

    def forward(self, windows):
        self.check_windows(windows)
        return self.net(windows.mean(dim=1))

    def representation_loss(self, windows, task_ids):
        z = self(windows)
        loss = (z[:, 0] - task_ids.float()).square().mean()
        return loss, {"regression_loss": loss.detach()}


def test_custom_encoder_plugs_in(random_collected: Path, tmp_path: Path) -> None:
    kwargs = {**TINY_DORA, "encoder_steps": 30}
    kwargs["policy_kwargs"] = dict(
        net_arch=[16], context_encoder_class=MeanPoolEncoder, context_encoder_kwargs=dict(width=4)
    )
    model = DORA(dataset=random_collected, latent_dim=3, **kwargs).learn(10)
    encoder = model.policy.context_encoder
    assert isinstance(encoder, MeanPoolEncoder) and encoder.net[0].out_features == 4
    model.save(tmp_path / "custom.zip")
    loaded = DORA.load(tmp_path / "custom.zip", device="cpu")
    assert isinstance(loaded.policy.context_encoder, MeanPoolEncoder)
    obs = np.zeros(9)
    np.testing.assert_array_equal(model.predict(obs)[0], loaded.predict(obs)[0])


class SetupCountingEncoder(MeanPoolEncoder):
    """A custom encoder whose ``setup_data`` has the hook's first signature, ``(dataset)`` alone."""

    calls: ClassVar[list[int]] = []

    def setup_data(self, dataset):
        self.calls.append(len(dataset))


def test_a_custom_encoders_setup_data_of_the_dataset_alone_still_runs(random_collected: Path, tmp_path: Path) -> None:
    kwargs = {**TINY_DORA, "encoder_steps": 5}
    kwargs["policy_kwargs"] = dict(net_arch=[16], context_encoder_class=SetupCountingEncoder)
    DORA(dataset=random_collected, latent_dim=3, **kwargs).learn(2, checkpoint_path=tmp_path / "ckpt.zip")
    assert SetupCountingEncoder.calls == [4000]


def test_dataset_spaces_must_match_the_env(random_collected: Path) -> None:
    with pytest.raises(ValueError, match=r"observation_space .* differs from the env's"):
        DORA(env=gym.make("DoraHopperGravity-v0"), dataset=random_collected, **TINY_DORA)


def test_wrong_observation_shape_in_predict(trained_dora: DORA) -> None:
    with pytest.raises(ValueError, match=r"Unexpected observation shape \(4,\)"):
        trained_dora.predict(np.zeros(4))
    _, state = trained_dora.predict(np.zeros((2, 9)))
    with pytest.raises(ValueError, match="Pass state=None to start anew"):
        trained_dora.predict(np.zeros((3, 9)), state)


def test_a_non_finite_observation_is_refused_before_it_enters_the_window(trained_dora: DORA) -> None:
    rng = np.random.default_rng(0)
    steps = rng.normal(size=(4, 2, 9)).astype(np.float32)
    clean_actions, state = [], None
    for i, obs in enumerate(steps):  # the episode without the bad observation
        action, state = trained_dora.predict(obs, state, episode_start=np.full(2, i == 0))
        clean_actions.append(action)
    state = None
    for i, obs in enumerate(steps):
        if i == 2:  # a NaN and an inf arrive at step 2: refused, and the caller goes on with the state it had
            bad = obs.copy()
            bad[1, 3], bad[0, 0] = np.nan, np.inf
            with pytest.raises(ValueError, match=r"not finite \(env 0 entry 0 = inf, env 1 entry 3 = nan\)"):
                trained_dora.predict(bad, state)
        action, state = trained_dora.predict(obs, state, episode_start=np.full(2, i == 0))
        np.testing.assert_array_equal(action, clean_actions[i])  # later actions are the clean episode's, not NaN
    with pytest.raises(ValueError, match=r"episode_start has 1 flag\(s\) for 4 observation\(s\)"):
        trained_dora.predict(np.zeros((4, 9)), episode_start=[True])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"latent_dim": -1}, r"DORA\(latent_dim=-1\): latent_dim must be an integer >= 0"),
        ({"history_len": 2.5}, r"history_len must be an integer >= 1"),
        ({"batch_size": True}, r"batch_size must be an integer >= 1"),
        ({"gamma": 1.5}, r"gamma must be a number >= 0 and <= 1"),
        ({"critic_lr": 0.0}, r"critic_lr must be a number > 0"),
        ({"beta": float("nan")}, r"beta must be a number >= 0"),
        ({"learner_kwargs": {"cql_weight": -1.0}}, r"learner_kwargs cql_weight=-1.0: cql_weight must be a number >= 0"),
    ],
)
def test_a_hyperparameter_out_of_its_range_is_named(random_collected: Path, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        DORA(dataset=random_collected, **{**TINY_DORA, **kwargs})


def test_encoder_class_must_be_a_context_encoder(random_collected: Path) -> None:
    with pytest.raises(TypeError, match=r"must be a subclass of sb3_dora\.encoders\.ContextEncoder"):
        DORA(dataset=random_collected, policy_kwargs=dict(context_encoder_class=th.nn.GRU))


class NaNAfterThreeSteps(MeanPoolEncoder):
    calls = 0

    def representation_loss(self, windows, task_ids):
        loss, logs = super().representation_loss(windows, task_ids)
        type(self).calls += 1
        if type(self).calls >= 3:
            logs["regression_loss"] = loss.detach() * float("nan")
            loss = loss * float("nan")
        return loss, logs


def test_a_nan_loss_stops_training(random_collected: Path, tmp_path: Path) -> None:
    kwargs = {**TINY_DORA, "policy_kwargs": dict(net_arch=[16], context_encoder_class=NaNAfterThreeSteps)}
    # Found at the first dump after it (dumps at steps 2 and 4), naming the interval and the values.
    NaNAfterThreeSteps.calls = 0
    with pytest.raises(FloatingPointError, match=r"encoder steps 3-4: the loss became non-finite \(loss, regression"):
        DORA(dataset=random_collected, **kwargs).learn(5, log_interval=2)
    # A checkpoint due after step 3 is not written from it: the last good one stays.
    NaNAfterThreeSteps.calls = 0
    model = DORA(dataset=random_collected, checkpoint_every_steps=1, **kwargs)
    with pytest.raises(FloatingPointError, match=r"encoder step 3: the loss became non-finite"):
        model.learn(5, log_interval=2, checkpoint_path=tmp_path / "ckpt.zip")
    assert DORA.load(tmp_path / "ckpt.zip").encoder_steps_done == 2


def test_missing_dataset_is_a_clear_error(trained_dora: DORA, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="needs a dataset"):
        DORA()
    trained_dora.save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match="No dataset: pass dataset="):
        DORA.load(tmp_path / "m.zip").learn(1)


def test_authors_variants_train(random_collected: Path) -> None:
    learner_kwargs = {**TINY_DORA["learner_kwargs"], "authors_cql_logsumexp": True}
    variants = dict(critic_task_mean_noise=0.005, authors_growing_buffer=True, learner_kwargs=learner_kwargs)
    kwargs = {**TINY_DORA, "encoder_steps": 20}
    del kwargs["learner_kwargs"]
    kwargs["policy_kwargs"] = dict(
        net_arch=[16], context_encoder_kwargs=dict(authors_distortion=True, authors_debias=True)
    )
    model = DORA(dataset=random_collected, **variants, **kwargs).learn(10)
    assert model.policy.context_encoder.authors_distortion and model.num_timesteps == 10
    assert model._learner.authors_cql_logsumexp
    assert "task_mean_z" in model._labels
    reference = DORA(dataset=random_collected, **{**TINY_DORA, "encoder_steps": 20}).learn(10)
    assert not np.allclose(model.predict(np.zeros(9))[0], reference.predict(np.zeros(9))[0])


def test_the_encoders_hyperparameters_are_doras_and_their_former_place_is_translated(random_collected: Path) -> None:
    kwargs = dict(encoder_steps=0, seed=0, device="cpu")
    former_kwargs = dict(net_arch=[16], context_encoder_kwargs=dict(beta=0.3, alpha=0.2, detach_prefix=True))
    with pytest.warns(DeprecationWarning, match=r"A DoraEncoder's beta, alpha in context_encoder_kwargs is deprecated"):
        former = DORA(dataset=random_collected, policy_kwargs=former_kwargs, **kwargs)
    assert (former.beta, former.distortion_alpha) == (0.3, 0.2)
    assert former.policy_kwargs == {"net_arch": [16], "context_encoder_kwargs": {"detach_prefix": True}}
    encoder = former.policy.context_encoder
    assert (encoder.beta, encoder.alpha, encoder.detach_prefix) == (0.3, 0.2, True)
    # A value in both places: the same is no clash, another is refused (a value left at DORA's default is not
    # given, so the encoder's wins, as it always did).
    DORA(dataset=random_collected, beta=0.3, policy_kwargs=dict(context_encoder_kwargs=dict(beta=0.3)), **kwargs)
    with pytest.raises(
        ValueError,
        match=r"DORA got beta=0.5 and context_encoder_kwargs beta=0.3: the encoder's .* "
        r"remove beta from context_encoder_kwargs",
    ):
        DORA(dataset=random_collected, beta=0.5, policy_kwargs=dict(context_encoder_kwargs=dict(beta=0.3)), **kwargs)
    # Another encoder's keyword of one of these names is that encoder's own: it stays.
    focal = {"policy_kwargs": {"context_encoder_class": "FocalEncoder", "context_encoder_kwargs": {"alpha": 2}}}
    assert upgrade_encoder_arguments(focal) == focal


def test_a_run_folders_former_settings_are_upgraded_in_one_call() -> None:
    # As a run.json of before held them: CQL's at the top, and (a user's config) the encoder's in its kwargs.
    before = {"batch_size": 64, "cql_n_actions": 4, "policy_kwargs": {"context_encoder_kwargs": {"latent_std": 0.4}}}
    with pytest.warns(DeprecationWarning):
        today = upgrade_dora_arguments(before)
    assert today == {"batch_size": 64, "learner_kwargs": {"cql_n_actions": 4}, "latent_std": 0.4, "policy_kwargs": {}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert upgrade_dora_arguments(today) == today  # today's form: as it is, silently
    with pytest.raises(ValueError, match=r"DORA got latent_std=0.5 and context_encoder_kwargs latent_std=0.4"):
        upgrade_dora_arguments({**before, "latent_std": 0.5})


def test_a_model_saved_with_the_encoders_beta_in_its_kwargs_loads_and_trains_on_the_same(
    random_collected: Path, tmp_path: Path
) -> None:
    # The code before let context_encoder_kwargs hold beta, over DORA's own (here its default, 1.0).
    kwargs = dict(encoder_steps=6, encoder_batch_size=32, beta=0.3, policy_kwargs=dict(net_arch=[16]), seed=0)
    model = DORA(dataset=random_collected, device="cpu", **kwargs)
    model.save(tmp_path / "today.zip")  # before its encoder stage: the debias weight acts on the steps after the load

    def before(data: dict) -> None:
        data["beta"] = 1.0
        data["policy_kwargs"]["context_encoder_kwargs"] = {"beta": 0.3}

    with zipfile.ZipFile(tmp_path / "today.zip") as old, zipfile.ZipFile(tmp_path / "before.zip", "w") as new:
        for item in old.infolist():
            content = old.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                before(data)
                content = json.dumps(data).encode()
            new.writestr(item, content)
    today, former = (DORA.load(tmp_path / f"{name}.zip", dataset=random_collected) for name in ("today", "before"))
    assert former.beta == 0.3 and former.policy.context_encoder.beta == 0.3
    assert former.policy_kwargs == today.policy_kwargs == {"net_arch": [16]}
    for loaded in (today, former):
        loaded.train_encoder(6)
    a, b = today.policy.state_dict(), former.policy.state_dict()
    assert all(th.equal(a[k], b[k]) for k in a)


ENCODERS = {
    "EscpEncoder": dict(latent_dim=2),
    "FocalEncoder": dict(latent_dim=6, context_encoder_kwargs=dict(net_arch=[16])),
    "CorroEncoder": dict(latent_dim=6, context_encoder_kwargs=dict(net_arch=[16], cvae_epochs=1)),
}


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_baseline_encoders_train_save_load_and_predict(name: str, random_collected: Path, tmp_path: Path) -> None:
    spec = dict(ENCODERS[name])
    latent_dim = spec.pop("latent_dim")
    kwargs = {**TINY_DORA, "encoder_steps": 30, "latent_dim": latent_dim}
    kwargs["policy_kwargs"] = dict(net_arch=[16], context_encoder_class=name, **spec)
    model = DORA(dataset=random_collected, **kwargs).learn(10)
    encoder = model.policy.context_encoder
    assert type(encoder).__name__ == name and not any(p.requires_grad for p in encoder.parameters())
    model.save(tmp_path / "m.zip")
    loaded = DORA.load(tmp_path / "m.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(20, 9))
    state_a = state_b = None
    for step in range(5):
        start = np.full(20, step == 0)
        a, state_a = model.predict(obs + step, state_a, start)
        b, state_b = loaded.predict(obs + step, state_b, start)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_encoder_gradient_clipping(random_collected: Path) -> None:
    moved = {}
    for clip in (None, 1e-12):
        model = DORA(dataset=random_collected, **{**TINY_DORA, "encoder_steps": 0}, encoder_max_grad_norm=clip)
        before = [p.detach().clone() for p in model.policy.context_encoder.parameters()]
        model.train_encoder(1)
        after = list(model.policy.context_encoder.parameters())
        moved[clip] = max(float((a - b).abs().max()) for a, b in zip(after, before, strict=True))
    # Adam's first step moves each weight by about lr whatever the gradient's scale, unless the clipped
    # gradient is far below Adam's epsilon (1e-8).
    assert moved[None] == pytest.approx(TINY_DORA["encoder_lr"], rel=0.01) and moved[1e-12] < moved[None] / 100


def test_actor_log_std_lower_bound(random_collected: Path) -> None:
    model = DORA(dataset=random_collected, **{**TINY_DORA, "policy_kwargs": dict(net_arch=[8], log_std_min=-5.0)})
    actor = model.policy.actor
    with th.no_grad():
        actor.log_std.bias.fill_(-100.0)
        actor.log_std.weight.zero_()
        _, std = actor.distribution(th.zeros(3, 11))
    th.testing.assert_close(std, th.full((3, 1), float(np.exp(-5.0))))


def test_authors_growing_buffer_grows_by_one_transition_per_step(
    random_collected: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = DORA(dataset=random_collected, **{**TINY_DORA, "encoder_steps": 0}, authors_growing_buffer=True)
    sizes = []
    sample = model.dataset.sample_windows

    def recording(batch_size, rng, buffer_size=None):
        sizes.append(buffer_size)
        return sample(batch_size, rng, buffer_size=buffer_size)

    monkeypatch.setattr(model.dataset, "sample_windows", recording)
    model.train_encoder(3)
    assert sizes == [20_001, 20_002, 20_003]


@pytest.mark.smoke
@pytest.mark.parametrize("name", ["DoraEncoder", *sorted(ENCODERS), "NoContextEncoder"])
def test_bfloat16_training_is_finite_and_saves_a_float32_model(
    name: str, random_collected: Path, tmp_path: Path
) -> None:
    spec = dict(ENCODERS.get(name, {}))
    latent_dim = spec.pop("latent_dim", 0 if name == "NoContextEncoder" else 2)
    kwargs = {**TINY_DORA, "encoder_steps": 20, "latent_dim": latent_dim, "precision": "bfloat16"}
    kwargs["policy_kwargs"] = dict(net_arch=[16], context_encoder_class=name, **spec)
    model = DORA(dataset=random_collected, **kwargs)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(20, log_interval=10)
    with open(tmp_path / "progress.csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get("train/critic_loss")]
    assert rows and all(np.isfinite(float(r["train/critic_loss"])) for r in rows)
    model.save(tmp_path / "m.zip")
    loaded = DORA.load(tmp_path / "m.zip", device="cpu")
    assert loaded.precision == "bfloat16" and {p.dtype for p in loaded.policy.parameters()} == {th.float32}
    action, _ = loaded.predict(np.zeros(9))
    assert action.dtype == np.float32 and np.isfinite(action).all()


def test_bfloat16_changes_the_matmuls_only(random_collected: Path) -> None:
    # The same seed in both precisions: close (bfloat16 keeps 8 bits of mantissa), not equal (it is not a no-op).
    models = {p: DORA(dataset=random_collected, **{**TINY_DORA, "encoder_steps": 5}, precision=p) for p in PRECISIONS}
    windows = th.as_tensor(models["float32"].dataset.windows(np.arange(64)))
    z = {}
    for precision, model in models.items():
        with model._autocast():
            z[precision] = model.policy.context_encoder(windows)
    assert z["bfloat16"].dtype == th.float32
    assert not th.equal(z["bfloat16"], z["float32"])
    th.testing.assert_close(z["bfloat16"], z["float32"], atol=0.05, rtol=0.05)
    with pytest.raises(ValueError, match="Unknown precision 'float16'"):
        DORA(dataset=random_collected, precision="float16")


def test_bfloat16_on_a_cpu_without_a_bfloat16_matmul_is_warned_of(
    random_collected: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        monkeypatch.setattr(th.cpu, probe, lambda: False)
    tiny = TINY_DORA  # today's form: a DeprecationWarning would be caught below as well
    with pytest.warns(UserWarning, match="emulated.*use precision='float32'"):
        DORA(dataset=random_collected, **tiny, precision="bfloat16")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DORA(dataset=random_collected, **tiny, precision="float32")  # float32: nothing to warn of
        monkeypatch.setattr(th.cpu, "_is_avx512_bf16_supported", lambda: True)  # AVX-512 BF16 without AMX
        DORA(dataset=random_collected, **tiny, precision="bfloat16")
        monkeypatch.delattr(th.cpu, "_is_avx512_bf16_supported")  # a torch that cannot tell: no warning
        monkeypatch.setattr(th.cpu, "_is_amx_tile_supported", lambda: False)
        DORA(dataset=random_collected, **tiny, precision="bfloat16")


class _DataDependentOps(TorchDispatchMode):
    """Records the operations whose output size or value must be read back from the device (on a GPU: a wait)."""

    NAMES = {"nonzero", "bincount", "_local_scalar_dense", "masked_select", "unique_dim", "_unique2", "item"}

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func._schema.name.split("::")[-1]
        if name in self.NAMES:
            self.seen.append(name)
        return func(*args, **(kwargs or {}))


#: The encoders whose steps have no data-dependent operation (CORRO's choice of queries has one), as
#: ``(latent_dim, policy_kwargs)``.
SYNC_FREE_ENCODERS = {
    "dora": (2, {}),
    "dora-authors": (2, dict(context_encoder_kwargs=dict(authors_distortion=True, authors_debias=True))),
    "escp": (2, dict(context_encoder_class="EscpEncoder")),
    "focal": (6, dict(context_encoder_class="FocalEncoder", context_encoder_kwargs=dict(net_arch=[16]))),
}


def _sync_free_dora(dataset: Path, encoder: str, **kwargs) -> DORA:
    latent_dim, policy_kwargs = SYNC_FREE_ENCODERS[encoder]
    base = tiny_dora(kwargs.pop("learner"), {}) if "learner" in kwargs else TINY_DORA
    kwargs = {**base, "latent_dim": latent_dim, **kwargs}
    return DORA(dataset=dataset, **{**kwargs, "policy_kwargs": {**kwargs["policy_kwargs"], **policy_kwargs}})


@pytest.mark.parametrize("encoder", sorted(SYNC_FREE_ENCODERS))
@pytest.mark.parametrize("precision", PRECISIONS)
def test_encoder_and_cql_steps_never_read_back_from_the_device(
    random_collected: Path, precision: str, encoder: str
) -> None:
    model = _sync_free_dora(random_collected, encoder, encoder_steps=2, precision=precision)
    model.learn(2)  # both stages once, the task means seeded, the data labelled
    encoder = model.policy.context_encoder
    encoder.train(True)
    encoder.requires_grad_(True)
    windows, task_ids = model.dataset.sample_windows(model.encoder_batch_size, model._rng)
    spy = _DataDependentOps()
    with spy:
        with model._autocast():
            loss, _ = encoder.representation_loss(upload(windows, model.device), upload(task_ids, model.device))
        loss.backward()
        model.encoder_optimizer.step()
        model._offline_step(model._labels)
    assert spy.seen == []
    # the reference the spy must catch: the moving averages' old form
    with spy:
        th.nonzero(th.ones(3) > 0)
    assert spy.seen == ["nonzero"]


@pytest.mark.parametrize(
    ("encoder", "learner"), [*((name, "cql") for name in sorted(SYNC_FREE_ENCODERS)), ("dora", "edac")]
)
def test_the_training_steps_keep_every_tensor_on_the_models_device(
    random_collected: Path, encoder: str, learner: str
) -> None:
    # CI has no GPU. The meta device stands in for one: like a GPU's, its tensors refuse to meet a CPU tensor
    # (other than a 0-d scalar) in one operation, so a tensor made on the CPU by mistake fails here as on CUDA.
    # It holds no data, so only the steps without data-dependent operations can run on it: the encoders'
    # losses but CORRO's, CQL and EDAC (not COMBO's rollouts).
    model = _sync_free_dora(random_collected, encoder, device="meta", encoder_steps=0, learner=learner)
    assert {p.device.type for p in model.policy.parameters()} == {"meta"}
    encoder = model.policy.context_encoder
    encoder.train(True)
    encoder.setup_tasks(model.dataset.n_tasks)
    windows, task_ids = model.dataset.sample_windows(model.encoder_batch_size, model._rng)
    with model._autocast():
        loss, logs = encoder.representation_loss(upload(windows, model.device), upload(task_ids, model.device))
    loss.backward()
    model.encoder_optimizer.step()
    assert {t.device.type for t in [loss, *logs.values(), *encoder.buffers()]} == {"meta"}
    encoder.train(False)
    encoder.requires_grad_(False)
    model.encoder_trained = True
    logs = model._offline_step(model._label_transitions())
    assert {"critic_loss", "actor_loss"} <= set(logs) and {t.device.type for t in logs.values()} == {"meta"}
    with pytest.raises(ValueError, match="needs torch\\.autocast, which has no 'meta' devices"):
        DORA(dataset=random_collected, **{**TINY_DORA, "device": "meta"}, precision="bfloat16")


def test_upload_keeps_values_and_dtype_on_a_cpu() -> None:
    array = np.arange(6, dtype=np.int64).reshape(2, 3)
    tensor = upload(array, th.device("cpu"))
    assert tensor.dtype == th.int64 and tensor.tolist() == [[0, 1, 2], [3, 4, 5]]
    assert upload(array, th.device("cpu"), dtype=th.float32).dtype == th.float32


def test_compiled_critics_train_as_the_eager_ones(random_collected: Path) -> None:
    kwargs = {**TINY_DORA, "encoder_steps": 5, "policy_kwargs": dict(net_arch=[8])}
    runs = []
    for torch_compile in (False, True):
        model = DORA(dataset=random_collected, torch_compile=torch_compile, **kwargs)
        model.train_encoder(5)
        labels = model._label_transitions()
        runs.append([model._offline_step(labels) for _ in range(3)])
    for eager, compiled in zip(*runs, strict=True):
        for key in ("critic_loss", "actor_loss", "cql_penalty"):
            assert float(compiled[key]) == pytest.approx(float(eager[key]), rel=1e-4, abs=1e-5), key
