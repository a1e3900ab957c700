"""The learner's native memory stays bounded (the soak's finding, docs/reliability.md).

With bf16 autocast, oneDNN and PyTorch's ideep layer cache a kernel per matmul shape; the
minibatch size followed the number of unpaused transitions, a new shape nearly every update, and
the learner's RSS grew 4-7 MiB per update. Paused transitions are now masked in the loss (the
minibatch is always the rollout's ``T x N`` over the minibatch count) and both caches are
bounded (tests/test_mappo.py checks the shapes). These checks are the cheap part; the soak (``dagcraft bench soak``) measures.
"""

from __future__ import annotations

import os

from dagcraft.soak import memory_summary


def test_kernel_caches_are_bounded_unless_configured() -> None:
    for var in ("ONEDNN_PRIMITIVE_CACHE_CAPACITY", "LRU_CACHE_CAPACITY"):
        assert int(os.environ[var]) <= 1024


def test_memory_summary_halves() -> None:
    flat = [(t, 1024 * (300 + (t % 3))) for t in range(20)]
    s = memory_summary({"learner": flat})["learner"]
    assert s["max_first_half_mib"] == s["max_second_half_mib"] == 302
    assert s["first_mib"] == 300 and s["samples"] == 20


def test_memory_slope_after_warmup() -> None:
    """A warm-up climb then a plateau: slope ~0 after warm-up; a leak: its rate, in MiB/h."""
    warm_then_flat = [(t, 1024 * (100 + min(t, 60))) for t in range(0, 600, 10)]
    s = memory_summary({"x": warm_then_flat})["x"]
    assert s["warmup_s"] == 148 and s["slope_after_warmup_mib_per_h"] == 0.0
    leak = [(t, 1024 * (200 + t / 60)) for t in range(0, 600, 10)]  # 1 MiB a minute
    assert memory_summary({"x": leak})["x"]["slope_after_warmup_mib_per_h"] == 60.0
