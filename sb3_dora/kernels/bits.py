"""Elementwise kernels run on the integer views of floating tensors' bits, on CPUs.

In bfloat16 (and float16), a CPU's float kernels convert every element to float32 and back, so a pass as simple
as a ReLU costs several times its integer version on the same bits. Where the float result is a function of the
bits an integer kernel can compute (a sign test, a mask), these run the integer kernel: the critics' fused
layers (:mod:`sb3_dora.kernels.fused_critic`), Prompt-DT's feed-forward blocks and dropout
(:mod:`sb3_dora.kernels.transformer`, :mod:`sb3_dora.kernels.dropout`).

Off with ``SB3_DORA_KERNELS_OFF=int_relu``: :func:`relu_` and :func:`relu_backward_` then run torch's float
kernels (still in place).
"""

from __future__ import annotations

import torch as th

from sb3_dora import kernels

#: The integer dtype of each floating dtype's size. Its sign bit is the float's: ``relu`` and its backward as
#: integer kernels (:func:`relu_`, :func:`relu_backward_`), masks as integer ``and`` (Prompt-DT's dropout).
SIGNED_VIEWS = {th.bfloat16: th.int16, th.float16: th.int16, th.float32: th.int32, th.float64: th.int64}


def relu_(x: th.Tensor) -> th.Tensor:
    """``relu`` in place. On a CPU, as an integer clamp of the same bits: a float is negative exactly where its
    bits, read as a signed integer, are, and ``+0.0`` is the integer 0. In bfloat16 torch's ``relu_`` converts every
    element to float32 and back; the integer pass does not (``benchmarks/critic_kernels.py`` times both). The one
    difference from ``relu``: a NaN with its sign bit set becomes 0. Elsewhere (GPUs), ``relu_`` itself."""
    if x.device.type != "cpu" or not kernels.enabled("int_relu"):
        return x.relu_()
    x.view(SIGNED_VIEWS[x.dtype]).clamp_min_(0)
    return x


def relu_backward_(grad: th.Tensor, output: th.Tensor) -> th.Tensor:
    """``relu``'s backward from its output, as autograd's ``threshold_backward``, written in place into ``grad``
    (which the caller owns): the pass then writes back the lines it has just read instead of fresh memory. On a CPU
    it runs on the integer views of the same bits (``output`` is ``+0.0`` or positive, so ``output <= 0`` is the
    integer's), where the bfloat16 kernel converts every element to float32 and back
    (``benchmarks/critic_kernels.py`` times both).

    :return: ``grad``, zeroed where ``output`` is
    """
    bits, output_bits = grad, output
    if grad.device.type == "cpu" and kernels.enabled("int_relu"):
        signed = SIGNED_VIEWS[grad.dtype]
        bits, output_bits = grad.view(signed), output.view(signed)
    th.ops.aten.threshold_backward.grad_input(bits, output_bits, 0, grad_input=bits)
    return grad
