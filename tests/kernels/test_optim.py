"""The optimizers' construction: fused where the device has the kernel, and Adam's update by hand."""

from __future__ import annotations

import pytest
import torch as th

from sb3_dora.kernels.optim import fused_adam


@pytest.mark.parametrize("optimizer_class", [th.optim.Adam, th.optim.AdamW])
def test_the_first_fused_step_moves_each_parameter_by_lr_against_its_gradients_sign(optimizer_class: type) -> None:
    # Adam's first step, bias-corrected: m / sqrt(v) = g / |g|, so each parameter moves by lr (eps aside).
    p = th.nn.Parameter(th.tensor([1.0, -2.0, 0.5]))
    optimizer = fused_adam([p], "cpu", optimizer_class, lr=0.1, weight_decay=0.0)
    assert optimizer.defaults["fused"] is True and isinstance(optimizer, optimizer_class)
    (p * th.tensor([3.0, 1.0, -4.0])).sum().backward()  # gradients 3, 1, -4
    optimizer.step()
    th.testing.assert_close(p.detach(), th.tensor([0.9, -2.1, 0.6]), rtol=0, atol=1e-6)


def test_a_device_without_the_fused_kernel_gets_the_plain_one() -> None:
    p = th.nn.Parameter(th.empty(3, device="meta"))
    assert fused_adam([p], "meta", lr=1e-3).defaults["fused"] is False
