"""The one-command pipeline on a tiny preset: every stage's files, the cached second run, refused settings."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from sb3_dora import DORA, pipeline
from sb3_dora.cli import main


def test_a_run_writes_every_stage(finished_run: Path) -> None:
    out = finished_run
    settings = json.loads((out / "run.json").read_text())
    assert settings["env_id"] == "DoraPendulumGravity-v0" and settings["seeds"] == [0, 1]
    assert settings["dora"]["encoder_steps"] == 40 and settings["n_timesteps"] == 20
    assert list(settings["methods"]) == ["dora"]  # a preset without methods runs DORA alone
    assert sorted(p.name for p in (out / "data").iterdir()) == ["task_00", "task_09"]
    for seed in (0, 1):
        model = DORA.load(out / "models" / "dora" / f"seed_{seed}.zip")
        assert model.num_timesteps == 20 and model.encoder_trained
    results = pd.read_csv(out / "results.csv")
    assert len(results) == 2 * 2 * 10  # seeds x protocols x test tasks
    assert set(results["protocol"]) == {"iid", "ns10"} and results["normalized_return"].notna().all()
    report = (out / "report.md").read_text()
    assert "| DoraPendulumGravity-v0 | dora |" in report and "ns10" in report and "IQM" in report
    assert set(results["method"]) == {"dora"}
    diagnostics = json.loads((out / "diagnostics.json").read_text())
    assert set(diagnostics) == {"dora"} and set(diagnostics["dora"]) == {"0", "1"}
    assert {"policy_bias_ratio", "probe_r2_iid", "latency_ns10"} <= set(diagnostics["dora"]["0"])
    # The figures and the points they show.
    for name in ("fig3_latent_scatter_dora", "fig4_tracking", "fig5_debias_dora"):
        assert (out / "figures" / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
        assert f"figures/{name}.png" in report
    iid_steps = int(results[(results.seed == 0) & (results.protocol == "iid")]["length"].sum())
    assert len(pd.read_csv(out / "figures" / "fig3_latent_scatter_dora.csv")) == min(200, iid_steps)
    assert len(pd.read_csv(out / "figures" / "fig5_debias_dora.csv")) == 5 * 2 * 20  # dynamics x policies x rollouts
    assert pd.read_csv(out / "figures" / "fig4_tracking.csv")["task_changed"].sum() >= 1
    assert not list(out.rglob(".*.tmp*"))  # no temporary left behind


def test_a_second_run_reuses_the_finished_stages(
    finished_run: Path, tiny_config: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    stamps = {p: p.stat().st_mtime_ns for p in [*finished_run.glob("models/*/*"), *finished_run.glob("eval/*/*")]}
    assert stamps

    def no_training(*args, **kwargs):
        raise AssertionError("a finished stage ran again")

    monkeypatch.setattr(DORA, "learn", no_training)
    monkeypatch.setattr("sb3_dora.evaluation.run_protocol", no_training)
    code = main(["run", "--preset", "tiny", "--config", str(tiny_config), "--out", str(finished_run), "--no-progress"])
    assert code == 0
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    printed = capsys.readouterr().out
    assert "| DoraPendulumGravity-v0 | dora |" in printed and f"report: {finished_run.resolve()}" in printed


def test_stage_subcommands_and_refused_settings(
    finished_run: Path, tiny_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # report alone rebuilds from the evaluations, reading the run's own settings.
    (finished_run / "report.md").unlink()
    assert main(["report", "--out", str(finished_run), "--seeds", "0"]) == 0
    assert "seeds 0)" in (finished_run / "report.md").read_text()
    # Other settings in the same folder are refused, naming what differs.
    other = tiny_config.parent / "other.yml"
    other.write_text(tiny_config.read_text().replace("encoder_steps: 40", "encoder_steps: 41"))
    code = main(["run", "--preset", "tiny", "--config", str(other), "--out", str(finished_run)])
    assert code == 1 and "other settings (they differ in: dora)" in capsys.readouterr().err
    # A stage of the finished run with another precision or device is refused before any work, naming both.
    for flag, value, ran in (("--precision", "bfloat16", "'float32'"), ("--device", "cuda", "'cpu'")):
        assert main(["train", "--out", str(finished_run), flag, value]) == 1
        assert f"was run with {flag[2:]} {ran}, not '{value}'" in capsys.readouterr().err
    assert main(["evaluate", "--out", str(finished_run), "--device", "cpu", "--no-progress"]) == 0  # the run's own
    # A stage whose input is missing says which command makes it.
    assert main(["train", "--preset", "tiny", "--config", str(tiny_config), "--out", str(tmp_path / "new")]) == 1
    assert "sb3-dora run --out" in capsys.readouterr().err
    assert main(["evaluate", "--out", str(tmp_path / "nothing")]) == 1
    assert "is not a run folder (no run.json)" in capsys.readouterr().err
    assert not (tmp_path / "nothing").exists()  # a failed stage leaves nothing behind


def test_bad_presets_are_named(tiny_config: Path) -> None:
    with pytest.raises(ValueError, match=r"Unknown preset 'huge'.*defines tiny"):
        pipeline.resolve_settings(preset="huge", config=tiny_config)
    packaged = pipeline.load_presets()
    assert {"quickstart", "cpu", "paper"} <= set(packaged)
    with pytest.raises(ValueError, match="names no env"):
        pipeline.resolve_settings(preset="paper")
    paper = pipeline.resolve_settings(env_id="DoraCheetahGravity-v0", preset="paper")
    assert paper.dora["beta"] == 0.2 and paper.dora["encoder_steps"] == 2_000_000
    assert paper.seeds == (0, 1, 2, 3, 4)
    for name in packaged:  # every packaged preset resolves, with its own env or one given
        settings = pipeline.resolve_settings(env_id="DoraPendulumActuator-v0" if name == "paper" else None, preset=name)
        assert settings.n_timesteps > 0 and settings.methods
    shared = pipeline.resolve_settings(preset="context-value-shared")
    assert shared.collect["design"] == "shared" and shared.curve["eval_every_steps"] == 2000
    matched = pipeline.resolve_settings(preset="context-value-shared-matched")
    assert matched.collect["shared_runs"] == 10 and "shared_runs" not in shared.collect


@pytest.mark.parametrize(
    ("replace", "typo", "message"),
    [
        ("encoder_steps: 40", "encoder_stepz: 40", r"method 'dora': encoder_stepz \(did you mean encoder_steps"),
        ("n_episodes: 1", "n_episode: 1", r"Preset 'tiny': unknown evaluate keys \['n_episode'\]; use protocols"),
        ("[iid, ns10]", "[iid, ns5]", r"Preset 'tiny': evaluate protocols must be a list of iid, .*\['iid', 'ns5'\]"),
        ("learning_starts: 100", "learnin_starts: 100", r"collect: sac: Unknown SAC hyperparameters \['learnin_"),
        ("transitions: 300", "transitions: 300\n      shared_runs: 2", r"collect shared_runs 2 needs design: shared"),
    ],
    ids=["dora-argument", "evaluate-key", "protocol", "sac-argument", "shared-runs"],
)
def test_a_typo_in_a_preset_is_named_before_any_work(
    replace: str, typo: str, message: str, tiny_config: Path, tmp_path: Path
) -> None:
    config = tmp_path / "typo.yml"
    text = tiny_config.read_text()
    assert text.count(replace) == 1
    config.write_text(text.replace(replace, typo))
    out = tmp_path / "run"
    assert main(["run", "--preset", "tiny", "--config", str(config), "--out", str(out), "--no-progress"]) == 1
    with pytest.raises(ValueError, match=message):
        pipeline.resolve_settings(preset="tiny", config=config)
    assert not out.exists()  # refused before anything was written


def test_report_without_behaviour_models_skips_the_debias_study(finished_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "copy"
    shutil.copytree(finished_run, run)
    for path in [*run.glob("data/task_*/sac_model.zip"), *run.glob("figures/fig5_*")]:
        path.unlink()
    main(["report", "--out", str(run)])
    assert "Fig. 5 and the policy-bias ratio need the SAC models" in (run / "report.md").read_text()
    assert "policy_bias_ratio" not in json.loads((run / "diagnostics.json").read_text())["dora"]["0"]
    assert (run / "figures" / "fig3_latent_scatter_dora.png").is_file() and not (
        run / "figures" / "fig5_debias_dora.png"
    ).exists()


def test_methods_side_by_side(
    finished_run: Path, tiny_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "methods"
    shutil.copytree(finished_run, run)
    methods = "dora,escp,focal,cql,oracle"
    args = ["run", "--preset", "tiny", "--config", str(tiny_config), "--out", str(run), "--seeds", "0"]
    assert main([*args, "--methods", methods, "--no-progress"]) == 0
    # The dora models of the first run are reused; one model per added method.
    assert sorted(p.parent.name for p in run.glob("models/*/seed_0.zip")) == sorted(methods.split(","))
    results = pd.read_csv(run / "results.csv")
    assert list(dict.fromkeys(results["method"])) == methods.split(",")
    report = (run / "report.md").read_text()
    for method in methods.split(","):
        assert f"| DoraPendulumGravity-v0 | {method} |" in report
    diagnostics = json.loads((run / "diagnostics.json").read_text())
    assert diagnostics["cql"]["0"] == {} and "probe_r2_iid" in diagnostics["focal"]["0"]
    for method in ("dora", "escp", "focal"):  # Fig. 3 for every encoder (t-SNE for FOCAL's 4-D z)
        assert (run / "figures" / f"fig3_latent_scatter_{method}.png").is_file()
    assert not (run / "figures" / "fig3_latent_scatter_cql.png").exists()
    tracking = pd.read_csv(run / "figures" / "fig4_tracking.csv")  # DORA and ESCP in the same episode
    assert set(tracking["method"]) == {"dora", "escp"}
    steps = tracking.groupby("method")["step"].apply(list)
    common = min(len(steps["dora"]), len(steps["escp"]))
    assert steps["dora"][:common] == steps["escp"][:common]
    # The oracle's observations carry u: its model was trained and evaluated on them.
    oracle = DORA.load(run / "models" / "oracle" / "seed_0.zip")
    assert oracle.observe_task and oracle.observation_space.shape == (10,)
    # An unknown method is refused by name, and a method's changed entries are refused.
    assert main([*args, "--methods", "dora,nope"]) == 1
    assert "unknown method(s) nope" in capsys.readouterr().err
    other = tiny_config.parent / "methods.yml"
    other.write_text(tiny_config.read_text().replace("latent_dim: 4", "latent_dim: 5"))
    code = main(["run", "--preset", "tiny", "--config", str(other), "--out", str(run), "--methods", "focal"])
    assert code == 1 and "method focal" in capsys.readouterr().err
    # A stage on the existing run for a method it has not run names the command that adds it.
    assert main(["evaluate", "--out", str(finished_run), "--methods", "escp"]) == 1
    assert "has not run escp" in capsys.readouterr().err


def test_the_learners_and_prompt_dt_side_by_side(finished_run: Path, tiny_config: Path, tmp_path: Path) -> None:
    from sb3_dora import PromptDT

    run = tmp_path / "learners"
    shutil.copytree(finished_run, run)
    methods = ["dora", "dora-edac", "dora-combo", "promptdt"]
    pipeline.run(run, preset="tiny", config=tiny_config, seeds=[0], methods=methods, progress_bar=False)
    results = pd.read_csv(run / "results.csv")
    assert list(dict.fromkeys(results["method"])) == methods
    assert DORA.load(run / "models" / "dora-edac" / "seed_0.zip").policy.n_critics == 3
    combo = DORA.load(run / "models" / "dora-combo" / "seed_0.zip")
    assert combo.learner == "combo" and bool(combo.dynamics.trained)
    promptdt = PromptDT.load(run / "models" / "promptdt" / "seed_0.zip")
    assert promptdt.num_timesteps == 20 and promptdt.policy.prompt_len == 3
    report = (run / "report.md").read_text()
    assert "| DoraPendulumGravity-v0 | promptdt |" in report
    # Table 7 needs the ns50 protocol, which the tiny preset does not run: the section is left out, not empty.
    assert "paper Table 7" not in report
    assert json.loads((run / "diagnostics.json").read_text())["promptdt"]["0"] == {}


def test_the_table7_section_sets_the_papers_values_beside_ours() -> None:
    rows = [
        {"env_id": "DoraPendulumGravity-v0", "method": m, "protocol": "ns50", "seed": s, "normalized_return": v}
        for m, s, v in [("dora", 0, 80.0), ("dora", 1, 90.0), ("dora-edac", 0, 50.0), ("cql", 0, 10.0)]
    ]
    lines = pipeline.report._learner_table(pd.DataFrame(rows), "DoraPendulumGravity-v0")
    assert "| dora | 85.0 +- 7.1 | 97.1 +- 16.9 |" in lines and "| dora-edac | 50.0 +- 0.0 | 93.1 +- 15.3 |" in lines
    assert not any("cql" in line for line in lines)
    assert pipeline.report._learner_table(pd.DataFrame(rows[:2]), "DoraPendulumGravity-v0") == []  # one learner: none


def test_an_interrupted_training_goes_on_from_its_checkpoint(
    finished_run: Path, tiny_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch as th

    from sb3_dora.checkpoint import TrainingInterrupted

    run = tmp_path / "resumed"
    shutil.copytree(finished_run, run, ignore=shutil.ignore_patterns("models", "logs", "eval"))
    original, calls = DORA._offline_step, []

    def interrupted_at_13(self, labels):
        calls.append(1)
        if len(calls) == 13:  # as the checkpointer does on SIGTERM: write a checkpoint, then stop
            raise TrainingInterrupted("simulated", run / "none")
        return original(self, labels)

    monkeypatch.setattr(DORA, "_offline_step", interrupted_at_13)
    args = ["train", "--out", str(run), "--seeds", "0", "--checkpoint-every-steps", "5", "--no-progress"]
    assert main(args) == 130
    checkpoint = run / "models" / "dora" / "seed_0.checkpoint.zip"
    assert DORA.load(checkpoint).num_timesteps == 10 and not (run / "models" / "dora" / "seed_0.zip").exists()
    monkeypatch.setattr(DORA, "_offline_step", original)
    assert main(args) == 0
    assert not checkpoint.exists() and not (run / "models" / "dora" / "seed_0.checkpoint.prev.zip").exists()
    resumed = DORA.load(run / "models" / "dora" / "seed_0.zip").policy.state_dict()
    reference = DORA.load(finished_run / "models" / "dora" / "seed_0.zip").policy.state_dict()
    assert all(th.equal(resumed[k], reference[k]) for k in reference)
    # The log goes on from the checkpoint's rows: the same rows as the uninterrupted training's.
    rows = pd.read_csv(run / "logs" / "dora" / "seed_0" / "progress.csv")
    expected = pd.read_csv(finished_run / "logs" / "dora" / "seed_0" / "progress.csv")
    pd.testing.assert_frame_equal(rows[sorted(rows.columns)], expected[sorted(expected.columns)])


def test_a_missing_optional_package_is_named_before_any_work(
    tiny_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "rliable" else find_spec(name, *a)
    )
    out = tmp_path / "run"
    assert main(["run", "--preset", "tiny", "--config", str(tiny_config), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "rliable for the interquartile means" in err and 'pip install "sb3-dora[eval]"' in err
    assert not out.exists()  # nothing was collected or trained
    # scikit-learn only matters when a method's z needs a t-SNE.
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "sklearn" else find_spec(name, *a)
    )
    settings = pipeline.resolve_settings(preset="tiny", config=tiny_config)
    pipeline.check_report_requirements(settings)
    with pytest.raises(ValueError, match=r"sklearn for the t-SNE.*sb3-dora\[plots\]"):
        pipeline.check_report_requirements(
            pipeline.resolve_settings(preset="tiny", config=tiny_config, methods=["focal"])
        )


def test_the_device_reaches_every_training_and_a_gpu_asks_ray_for_one(tmp_path: Path) -> None:
    methods = ["dora", "promptdt"]
    settings = pipeline.resolve_settings(preset="quickstart", methods=methods, device="cuda:1")
    assert {pipeline.method_settings(settings, m)["device"] for m in methods} == {"cuda:1"}
    assert {job.gpus for job in pipeline.stage_jobs(tmp_path, settings, ["train"])} == {1.0}
    for device in ("cpu", "auto"):
        settings = pipeline.resolve_settings(preset="quickstart", methods=methods, device=device)
        assert {job.gpus for job in pipeline.stage_jobs(tmp_path, settings, ["train"])} == {0.0}
    assert "device" not in pipeline.resolve_settings(preset="quickstart").dora  # the config's, SB3's auto
    with pytest.raises(ValueError, match="Unknown device 'gpu0': use auto, cpu, cuda or cuda:N"):
        pipeline.resolve_settings(preset="quickstart", device="gpu0")


def test_a_methods_per_env_entries_apply_to_that_env_only() -> None:
    for env_id, n_critics in (("DoraHopperGravity-v0", 50), ("DoraCheetahGravity-v0", 10)):
        settings = pipeline.resolve_settings(env_id=env_id, preset="quickstart", methods=["dora-edac"])
        kwargs = pipeline.method_settings(settings, "dora-edac")
        assert kwargs["learner"] == "edac" and kwargs["learner_kwargs"] == {"n_critics": n_critics, "eta": 1.0}
        assert "per_env" not in kwargs and kwargs["batch_size"] == 128  # the preset's entries stay


def test_a_presets_method_overrides_apply_to_the_methods_that_run() -> None:
    settings = pipeline.resolve_settings(preset="quickstart", methods=["dora", "dora-combo"])
    combo = pipeline.method_settings(settings, "dora-combo")["learner_kwargs"]
    assert combo["rollout_batch_size"] == 5000 and combo["real_ratio"] == 0.5  # replaced, and kept
    cql = {"cql_weight": 5.0, "cql_temperature": 1.0, "cql_n_actions": 4}  # the env's, with the preset's
    assert pipeline.method_settings(settings, "dora")["learner_kwargs"] == cql
    assert {k: combo[k] for k in cql} == cql  # COMBO's conservative term takes CQL's; EDAC none (above)
    # Prompt-DT's own budget replaces the run's CQL steps for it alone.
    promptdt = pipeline.method_settings(
        pipeline.resolve_settings(preset="quickstart", methods=["promptdt"]), "promptdt"
    )
    assert promptdt["n_timesteps"] == 5000 and promptdt["context_len"] == 10 and "beta" not in promptdt
    walker = pipeline.resolve_settings(env_id="DoraWalkerGravity-v0", preset="quickstart", methods=["dora-combo"])
    assert pipeline.method_settings(walker, "dora-combo")["learner_kwargs"]["rollout_length"] == 1


def test_no_latency_where_tasks_change_more_often_than_the_history_length() -> None:
    steps = np.arange(60)
    trace = pd.DataFrame(
        {
            "protocol": "ns10",
            "task": 0,
            "episode": 0,
            "step": steps,
            "task_index": steps // 10,
            "log_scale": (steps // 10) % 2 - 0.5,
            "task_changed": (steps % 10 == 0) & (steps > 0),
            "z_0": (steps // 10) % 2 * 1.0,
            "z_1": 0.0,
        }
    )
    short, long = SimpleNamespace(history_len=4), SimpleNamespace(history_len=16)
    assert pipeline.seed_diagnostics(short, trace, None)["latency_ns10"]["changes"] == 5
    assert pipeline.seed_diagnostics(long, trace, None) == {"latency_ns10": None}  # no window lies in one task
    assert pipeline.report._diagnostic_cell(None) == "-"


#: The tiny preset on the shared behaviour design, with learning curves, for cql and oracle.
CURVES_PRESET = """
  tiny-curves:
    env: DoraPendulumGravity-v0
    seeds: [0, 1]
    methods: [cql, oracle]
    collect:
      design: shared
      tasks: [0, 9]
      transitions: 300
      sac:
        learning_starts: 100
        batch_size: 32
        buffer_size: 1000
        policy_kwargs:
          net_arch: [16]
    dora:
      n_timesteps: 20
      batch_size: 32
      cql_n_actions: 2
      device: cpu
      policy_kwargs:
        net_arch: [16]
    curve:
      eval_every_steps: 10
      protocols: [iid, ns10]
    evaluate:
      protocols: [iid, ns10]
      n_episodes: 1
      max_episode_steps: 25
"""


def test_a_run_with_curves_on_shared_behaviour_data(tmp_path: Path) -> None:
    from conftest import TINY_DORA_YAML

    from sb3_dora.curves import read_curve

    config = tmp_path / "dora.yml"
    config.write_text(TINY_DORA_YAML + CURVES_PRESET)
    out = tmp_path / "run"
    pipeline.run(out, preset="tiny-curves", config=config, n_jobs=1, progress_bar=False)
    metas = [json.loads((out / "data" / t / "meta.json").read_text()) for t in ("task_00", "task_09")]
    assert [m["collection"]["design"] for m in metas] == ["shared", "shared"]
    settings = json.loads((out / "run.json").read_text())
    assert settings["curve"] == {"protocols": ["iid", "ns10"], "n_episodes": 1, "eval_every_steps": 10}
    results = pd.read_csv(out / "results.csv")
    for method in ("cql", "oracle"):
        for seed in (0, 1):
            curve = read_curve(out / "curves" / method / f"seed_{seed}.csv")
            assert sorted(set(curve["step"])) == [10, 20]
            # The curve's last point is the final evaluation (same seeds, same protocols, same episodes).
            final = results[(results.method == method) & (results.seed == seed)]
            np.testing.assert_allclose(  # to the last digit or so: results.csv went through a CSV round trip more
                curve[curve.step == 20].sort_values(["protocol", "task"])["return"].to_numpy(),
                final.sort_values(["protocol", "task"])["return"].to_numpy(),
                rtol=1e-14,
            )
    report = (out / "report.md").read_text()
    assert "## Learning curves" in report and "figures/learning_curves.png" in report
    assert "| iid | oracle |" in report and "| ns10 | oracle |" in report
    assert (out / "figures" / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"
    # rliable's comparison of the two methods: oracle against cql (no dora in this run), both optimality gaps.
    assert "## Method comparison (rliable)" in report and "| iid | oracle | cql |" in report
    assert "| ns10 | cql | " in report.split("| protocol | method | optimality gap |")[1]
    assert (out / "figures" / "performance_profiles.png").read_bytes()[:4] == b"\x89PNG"
    improvement = pd.read_csv(out / "figures" / "comparison_improvement.csv")
    assert sorted(zip(improvement.method, improvement.reference, strict=True)) == [("oracle", "cql")] * 2
    intervals = pd.read_csv(out / "figures" / "learning_curves.csv")
    assert len(intervals) == 2 * 2 * 2  # methods x protocols x steps
    # A second run reuses the trainings and their curves: nothing is trained or evaluated again.
    stamps = {path: path.stat().st_mtime_ns for path in out.glob("curves/*/*.csv")}
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(DORA, "learn", lambda *a, **k: pytest.fail("a finished training ran again"))
        patch.setattr("sb3_dora.evaluation.run_protocol", lambda *a, **k: pytest.fail("an evaluation ran again"))
        pipeline.run(out, preset="tiny-curves", config=config, n_jobs=1, progress_bar=False)
    assert len(stamps) == 4 and {path: path.stat().st_mtime_ns for path in stamps} == stamps
    # The data design is part of the run's identity (and of the data's: test_shared_behaviour.py).
    config.write_text(TINY_DORA_YAML + CURVES_PRESET.replace("design: shared", "design: per-task"))
    with pytest.raises(ValueError, match=r"differ in: collect"):
        pipeline.run(out, preset="tiny-curves", config=config, n_jobs=1, progress_bar=False)


def test_a_presets_shared_runs_reach_the_collection(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from conftest import TINY_DORA_YAML

    config = tmp_path / "runs.yml"
    config.write_text(TINY_DORA_YAML + CURVES_PRESET.replace("design: shared", "design: shared\n      shared_runs: 2"))
    settings = pipeline.resolve_settings(preset="tiny-curves", config=config)
    pipeline.collect_stage(tmp_path / "run", settings, progress_bar=False)
    meta = json.loads((tmp_path / "run" / "data" / "task_09" / "meta.json").read_text())
    assert meta["collection"]["shared_runs"] == 2 and meta["n_transitions"] == 300
    # The command line's --shared-runs reaches the collection too (here refused: it needs the shared design).
    assert main(["collect", "--env", "DoraPendulumGravity-v0", "--out", str(tmp_path / "d"), "--shared-runs", "2"]) == 1
    assert "shared_runs=2 needs design='shared'" in capsys.readouterr().err
