"""Prompt-DT's transformer layer on CPUs: torch's layer's values and gradients, and its dropout built by hand."""

from __future__ import annotations

import math

import pytest
import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_dora.kernels.dropout import CpuDropout, keep_mask
from sb3_dora.kernels.transformer import CpuTransformerEncoderLayer

WIDTH, INNER, BATCH, LENGTH = 16, 32, 3, 7


def layers(heads: int, p: float) -> tuple[CpuTransformerEncoderLayer, nn.TransformerEncoderLayer]:
    th.manual_seed(0)
    kwargs = dict(activation="relu", batch_first=True, norm_first=True)
    ours = CpuTransformerEncoderLayer(WIDTH, heads, INNER, p, **kwargs)
    ours.dropout, ours.dropout1, ours.dropout2 = CpuDropout(p), CpuDropout(p), CpuDropout(p)
    torch_layer = nn.TransformerEncoderLayer(WIDTH, heads, INNER, p, **kwargs)
    torch_layer.load_state_dict(ours.state_dict())
    return ours.train(), torch_layer.train()


def causal_mask(heads: int) -> th.Tensor:
    """As nn.TransformerEncoder hands it to its layers: float, -inf where not attended, one per sequence and head."""
    allowed = th.ones(LENGTH, LENGTH, dtype=th.bool).tril()
    return th.zeros(BATCH * heads, LENGTH, LENGTH).masked_fill_(~allowed, -th.inf)


def run(layer: nn.Module, x: th.Tensor, mask: th.Tensor | None) -> tuple[th.Tensor, th.Tensor, list[th.Tensor]]:
    """The output, and the gradients of a weighted sum of it for the input and each parameter."""
    layer.zero_grad()
    x = x.clone().requires_grad_()
    y = layer(x, src_mask=mask)
    (y * th.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
    return y.detach(), x.grad, [q.grad for q in layer.parameters()]


def assert_same(a: tuple, b: tuple, atol: float) -> None:
    th.testing.assert_close(a[0], b[0], rtol=0, atol=atol)
    th.testing.assert_close(a[1], b[1], rtol=0, atol=atol)
    for ours, theirs in zip(a[2], b[2], strict=True):
        th.testing.assert_close(ours, theirs, rtol=0, atol=atol)


@pytest.mark.parametrize("heads", [1, 2])
@pytest.mark.parametrize("mask", ["none", "per sequence", "shared"])
def test_without_dropout_it_gives_torchs_values_and_gradients(heads: int, mask: str) -> None:
    ours, torch_layer = layers(heads, 0.0)
    masks = {"none": None, "per sequence": causal_mask(heads), "shared": causal_mask(heads)[0]}
    x = th.randn(BATCH, LENGTH, WIDTH)
    assert_same(run(ours, x, masks[mask]), run(torch_layer, x, masks[mask]), atol=1e-5)


def test_with_dropout_it_is_the_layer_written_out_with_the_same_masks() -> None:
    heads, p = 2, 0.25  # 0.25 * 2**15 is an integer: the masks' rate is p itself
    ours, _ = layers(heads, p)
    x, mask = th.randn(BATCH, LENGTH, WIDTH), causal_mask(heads)
    th.manual_seed(3)
    result = run(ours, x, mask)

    # The masks in the order the layer draws them: attention weights, attention output, feed-forward hidden
    # units, feed-forward output.
    th.manual_seed(3)
    size = WIDTH // heads
    shapes = [(BATCH * heads, LENGTH, LENGTH), (BATCH, LENGTH, WIDTH), (BATCH * LENGTH, INNER), (BATCH, LENGTH, WIDTH)]
    keeps = [keep_mask(shape, p).float() / (1 - p) for shape in shapes]
    assert all(0 < (k == 0).float().mean() < 0.5 for k in keeps)  # every mask drops some elements

    def by_hand(x: th.Tensor) -> th.Tensor:
        attention = ours.self_attn
        h = F.layer_norm(x, (WIDTH,), ours.norm1.weight, ours.norm1.bias, ours.norm1.eps)
        q, k, v = (h @ attention.in_proj_weight.T + attention.in_proj_bias).chunk(3, dim=-1)
        per_head = [t.reshape(BATCH, LENGTH, heads, size).transpose(1, 2).reshape(-1, LENGTH, size) for t in (q, k, v)]
        q, k, v = per_head
        weights = th.softmax(q @ k.transpose(1, 2) / math.sqrt(size) + mask, dim=-1) * keeps[0]
        out = (weights @ v).reshape(BATCH, heads, LENGTH, size).transpose(1, 2).reshape(BATCH, LENGTH, WIDTH)
        x = x + (out @ attention.out_proj.weight.T + attention.out_proj.bias) * keeps[1]
        h = F.layer_norm(x, (WIDTH,), ours.norm2.weight, ours.norm2.bias, ours.norm2.eps).reshape(-1, WIDTH)
        hidden = th.relu(h @ ours.linear1.weight.T + ours.linear1.bias) * keeps[2]
        out = (hidden @ ours.linear2.weight.T + ours.linear2.bias).reshape(BATCH, LENGTH, WIDTH)
        return x + out * keeps[3]

    ours.zero_grad()
    leaf = x.clone().requires_grad_()
    y = by_hand(leaf)
    (y * th.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
    assert_same(result, (y.detach(), leaf.grad, [q.grad for q in ours.parameters()]), atol=1e-5)


def test_in_bfloat16_it_stays_near_torchs_layer_and_its_gradients_reach_the_float32_weights() -> None:
    ours, torch_layer = layers(1, 0.0)
    x, mask = th.randn(BATCH, LENGTH, WIDTH), causal_mask(1)
    with th.autocast("cpu", dtype=th.bfloat16):
        result = run(ours, x, mask)
        reference = run(torch_layer, x, mask)
    assert all(g.dtype == th.float32 and g.isfinite().all() for g in result[2])
    scale = reference[0].abs().max()
    assert (result[0] - reference[0]).abs().max() < 0.02 * scale  # bfloat16's rounding, not another function
    for ours_grad, torch_grad in zip(result[2], reference[2], strict=True):
        assert (ours_grad - torch_grad).abs().max() <= 0.05 * torch_grad.abs().max() + 1e-3


def test_evaluation_and_a_key_padding_mask_take_torchs_path(monkeypatch: pytest.MonkeyPatch) -> None:
    ours, torch_layer = layers(1, 0.1)
    x = th.randn(BATCH, LENGTH, WIDTH)
    ours.eval(), torch_layer.eval()
    assert th.equal(ours(x, src_mask=causal_mask(1)), torch_layer(x, src_mask=causal_mask(1)))
    ours.train()
    padding = th.zeros(BATCH, LENGTH, dtype=th.bool)
    padding[:, -1] = True
    calls = []
    monkeypatch.setattr(nn.MultiheadAttention, "forward", lambda self, *a, **k: calls.append(1) or (a[0], None))
    ours(x, src_key_padding_mask=padding)
    assert calls == [1]


def test_only_relu_and_batch_first() -> None:
    with pytest.raises(ValueError, match="activation='relu' and batch_first=True"):
        CpuTransformerEncoderLayer(WIDTH, 1, INNER, 0.1, activation="gelu", batch_first=True)
