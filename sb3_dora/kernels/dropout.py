"""Dropout whose mask costs a quarter of the random draws on a CPU: Prompt-DT's transformer spends most of a
training step drawing dropout masks there.

On a CPU, ``torch.nn.functional.dropout`` draws its mask with ``bernoulli_``, one draw from the generator per
element: for the ``(160, 84, 512)`` activations of Prompt-DT's feed-forward layers at the reference's sizes that
takes longer than the matmuls around them. The generator is the cost, not the arithmetic. One 64-bit draw holds
four 16-bit integers; each has 15 random bits once its top bit is cleared, and each becomes one element's keep
bit by comparing it with ``round(p * 2**15)``. That takes a quarter of the draws, and on a CPU the draws come
from NumPy's ``PCG64DXSM``, faster per 64 bits than torch's generator there (:func:`_random_levels`;
``benchmarks/promptdt_step.py --draws`` times both).

The mask is applied as an integer ``and`` on the bits of the activations (:func:`keep_bits`), not as a
multiplication by a boolean or floating mask: on a CPU, converting a boolean mask and multiplying bfloat16 tensors
each cost several times the integer pass (``tests/kernels/test_dropout.py`` checks the values;
``benchmarks/promptdt_step.py`` times the step).

Where it differs from ``nn.Dropout``: the drop probability is ``round(p * 32768) / 32768``, within ``1 / 65536``
of ``p`` (0.1 becomes 0.100006), the masks come from another sequence of the same seeded generator, and a dropped
element is ``+0.0`` whatever it was (a dropped NaN too, where ``x * 0`` keeps it). Off a CPU (a GPU's dropout is
one fused kernel), in evaluation and with ``SB3_DORA_KERNELS_OFF=cpu_dropout`` it is ``nn.Dropout``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
from torch import nn

from sb3_dora import kernels
from sb3_dora.kernels.bits import SIGNED_VIEWS

#: The keep bits' resolution: 15 random bits per element.
LEVELS = 1 << 15


def keep_mask(shape: th.Size | tuple[int, ...], p: float, device: th.device | str = "cpu") -> th.Tensor:
    """A boolean mask of ``shape`` whose elements are True with probability ``1 - round(p * 2**15) / 2**15``,
    independently, from the default generator of ``device``.

    :param shape: the mask's shape
    :param p: the drop probability, in ``[0, 1]``
    :param device: where the mask is drawn
    """
    threshold = round(p * LEVELS)
    if threshold >= LEVELS:  # p = 1 (and 2**15 would not fit the 16-bit comparison)
        return th.zeros(shape, dtype=th.bool, device=device)
    return _random_levels(shape, device) >= threshold


def _random_levels(shape: th.Size | tuple[int, ...], device: th.device | str) -> th.Tensor:
    """``int16`` values uniform in ``[0, 2**15)``, four from each 64-bit draw.

    On a CPU the draws are NumPy's ``PCG64DXSM``, seeded by one draw of torch's default generator (so
    ``torch.manual_seed`` and torch's saved generator state decide them, as they decide torch's own dropout):
    it gives 64 bits in a half to a quarter of the time of torch's ``random_``, which is the Mersenne Twister
    (``benchmarks/promptdt_step.py --draws`` times both). Elsewhere they are the device generator's ``random_``.
    """
    n = math.prod(shape)
    words = (n + 3) // 4
    if th.device(device).type == "cpu":
        seed = int(th.randint(0, 2**63 - 1, (), dtype=th.int64))
        bits = th.from_numpy(np.random.PCG64DXSM(seed).random_raw(words).view(np.int64))
    else:
        bits = th.empty(words, dtype=th.int64, device=device).random_()  # 63 random bits in each
    sixteen = bits.view(th.int16)[:n].view(shape)
    # Each 16-bit quarter's low 15 bits are random: keep those 15, as a value uniform in [0, 2**15).
    return sixteen.bitwise_and_(LEVELS - 1)


def keep_bits(
    shape: th.Size | tuple[int, ...], p: float, dtype: th.dtype = th.float32, device: th.device | str = "cpu"
) -> th.Tensor:
    """:func:`keep_mask` (the same draws, the same elements kept) as an integer mask for the bits of a ``dtype``
    tensor: all ones (``-1``) where an element is kept, ``0`` where it is dropped. ``x.view(int) & bits`` is then
    the kept elements of ``x`` and ``+0.0`` elsewhere.

    :param shape: the mask's shape
    :param p: the drop probability, in ``[0, 1]``
    :param dtype: the floating dtype of the tensors it masks (its integer view, :data:`SIGNED_VIEWS`, is the mask's)
    :param device: where the mask is drawn
    """
    threshold = round(p * LEVELS)
    if threshold >= LEVELS:
        return th.zeros(shape, dtype=SIGNED_VIEWS[dtype], device=device)
    # (threshold - 1 - level) is negative exactly where level >= threshold (kept); in [-2**15, 2**15 - 2], so
    # it fits int16, and its arithmetic shift by 15 is -1 there and 0 elsewhere.
    levels = _random_levels(shape, device)
    bits = levels.neg_().add_(threshold - 1).bitwise_right_shift_(15)
    return bits.to(SIGNED_VIEWS[dtype])  # sign-extended: -1 stays all ones


def mask_bits(x: th.Tensor, bits: th.Tensor) -> th.Tensor:
    """``x`` where ``bits`` (:func:`keep_bits`) are ones, ``+0.0`` where they are zeros, in a new tensor."""
    view = SIGNED_VIEWS[x.dtype]
    return th.bitwise_and(x.contiguous().view(view), bits).view(x.dtype)


class _KeepBits(th.autograd.Function):
    """``mask_bits(x, bits) * scale`` and its gradient ``mask_bits(grad, bits) * scale`` (the scale applied as a
    float32 scalar, as ATen's dropout applies it: in bfloat16 a scale tensor would be rounded to 1.109375)."""

    @staticmethod
    def forward(ctx: Any, x: th.Tensor, bits: th.Tensor, scale: float, inplace: bool) -> th.Tensor:
        ctx.save_for_backward(bits)
        ctx.scale = scale
        if inplace:
            ctx.mark_dirty(x)
            x.view(SIGNED_VIEWS[x.dtype]).bitwise_and_(bits)
            return x.mul_(scale)
        return mask_bits(x, bits).mul_(scale)

    @staticmethod
    def backward(ctx: Any, grad: th.Tensor) -> tuple[th.Tensor | None, ...]:
        (bits,) = ctx.saved_tensors
        return mask_bits(grad, bits).mul_(ctx.scale), None, None, None


def apply_keep_bits(x: th.Tensor, bits: th.Tensor, scale: float, inplace: bool = False) -> th.Tensor:
    """Dropout with a drawn mask: ``x``'s kept elements (``bits``, :func:`keep_bits`) times ``scale``, zeros
    elsewhere, differentiable (the gradient is masked and scaled the same way).

    :param x: the activations
    :param bits: :func:`keep_bits` of ``x``'s shape and dtype
    :param scale: the kept elements' factor, :func:`dropout_scale`
    :param inplace: write the result into ``x``
    """
    return _KeepBits.apply(x, bits, scale, inplace)


def dropout_scale(p: float) -> float:
    """The kept elements' factor ``1 / (1 - p)``; 0 for ``p = 1``, where nothing is kept."""
    return 0.0 if p >= 1 else 1.0 / (1.0 - p)


class CpuDropout(nn.Dropout):
    """``nn.Dropout`` with :func:`keep_bits` on CPU tensors in training: the same scaling (kept elements times
    ``1 / (1 - p)``), four times fewer random draws, and an integer pass to apply the mask (see the module
    docstring for how it differs).

    :param p: the drop probability
    """

    def forward(self, x: th.Tensor) -> th.Tensor:
        if not self.training or self.p == 0 or x.device.type != "cpu" or x.dtype not in SIGNED_VIEWS:
            return super().forward(x)
        if not kernels.enabled("cpu_dropout"):
            return super().forward(x)
        bits = keep_bits(x.shape, self.p, x.dtype, x.device)
        return apply_keep_bits(x, bits, dropout_scale(self.p), self.inplace)
