"""The integer kernels on floats' bits: relu and its backward, against the float kernels."""

from __future__ import annotations

import pytest
import torch as th

from sb3_dora.kernels.bits import relu_, relu_backward_


def test_the_integer_relu_is_relu() -> None:
    values = [-3.5, -1e-30, -0.0, 0.0, 1e-30, 2.25, float("inf"), float("-inf")]
    for dtype in (th.float32, th.bfloat16):
        x = th.tensor(values, dtype=dtype)
        assert th.equal(relu_(x.clone()), th.relu(x))
        assert relu_(x.clone()).data_ptr() != x.data_ptr()  # clone: in place on the copy, not on x


def test_the_relu_backward_zeroes_the_gradient_in_place_where_the_output_is_zero() -> None:
    output = [0.0, 0.0, 1e-30, 2.25, float("inf"), 0.0]  # a relu's outputs: +0.0 where the input was not positive
    grad = [1.5, -2.0, 3.0, -4.0, 5.0, float("nan")]
    for dtype in (th.float32, th.bfloat16):
        g = th.tensor(grad, dtype=dtype)
        result = relu_backward_(g, th.tensor(output, dtype=dtype))
        assert result.data_ptr() == g.data_ptr()  # in place
        assert th.equal(result, th.tensor([0.0, 0.0, 3.0, -4.0, 5.0, 0.0], dtype=dtype))


@pytest.mark.smoke
def test_the_relu_kernels_off_cpus_are_valid_calls_of_the_float_kernels() -> None:
    # No GPU in CI: the meta device takes the non-CPU branches and checks each call's arguments and shapes.
    output, grad = th.empty(2, 7, 3, device="meta"), th.empty(2, 7, 3, device="meta")
    assert relu_(output) is output
    assert relu_backward_(grad, output) is grad
