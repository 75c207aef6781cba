"""Numeric precision (fp32, or bf16 mixed precision where bf16 matmuls are fast) and the device asked for."""

from __future__ import annotations

import contextlib
import functools

import torch as th

from sb3_dasp.common.validation import check_choice

PRECISIONS = ("fp32", "bf16", "auto")


@functools.cache
def cpu_has_amx() -> bool:
    """Whether this CPU has AMX bf16 units (Linux ``/proc/cpuinfo`` flag ``amx_bf16``), where bf16 matmuls are fast."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            return any("amx_bf16" in line for line in cpuinfo if line.startswith("flags"))
    except OSError:
        return False


def check_device(device: th.device | str) -> None:
    """Refuse a CUDA device on a machine without one, which SB3 would replace by the CPU without a word.

    :param device: the device asked for (``"auto"``: the GPU when there is one)
    :raises ValueError: naming the device and the choices
    """
    if device == "auto":
        return
    try:
        kind = th.device(device).type
    except (RuntimeError, TypeError):
        raise ValueError(f"device={device!r} is not a device: pass 'auto', 'cpu', 'cuda' or 'cuda:<index>'") from None
    if kind == "cuda" and not th.cuda.is_available():
        raise ValueError(
            f"device={str(device)!r}: no CUDA GPU is available here; pass device='auto' (the GPU when there is one) "
            "or 'cpu'"
        )


def check_precision(precision: str) -> None:
    """Refuse a precision argument that is not one of :data:`PRECISIONS`.

    :param precision: the argument
    :raises ValueError: naming the value and the choices
    """
    check_choice("precision", precision, PRECISIONS)


def resolve_precision(precision: str, device: th.device) -> str:
    """Turn a precision argument into the precision that runs on ``device``.

    ``"auto"`` picks bf16 mixed precision where bf16 matmuls are fast (a CUDA GPU with bf16 support, a CPU with
    AMX) and fp32 elsewhere (without AMX, bf16 on a CPU is slower than fp32).

    :param precision: ``"fp32"``, ``"bf16"`` or ``"auto"``
    :param device: the device the networks live on
    :return: ``"fp32"`` or ``"bf16"``
    """
    check_precision(precision)
    if precision == "bf16" and device.type == "cuda" and not th.cuda.is_bf16_supported():
        raise ValueError(
            f"precision='bf16' on {device}, a GPU without bf16 support: pass precision='fp32' (or 'auto', which picks "
            "it there)"
        )
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if th.cuda.is_bf16_supported() else "fp32"
    return "bf16" if device.type == "cpu" and cpu_has_amx() else "fp32"


def full_precision(device: th.device) -> contextlib.AbstractContextManager:
    """An fp32 region inside an autocast one, for values that differ by less than bf16 resolves: the smoothing terms
    compare a network at a state and at perturbations of 0.001-0.01 of its std, which bf16's 8 bits of mantissa
    (steps of 0.004-0.008 near 1) would mostly round away.

    :param device: the device the networks live on
    """
    return th.autocast(device_type=device.type, enabled=False)


def autocast(precision: str, device: th.device) -> contextlib.AbstractContextManager:
    """The autocast region of a resolved precision: bf16 matmuls with fp32 weights, or nothing for fp32.

    :param precision: ``"fp32"`` or ``"bf16"``
    :param device: the device the networks live on
    """
    return th.autocast(device_type=device.type, dtype=th.bfloat16, enabled=precision == "bf16")
