"""Learning curves: the callback leaves the training bit-identical, resumes with its checkpoint, and the crossing
points are read off the intervals as the definition says."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch as th
from conftest import TINY_DORA

from sb3_dora import DORA
from sb3_dora.checkpoint import TrainingInterrupted
from sb3_dora.curves import LearningCurveCallback, crossing_points, curve_intervals, read_curve
from sb3_dora.data import MultiTaskDataset

ENV = "DoraPendulumGravity-v0"
#: A context-free CQL: no encoder stage, so the curve is all there is to compare.
CQL = {**TINY_DORA, "latent_dim": 0, "policy_kwargs": {"net_arch": [16], "context_encoder_class": "NoContextEncoder"}}


def _curve(data: Path, path: Path | None = None, every: int = 10) -> LearningCurveCallback:
    return LearningCurveCallback(
        ENV,
        every,
        MultiTaskDataset.load(data).return_range(),
        protocols=("iid", "ns10"),
        seed=3,
        label="cql",
        path=path,
        max_episode_steps=15,
    )


def _weights(model: DORA) -> dict[str, th.Tensor]:
    state = {f"policy.{k}": v for k, v in model.policy.state_dict().items()}
    state["log_ent_coef"] = model.log_ent_coef.detach()
    for name in ("actor_optimizer", "critic_optimizer"):
        for i, values in getattr(model, name).state_dict()["state"].items():
            state.update({f"{name}.{i}.{k}": v for k, v in values.items() if isinstance(v, th.Tensor)})
    return state


def test_a_model_trained_with_a_curve_is_bit_identical(random_collected: Path, tmp_path: Path) -> None:
    plain = DORA(dataset=random_collected, **CQL).learn(30)
    callback = _curve(random_collected, tmp_path / "curve.csv")
    curved = DORA(dataset=random_collected, **CQL).learn(30, callback=callback)
    a, b = _weights(plain), _weights(curved)
    assert a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)
    assert plain._rng.bit_generator.state == curved._rng.bit_generator.state
    curve = read_curve(tmp_path / "curve.csv")
    assert sorted(set(curve["step"])) == [10, 20, 30]
    assert len(curve) == 3 * 2 * 10  # points x protocols x test tasks
    # The points differ with the training (the policy changes between them)...
    per_step = curve.groupby("step")["return"].apply(lambda r: r.to_numpy().round(6).tobytes())
    assert per_step.nunique() > 1
    # ... and the last one is what an evaluation of the final model gives with the same seed.
    from sb3_dora.evaluation import evaluate

    episodes, _ = evaluate(
        curved,
        ENV,
        ("iid", "ns10"),
        MultiTaskDataset.load(random_collected).return_range(),
        seed=3,
        max_episode_steps=15,
    )
    last = curve[curve["step"] == 30].reset_index(drop=True)
    np.testing.assert_array_equal(last["return"].to_numpy(), episodes["return"].to_numpy())


def test_the_last_step_is_a_point_and_a_resumed_curve_keeps_its_points(random_collected: Path, tmp_path: Path) -> None:
    reference = _curve(random_collected, every=20)
    DORA(dataset=random_collected, **CQL).learn(50, callback=reference)
    assert sorted(set(reference.curve["step"])) == [20, 40, 50]

    path, ckpt = tmp_path / "curve.csv", tmp_path / "ckpt.zip"
    model = DORA(dataset=random_collected, **CQL)
    model.checkpoint_every_steps = 25

    class StopAt(LearningCurveCallback):  # an interruption at step 33, after the checkpoint at step 25
        def _on_step(self) -> bool:
            if self.model.num_timesteps == 33:
                raise TrainingInterrupted("simulated interruption", ckpt)
            return super()._on_step()

    stopping = StopAt(
        ENV,
        20,
        MultiTaskDataset.load(random_collected).return_range(),
        ("iid", "ns10"),
        seed=3,
        label="cql",
        path=path,
        max_episode_steps=15,
    )
    with pytest.raises(TrainingInterrupted):
        model.learn(50, callback=stopping, checkpoint_path=ckpt)
    assert sorted(set(read_curve(path)["step"])) == [20]
    # Points written after the checkpoint's step are dropped and computed again (a stale one is planted here).
    stale = read_curve(path).assign(step=30, **{"return": -1.0})
    pd.concat([read_curve(path), stale]).to_csv(path, index=False)
    resumed = DORA.load(ckpt, dataset=random_collected)
    assert resumed.num_timesteps == 25
    again = _curve(random_collected, path, every=20)
    resumed.learn(50 - resumed.num_timesteps, reset_num_timesteps=False, callback=again)
    pd.testing.assert_frame_equal(read_curve(path), reference.curve, check_dtype=False)


def test_bad_curve_settings_are_refused(random_collected: Path) -> None:
    with pytest.raises(ValueError, match="eval_every_steps must be a positive integer, got 0"):
        LearningCurveCallback(ENV, 0, (0.0, 1.0))
    with pytest.raises(ValueError, match=r"Unknown curve protocols \['ns7'\]"):
        LearningCurveCallback(ENV, 10, (0.0, 1.0), protocols=("iid", "ns7"))


def _hand_made_intervals() -> pd.DataFrame:
    rows = []
    # cql's interval: [40, 50] at every step. oracle: below, overlapping, then above from step 200 on.
    # dora: above at step 100 only (the first crossing counts, the end does not lie above).
    table = {
        "cql": [(40, 50), (40, 50), (40, 50), (40, 50)],
        "oracle": [(10, 20), (45, 55), (51, 60), (70, 80)],
        "dora": [(20, 30), (55, 65), (30, 45), (35, 49)],
    }
    for method, spans in table.items():
        for step, (low, high) in zip((50, 100, 200, 300), spans, strict=True):
            rows.append(
                {
                    "env_id": ENV,
                    "method": method,
                    "protocol": "iid",
                    "step": step,
                    "iqm": (low + high) / 2,
                    "iqm_low": float(low),
                    "iqm_high": float(high),
                    "n_seeds": 3,
                }
            )
    return pd.DataFrame(rows)


def test_crossing_points_on_hand_made_intervals() -> None:
    points = crossing_points(_hand_made_intervals()).set_index("method")
    assert points.loc["oracle", "first_above"] == 200  # at 100 its low end 45 is inside cql's [40, 50]
    assert bool(points.loc["oracle", "above_at_end"]) is True
    assert points.loc["dora", "first_above"] == 100
    assert bool(points.loc["dora", "above_at_end"]) is False
    assert points.loc["oracle", "iqm"] == 75 and points.loc["oracle", "reference_iqm"] == 45
    never = _hand_made_intervals()
    never = never[never["method"] != "oracle"].assign(iqm_low=lambda f: f["iqm_low"].where(f["method"] == "cql", 0))
    assert np.isnan(crossing_points(never).set_index("method").loc["dora", "first_above"])
    with pytest.raises(ValueError, match="No curve of the reference method 'cql'"):
        crossing_points(_hand_made_intervals().query("method != 'cql'"))


def test_curve_intervals_are_the_iqm_over_seeds_and_tasks_at_each_step() -> None:
    # Two seeds x four tasks at two steps; at step 1 every score is 10, at step 2 the scores are 0..7: the IQM of
    # 8 values drops the lowest and highest quarter (0, 1 and 6, 7) and averages 2, 3, 4, 5: 3.5.
    rows = []
    for step, scores in ((1, [10.0] * 8), (2, [float(v) for v in range(8)])):
        for i, score in enumerate(scores):
            rows.append(
                {
                    "env_id": ENV,
                    "method": "cql",
                    "seed": i // 4,
                    "step": step,
                    "protocol": "iid",
                    "task": i % 4,
                    "episode": 0,
                    "return": score,
                    "length": 1,
                    "normalized_return": score,
                }
            )
    intervals = curve_intervals(pd.DataFrame(rows), reps=200).set_index("step")
    assert intervals.loc[1, "iqm"] == pytest.approx(10.0)
    assert intervals.loc[1, "iqm_low"] == pytest.approx(10.0) and intervals.loc[1, "iqm_high"] == pytest.approx(10.0)
    assert intervals.loc[2, "iqm"] == pytest.approx(3.5)
    assert intervals.loc[2, "iqm_low"] <= 3.5 <= intervals.loc[2, "iqm_high"]
    assert intervals.loc[2, "n_seeds"] == 2
