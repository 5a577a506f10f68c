"""Prompt-DT: its data split, the transformer overfitting two tasks, online prediction, save and load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th
from conftest import ACT_SPACE, OBS_SPACE, synthetic_task

from sb3_dora import PromptDT
from sb3_dora.data import MultiTaskDataset
from sb3_dora.data.storage import TaskDataset, build_meta
from sb3_dora.promptdt.promptdt import _Episodes

SMALL = dict(
    context_len=6,
    prompt_len=3,
    batch_size_per_task=16,
    learning_rate=3e-3,
    warmup_steps=10,
    device="cpu",
    seed=0,
    policy_kwargs=dict(hidden=32, n_layers=2, inner=64, dropout=0.0, reward_net_arch=[32]),
)


def two_tasks(episodes: int = 8, length: int = 10) -> MultiTaskDataset:
    """Two tasks whose behaviour differs in sign: a = +-0.8 sin(3 s_0); reward s_0; episode e's states grow with e
    (so that the best-return episodes are the last ones)."""
    rng = np.random.default_rng(0)
    tasks = []
    for index, sign in ((0, 1.0), (9, -1.0)):
        n = episodes * length
        obs = rng.normal(size=(n, 2)) + np.repeat(np.arange(episodes), length)[:, None] * 0.1
        actions = (sign * 0.8 * np.sin(3 * obs[:, :1])).astype(np.float32)
        truncated = np.zeros(n, dtype=bool)
        truncated[length - 1 :: length] = True
        next_obs = np.roll(obs, -1, axis=0)
        arrays = {
            "observations": obs,
            "actions": actions,
            "rewards": obs[:, 0].astype(np.float32),
            "next_observations": next_obs,
            "terminated": np.zeros(n, dtype=bool),
            "truncated": truncated,
        }
        task = {
            "index": index,
            "split": "train",
            "log_scale": float(sign),
            "multiplier": 1.5**sign,
            "parameter": "gravity",
        }
        meta = build_meta(
            arrays, "DoraPendulumGravity-v0", {}, task, OBS_SPACE, ACT_SPACE, {"algorithm": "synthetic", "seed": 0}
        )
        tasks.append(TaskDataset(arrays=arrays, meta=meta))
    return MultiTaskDataset(tasks, history_len=3)


def test_the_best_episodes_are_prompts_and_left_out_of_training() -> None:
    data = two_tasks()
    episodes = _Episodes(data, n_prompt=5)
    returns = np.add.reduceat(data.rewards.astype(np.float64), episodes.start)
    for k in range(2):
        mine = np.flatnonzero(episodes.task == k)
        assert len(episodes.prompt[k]) == 5 and len(episodes.train[k]) == 3
        assert set(episodes.prompt[k]) | set(episodes.train[k]) == set(mine)
        assert returns[episodes.prompt[k]].min() >= returns[episodes.train[k]].max()
    # Returns-to-go: the rest of the episode's rewards; the last step's is its own reward.
    first = slice(0, 10)
    assert np.allclose(episodes.returns_to_go[first], np.cumsum(data.rewards[first][::-1])[::-1], atol=1e-5)
    assert episodes.timestep[:12].tolist() == [*range(10), 0, 1]
    with pytest.raises(ValueError, match=r"Task 0 has 8 finished episode\(s\) of 8: Prompt-DT takes its 8 best"):
        _Episodes(data, n_prompt=8)


def test_a_tasks_unfinished_last_episode_is_never_a_prompt() -> None:
    # Reward 1 a step: returns are lengths. The last episode (9 steps) is cut off by the end of the data: its
    # return is the largest, and not an episode's. The prompts are the two best finished ones (4 and 3 steps).
    data = MultiTaskDataset([synthetic_task(0, [2, 3, 4, 9], [True, True, True, False])], history_len=3)
    episodes = _Episodes(data, n_prompt=2)
    assert episodes.length[episodes.prompt[0]].tolist() == [4, 3]
    assert sorted(episodes.length[episodes.train[0]].tolist()) == [2, 9]  # it still trains
    assert episodes.best_return == 4.0
    with pytest.raises(ValueError, match=r"Task 0 has 3 finished episode\(s\) of 4: .* its 4 best finished"):
        _Episodes(data, n_prompt=4)


def test_prompt_dt_overfits_two_tasks_and_predicts_the_same_after_load(tmp_path: Path) -> None:
    data = two_tasks()
    model = PromptDT(dataset=data, **SMALL)
    th.manual_seed(0)
    prompt, sequence, target = model._batch()
    with th.no_grad():
        before = float(((model.policy.actions(prompt, sequence) - target) ** 2)[sequence["mask"]].mean())
    model.learn(400)
    model._rng = np.random.default_rng(123)  # fresh sequences of the training data
    prompt, sequence, target = model._batch()
    with th.no_grad():
        after = float(((model.policy.actions(prompt, sequence) - target) ** 2)[sequence["mask"]].mean())
    assert after < 0.02 and after < before / 10  # the data's actions have variance about 0.3
    # Online: an episode of task 9's states, acting step by step; the loaded model acts the same.
    model.save(tmp_path / "pdt.zip")
    loaded = PromptDT.load(tmp_path / "pdt.zip")
    observations = data.observations[data.task_ids == 1][:12]
    states = [None, None]
    for t, obs in enumerate(observations):
        start = np.array([t == 0])
        a0, states[0] = model.predict(obs[None], states[0], start)
        a1, states[1] = loaded.predict(obs[None], states[1], start)
        assert np.array_equal(a0, a1) and np.array_equal(states[0][2], states[1][2])
    # The state holds the last steps; each return-to-go is the one before minus the reward model's estimate.
    obs_hist, act_hist, rtg, steps, held = states[0]
    assert held[0] == model.policy.history_len and steps[0].tolist() == list(range(12 - len(steps[0]), 12))
    with th.no_grad():
        estimate = model.policy.reward(*(th.as_tensor(x) for x in (obs_hist[:, -2], act_hist[:, -2], obs_hist[:, -1])))
    assert rtg[0, -1] == pytest.approx(rtg[0, -2] - float(estimate[0]), abs=1e-5)
    best = float(np.add.reduceat(data.rewards, _Episodes(data, 5).start).max())
    assert float(loaded.policy.target_return) == pytest.approx(best, rel=1e-5)


def test_a_bad_state_is_named() -> None:
    model = PromptDT(dataset=two_tasks(), **SMALL)
    with pytest.raises(ValueError, match="state must be the one returned by the previous predict"):
        model.predict(np.zeros((1, 2), dtype=np.float32), state=model.policy.initial_state(3))


def test_a_non_finite_observation_is_refused_before_it_enters_the_history() -> None:
    model = PromptDT(dataset=two_tasks(), **SMALL)
    first, second = np.zeros((1, 2), dtype=np.float32), np.ones((1, 2), dtype=np.float32)
    _, state = model.predict(first, episode_start=[True])
    expected, _ = model.predict(second, state)
    _, state = model.predict(first, episode_start=[True])
    with pytest.raises(ValueError, match=r"not finite \(env 0 entry 1 = nan\)"):
        model.predict(np.array([[0.0, np.nan]], dtype=np.float32), state)
    again, _ = model.predict(second, state)  # the caller goes on with the state it had
    np.testing.assert_array_equal(again, expected)


def test_a_saved_prompt_dt_trains_on_exactly_as_the_uninterrupted_one(tmp_path: Path) -> None:
    data = two_tasks()
    kwargs = {**SMALL, "policy_kwargs": {**SMALL["policy_kwargs"], "dropout": 0.1}}  # the torch RNG in play
    straight = PromptDT(dataset=data, **kwargs).learn(20)
    first = PromptDT(dataset=data, **kwargs).learn(10)
    first.save(tmp_path / "half.zip")
    resumed = PromptDT.load(tmp_path / "half.zip", dataset=data).learn(10, reset_num_timesteps=False)
    assert resumed.num_timesteps == 20
    a, b = straight.policy.state_dict(), resumed.policy.state_dict()
    assert all(th.equal(a[k], b[k]) for k in a)
    assert resumed.optimizer.param_groups[0]["lr"] == straight.optimizer.param_groups[0]["lr"]


@pytest.mark.smoke
def test_prompt_dt_trains_in_bfloat16_and_saves_float32(tmp_path: Path) -> None:
    model = PromptDT(dataset=two_tasks(), **{**SMALL, "precision": "bfloat16"})
    logs = []
    model._accumulate = lambda step_logs: logs.append(step_logs)
    model.learn(5)
    assert len(logs) == 5 and all(np.isfinite(float(v)) for step in logs for v in step.values())
    del model._accumulate  # the test's own function: a saved lambda would be refused by the loader
    model.save(tmp_path / "m.zip")
    loaded = PromptDT.load(tmp_path / "m.zip")
    assert {p.dtype for p in loaded.policy.parameters()} == {th.float32}
    assert np.isfinite(loaded.predict(np.zeros(2, dtype=np.float32))[0]).all()


def test_prompt_dt_checks_its_precision_as_dora_does(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="Unknown precision 'float16'"):
        PromptDT(dataset=two_tasks(), **{**SMALL, "precision": "float16"})
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        monkeypatch.setattr(th.cpu, probe, lambda: False)
    with pytest.warns(UserWarning, match="use precision='float32'"):
        PromptDT(dataset=two_tasks(), **{**SMALL, "precision": "bfloat16"})


@pytest.mark.smoke
def test_a_prompt_dt_step_keeps_every_tensor_on_the_models_device() -> None:
    # The meta device stands in for a GPU, as in test_dora.py: a tensor made on the CPU by mistake fails here.
    model = PromptDT(dataset=two_tasks(), **{**SMALL, "device": "meta"})
    assert {p.device.type for p in model.policy.parameters()} == {"meta"}
    logs = model._train_step()
    assert set(logs) == {"action_loss", "reward_loss"} and {t.device.type for t in logs.values()} == {"meta"}


@pytest.mark.smoke
def test_sb3_evaluate_policy_drives_prompt_dt(random_collected: Path) -> None:
    import gymnasium as gym
    from stable_baselines3.common.evaluation import evaluate_policy

    model = PromptDT(dataset=random_collected, **SMALL).learn(3)
    env = gym.make("DoraPendulumGravity-v0", split="nonstationary")
    returns, lengths = evaluate_policy(model, env, n_eval_episodes=2, return_episode_rewards=True)
    assert len(returns) == 2 and all(np.isfinite(returns)) and all(n >= 1 for n in lengths)


def test_loading_another_algorithms_zip_names_the_right_loader(trained_dora, collected: Path, tmp_path: Path) -> None:
    from sb3_dora import DORA

    trained_dora.save(tmp_path / "dora.zip")
    PromptDT(dataset=two_tasks(), **SMALL).save(tmp_path / "promptdt.zip")
    with pytest.raises(ValueError, match=r"dora.zip holds a model of another algorithm .* load it with sb3_dora.DORA"):
        PromptDT.load(tmp_path / "dora.zip")
    with pytest.raises(ValueError, match=r"PromptDTPolicy\), not a DORA: load it with sb3_dora.PromptDT.load"):
        DORA.load(tmp_path / "promptdt")  # SB3's convention: the .zip may be left out
    sac = collected / "task_00" / "sac_model.zip"
    with pytest.raises(ValueError, match=r"sac.policies.SACPolicy\), not a DORA: load it with stable_baselines3.SAC"):
        DORA.load(sac)
    assert isinstance(DORA.load(tmp_path / "dora.zip"), DORA)  # its own loads as before
