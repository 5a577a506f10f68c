"""Exported models: rl-zoo3's layout and its replay, the push to a Hugging Face Hub repo (its calls recorded, no
network) and the load from a Hub id through huggingface_hub's cache, offline."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from sb3_dora import DORA, pipeline
from sb3_dora.export import export_model, load_exported, push_to_hub
from sb3_dora.zoo import main as zoo

ENV = "DoraPendulumGravity-v0"


@pytest.fixture(scope="module")
def exported(finished_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The export's folder (``OUT``) of the tiny run's dora model of seed 0; tests copy it before changing it."""
    out = tmp_path_factory.mktemp("exported")
    export_model(finished_run, "dora", 0, out)
    return out


def test_a_model_exported_in_rl_zoo3s_layout_loads_back_and_replays(
    finished_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("rl_zoo3", reason='the rl-zoo3 integration is an extra: pip install "sb3-dora[zoo]"')
    import yaml

    env = ENV
    shared = tmp_path / "shared"
    zoo(["export", "--run", str(finished_run), "--method", "dora", "--seed", "0", "--out", str(shared)])
    folder = shared / "dora" / f"{env}_1"
    assert sorted(p.name for p in folder.iterdir()) == sorted([f"{env}.zip", env, "README.md", "results.csv"])
    config = yaml.safe_load((folder / env / "config.yml").read_text())  # plain YAML: no tags, no objects
    assert config["method"] == "dora" and config["seed"] == 0 and config["encoder_steps"] == 40
    card = (folder / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: stable-baselines3\n") and "sb3-dora" in card
    results = pd.read_csv(folder / "results.csv")
    assert set(results["seed"]) == {0} and set(results["method"]) == {"dora"}
    iid = results.loc[results["protocol"] == "iid", "normalized_return"].mean()
    assert f"| iid | {int((results['protocol'] == 'iid').sum())} | {iid:.1f} |" in card

    original, loaded = DORA.load(pipeline.model_path(finished_run, "dora", 0)), load_exported(shared)
    obs = np.linspace(-0.5, 0.5, original.observation_space.shape[0], dtype=np.float32)[None]
    assert np.array_equal(original.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    assert isinstance(load_exported(folder), DORA)
    capsys.readouterr()
    zoo(["enjoy", "--env", env, "-f", str(shared), "--exp-id", "1", "--no-render", "-n", "60", "--device", "cpu"])
    assert "Mean reward" in capsys.readouterr().out  # rl-zoo3's replay of the exported folder
    with pytest.raises(SystemExit, match=r"no trained model of method 'nope'.*sb3-dora train --out"):
        zoo(["export", "--run", str(finished_run), "--method", "nope", "--out", str(tmp_path / "x")])
    with pytest.raises(ValueError, match="holds 0 exported models"):
        load_exported(tmp_path)


def _record_hub_calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """Replace ``HfApi.create_repo`` and ``upload_folder`` by fakes that record their arguments, and, for the
    upload, the files huggingface_hub's own pattern filter selects of the folder (what the repo would get).

    :return: the record: ``token``, ``create_repo`` (its arguments), ``upload_folder`` and ``files`` (each
        uploaded path in the repo and its bytes)
    """
    huggingface_hub = pytest.importorskip("huggingface_hub")
    from huggingface_hub.utils import filter_repo_objects

    calls: dict[str, Any] = {}

    def create_repo(self: Any, repo_id: str, **kwargs: Any) -> Any:
        calls["token"], calls["create_repo"] = self.token, {"repo_id": repo_id, **kwargs}
        return huggingface_hub.RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(self: Any, **kwargs: Any) -> None:
        calls["upload_folder"] = kwargs
        folder = Path(kwargs["folder_path"])
        local = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
        chosen = filter_repo_objects(local, allow_patterns=kwargs.get("allow_patterns"))
        calls["files"] = {path: (folder / path).read_bytes() for path in chosen}

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", create_repo)
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
    return calls


def test_push_refuses_an_incomplete_export_before_any_network_call(
    exported: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    huggingface_hub = pytest.importorskip("huggingface_hub")

    def no_network(*args: Any, **kwargs: Any) -> None:
        pytest.fail("push_to_hub reached the Hub with a folder it should have refused")

    monkeypatch.setattr(huggingface_hub, "HfApi", no_network)
    for name in ("create_repo", "upload_folder", "create_commit"):
        monkeypatch.setattr(huggingface_hub.hf_api.HfApi, name, no_network)
    out = tmp_path / "out"
    shutil.copytree(exported, out)
    experiment = out / "dora" / f"{ENV}_1"
    (experiment / "README.md").unlink()
    (experiment / ENV / "config.yml").unlink()
    push = ["push", "--folder", str(out), "--repo-id", "user/dora-pendulum"]
    export = "python -m sb3_dora.zoo export --run RUN --method METHOD --seed SEED --out"
    with pytest.raises(SystemExit) as refusal:
        zoo(push)
    message = str(refusal.value)
    assert message.startswith(f"python -m sb3_dora.zoo push: error: {experiment} is an incomplete export")
    assert f"lacks {ENV}/config.yml (its settings), README.md (the model card)" in message
    assert message.endswith(f"Export the model again with `{export} {out}`.")
    (experiment / f"{ENV}.zip").unlink()
    with pytest.raises(ValueError, match=rf"lacks {ENV}\.zip \(the model\), {ENV}/config\.yml"):
        push_to_hub(experiment, "user/dora-pendulum")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=re.escape(f"holds no exported model: write one with `{export} {empty}`.")):
        push_to_hub(empty, "user/dora-pendulum")
    with pytest.raises(ValueError, match="is no folder: export a model there first"):
        push_to_hub(tmp_path / "missing", "user/dora-pendulum")
    shutil.copytree(exported / "dora" / f"{ENV}_1", out / "dora" / "DoraCheetahVel-v0_1")
    with pytest.raises(ValueError, match=r"holds 2 exported models \(DoraCheetahVel-v0, DoraPendulumGravity-v0\)"):
        push_to_hub(out, "user/dora-pendulum")
    for repo_id, reason in [("dora-pendulum", "not of the form USER/NAME"), ("user/dora--pendulum", "--")]:
        with pytest.raises(SystemExit, match=f"'{repo_id}' is no Hub repo id .*{reason}"):
            zoo(["push", "--folder", str(exported), "--repo-id", repo_id])


def test_push_uploads_the_export_to_the_top_of_the_repo(
    exported: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from huggingface_hub.utils import filter_repo_objects

    calls = _record_hub_calls(monkeypatch)
    out = tmp_path / "out"
    shutil.copytree(exported, out)
    experiment = out / "dora" / f"{ENV}_1"
    (experiment / "notes.txt").write_text("not part of the export")  # what else lies there stays local
    (experiment / f".{ENV}.zip.tmp123").write_bytes(b"an interrupted write")
    url = push_to_hub(out, "user/dora-pendulum", token="hf_secret", private=True, commit_message="first model")
    assert url == "https://huggingface.co/user/dora-pendulum" and calls["token"] == "hf_secret"
    assert calls["create_repo"] == {
        "repo_id": "user/dora-pendulum",
        "repo_type": "model",
        "private": True,
        "exist_ok": True,
    }
    upload = calls["upload_folder"]
    assert upload["repo_id"] == "user/dora-pendulum" and Path(upload["folder_path"]) == experiment
    assert upload["commit_message"] == "first model" and upload["repo_type"] == "model"
    # The experiment folder's files go to the top of the repo, where the Hub shows the card.
    assert sorted(calls["files"]) == sorted([f"{ENV}.zip", f"{ENV}/config.yml", "README.md", "results.csv"])
    for path, data in calls["files"].items():
        assert data == (experiment / path).read_bytes()
    assert calls["files"]["README.md"].startswith(b"---\nlibrary_name: stable-baselines3\n")
    # An earlier push's model, settings and results go in the same commit: the repo holds one model.
    remote = [f"{ENV}.zip", "Old-v0.zip", "Old-v0/config.yml", "results.csv", ".gitattributes", "replay.mp4"]
    deleted = set(filter_repo_objects(remote, allow_patterns=upload["delete_patterns"]))
    assert deleted == {f"{ENV}.zip", "Old-v0.zip", "Old-v0/config.yml", "results.csv"}
    # The command line: the experiment folder given directly, the default visibility, the URL printed.
    capsys.readouterr()
    zoo(["push", "--folder", str(exported / "dora" / f"{ENV}_1"), "--repo-id", "org/other"])
    assert calls["create_repo"]["private"] is False and calls["token"] is None
    assert "pushed: https://huggingface.co/org/other" in capsys.readouterr().out


def _cache_repo(cache: Path, repo_id: str, files: dict[str, bytes]) -> str:
    """Lay out a model repo in huggingface_hub's cache as a download leaves it: ``models--USER--NAME/blobs``
    holding the contents, ``snapshots/COMMIT/...`` relative links to them, and ``refs/main`` naming the commit.

    :return: the commit hash
    """
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    commit = hashlib.sha1(repo_id.encode()).hexdigest()
    for path, data in files.items():
        blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
        blob.parent.mkdir(parents=True, exist_ok=True)
        blob.write_bytes(data)
        link = repo / "snapshots" / commit / path
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(os.path.relpath(blob, link.parent))
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)  # no newline: huggingface_hub reads the file as the hash
    return commit


def test_load_exported_from_a_hub_id_offline(
    exported: Path, finished_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    huggingface_hub = pytest.importorskip("huggingface_hub")
    calls = _record_hub_calls(monkeypatch)
    push_to_hub(exported, "user/dora-pendulum")  # what the repo holds after a push
    home = tmp_path / "hf"
    cache = home / "hub"
    commit = _cache_repo(cache, "user/dora-pendulum", calls["files"])
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(home))
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    # huggingface_hub reads those variables once, when it is imported (maybe by an earlier test): set its values.
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HOME", str(home))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.chdir(tmp_path)  # no local folder named user/dora-pendulum

    loaded = load_exported("user/dora-pendulum", device="cpu")
    original = DORA.load(pipeline.model_path(finished_run, "dora", 0), device="cpu")
    assert isinstance(loaded, DORA)
    dim = original.observation_space.shape[0]
    obs = np.stack([np.linspace(-0.5, 0.5, dim), np.linspace(1.0, -1.0, dim), np.zeros(dim)]).astype(np.float32)
    assert np.array_equal(original.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    snapshot = cache / "models--user--dora-pendulum" / "snapshots" / commit
    assert Path(huggingface_hub.snapshot_download("user/dora-pendulum")) == snapshot.resolve()  # from the cache
    # Offline, a repo the cache does not hold is refused with the way out, and without trying the network.
    with pytest.raises(
        ValueError,
        match=r"user/elsewhere is no existing folder, and the Hub gave no model repo.*"
        r"HF_HUB_OFFLINE=1\) only a repo already downloaded loads",
    ) as refusal:
        load_exported("user/elsewhere")
    assert isinstance(refusal.value.__cause__.__cause__, huggingface_hub.errors.OfflineModeIsEnabled)
    # A local folder of that name wins over the Hub (whose cache no longer has the repo).
    shutil.rmtree(cache)
    shutil.copytree(exported, tmp_path / "user" / "dora-pendulum")
    assert isinstance(load_exported("user/dora-pendulum"), DORA)
    for source, match in [
        ("no such folder", "is neither an existing folder nor a Hub repo id"),
        ("runs/shared/dora", "is neither an existing folder nor a Hub repo id"),
        ("user/bad..name", r"nor a valid Hub repo id \(Cannot have -- or \.\."),
        (Path("user/elsewhere"), "user/elsewhere does not exist: give the folder of an export"),
    ]:
        with pytest.raises(ValueError, match=match):
            load_exported(source)
