"""The paper's studies as commands: the packaged experiments resolve to the settings they name, a tiny experiment
runs end to end with the paper's values beside ours, a rerun trains nothing, a task subset stays its tasks'."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import nonstationary_envs
from sb3_dora import DORA, pipeline
from sb3_dora.cli import main
from sb3_dora.data.dataset import MultiTaskDataset
from sb3_dora.evaluation import PROTOCOLS
from sb3_dora.pipeline import experiments

#: A study of the test's own on the tiny preset of conftest's dora.yml (tasks 0 and 9).
TINY_EXPERIMENTS_YAML = """
variants:
  dora-half:
    method: dora
    data: {fraction: 0.5}
  dora-task0:
    method: dora
    data: {tasks: [0]}
  dora-beta0:
    method: dora
    settings: {beta: 0.0}
  dora-beta1:
    method: dora
    settings: {beta: 1.0}
experiments:
  tiny-study:
    title: A tiny study
    source: made up for the test
    protocols: [iid, ood]
    variants: [dora, dora-half, dora-task0, dora-beta0, dora-beta1]
    figure:
      kind: curve
      x: {dora: 1, dora-half: 2, dora-task0: 3, dora-beta0: 4, dora-beta1: 5}
      xlabel: variant
    paper:
      DoraPendulumGravity-v0:
        dora: {iid: [90.0, 1.0], ood: [80.0, 2.0]}
        dora-half: {iid: [70.0, 3.0], ood: [60.0, 4.0]}
        dora-task0: {iid: [50.0, 5.0], ood: [40.0, 6.0]}
        dora-beta0: {iid: [30.0, 7.0], ood: [20.0, 8.0]}
        dora-beta1: {iid: [10.0, 9.0], ood: [5.0, 1.5]}
"""


@pytest.fixture(scope="module")
def tiny_experiments(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("experiments") / "experiments.yml"
    path.write_text(TINY_EXPERIMENTS_YAML)
    return path


@pytest.fixture(scope="module")
def finished_study(tiny_config: Path, tiny_experiments: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("study")
    code = main(
        [
            "experiment",
            "tiny-study",
            "--preset",
            "tiny",
            "--seeds",
            "0",
            "--config",
            str(tiny_config),
            "--experiments",
            str(tiny_experiments),
            "--out",
            str(out),
            "--n-jobs",
            "1",
            "--no-progress",
        ]
    )
    assert code == 0
    return out


def test_the_papers_experiments_resolve_to_the_settings_they_name() -> None:
    variant = {}
    for name in ("beta", "history", "table5", "table6", "no-distortion", "omrl-context"):
        settings, trained_as, _ = experiments.resolve_experiment(name, "DoraCheetahGravity-v0", preset="cpu")
        variant[name] = (settings, trained_as)
    settings, trained_as = variant["beta"]
    # Cheetah-gravity's own beta is 0.2: that variant is DORA itself, trained once under its name.
    assert trained_as == {"dora-beta0.2": "dora", "dora-beta1": "dora-beta1", "dora-beta10": "dora-beta10"}
    assert pipeline.method_settings(settings, "dora-beta10")["beta"] == 10.0
    assert pipeline.method_settings(settings, "dora")["beta"] == 0.2
    settings, trained_as = variant["history"]
    assert [pipeline.method_settings(settings, trained_as[v])["history_len"] for v in trained_as] == [4, 8, 16]
    settings, trained_as = variant["table5"]
    assert pipeline.method_data(settings, "promptdt-half") == {"fraction": 0.5}
    assert pipeline.method_data(settings, "promptdt") is None
    assert settings.methods["promptdt-half"]["algorithm"] == "promptdt"
    settings, trained_as = variant["table6"]
    assert pipeline.method_data(settings, "dora-tasks5") == {"tasks": [0, 1, 2, 3, 4]}
    assert pipeline.method_data(settings, "dora-tasks8") == {"tasks": list(range(8))}
    assert trained_as["dora-tasks10"] == "dora"  # all 10 collected tasks: DORA itself
    settings, _ = variant["no-distortion"]
    kwargs = pipeline.method_settings(settings, "dora-nodistortion")
    assert kwargs["policy_kwargs"]["context_encoder_kwargs"] == {"distortion_weight": 0.0}
    assert kwargs["policy_kwargs"]["net_arch"] == [128, 128]  # the preset's network is kept
    settings, _ = variant["omrl-context"]
    assert {"iid-context", "ood-context"} <= set(settings.evaluate["protocols"])
    assert list(settings.methods) == ["escp", "focal", "corro", "dora"]
    # On Pendulum-gravity (beta 1) the other beta variant is DORA itself.
    _, trained_as, _ = experiments.resolve_experiment("beta", preset="quickstart")
    assert trained_as["dora-beta1"] == "dora" and trained_as["dora-beta0.2"] == "dora-beta0.2"


def test_every_paper_value_names_a_variant_and_protocol_of_its_experiment() -> None:
    families = set(nonstationary_envs.FAMILIES)
    expected = {"table1", "table2", "table5", "table6", "table7", "table8", "beta", "history", "no-debias"}
    assert expected | {"no-distortion", "omrl-context", "context-value"} == set(experiments.load_experiments())
    for name, spec in experiments.load_experiments().items():
        assert set(spec["protocols"]) <= set(PROTOCOLS), name
        assert spec.get("source"), name
        for env_id, cells in (spec.get("paper") or {}).items():
            assert env_id in families, (name, env_id)
            for variant, values in cells.items():
                assert variant in spec["variants"], (name, variant)
                assert set(values) <= set(spec["protocols"]), (name, variant)
                assert all(len(v) == 2 and 0 <= v[0] <= 101 and v[1] >= 0 for v in values.values())
        if not spec.get("paper"):
            assert spec.get("claim"), f"{name}: no values and no claim of the paper's text"
    # Two transcriptions of one cell agree (Table 2's DORA is Table 7's DORA(CQL) and Table 8's ns50).
    studies = experiments.load_experiments()
    for study in ("table7", "table8"):
        assert studies[study]["paper"]["DoraPendulumGravity-v0"]["dora"]["ns50"] == [97.11, 16.91]


def test_bad_experiments_are_refused_with_the_fix(tiny_config: Path, tiny_experiments: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"Unknown experiment 'tabel1'.*table1"):
        experiments.resolve_experiment("tabel1")
    with pytest.raises(ValueError, match=r"needs 10 training tasks.*quickstart.*cpu"):
        experiments.resolve_experiment("table6", preset="quickstart")
    bad = tmp_path / "bad.yml"
    bad.write_text("experiments:\n  x:\n    protocols: [iid]\n    variants: [dora-nothing]\n")
    with pytest.raises(ValueError, match=r"dora-nothing.*neither a variant.*define it under `variants:`"):
        experiments.resolve_experiment("x", experiments=bad)
    bad.write_text("variants:\n  v: {method: sac}\nexperiments:\n  x:\n    protocols: [iid]\n    variants: [v]\n")
    with pytest.raises(ValueError, match="method 'sac', which the registry does not define"):
        experiments.resolve_experiment("x", experiments=bad)
    bad.write_text(
        "variants:\n  v: {method: dora, data: {n_tasks: 3}}\nexperiments:\n  x:\n    protocols: [iid]\n"
        "    variants: [v]\n"
    )
    with pytest.raises(ValueError, match="trains on 3 tasks but the preset collects 2"):
        experiments.resolve_experiment("x", preset="tiny", config=tiny_config, experiments=bad)
    bad.write_text("experiments:\n  x:\n    protocols: [ns7]\n    variants: [dora]\n")
    with pytest.raises(ValueError, match=r"protocols \['ns7'\]"):
        experiments.resolve_experiment("x", experiments=bad)
    bad.write_text(
        "variants:\n  v: {method: dora, settings: {betta: 0.5}}\nexperiments:\n  x:\n    protocols: [iid]\n"
        "    variants: [v]\n"
    )
    with pytest.raises(ValueError, match=r"Experiment 'x', variant 'v': betta \(did you mean beta.*of DORA"):
        experiments.resolve_experiment("x", preset="tiny", config=tiny_config, experiments=bad)
    assert main(["experiment", "--out", str(tmp_path)]) == 1  # no name: the usage is named


def test_the_command_lists_the_experiments(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", "--list"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert listed == list(experiments.load_experiments())


def test_a_tiny_experiment_sets_the_papers_values_beside_ours(finished_study: Path) -> None:
    out = finished_study
    table = pd.read_csv(out / "tiny-study.csv")
    assert len(table) == 5 * 2  # variants x protocols
    assert table[["mean", "std", "iqm", "iqm_low", "iqm_high", "paper_mean", "paper_std"]].notna().all().all()
    assert (table["seeds"] == 1).all() and (table["experiment"] == "tiny-study").all()
    row = table[(table["variant"] == "dora-half") & (table["protocol"] == "ood")].iloc[0]
    assert (row["paper_mean"], row["paper_std"]) == (60.0, 4.0)
    # Our value is the run's: the mean normalised return of the variant's evaluation episodes in that protocol.
    episodes = pd.read_csv(out / "eval" / "dora-half" / "seed_0_episodes.csv")
    assert row["mean"] == pytest.approx(episodes[episodes["protocol"] == "ood"]["normalized_return"].mean())
    # The tiny config's dora has beta 1: dora-beta1 is DORA, not trained twice; dora-beta0 is trained.
    assert dict(zip(table["variant"], table["trained_as"], strict=False))["dora-beta1"] == "dora"
    assert sorted(p.name for p in (out / "models").iterdir()) == ["dora", "dora-beta0", "dora-half", "dora-task0"]
    markdown = (out / "tiny-study.md").read_text()
    assert "| dora-half | ood |" in markdown and "| 60.0 +- 4.0 |" in markdown
    assert "| dora-beta1 (= dora) | iid |" in markdown and "| 10.0 +- 9.0 |" in markdown
    assert (out / "figures" / "tiny-study.png").read_bytes()[:4] == b"\x89PNG"
    assert "figures/tiny-study.png" in markdown and "probe R2 (iid)" in markdown


def test_the_other_figures_of_a_study(finished_study: Path, tiny_experiments: Path) -> None:
    settings = pipeline.read_settings(finished_study)
    spec = experiments.load_experiments(tiny_experiments)["tiny-study"]
    trained_as = {"dora": "dora", "dora-beta0": "dora-beta0", "dora-beta1": "dora"}
    markdown = experiments.experiment_report(
        finished_study, "latent-study", settings, trained_as, {**spec, "figure": {"kind": "latent"}}
    ).read_text()
    # Each variant's latent scatter (the run report's Fig. 3 of the method it was trained as).
    for variant, method in trained_as.items():
        assert f"![{variant}: z of IID test windows](figures/fig3_latent_scatter_{method}.png)" in markdown
    experiments.experiment_report(
        finished_study, "bars-study", settings, trained_as, {**spec, "figure": {"kind": "bars"}}
    )
    assert (finished_study / "figures" / "bars-study.png").read_bytes()[:4] == b"\x89PNG"
    assert len(pd.read_csv(finished_study / "bars-study.csv")) == 3 * 2


def test_a_rerun_of_an_experiment_trains_and_evaluates_nothing(
    finished_study: Path, tiny_config: Path, tiny_experiments: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    stamps = {p: p.stat().st_mtime_ns for p in [*finished_study.glob("models/*/*"), *finished_study.glob("eval/*/*")]}

    def no_work(*args, **kwargs):
        raise AssertionError("a finished stage ran again")

    monkeypatch.setattr(DORA, "learn", no_work)
    monkeypatch.setattr("sb3_dora.evaluation.run_protocol", no_work)
    monkeypatch.setattr("sb3_dora.data.collect.collect_task", no_work)
    report = experiments.run_experiment(
        "tiny-study",
        finished_study,
        preset="tiny",
        seeds=[0],
        config=tiny_config,
        experiments=tiny_experiments,
        progress_bar=False,
    )
    assert report == finished_study / "tiny-study.md"
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is an optional extra")
def test_on_ray_the_variants_train_on_their_part_of_the_shipped_data(
    finished_study: Path, tiny_config: Path, tiny_experiments: Path, tmp_path: Path
) -> None:
    import ray
    import torch as th

    # The serial study's folder without the two variants that train on part of the data: Ray trains those.
    out = tmp_path / "ray"
    shutil.copytree(finished_study, out, ignore=shutil.ignore_patterns("dora-half", "dora-task0", "*.md"))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        experiments.run_experiment(
            "tiny-study",
            out,
            preset="tiny",
            seeds=[0],
            config=tiny_config,
            experiments=tiny_experiments,
            progress_bar=False,
            backend="ray",
        )
    finally:
        ray.shutdown()
    for variant in ("dora-half", "dora-task0"):
        ours = DORA.load(out / "models" / variant / "seed_0.zip").policy.state_dict()
        serial = DORA.load(finished_study / "models" / variant / "seed_0.zip").policy.state_dict()
        assert all(th.equal(ours[k], serial[k]) for k in serial), variant
        episodes = f"eval/{variant}/seed_0_episodes.csv"
        assert (out / episodes).read_text() == (finished_study / episodes).read_text()
    assert (out / "tiny-study.csv").read_text() == (finished_study / "tiny-study.csv").read_text()


def test_a_task_subset_trains_on_its_tasks_only(finished_study: Path) -> None:
    settings = pipeline.read_settings(finished_study)
    assert pipeline.training_data(finished_study, settings, "dora") == finished_study / "data"  # all of it
    full = MultiTaskDataset.load(finished_study / "data")
    subset = pipeline.training_data(finished_study, settings, "dora-task0")
    assert [t.task_index for t in subset.tasks] == [0]
    assert {k: v.tolist() for k, v in subset.tasks[0].arrays.items()} == {
        k: v.tolist() for k, v in full.tasks[0].arrays.items()
    }
    batch = subset.sample_transitions(256, np.random.default_rng(0))
    assert set(batch["task_ids"].tolist()) == {0}
    task0 = {row.tobytes() for row in full.tasks[0].arrays["observations"].astype(np.float32)}
    assert {row.tobytes() for row in batch["observations"].astype(np.float32)} <= task0
    half = pipeline.training_data(finished_study, settings, "dora-half")
    assert [len(t) for t in half.tasks] == [len(t) // 2 for t in full.tasks]


def test_the_training_stage_hands_the_variant_its_part_of_the_data(
    finished_study: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    settings = pipeline.read_settings(finished_study)
    shutil.copytree(finished_study / "data", tmp_path / "data")
    seen = {}

    class Stop(Exception):
        pass

    def spy(model, *args, **kwargs):
        seen["tasks"] = [t.task_index for t in model.dataset.tasks]
        seen["lengths"] = [len(t) for t in model.dataset.tasks]
        raise Stop

    monkeypatch.setattr(DORA, "learn", spy)
    full = MultiTaskDataset.load(tmp_path / "data")
    for method, tasks, lengths in (
        ("dora-task0", [0], [len(full.tasks[0])]),
        ("dora-half", [0, 9], [len(t) // 2 for t in full.tasks]),
        ("dora", [0, 9], [len(t) for t in full.tasks]),
    ):
        with pytest.raises(Stop):
            pipeline.train_stage(tmp_path, settings, method, 0, progress_bar=False)
        assert seen == {"tasks": tasks, "lengths": lengths}, method
