"""Behaviour of the nonstationary_envs package: registration, task sets, task switching, physics, errors."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from nonstationary_envs.dynamics import BodyMass, make_parameter
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import nonstationary_envs
from nonstationary_envs import NonStationaryDynamics, task_set

ENV_IDS = [
    "DoraCheetahGravity-v0",
    "DoraCheetahDof-v0",
    "DoraCheetahTorso-v0",
    "DoraHopperGravity-v0",
    "DoraWalkerGravity-v0",
    "DoraPendulumGravity-v0",
    "DoraPendulumActuator-v0",
]
BASE_IDS = {
    "DoraCheetahGravity-v0": "HalfCheetah-v5",
    "DoraCheetahDof-v0": "HalfCheetah-v5",
    "DoraCheetahTorso-v0": "HalfCheetah-v5",
    "DoraHopperGravity-v0": "Hopper-v5",
    "DoraWalkerGravity-v0": "Walker2d-v5",
    "DoraPendulumGravity-v0": "InvertedDoublePendulum-v5",
    "DoraPendulumActuator-v0": "InvertedDoublePendulum-v5",
}


def _wrapper(env: gym.Env) -> NonStationaryDynamics:
    while not isinstance(env, NonStationaryDynamics):
        env = env.env
    return env


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_registered_and_checked(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 1000
    assert env.observation_space == gym.make(BASE_IDS[env_id]).observation_space
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gym_check_env(env.unwrapped, skip_render_check=True)
        gym_check_env(env, skip_render_check=True)
        sb3_check_env(env)


def test_make_with_module_prefix_needs_no_import() -> None:
    code = (
        "import gymnasium, sys\n"
        "env = gymnasium.make('nonstationary_envs:DoraCheetahGravity-v0', split='ood', task=2)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(info['task']['index'], info['task']['split'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["2", "ood"]


def test_task_sets_ranges_and_stability() -> None:
    sets = {split: task_set("DoraCheetahGravity-v0", split) for split in nonstationary_envs.SPLITS}
    for tasks in sets.values():
        assert len(tasks) == 10
        assert [t["index"] for t in tasks] == list(range(10))
        for t in tasks:
            assert t["multiplier"] == pytest.approx(1.5 ** t["log_scale"])
            assert dict(t)["log_scale"] == t.log_scale
    train_u = np.array([t["log_scale"] for t in sets["train"]])
    iid_u = np.array([t["log_scale"] for t in sets["iid"]])
    ood_u = np.abs([t["log_scale"] for t in sets["ood"]])
    ns_u = np.array([t["log_scale"] for t in sets["nonstationary"]])
    assert np.all(np.abs(train_u) <= 1.5) and np.all(np.abs(iid_u) <= 1.5)
    assert np.all((ood_u >= 1.5) & (ood_u <= 1.8))
    assert np.all(np.abs(ns_u) <= 1.8)
    assert not set(train_u) & set(iid_u), "train and test tasks must differ"
    # Same across families and calls, and pinned so that a change of seed cannot pass unnoticed.
    assert task_set("DoraHopperGravity-v0", "train") == sets["train"]
    pinned = {"train": [1.0814, -1.1259, 0.6041], "iid": [1.1564, 0.3291], "ood": [-1.5331, -1.6582, 1.5902]}
    for split, values in pinned.items():
        assert [round(t.log_scale, 4) for t in sets[split][: len(values)]] == values


def test_fixed_task_and_info() -> None:
    env = gym.make("DoraCheetahDof-v0", split="train", task=4)
    expected = task_set("DoraCheetahDof-v0", "train")[4]
    _, info = env.reset(seed=3)
    for _ in range(3):
        assert info["task"]["index"] == 4
        assert info["task"]["log_scale"] == expected.log_scale
        assert info["task"]["multiplier"] == expected.multiplier
        assert info["task"]["parameter"] == "dof_damping"
        assert info["task_changed"] is False
        info["task"]["index"] = 99  # a fresh copy: mutating it changes nothing
        *_, info = env.step(env.action_space.sample())
    _, info = env.reset(options={"task": 7})
    assert info["task"]["index"] == 7
    _, info = env.reset(options={"log_scale": 1.7})
    assert info["task"]["split"] == "custom" and info["task"]["multiplier"] == pytest.approx(1.5**1.7)


def _rollout(env_id: str, seed: int, steps: int, **kwargs) -> tuple[np.ndarray, list[int]]:
    env = gym.make(env_id, **kwargs)
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    observations, tasks = [obs], [info["task"]["index"]]
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, info = env.reset()
        observations.append(obs)
        tasks.append(info["task"]["index"])
    for _ in range(5):  # draws at reset
        _, info = env.reset()
        tasks.append(info["task"]["index"])
    return np.array(observations), tasks


def test_same_seed_same_tasks_and_observations() -> None:
    obs_a, tasks_a = _rollout("DoraHopperGravity-v0", 11, 120, split="nonstationary", change_every=10)
    obs_b, tasks_b = _rollout("DoraHopperGravity-v0", 11, 120, split="nonstationary", change_every=10)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert tasks_a == tasks_b
    _, tasks_c = _rollout("DoraHopperGravity-v0", 12, 120, split="nonstationary", change_every=10)
    assert tasks_c != tasks_a


@pytest.mark.parametrize("change_every", [10, 50])
def test_nonstationary_changes_every_k_steps(change_every: int) -> None:
    env = gym.make("DoraCheetahGravity-v0", split="nonstationary", change_every=change_every)
    _, info = env.reset(seed=0)
    previous = info["task"]["index"]
    changes = []
    for step in range(300):
        _, _, _, _, info = env.step(env.action_space.sample())
        if info["task_changed"]:
            changes.append(step)
            assert info["task"]["index"] != previous
        else:
            assert info["task"]["index"] == previous
        previous = info["task"]["index"]
    assert changes == list(range(change_every, 300, change_every))


def test_nonstationary_default_change_every_is_50() -> None:
    assert _wrapper(gym.make("DoraPendulumGravity-v0", split="nonstationary")).change_every == 50
    assert _wrapper(gym.make("DoraPendulumGravity-v0", split="iid")).change_every is None


@pytest.mark.parametrize("env_id", ["DoraCheetahGravity-v0", "DoraCheetahDof-v0", "DoraCheetahTorso-v0"])
def test_no_compounding_after_1000_switches(env_id: str) -> None:
    env = gym.make(env_id, split="nonstationary", change_every=1)
    wrapper = _wrapper(env)
    default = wrapper.parameter.default.copy()
    model = env.unwrapped.model
    env.reset(seed=0)
    for _ in range(1000):
        env.step(env.action_space.sample())
    np.testing.assert_allclose(wrapper.parameter.value, default * wrapper.task.multiplier, rtol=1e-12)
    bare = gym.make(BASE_IDS[env_id]).unwrapped.model
    if env_id == "DoraCheetahTorso-v0":
        np.testing.assert_array_equal(model.body_mass[2:], bare.body_mass[2:])
        assert model.body_mass[1] == pytest.approx(bare.body_mass[1] * wrapper.task.multiplier)
    else:
        np.testing.assert_array_equal(model.body_mass, bare.body_mass)


def _steps_until_fall(log_scale: float) -> int:
    env = gym.make("DoraPendulumGravity-v0")
    env.reset(seed=5, options={"log_scale": log_scale})
    for step in range(1000):
        _, _, terminated, _, _ = env.step(np.zeros(1, dtype=np.float32))
        if terminated:
            return step
    return 1000


def test_stronger_gravity_makes_the_pendulum_fall_sooner() -> None:
    weak, default, strong = _steps_until_fall(-1.8), _steps_until_fall(0.0), _steps_until_fall(1.8)
    assert weak > default > strong


def _cart_moved(log_scale: float) -> float:
    """How far a push of +1 moves Pendulum-actuator's cart in one step from the same state."""
    env = gym.make("DoraPendulumActuator-v0")
    obs, info = env.reset(seed=0, options={"log_scale": log_scale})
    assert info["task"]["parameter"] == "actuator_gear:reversed_below_1"
    return float(env.step(np.ones(1, dtype=np.float32))[0][0] - obs[0])  # obs[0] is the cart's position


def test_actuator_gain_scales_and_reverses_below_one() -> None:
    env = gym.make("DoraPendulumActuator-v0", split="train")
    default = gym.make("InvertedDoublePendulum-v5").unwrapped.model.actuator_gear[0, 0]
    for task in task_set("DoraPendulumActuator-v0", "train"):
        env.reset(seed=0, options={"task": task.index})
        sign = -1.0 if task.log_scale < 0 else 1.0  # reverse_below=1: the tasks with u < 0 (m < 1)
        assert env.unwrapped.model.actuator_gear[0, 0] == pytest.approx(sign * default * 1.5**task.log_scale)
    # The same push moves the cart the other way in a reversed task, and less where the gain is smaller.
    forward, backward, weaker = _cart_moved(1.0), _cart_moved(-1.0), _cart_moved(0.5)
    assert forward > weaker > 0 > backward
    assert make_parameter("actuator_gear", env.unwrapped.model).name == "actuator_gear"
    with pytest.raises(ValueError, match="reverse_below must be a positive number or None"):
        make_parameter("actuator_gear", env.unwrapped.model, reverse_below=-1)


def test_torso_subtree_mass_follows_the_new_mass() -> None:
    env = gym.make("DoraCheetahTorso-v0")
    model = env.unwrapped.model
    for log_scale in (-1.5, 1.2):
        env.reset(seed=0, options={"log_scale": log_scale})
        # The torso is the root of the cheetah: its subtree holds every body, recomputed by mj_setConst.
        assert model.body_subtreemass[1] == pytest.approx(model.body_mass[1:].sum())
        assert model.body_mass[1] == pytest.approx(_wrapper(env).parameter.default[0] * 1.5**log_scale)


def test_body_mass_change_leaves_the_state_untouched() -> None:
    env = gym.make("HalfCheetah-v5").unwrapped
    env.reset(seed=0)
    for _ in range(20):
        env.step(env.action_space.sample())
    qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
    BodyMass(env.model, "torso").apply(2.0)
    np.testing.assert_array_equal(env.data.qpos, qpos)
    np.testing.assert_array_equal(env.data.qvel, qvel)


def test_register_a_new_family_in_a_few_lines() -> None:
    nonstationary_envs.register_family("TestHopperTorso-v0", "Hopper-v5", "body_mass", {"body": "torso"})
    env = gym.make("TestHopperTorso-v0", split="ood", task=0)
    _, info = env.reset(seed=0)
    assert info["task"]["parameter"] == "body_mass:torso"
    default = gym.make("Hopper-v5").unwrapped.model.body_mass[1]
    assert env.unwrapped.model.body_mass[1] == pytest.approx(
        default * task_set("TestHopperTorso-v0", "ood")[0].multiplier
    )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"split": "test"}, "allowed splits are 'train', 'iid', 'ood', 'nonstationary'"),
        ({"task": 10}, "use an integer from 0 to 9"),
        ({"task": -1}, "use an integer from 0 to 9"),
        ({"change_every": 0}, "change_every must be a positive integer"),
        ({"change_every": -5}, "change_every must be a positive integer"),
        ({"task": 1, "change_every": 10}, "pass one of the two"),
        ({"observe_task": "yes"}, "observe_task must be True or False, got 'yes'"),
    ],
)
def test_bad_env_kwargs(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        gym.make("DoraCheetahGravity-v0", **kwargs)


@pytest.mark.parametrize("log_scale", [float("nan"), float("inf"), 2.5, -1.9])
def test_bad_explicit_scale(log_scale: float) -> None:
    env = gym.make("DoraPendulumGravity-v0")
    with pytest.raises(ValueError, match=r"log_scale must be finite and within \[-1.8, 1.8\]"):
        env.reset(options={"log_scale": log_scale})
    with pytest.raises(ValueError, match="use an integer from 0 to 9"):
        env.reset(options={"task": 12})


def test_bad_parameter_and_multiplier() -> None:
    with pytest.raises(ValueError, match="allowed parameters are 'gravity', 'dof_damping', 'body_mass'"):
        nonstationary_envs.register_family("Bad-v0", "Hopper-v5", "friction")
    model = gym.make("Hopper-v5").unwrapped.model
    with pytest.raises(ValueError, match="allowed parameters"):
        make_parameter("friction", model)
    with pytest.raises(ValueError, match=r"Unknown body 'head'.*'torso'"):
        make_parameter("body_mass", model, body="head")
    with pytest.raises(ValueError, match="finite and positive"):
        make_parameter("gravity", model).apply(float("nan"))
    with pytest.raises(ValueError, match="finite and positive"):
        make_parameter("gravity", model).apply(-1.0)
    with pytest.raises(ValueError, match="registered families"):
        task_set("HalfCheetah-v5", "iid")
    with pytest.raises(ValueError, match="allowed splits"):
        task_set("DoraCheetahGravity-v0", "validation")
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso") == 1


@pytest.mark.smoke
def test_readme_examples_run() -> None:
    readme = (Path(__file__).parents[1] / "nonstationary_envs" / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert len(blocks) == 2
    for block in blocks:  # the usage lines and the new-family example, exactly as documented
        exec(compile(block, "nonstationary_envs/README.md", "exec"), {})
    assert "MyHopperTorso-v0" in nonstationary_envs.FAMILIES
