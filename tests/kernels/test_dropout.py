"""Prompt-DT's CPU dropout: its mask built by hand from the same random draws, its rate, its scaling and gradient."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_dora.kernels import dropout
from sb3_dora.kernels.bits import SIGNED_VIEWS
from sb3_dora.kernels.dropout import LEVELS, CpuDropout, keep_bits, keep_mask, mask_bits


def test_the_mask_is_four_fifteen_bit_levels_per_64_bit_draw_by_hand() -> None:
    p, shape = 0.1, (3, 5)  # 15 elements: 4 draws, the last one's fourth quarter unused
    th.manual_seed(7)
    seed = int(th.randint(0, 2**63 - 1, (), dtype=th.int64))  # one draw of torch's generator seeds NumPy's
    draws = [int(v) for v in np.random.PCG64DXSM(seed).random_raw(4)]
    threshold = round(p * LEVELS)  # 3277
    expected = []
    for value in draws:
        for quarter in range(4):  # little-endian: the low 16 bits are the first element
            expected.append(((value >> (16 * quarter)) & 0x7FFF) >= threshold)
    th.manual_seed(7)
    mask = keep_mask(shape, p)
    assert mask.dtype == th.bool and mask.shape == shape
    assert mask.flatten().tolist() == expected[:15]


def test_the_mask_keeps_each_element_with_the_quantised_probability() -> None:
    th.manual_seed(0)
    n, p = 1 << 20, 0.1
    mask = keep_mask((n,), p)
    keep = 1 - round(p * LEVELS) / LEVELS  # 0.899994
    tolerance = 4 * (keep * (1 - keep) / (n / 4)) ** 0.5
    # Every quarter of the 64-bit draws keeps at the same rate.
    for quarter in range(4):
        assert abs(mask[quarter::4].float().mean().item() - keep) < tolerance
    assert keep_mask((1000,), 0.0).all()
    assert not keep_mask((1000,), 1.0).any()


def test_cpu_dropout_scales_the_kept_elements_and_masks_the_gradient() -> None:
    th.manual_seed(1)
    x = th.randn(64, 33, requires_grad=True)
    dropout = CpuDropout(0.25).train()
    y = dropout(x)
    kept = y != 0
    assert 0 < kept.float().mean().item() < 1
    th.testing.assert_close(y[kept], x[kept] / 0.75, rtol=0, atol=1e-6)
    y.sum().backward()
    assert th.equal(x.grad, kept.float() / 0.75)
    # Evaluation, p = 0: the input itself; p = 1: zeros.
    assert dropout.eval()(x) is x
    assert CpuDropout(0.0).train()(x) is x
    assert not CpuDropout(1.0).train()(x).any()


def test_in_bfloat16_the_scale_is_applied_as_a_float32_scalar_like_atens_dropout() -> None:
    th.manual_seed(2)
    x = th.randn(4096).bfloat16()
    y = CpuDropout(0.1).train()(x)
    kept = y != 0
    # x * (1 / 0.9) rounded once to bfloat16, not x * bfloat16(1 / 0.9) = x * 1.109375.
    assert th.equal(y[kept], (x[kept].float() * (1 / 0.9)).bfloat16())
    assert y.dtype == th.bfloat16


def test_in_place_and_off_the_cpu() -> None:
    th.manual_seed(3)
    x = th.randn(100)
    out = CpuDropout(0.5, inplace=True).train()(x)
    assert out.data_ptr() == x.data_ptr()
    meta = th.empty(8, 8, device="meta")
    assert CpuDropout(0.1).train()(meta).device.type == "meta"  # nn.Dropout's path


@pytest.mark.parametrize("p", [0.1, 0.5])
def test_the_same_seed_gives_the_same_mask(p: float) -> None:
    th.manual_seed(5)
    first = keep_mask((17, 9), p)
    th.manual_seed(5)
    assert th.equal(first, keep_mask((17, 9), p))
    assert not th.equal(first, keep_mask((17, 9), p))  # each mask draws its seed from torch's generator
    # Off the CPU the draws are the device generator's (here the meta device's, which has no values).
    assert keep_mask((17, 9), p, "meta").device.type == "meta"


@pytest.mark.parametrize("dtype", [th.bfloat16, th.float32, th.float64])
@pytest.mark.parametrize("p", [0.0, 0.1, 0.5, 1.0])
def test_keep_bits_are_the_masks_elements_as_all_ones_or_zeros(dtype: th.dtype, p: float) -> None:
    th.manual_seed(11)
    mask = keep_mask((37, 5), p)
    th.manual_seed(11)
    bits = keep_bits((37, 5), p, dtype)
    assert bits.dtype == SIGNED_VIEWS[dtype] and bits.shape == (37, 5)
    assert th.equal(bits, th.where(mask, -1, 0).to(bits.dtype))  # -1: every bit set
    x = th.randn(37, 5, dtype=dtype)
    masked = mask_bits(x, bits)
    assert th.equal(masked[mask], x[mask])
    assert masked[~mask].view(SIGNED_VIEWS[dtype]).eq(0).all()  # +0.0, also where x was negative


def test_the_threshold_is_exact_at_the_edges_of_the_levels(monkeypatch: pytest.MonkeyPatch) -> None:
    # A level equal to round(p * 2**15) is kept, one below it dropped; the extreme levels too.
    threshold = round(0.1 * LEVELS)  # 3277
    levels = [0, threshold - 1, threshold, threshold + 1, LEVELS - 1]
    monkeypatch.setattr(dropout, "_random_levels", lambda shape, device: th.tensor(levels, dtype=th.int16))
    assert keep_bits((5,), 0.1, th.float32).tolist() == [0, 0, -1, -1, -1]
    assert keep_mask((5,), 0.1).tolist() == [False, False, True, True, True]
    assert keep_bits((5,), 0.0, th.bfloat16).tolist() == [-1] * 5  # p = 0: every level kept
    assert keep_bits((5,), 1 - 1 / LEVELS, th.bfloat16).tolist() == [0] * 4 + [-1]  # threshold 2**15 - 1
