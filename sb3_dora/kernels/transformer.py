"""Prompt-DT's transformer layer, with a faster training pass on CPUs.

:class:`CpuTransformerEncoderLayer` is ``nn.TransformerEncoderLayer`` (the same parameters, state dict and
evaluation path). In training on a CPU, its two blocks run differently, with the same values up to rounding
(and two edge cases of the integer kernels: a NaN with its sign bit set leaves the ReLU as 0, a dropped NaN as
``+0.0``):

- The feed-forward block, ``linear2(dropout(relu(linear1(x))))``, is one autograd function
  (:class:`_FeedForward`). Its ReLU and its dropout mask are integer passes over the bits of the ``(N, inner)``
  activation (:mod:`sb3_dora.kernels.dropout`). The dropout's ``1 / (1 - p)`` is the ``alpha`` of the matmuls
  that follow, so no pass over the activation scales it. In bfloat16, torch's ReLU, its backward, a mask's
  conversion and each multiplication each convert every element to float32 and back. Together they took most
  of the block's time.
- The self-attention block computes its attention in the batch-first layout, with the mask and the
  ``1 / sqrt(d)`` scale inside one ``baddbmm``. The attention weights' dropout draws its mask with
  :func:`~sb3_dora.kernels.dropout.keep_bits`. On a CPU, torch's attention draws that mask with ``bernoulli_``
  (one draw per element) and transposes its inputs to the sequence-first layout and back.

Elsewhere (GPUs, evaluation, ``SB3_DORA_KERNELS_OFF=cpu_transformer``, inputs this path does not take: a key
padding mask, ``is_causal``, a boolean mask)
the layer is torch's. The dropouts there are the layer's modules (``CpuDropout`` in Prompt-DT).
"""

from __future__ import annotations

from typing import Any

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_dora import kernels
from sb3_dora.kernels.amp import autocast_off, compute_dtype
from sb3_dora.kernels.bits import SIGNED_VIEWS, relu_, relu_backward_
from sb3_dora.kernels.dropout import apply_keep_bits, dropout_scale, keep_bits


class _FeedForward(th.autograd.Function):
    """``linear2(dropout(relu(linear1(x))))`` on 2-D ``x`` with the dropout's kept ``bits`` and ``scale``.

    Saved for the backward pass: ``x``, the weights and the masked ReLU output ``hidden``, which is positive
    exactly where an element was kept and its pre-activation positive, so it alone gives the gradient's mask.
    Inputs and weights are already in the compute dtype; the gradients go back in it.
    """

    @staticmethod
    def forward(
        ctx: Any,
        x: th.Tensor,
        w1: th.Tensor,
        b1: th.Tensor,
        w2: th.Tensor,
        b2: th.Tensor,
        bits: th.Tensor | None,
        scale: float,
    ) -> th.Tensor:
        hidden = relu_(th.addmm(b1, x, w1.t()))
        if bits is not None:
            hidden.view(SIGNED_VIEWS[hidden.dtype]).bitwise_and_(bits)
        ctx.save_for_backward(x, w1, w2, hidden)
        ctx.scale = scale
        return th.addmm(b2, hidden, w2.t(), alpha=scale)

    @staticmethod
    def backward(ctx: Any, grad: th.Tensor) -> tuple[th.Tensor | None, ...]:
        if th.is_grad_enabled():
            raise RuntimeError("CpuTransformerEncoderLayer's feed-forward pass gives first-order gradients only.")
        x, w1, w2, hidden = ctx.saved_tensors
        scale = ctx.scale
        grad = grad.contiguous()
        grad_w2 = th.addmm(w2, grad.t(), hidden, beta=0, alpha=scale)  # beta = 0: w2 only gives the shape
        grad_b2 = grad.sum(0)
        grad_hidden = th.mm(grad, w2)  # the gradient of the masked output, before its scale
        relu_backward_(grad_hidden, hidden)  # in place; hidden is 0 where dropped or not positive
        grad_w1 = th.addmm(w1, grad_hidden.t(), x, beta=0, alpha=scale)
        grad_b1 = grad_hidden.sum(0).mul_(scale)
        grad_x = th.addmm(x, grad_hidden, w1, beta=0, alpha=scale) if ctx.needs_input_grad[0] else None
        return grad_x, grad_w1, grad_b1, grad_w2, grad_b2, None, None


class CpuTransformerEncoderLayer(nn.TransformerEncoderLayer):
    """``nn.TransformerEncoderLayer`` with ReLU, whose training pass on a CPU runs as the module docstring says.

    Takes ``nn.TransformerEncoderLayer``'s arguments; ``activation`` must be ``"relu"`` and ``batch_first``
    True.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.activation_relu_or_gelu != 1 or not self.self_attn.batch_first:
            raise ValueError("CpuTransformerEncoderLayer needs activation='relu' and batch_first=True.")

    def _cpu_training(self, x: th.Tensor) -> bool:
        cpu_training = self.training and x.device.type == "cpu" and compute_dtype(x) in SIGNED_VIEWS
        return cpu_training and kernels.enabled("cpu_transformer")

    def _ff_block(self, x: th.Tensor) -> th.Tensor:
        if not self._cpu_training(x):
            return super()._ff_block(x)
        dtype, p = compute_dtype(x), self.dropout.p
        params = [self.linear1.weight, self.linear1.bias, self.linear2.weight, self.linear2.bias]
        flat = x.reshape(-1, x.shape[-1]).to(dtype)
        bits = keep_bits((flat.shape[0], self.linear1.out_features), p, dtype) if p > 0 else None
        # Autocast would cast these arguments as it casts a linear layer's; they are cast above.
        with autocast_off("cpu"):
            out = _FeedForward.apply(flat, *(q.to(dtype) for q in params), bits, dropout_scale(p))
        return self.dropout2(out.view(*x.shape[:-1], -1))

    def _sa_block(
        self, x: th.Tensor, attn_mask: th.Tensor | None, key_padding_mask: th.Tensor | None, is_causal: bool = False
    ) -> th.Tensor:
        attention = self.self_attn
        usable = (
            (attn_mask is None or (attn_mask.is_floating_point() and attn_mask.dim() in (2, 3)))
            and key_padding_mask is None
            and not is_causal
            and attention.in_proj_weight is not None  # the same width for queries, keys and values
            and attention.bias_k is None
            and not attention.add_zero_attn
        )
        if not usable or not self._cpu_training(x):
            return super()._sa_block(x, attn_mask, key_padding_mask, is_causal)
        batch, length, width = x.shape
        heads = attention.num_heads
        size = width // heads
        qkv = F.linear(x, attention.in_proj_weight, attention.in_proj_bias)  # (B, L, 3E)
        # (B * heads, L, size) each; split's backward is one concatenation
        q, k, v = (
            part.unflatten(-1, (heads, size)).transpose(1, 2).reshape(batch * heads, length, size)
            for part in qkv.split(width, dim=-1)
        )
        if attn_mask is None:
            scores = th.bmm(q, k.transpose(1, 2)).mul_(size**-0.5)
        else:  # (L, L) or (B * heads, L, L), added (-inf where not attended) inside the matmul
            mask = attn_mask.expand(batch * heads, length, length)
            scores = th.baddbmm(mask.to(q.dtype), q, k.transpose(1, 2), alpha=size**-0.5)
        weights = th.softmax(scores, dim=-1)
        p = attention.dropout
        if p > 0:
            bits = keep_bits(weights.shape, p, weights.dtype)
            weights = apply_keep_bits(weights, bits, dropout_scale(p))
        out = th.bmm(weights.to(v.dtype), v)
        out = out.view(batch, heads, length, size).transpose(1, 2).reshape(batch, length, width)
        return self.dropout1(attention.out_proj(out))
