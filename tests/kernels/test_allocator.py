"""The freed-memory setting of the C allocator: what it changes (page faults), and when it stays out of the way.

Each check runs in a fresh Python process: the setting is process-wide and acts once.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from sb3_dora.kernels.allocator import OPT_OUT, glibc_mallopt, user_allocator_settings

needs_glibc = pytest.mark.skipif(glibc_mallopt() is None, reason="mallopt's thresholds are glibc's")

# A 40 MB tensor made, filled and freed 8 times: above the 32 MiB that glibc's mmap threshold can reach by
# itself, so by default each one is mmapped and each of its 9,766 pages faulted in again. The child prints
# retain_freed_memory's answer and the minor faults of each round. Retained, the chunk settles at the heap's top
# within the first rounds (the interpreter's own small allocations can land after it once or twice), so the
# checks read the last 4 rounds.
CHILD = """
import json, resource, sys
import torch
from sb3_dora.kernels.allocator import retain_freed_memory
applied = retain_freed_memory() if sys.argv[1] == "call" else None
faults = []
for _ in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    x = torch.empty(10_000_000, dtype=torch.float32).fill_(1.0)
    del x
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({"applied": applied, "again": retain_freed_memory() if applied is not None else None,
                  "faults": faults}))
"""


def _child(mode: str, **env: str) -> dict:
    environ = {k: v for k, v in os.environ.items() if not (k.startswith("MALLOC_") or k == OPT_OUT)}
    environ.update(env)
    out = subprocess.run(
        [sys.executable, "-c", CHILD, mode], env=environ, capture_output=True, text=True, timeout=120, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@needs_glibc
def test_retained_memory_is_reused_without_faulting_its_pages_in_again():
    default = _child("none")
    retained = _child("call")
    assert retained["applied"] is True and retained["again"] is True
    # 9,766 pages a round by default; a reused chunk needs none (a few dozen for the interpreter's own work).
    assert all(f > 9000 for f in default["faults"][4:]), default
    assert all(f < 500 for f in retained["faults"][4:]), retained


@needs_glibc
def test_the_opt_out_and_the_users_own_settings_leave_the_allocator_alone():
    opted_out = _child("call", **{OPT_OUT: "0"})
    assert opted_out["applied"] is False
    assert all(f > 9000 for f in opted_out["faults"][4:]), opted_out
    users = _child("call", MALLOC_ARENA_MAX="2")
    assert users["applied"] is False and users["again"] is False


def test_the_users_allocator_settings_are_named():
    assert user_allocator_settings({}) is None
    assert user_allocator_settings({"PATH": "/bin", "LD_PRELOAD": " "}) is None
    assert user_allocator_settings({"MALLOC_TRIM_THRESHOLD_": "1"}) == "MALLOC_TRIM_THRESHOLD_"
    assert user_allocator_settings({"GLIBC_TUNABLES": "glibc.malloc.top_pad=1"}) == "GLIBC_TUNABLES"
    assert user_allocator_settings({"GLIBC_TUNABLES": "glibc.rtld.nns=2"}) is None
    assert user_allocator_settings({"LD_PRELOAD": "/usr/lib/libjemalloc.so.2"}) == "LD_PRELOAD"


def test_training_on_a_cpu_retains_the_memory_and_elsewhere_does_not(monkeypatch, random_collected):
    import torch as th
    from conftest import TINY_DORA

    import sb3_dora.offline as offline
    from sb3_dora import DORA

    calls = []
    monkeypatch.setattr(offline, "retain_freed_memory", lambda: calls.append(True) or True)
    model = DORA(dataset=random_collected, **{**TINY_DORA, "encoder_steps": 2})
    model.train_encoder(2)  # on its own, as the benchmarks call it
    assert len(calls) == 1
    model.learn(1)
    assert len(calls) == 2
    model.device = th.device("meta")  # what a GPU's training would read
    model._retain_freed_memory()
    assert len(calls) == 2
