"""Timing and FLOP-counting helpers of the benchmark scripts: matmul FLOPs of a call, the time per gradient step
(the device's queued work included), the ``torch.bmm`` peak of a shape, a profile by operator group and the time of
a model's ``check_finite()``.

FLOPs are those ``torch.utils.flop_counter.FlopCounterMode`` counts: the matmuls of the forward and backward passes
(``mm``, ``addmm``, ``bmm``, ``baddbmm``: 2 m n k each); element-wise work and the optimiser are not counted.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import torch as th
from torch.utils.flop_counter import FlopCounterMode

#: Operator groups of ``--profile``: the torch operators whose self time each group sums.
PROFILE_GROUPS = {
    "matmul": ("aten::bmm", "aten::baddbmm", "aten::addmm", "aten::mm"),
    "copies and casts": ("aten::copy_",),
    "relu fwd/bwd": ("aten::relu", "aten::clamp_min", "aten::threshold_backward"),
    "optimizer": ("aten::_fused_adam_",),
}


class _GlobalScope:
    """A stand-in for ``FlopCounterMode``'s module tracker that puts every count under "Global" and installs no
    module hooks: the tracker's hooks make ``torch.autograd.grad`` fail ("A leaf node was passed to
    _will_engine_execute_node", pytorch/pytorch#131753), and EDAC's term calls it inside the step."""

    parents = frozenset({"Global"})

    def __enter__(self) -> _GlobalScope:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def count_flops(fn: Callable[[], object]) -> int:
    """The matmul FLOPs of ``fn()``, forward and backward, as ``FlopCounterMode`` counts them (2 m n k per matmul).

    :param fn: the work to count
    :return: the FLOPs
    """
    counter = FlopCounterMode(display=False)
    if hasattr(counter, "mod_tracker"):  # the torch versions whose counter tracks modules
        counter.mod_tracker = _GlobalScope()
    with counter:
        fn()
    return int(counter.get_total_flops())


def synchronize(device: str) -> None:
    """Wait for the device's queued work (a no-op on the CPU), so that a timing covers it.

    :param device: ``"cpu"`` or ``"cuda"``
    """
    if device == "cuda":
        th.cuda.synchronize()


def bmm_peak(
    n: int, rows: int, width: int, dtype: th.dtype, repeats: int, min_seconds: float = 0.05, device: str = "cpu"
) -> float:
    """The best rate of ``torch.bmm`` of [n, rows, width] x [n, width, width] in ``dtype`` on ``device``.

    Each of the ``repeats`` timings runs enough calls to last about ``min_seconds``; the fastest call rate wins.

    :param n: batch of matrices (the critics)
    :param rows: rows of the left matrices (perturbed states times batch)
    :param width: hidden width
    :param dtype: ``th.bfloat16`` or ``th.float32``
    :param repeats: timings
    :param min_seconds: least duration of one timing
    :param device: ``"cpu"`` or ``"cuda"``
    :return: GFLOP/s
    """
    left = th.randn(n, rows, width, device=device).to(dtype)
    right = th.randn(n, width, width, device=device).to(dtype)
    out = th.bmm(left, right)
    th.bmm(left, right, out=out)
    synchronize(device)
    start = time.perf_counter()
    th.bmm(left, right, out=out)
    synchronize(device)
    calls = max(1, math.ceil(min_seconds / max(time.perf_counter() - start, 1e-9)))
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            th.bmm(left, right, out=out)
        synchronize(device)
        best = min(best, (time.perf_counter() - start) / calls)
    return 2 * n * rows * width * width / best / 1e9


def profile_steps(train: Callable[[int], None], steps: int) -> dict[str, float]:
    """Self CPU milliseconds per gradient step of ``train(steps)``, by operator group (the rest is "other").

    :param train: runs that many gradient steps
    :param steps: gradient steps to profile
    :return: milliseconds per step by group
    """
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        train(steps)
    totals = dict.fromkeys([*PROFILE_GROUPS, "other"], 0.0)
    for event in prof.key_averages():
        group = next((name for name, ops in PROFILE_GROUPS.items() if event.key in ops), "other")
        totals[group] += event.self_cpu_time_total / 1000 / steps
    return {name: round(ms, 2) for name, ms in totals.items()}


def time_steps(train: Callable[[int], None], steps: int, device: str = "cpu") -> float:
    """Milliseconds per gradient step of ``train(steps)``, the device's queued work included.

    :param train: runs that many gradient steps
    :param steps: gradient steps
    :param device: ``"cpu"`` or ``"cuda"``
    :return: milliseconds per step
    """
    synchronize(device)
    start = time.perf_counter()
    train(steps)
    synchronize(device)
    return (time.perf_counter() - start) * 1000 / steps


def time_check_finite(model: Any, calls: int = 200) -> float | None:
    """Microseconds per call of the model's ``check_finite()`` after a step (None when it has none).

    :param model: the algorithm
    :param calls: calls timed
    :return: microseconds per call
    """
    check = getattr(model, "check_finite", None)
    if check is None:
        return None
    check()
    start = time.perf_counter()
    for _ in range(calls):
        check()
    return (time.perf_counter() - start) * 1e6 / calls
