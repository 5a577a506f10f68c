"""Files that name code: models, checkpoints and configs are read without running what a crafted one names."""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from conftest import TINY_DORA, collect_until_a_step_fails

from sb3_dora import DORA, ContextEncoder
from sb3_dora.data.collect import collect
from sb3_dora.data.sac_checkpoint import load_task_state, task_checkpoint_path
from sb3_dora.encoders.base import import_encoder, resolve_encoder_class
from sb3_dora.trust import UntrustedFileError, restricted_loads


class _OpensAFile:
    """Unpickled, it calls ``open(path, "w")``: a visible effect that a reader must not let happen."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple:
        return open, (str(self.path), "w")


def _with_field(model_zip: Path, out: Path, field: str, payload: object) -> Path:
    """A copy of an SB3 zip whose ``data`` field ``field`` is ``payload`` pickled, as SB3 writes such fields."""
    with zipfile.ZipFile(model_zip) as source, zipfile.ZipFile(out, "w") as target:
        for name in source.namelist():
            content = source.read(name)
            if name == "data":
                data = json.loads(content)
                data[field] = {":type:": "crafted", ":serialized:": base64.b64encode(pickle.dumps(payload)).decode()}
                content = json.dumps(data).encode()
            target.writestr(name, content)
    return out


def test_a_model_field_that_names_code_is_refused_before_it_runs(trained_dora: DORA, tmp_path: Path) -> None:
    trained_dora.save(tmp_path / "model.zip")
    marker = tmp_path / "ran"
    crafted = _with_field(tmp_path / "model.zip", tmp_path / "crafted.zip", "_random_state", _OpensAFile(marker))
    with pytest.raises(UntrustedFileError, match=r"crafted.zip \(field '_random_state'\) names (io|builtins).open"):
        DORA.load(crafted, device="cpu")
    assert not marker.exists()
    DORA.load(crafted, device="cpu", trusted=True)  # SB3's unpickling: what the flag says it does
    assert marker.exists()


def test_a_tensor_whose_bytes_hide_another_pickle_is_refused(tmp_path: Path) -> None:
    # A tensor's storage is pickled as torch.storage._load_from_bytes(bytes), which torch reads with
    # weights_only=False: the bytes could be a torch file of anything. Here they are read as weights only.
    marker = tmp_path / "ran"
    hidden = io.BytesIO()
    th.save(_OpensAFile(marker), hidden)

    class _Storage:
        def __reduce__(self) -> tuple:
            return th.storage._load_from_bytes, (hidden.getvalue(),)

    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        restricted_loads(pickle.dumps(_Storage()), "a crafted tensor")
    assert not marker.exists()
    real = th.arange(3.0)
    assert th.equal(restricted_loads(pickle.dumps(real), "a tensor"), real)  # tensors themselves still load


def test_the_types_these_files_hold_load_and_nothing_else(tmp_path: Path) -> None:
    generator = np.random.default_rng(3)
    generator.random()
    state = {"numpy": generator, "array": np.arange(4), "torch": th.get_rng_state(), "python": (3, (1, 2), None)}
    again = restricted_loads(pickle.dumps(state), "states")
    assert again["numpy"].random() == generator.random()
    assert np.array_equal(again["array"], state["array"]) and th.equal(again["torch"], state["torch"])
    for refused in (print, eval, getattr, zipfile.ZipFile, th.save):
        with pytest.raises(UntrustedFileError, match="not among the types"):
            restricted_loads(pickle.dumps(refused), "a pickle")


def test_a_collection_checkpoint_whose_env_names_code_stops_the_resume_and_is_kept(
    tiny_sac_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "data"
    collect_until_a_step_fails(out, tiny_sac_config, 150, monkeypatch)
    ckpt = task_checkpoint_path(out, 0)
    assert load_task_state(ckpt, device="cpu").num_timesteps == 120  # a genuine checkpoint loads untrusted
    marker = tmp_path / "ran"
    with zipfile.ZipFile(ckpt) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    entries["env.pkl"] = pickle.dumps(_OpensAFile(marker))
    with zipfile.ZipFile(ckpt, "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)
    crafted = ckpt.read_bytes()
    with pytest.raises(UntrustedFileError, match=r"task_00.zip \(env.pkl\) names (io|builtins).open.*delete .*task_00"):
        collect("DoraPendulumGravity-v0", out, tasks=[0], config=tiny_sac_config, progress_bar=False)
    assert not marker.exists()
    assert ckpt.read_bytes() == crafted  # not replaced by a fresh training: the user decides


def test_a_config_cannot_make_the_process_import_a_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    package = tmp_path / "pkg"
    package.mkdir()
    marker = tmp_path / "imported"
    (package / "side_effect_encoders.py").write_text(
        f"from pathlib import Path\nPath({str(marker)!r}).touch()\n"
        "from sb3_dora.encoders.no_context import NoContextEncoder\n"
        "class SideEffectEncoder(NoContextEncoder):\n    pass\n"
    )
    monkeypatch.syspath_prepend(str(package))
    monkeypatch.delenv("SB3_DORA_ENCODERS", raising=False)
    with pytest.raises(
        ValueError, match=r"'side_effect_encoders.SideEffectEncoder' is not a defined encoder.*--encoder"
    ):
        resolve_encoder_class("side_effect_encoders.SideEffectEncoder")
    assert not marker.exists() and "side_effect_encoders" not in sys.modules
    # Named on the command line (--encoder module:Class), it is imported, and configs then name it by its name.
    imported = import_encoder("side_effect_encoders:SideEffectEncoder")
    assert marker.exists()
    assert resolve_encoder_class("SideEffectEncoder") is imported
    with pytest.raises(ValueError, match="module:Class"):
        import_encoder("side_effect_encoders.SideEffectEncoder")
    # A job's process (a fresh interpreter that inherits the environment) finds it by name too.
    job = subprocess.run(
        [
            sys.executable,
            "-c",
            "from sb3_dora.encoders.base import resolve_encoder_class as r; print(r('SideEffectEncoder').__module__)",
        ],
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(package), *sys.path])},
        capture_output=True,
        text=True,
        check=False,
    )
    assert job.stdout.strip() == "side_effect_encoders", job.stderr


class ModuleLevelEncoder(ContextEncoder):
    """An encoder of the user's own, defined at a module's top level: mean of the window's last token."""

    def __init__(self, observation_space, action_space, history_len: int = 8, latent_dim: int = 2) -> None:
        super().__init__(observation_space, action_space, history_len, latent_dim)
        self.linear = th.nn.Linear(self.token_dim, latent_dim)

    def forward(self, windows: th.Tensor) -> th.Tensor:
        return self.linear(windows[:, -1])

    def representation_loss(self, windows: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, dict]:
        z = self(windows)
        return z.pow(2).mean(), {}


def test_a_model_of_a_users_encoder_loads_once_its_class_is_defined(random_collected: Path, tmp_path: Path) -> None:
    kwargs = {
        **TINY_DORA,
        "encoder_steps": 2,
        "policy_kwargs": dict(net_arch=[8], context_encoder_class=ModuleLevelEncoder),
    }
    model = DORA(dataset=random_collected, **kwargs).learn(2)
    model.save(tmp_path / "mine.zip")
    obs = np.zeros((1, *model.observation_space.shape), dtype=np.float32)
    loaded = DORA.load(tmp_path / "mine.zip", device="cpu")  # the class is defined here: the file may name it
    assert type(loaded.policy.context_encoder) is ModuleLevelEncoder
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])

    class DefinedInAFunction(ModuleLevelEncoder):  # pickled by value: its code is in the file
        pass

    kwargs["policy_kwargs"] = dict(net_arch=[8], context_encoder_class=DefinedInAFunction)
    DORA(dataset=random_collected, **kwargs).learn(2).save(tmp_path / "local.zip")
    with pytest.raises(UntrustedFileError, match=r"field 'policy_kwargs'.*trusted=True"):
        DORA.load(tmp_path / "local.zip", device="cpu")
    assert DORA.load(tmp_path / "local.zip", device="cpu", trusted=True).policy.context_encoder is not None


def test_a_saved_model_pickles_only_what_sb3_itself_pickles(trained_dora: DORA, tmp_path: Path) -> None:
    # The random states are JSON; the policy class and the spaces are SB3's own pickled fields.
    trained_dora.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        data = json.loads(archive.read("data"))
    pickled = sorted(k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v)
    assert pickled == ["action_space", "observation_space", "policy_class"]
    assert data["_random_state"]["numpy"]["bit_generator"] == "PCG64" and len(data["_random_state"]["torch"]) > 0


def test_a_model_saved_by_an_earlier_version_loads_and_trains_on(trained_dora: DORA, tmp_path: Path) -> None:
    # Earlier versions pickled the random states (a torch tensor among them); they are read by the restricted
    # reader, and the loaded model restores them as before.
    trained_dora.save(tmp_path / "model.zip")
    th.manual_seed(123)
    state = {"numpy": np.random.default_rng(5).bit_generator.state, "torch": th.get_rng_state(), "cuda": None}
    old = _with_field(tmp_path / "model.zip", tmp_path / "old.zip", "_random_state", state)
    loaded = DORA.load(old, device="cpu", dataset=trained_dora.dataset)
    th.manual_seed(0)
    loaded._restore_random_state()
    assert th.equal(th.get_rng_state(), state["torch"])
    assert loaded._rng.bit_generator.state == state["numpy"]
    loaded.learn(2, reset_num_timesteps=False)
    assert loaded.num_timesteps == trained_dora.num_timesteps + 2
