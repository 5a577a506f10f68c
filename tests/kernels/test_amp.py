"""The mixed-precision helpers: the dtype autocast gives a matmul, and a region with autocast off."""

from __future__ import annotations

import pytest
import torch as th

from sb3_dora.kernels.amp import autocast_off, compute_dtype


def test_the_compute_dtype_is_autocasts_inside_it_and_the_tensors_outside() -> None:
    x = th.ones(2, 2, dtype=th.float64)
    assert compute_dtype(x) == th.float64
    with th.autocast("cpu", dtype=th.bfloat16):
        assert compute_dtype(x) == th.bfloat16
        with autocast_off("cpu"):
            assert compute_dtype(x) == th.float64
            assert (x @ x).dtype == th.float64  # the matmul runs in the tensors' dtype
        assert (x.float() @ x.float()).dtype == th.bfloat16


@pytest.mark.smoke
def test_a_device_without_autocast_gets_an_empty_region() -> None:
    assert not th.amp.is_autocast_available("meta")
    with autocast_off("meta"):
        assert th.empty(2, device="meta").device.type == "meta"
