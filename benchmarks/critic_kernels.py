"""The elementwise kernels around the fused critics' matmuls at the paper-size CQL step's shapes, and Adam.

At the CQL step's shapes (2 critics x 7936 rows x 256 units: 256 states x (1 + 3 x 10) actions), each pass
over an activation is a pass over 8 MB (bfloat16). This times, in milliseconds per call, the kernels that
``EnsembleCritic``'s fused passes use against the ones autograd would: ``relu`` and its backward as float
kernels and as integer kernels on the same bits (``relu_`` and ``relu_backward_`` of
``sb3_dora.kernels.bits``; the backward into a new tensor, as autograd's, and in place), the bias gradient's
reduction, a plain copy for scale; one Adam step of the paper-size critics' parameters, foreach against
fused; and single matmuls at the shapes of a DORA update (the critics' CQL pass, the actor's and the critics'
256- and 512-row passes, the GRU encoder's input projection and recurrent step), where bfloat16's fixed cost per
call shows; and one hidden layer of the critics' CQL pass as its forward and backward run it (the bias inside the
matmul, the gradients' two matmuls).

    python benchmarks/critic_kernels.py [--threads N] [--calls 50]
"""

from __future__ import annotations

import argparse
import time

import torch as th

from sb3_dora.dora.policies import EnsembleCritic
from sb3_dora.kernels.bits import SIGNED_VIEWS, relu_, relu_backward_


def per_call_ms(fn, calls: int) -> float:
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e3


#: Matmul shapes of a paper-size DORA update, (M, K, N); each timed as the best of 5 runs of calls.
MATMULS = {
    "critics' CQL pass, one member (7936, 256, 256)": (7936, 256, 256),
    "GRU input projection (2048, 128, 192)": (2048, 128, 192),
    "actor at s and s' (512, 256, 256)": (512, 256, 256),
    "actor or critic at s (256, 256, 256)": (256, 256, 256),
    "GRU recurrent step (256, 64, 192)": (256, 64, 192),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--calls", type=int, default=50)
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)
    print(f"torch {th.__version__}, threads {th.get_num_threads()}, shape (2, 7936, 256), ms per call")
    print(f"{'kernel':<44} {'float32':>8} {'bfloat16':>9}")
    rows: dict[str, list[float]] = {}
    for dtype in (th.float32, th.bfloat16):
        h = th.randn(2, 7936, 256, dtype=dtype).relu_()  # a saved relu output
        g = th.randn(2, 7936, 256, dtype=dtype)  # a gradient
        x, y = g.clone(), g.clone()
        bits = SIGNED_VIEWS[dtype]
        kernels = {
            "relu (autograd's forward)": lambda g=g: th.relu(g),
            "relu_ in place, float kernel": lambda x=x: x.relu_(),
            "relu in place, integer clamp (ours)": lambda x=x: relu_(x),
            "threshold_backward, float (autograd's)": lambda g=g, h=h: th.ops.aten.threshold_backward(g, h, 0),
            "threshold_backward, integer views": lambda g=g, h=h, bits=bits: th.ops.aten.threshold_backward(
                g.view(bits), h.view(bits), 0
            ),
            "threshold_backward, integer, in place (ours)": lambda y=y, h=h: relu_backward_(y, h),
            "bias gradient: sum over the rows": lambda g=g: g.sum(1, keepdim=True),
            "copy (for scale)": lambda g=g: g.clone(),
        }
        for name, fn in kernels.items():
            rows.setdefault(name, []).append(per_call_ms(fn, args.calls))
    for name, (f32, bf16) in rows.items():
        print(f"{name:<44} {f32:>8.3f} {bf16:>9.3f}")

    critic = EnsembleCritic(17 + 2 + 6, [256] * 3, n_critics=2)
    for p in critic.parameters():
        p.grad = th.randn_like(p) * 1e-3
    print(f"\nAdam step of the paper-size twin critics ({sum(p.numel() for p in critic.parameters())} parameters)")
    for kwargs in ({"foreach": True}, {"fused": True}):
        optimizer = th.optim.Adam(critic.parameters(), lr=3e-4, **kwargs)
        print(f"  {next(iter(kwargs)):<8} {per_call_ms(optimizer.step, args.calls * 2):.3f} ms")

    print(f"\n{'matmul (M, K) x (K, N)':<44} {'float32':>16} {'bfloat16':>16}   (us per call, GFLOP/s)")
    for label, (m, k, n) in MATMULS.items():
        cells = ""
        for dtype in (th.float32, th.bfloat16):
            a, b = th.randn(m, k, dtype=dtype), th.randn(k, n, dtype=dtype)
            seconds = (
                min(per_call_ms(lambda a=a, b=b: a @ b, max(3, 2 * args.calls * 256 // m)) for _ in range(5)) / 1e3
            )
            cells += f" {seconds * 1e6:>8.1f} {2 * m * k * n / seconds / 1e9:>7.0f}"
        print(f"{label:<44}{cells}")

    # One hidden layer of the fused critics' CQL pass, as its forward and backward call it: the bias inside the
    # matmul (baddbmm broadcasts it into the output first) and the weight gradient, whose left operand x^T is
    # the saved activation transposed.
    print(f"\n{'a critic layer of the CQL pass, 2 x (7936, 256, 256)':<52} {'float32':>16} {'bfloat16':>16}")
    flop = 2 * 2 * 7936 * 256 * 256
    cells: dict[str, str] = {}
    for dtype in (th.float32, th.bfloat16):
        x, g = th.randn(2, 7936, 256, dtype=dtype), th.randn(2, 7936, 256, dtype=dtype)
        w, b = th.randn(2, 256, 256, dtype=dtype), th.randn(2, 1, 256, dtype=dtype)
        layer = {
            "forward without the bias: bmm(x, W)": lambda x=x, w=w: th.bmm(x, w),
            "forward: baddbmm(b, x, W) (ours)": lambda x=x, w=w, b=b: th.baddbmm(b, x, w),
            "input gradient: bmm(g, W^T)": lambda g=g, w=w: th.bmm(g, w.transpose(1, 2)),
            "weight gradient: bmm(x^T, g)": lambda x=x, g=g: th.bmm(x.transpose(1, 2), g),
        }
        for name, fn in layer.items():
            seconds = min(per_call_ms(fn, max(3, args.calls // 5)) for _ in range(5)) / 1e3
            cells[name] = cells.get(name, "") + f" {seconds * 1e6:>8.1f} {flop / seconds / 1e9:>7.0f}"
    for name, row in cells.items():
        print(f"{name:<52}{row}")


if __name__ == "__main__":
    main()
