"""Where the networks run (`device`: auto, cpu, cuda) and in what precision (`train.precision`).

`resolve_device` turns the config's `device` into a torch.device: `auto` is CUDA when torch sees
a CUDA device and the CPU otherwise; `cuda` on a host without one is refused with a ConfigError
(before anything starts), never silently run on the CPU.

`resolve_conv_dtype` turns `train.precision` into the dtype the learner's convolutions (the VAE
encoder and decoder, most of an update's time on pixels) run in under autocast: bf16 on CUDA and
on CPUs with native bf16 arithmetic (AVX512-BF16 or AMX, where oneDNN's bf16 convolutions are
fast), fp32 (None) elsewhere. Everything else of the update stays fp32 (bench/learner.py).
"""

from __future__ import annotations

import functools

import torch

from shared.config import ConfigError


def cuda_available() -> bool:
    """True if this torch build has CUDA and sees at least one device."""
    try:
        return bool(torch.cuda.is_available()) and torch.cuda.device_count() > 0
    except (AssertionError, RuntimeError):  # a CPU build, or a broken driver
        return False


def resolve_device(name: str) -> torch.device:
    """`auto` | `cpu` | `cuda` (or `cuda:N`) -> torch.device; ConfigError for a CUDA device that
    does not exist here."""
    if name == "auto":
        return torch.device("cuda") if cuda_available() else torch.device("cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not cuda_available():
            build = "a CPU-only build" if torch.version.cuda is None else \
                f"CUDA {torch.version.cuda}, but no device is visible"
            raise ConfigError(f"device: {name!r} was asked for, but this torch "
                              f"({torch.__version__}, {build}) has no CUDA device; use "
                              f"device=cpu or device=auto (launch/setup.sh installs a CUDA build "
                              f"of torch where nvidia-smi finds a GPU)")
        dev = torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device: {name!r}: only {torch.cuda.device_count()} CUDA "
                              f"device(s) here")
        return dev
    raise ConfigError(f"device: {name!r} is not one of 'auto', 'cpu', 'cuda'")


@functools.cache
def cpu_has_native_bf16() -> bool:
    """The CPU has bf16 arithmetic (AVX512-BF16 or AMX-BF16): oneDNN's bf16 kernels beat fp32
    there; without it bf16 is emulated and slower, so `precision=auto` keeps fp32."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool({"avx512_bf16", "amx_bf16"} & flags)
    except OSError:
        pass
    return False


def resolve_conv_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """`train.precision` -> the autocast dtype of the convolutions, None for fp32."""
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision == "auto":
        if device.type == "cuda":
            return torch.bfloat16
        return torch.bfloat16 if cpu_has_native_bf16() else None
    raise ConfigError(f"train.precision: {precision!r} is not one of 'auto', 'fp32', 'bf16'")
