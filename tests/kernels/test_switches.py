"""Each CPU speed-up's switch: ``SB3_DORA_KERNELS_OFF`` turns it off, and the plain torch path then computes what
the speed-up computes."""

from __future__ import annotations

import pytest
import torch as th
from torch import nn

from sb3_dora import kernels
from sb3_dora.dora.policies import EnsembleCritic
from sb3_dora.kernels.bits import relu_
from sb3_dora.kernels.dropout import CpuDropout
from sb3_dora.kernels.transformer import CpuTransformerEncoderLayer


def test_the_variable_names_speed_ups_or_all(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(kernels.OFF_VARIABLE, raising=False)
    assert all(kernels.enabled(name) for name in kernels.KERNELS)
    monkeypatch.setenv(kernels.OFF_VARIABLE, "fused_critic, cpu_dropout")
    assert kernels.disabled() == {"fused_critic", "cpu_dropout"} and kernels.enabled("int_relu")
    monkeypatch.setenv(kernels.OFF_VARIABLE, "all")
    assert not any(kernels.enabled(name) for name in kernels.KERNELS)


def test_an_unknown_name_says_which_names_there_are(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(kernels.OFF_VARIABLE, "fused_critics")
    with pytest.raises(ValueError, match=r"unknown speed-ups \['fused_critics'\].*fused_critic"):
        kernels.enabled("fused_critic")
    with pytest.raises(KeyError, match="No speed-up named 'fast'"):
        kernels.enabled("fast")


def test_int_relu_off_is_torchs_relu(monkeypatch: pytest.MonkeyPatch) -> None:
    negative_nan = th.tensor([-float("nan"), -1.0, 2.0])  # the one input where the integer clamp differs
    assert relu_(negative_nan.clone()).tolist() == [0.0, 0.0, 2.0]
    monkeypatch.setenv(kernels.OFF_VARIABLE, "int_relu")
    out = relu_(negative_nan.clone())
    assert th.isnan(out[0]) and out[1:].tolist() == [0.0, 2.0]


def _critic_values_and_gradients() -> tuple[th.Tensor, list[th.Tensor]]:
    th.manual_seed(0)
    critic = EnsembleCritic(5, [16, 16], n_critics=2)
    x = th.randn(32, 5)
    q = critic(x)
    (q * th.arange(1.0, 3.0).unsqueeze(1)).sum().backward()
    return q.detach(), [p.grad for p in critic.parameters()]


def test_fused_critic_off_gives_the_same_values_and_gradients(monkeypatch: pytest.MonkeyPatch) -> None:
    fused_q, fused_grads = _critic_values_and_gradients()
    monkeypatch.setenv(kernels.OFF_VARIABLE, "fused_critic")
    plain_q, plain_grads = _critic_values_and_gradients()
    assert th.equal(fused_q, plain_q)  # float32: the same kernels in the same order, bit for bit
    for fused, plain in zip(fused_grads, plain_grads, strict=True):
        assert th.allclose(fused, plain, atol=1e-6)


def test_cpu_dropout_off_is_torchs_dropout(monkeypatch: pytest.MonkeyPatch) -> None:
    dropout = CpuDropout(0.5).train()
    x = th.ones(1000)
    monkeypatch.setenv(kernels.OFF_VARIABLE, "cpu_dropout")
    th.manual_seed(3)
    ours = dropout(x)
    th.manual_seed(3)
    assert th.equal(ours, nn.functional.dropout(x, 0.5, training=True))


def test_cpu_transformer_off_is_torchs_layer(monkeypatch: pytest.MonkeyPatch) -> None:
    options = dict(d_model=8, nhead=2, dim_feedforward=16, dropout=0.2, batch_first=True, norm_first=True)
    th.manual_seed(0)
    ours = CpuTransformerEncoderLayer(**options).train()
    torchs = nn.TransformerEncoderLayer(**options).train()
    torchs.load_state_dict(ours.state_dict())
    x = th.randn(3, 5, 8)
    monkeypatch.setenv(kernels.OFF_VARIABLE, "cpu_transformer")
    th.manual_seed(1)
    off = ours(x)
    th.manual_seed(1)
    assert th.equal(off, torchs(x))
