"""Execution backends: the same files serially, in processes and on Ray; remote writes land atomically."""

from __future__ import annotations

import dataclasses
import importlib.util
import shutil
import signal
import sys
import threading
from pathlib import Path

import pandas as pd
import pytest
import torch as th
from conftest import collect_until_a_step_fails

from sb3_dora import DORA, pipeline
from sb3_dora.backends import Job, Notify, ProcessBackend, RayBackend, SerialBackend, land, make_backend, pack
from sb3_dora.cli import main
from sb3_dora.data import load_task_dataset
from sb3_dora.data.collect import collect
from sb3_dora.data.sac_checkpoint import load_task_state, read_task_settings, save_task_state, task_checkpoint_path

HAS_RAY = importlib.util.find_spec("ray") is not None


# ------------------------------------------------------------------------------------- landing of writes


def test_pack_and_land_put_files_and_folders_in_place(tmp_path: Path) -> None:
    home, away = tmp_path / "home", tmp_path / "away"
    (away / "logs" / "sub").mkdir(parents=True)
    (away / "logs" / "progress.csv").write_text("a,b\n1,2\n")
    (away / "logs" / "sub" / "events").write_bytes(b"\x00\x01")
    (away / "model.zip").write_bytes(b"zip")
    (home / "logs").mkdir(parents=True)
    (home / "logs" / "stale.csv").write_text("old")  # a folder is replaced whole, as it is away
    (home / "checkpoint.zip").write_bytes(b"ckpt")
    writes = {"logs": pack(away, "logs"), "checkpoint.zip": None, "model.zip": pack(away, "model.zip")}
    assert pack(away, "missing") is None
    land(home, writes)
    assert (home / "logs" / "progress.csv").read_text() == "a,b\n1,2\n"
    assert (home / "logs" / "sub" / "events").read_bytes() == b"\x00\x01"
    assert not (home / "logs" / "stale.csv").exists()
    assert (home / "model.zip").read_bytes() == b"zip" and not (home / "checkpoint.zip").exists()
    assert sorted(p.name for p in home.iterdir()) == ["logs", "model.zip"]  # no temporary left behind


def test_removals_land_only_after_the_writes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sb3_dora.backends as backends

    (tmp_path / "checkpoint.zip").write_bytes(b"ckpt")
    original, seen = backends.unpack, []

    def failing(root: Path, path: str, content: dict | None) -> None:
        seen.append(path)
        if path == "model.zip":
            raise OSError("disk full")
        original(root, path, content)

    monkeypatch.setattr(backends, "unpack", failing)
    with pytest.raises(OSError, match="disk full"):
        land(tmp_path, {"checkpoint.zip": None, "model.zip": {"file": b"zip"}})
    assert seen == ["model.zip"] and (tmp_path / "checkpoint.zip").read_bytes() == b"ckpt"


# ----------------------------------------------------------------------------------- jobs on the backends


def _write_job(root: Path, name: str, text: str, notify: Notify) -> None:
    """A job that reads ``input.txt``, reports progress, sends a file early and writes its result."""
    source = (root / "input.txt").read_text()
    notify.progress(2)
    (root / "early").mkdir(exist_ok=True)
    (root / "early" / f"{name}.txt").write_text(f"early {name}")
    notify.files([f"early/{name}.txt"])
    if text == "fail":
        raise RuntimeError(f"job {name} failed")
    if text == "interrupt":  # as a training or collection task that got SIGTERM stops, after its checkpoint
        raise KeyboardInterrupt(f"checkpoint written to {name}.zip")
    (root / f"{name}.out").write_text(f"{source} {text} threads={th.get_num_threads()}")


def _jobs(texts: dict[str, str]) -> list[Job]:
    return [
        Job(f"job {n}", _write_job, args=(n, t), reads=("input.txt",), writes=(f"early/{n}.txt", f"{n}.out"), units=5)
        for n, t in texts.items()
    ]


class _Bar:
    def __init__(self) -> None:
        self.n = 0

    def update(self, n: int) -> None:
        self.n += n


@pytest.mark.parametrize("backend", [SerialBackend(threads=1), ProcessBackend(threads=1, n_jobs=2)])
def test_local_backends_run_every_job_with_fixed_threads(backend, tmp_path: Path) -> None:
    (tmp_path / "input.txt").write_text("in")
    bar = _Bar()
    backend.run(tmp_path, _jobs({"a": "x", "b": "y"}), bar)
    assert (tmp_path / "a.out").read_text() == "in x threads=1" and (tmp_path / "b.out").read_text() == "in y threads=1"
    assert bar.n == 10  # each job's 5 units: 2 reported, 3 when it finished


def test_a_failing_job_raises_in_the_driver(tmp_path: Path) -> None:
    (tmp_path / "input.txt").write_text("in")
    with pytest.raises(RuntimeError, match="job b failed"):
        ProcessBackend(n_jobs=2).run(tmp_path, _jobs({"a": "x", "b": "fail"}))


def test_a_job_interrupted_in_its_worker_stops_the_run_with_its_message(tmp_path: Path) -> None:
    # A scheduler may signal one worker alone. Its job stopped with a KeyboardInterrupt, which the pool cannot send
    # back, so the driver waited for that job for ever; now the run stops, with the job's message.
    (tmp_path / "input.txt").write_text("in")
    outcome: dict[str, str] = {}

    def run() -> None:
        try:
            ProcessBackend(n_jobs=2).run(tmp_path, _jobs({"a": "x", "b": "interrupt"}))
        except KeyboardInterrupt as stop:
            outcome["stop"] = str(stop)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout=120)
    assert not thread.is_alive(), "the driver waited for the interrupted job"
    assert outcome == {"stop": "job b: checkpoint written to b.zip"}


def test_bad_backend_settings_are_named() -> None:
    with pytest.raises(ValueError, match="Unknown backend 'dask'"):
        make_backend("dask")
    with pytest.raises(ValueError, match="at least 1"):
        make_backend("local", n_jobs=0)
    with pytest.raises(ValueError, match="--ray-address needs --backend ray"):
        make_backend("local", ray_address="auto")
    assert isinstance(make_backend("local", n_jobs=1), SerialBackend)
    assert isinstance(make_backend("local", n_jobs=3), ProcessBackend)


def test_a_missing_ray_is_named_before_any_work(
    tiny_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else find_spec(name, *a))
    out = tmp_path / "run"
    args = ["run", "--preset", "tiny", "--config", str(tiny_config), "--out", str(out), "--backend", "ray"]
    assert main(args) == 1
    assert 'pip install "sb3-dora[ray]"' in capsys.readouterr().err
    assert not out.exists()


# ------------------------------------------------------------------------------ a tiny grid, every backend


#: TensorBoard's event files, named by their folder (their own names carry the time, the host and the process).
EVENTS = "tensorboard-events"


def _files(folder: Path) -> list[str]:
    """:return: the files under ``folder``, relative to it, TensorBoard's event files as ``FOLDER/EVENTS``."""
    names = (p.relative_to(folder) for p in folder.rglob("*") if p.is_file())
    return sorted(str(n.parent / EVENTS) if n.name.startswith("events.out.tfevents.") else str(n) for n in names)


def _scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """:return: the scalars TensorBoard shows of an event folder, tag -> (step, value)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder)).Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def _same_files(ours: Path, reference: Path) -> None:
    """The run folders hold the same data, models, logs (but wall time) and evaluations."""
    names = _files(reference)
    assert names == _files(ours)
    for name in names:
        if name.endswith(".png") or name == "run.json":
            continue  # the figures' bytes carry matplotlib metadata; run.json is compared by the settings check
        if name.endswith(EVENTS):
            assert _scalars((ours / name).parent) == _scalars((reference / name).parent), name
            continue
        if name.startswith("models/") and name.endswith(".zip"):
            a, b = DORA.load(ours / name).policy.state_dict(), DORA.load(reference / name).policy.state_dict()
            assert all(th.equal(a[k], b[k]) for k in b), name
        elif name.endswith("progress.csv"):
            # SB3's CSV orders new columns as a set does (by the process's hash seed): compare them sorted.
            a, b = pd.read_csv(ours / name), pd.read_csv(reference / name)
            columns = sorted(c for c in b.columns if not c.startswith("time/"))
            pd.testing.assert_frame_equal(a[columns], b[columns])
        elif name.startswith("data/") and name.endswith("sac_model.zip"):
            continue  # an SB3 zip stamps its files with the time; the arrays' checksum is in metadata.json
        elif name.endswith(".csv") or name.endswith(".json") or name.endswith(".md"):
            assert (ours / name).read_text() == (reference / name).read_text(), name


@pytest.fixture(scope="module")
def serial_grid(tiny_config: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("serial")
    pipeline.run(out, preset="tiny", config=tiny_config, n_jobs=1, progress_bar=False, methods=["dora", "cql"])
    return out


def test_processes_write_the_files_of_a_serial_run(serial_grid: Path, tiny_config: Path, tmp_path: Path) -> None:
    out = tmp_path / "processes"
    shutil.copytree(serial_grid, out, ignore=shutil.ignore_patterns("models", "logs", "eval", "figures", "*.md"))
    pipeline.run(out, preset="tiny", config=tiny_config, n_jobs=2, progress_bar=False, methods=["dora", "cql"])
    _same_files(out, serial_grid)


@pytest.mark.skipif(not HAS_RAY, reason="Ray is an optional extra: pip install 'sb3-dora[ray]'")
def test_ray_writes_the_files_of_a_serial_run(
    serial_grid: Path,
    tiny_config: Path,
    collected: Path,
    tiny_sac_config: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        # Jobs sent away, collection included: what comes back lands in the run folder.
        out = tmp_path / "ray"
        pipeline.run(out, preset="tiny", config=tiny_config, progress_bar=False, methods=["dora", "cql"], backend="ray")
        _same_files(out, serial_grid)

        # An interrupted collection task goes on from its checkpoint on Ray as it does here. The checkpoint's torch
        # generator is moved on, so that only a task that really went on from it gives these data.
        local, remote = tmp_path / "collection_local", tmp_path / "collection_ray"
        collect_until_a_step_fails(local, tiny_sac_config, 150, monkeypatch)
        ckpt = task_checkpoint_path(local, 0)
        model = load_task_state(ckpt)
        th.manual_seed(123)
        save_task_state(model, ckpt, read_task_settings(ckpt))
        shutil.copytree(local, remote)
        args = ("DoraPendulumGravity-v0",)
        kwargs = {"tasks": [0], "config": tiny_sac_config, "progress_bar": False}
        collect(*args, local, **kwargs)
        collect(*args, remote, backend=RayBackend(threads=1), **kwargs)
        checksums = [load_task_dataset(folder / "task_00").meta["checksum"] for folder in (local, remote, collected)]
        assert checksums[0] == checksums[1] != checksums[2]
        assert sorted(p.name for p in remote.iterdir()) == ["task_00"]  # the checkpoints removed at home

        # A job's early files (a training's checkpoints) land while it runs and stay when it then fails.
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        (tmp_path / "input.txt").write_text("in")
        with pytest.raises(RuntimeError, match="job b failed"):
            RayBackend(threads=1).run(tmp_path, _jobs({"a": "x", "b": "fail"}))
        assert (tmp_path / "early" / "b.txt").read_text() == "early b" and not (tmp_path / "b.out").exists()

        # A job asking for a GPU, or more CPUs than a node has, would wait for ever: refused before any job runs.
        gpu_job = [dataclasses.replace(job, gpus=1.0) for job in _jobs({"c": "x"})]
        with pytest.raises(ValueError, match=r"ask Ray for 1 GPU\(s\) each and no node of the local Ray has more "):
            RayBackend(threads=1).run(tmp_path, gpu_job)
        with pytest.raises(ValueError, match=r"ask Ray for 3 CPU\(s\) each.*more than 2: .*--device cpu"):
            RayBackend(threads=3).run(tmp_path, _jobs({"d": "x"}))
        with pytest.warns(UserWarning, match="they wait until the cluster has such a node"):
            RayBackend(threads=1, address="auto")._check_resources(ray, gpu_job)
        assert not (tmp_path / "early" / "c.txt").exists() and not (tmp_path / "early" / "d.txt").exists()
    finally:
        ray.shutdown()


@pytest.mark.skipif(not HAS_RAY, reason="Ray is an optional extra: pip install 'sb3-dora[ray]'")
def test_a_ray_the_backend_starts_keeps_the_commands_sigterm_handling(tmp_path: Path) -> None:
    # ray.init makes SIGTERM exit the process at once. The command's own handler (stop as on Ctrl-C: cancel the
    # tasks, land the checkpoints that came back, exit 130) must stay in place.
    import ray

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        (tmp_path / "input.txt").write_text("in")
        RayBackend(threads=1, num_cpus=1).run(tmp_path, _jobs({"a": "x"}))
        assert signal.getsignal(signal.SIGTERM) is handler
        assert (tmp_path / "a.out").read_text() == "in x threads=1"
    finally:
        signal.signal(signal.SIGTERM, previous)
