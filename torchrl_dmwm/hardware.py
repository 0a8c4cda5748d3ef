"""What the CPU can do for bf16: whether ``torch.autocast("cpu", torch.bfloat16)`` pays off.

bf16 autocast is only faster on a CPU with bf16 instructions (Intel AMX or AVX512-BF16, as on
Sapphire Rapids and later Xeons). Without them oneDNN converts to fp32 around every product and
bf16 is slower than fp32: on an AVX512 Xeon without either, the imagination update of
``benchmarks/bench_imagination.py`` took 6.5 s in bf16 against 3.8 s in fp32, where an AMX
Xeon gave 2.0 s against 4.6 s (README, "Benchmarks").
"""

from __future__ import annotations

import platform

import torch

__all__ = ["cpu_description", "cpu_has_native_bf16"]


def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX tiles or AVX512-BF16)."""
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def _model_name() -> str:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_description() -> str:
    """One line for benchmark headers: model, torch's vector ISA, and the bf16 verdict."""
    if torch.cpu._is_amx_tile_supported():
        bf16 = "bf16 native (AMX)"
    elif torch.cpu._is_avx512_bf16_supported():
        bf16 = "bf16 native (AVX512-BF16)"
    else:
        bf16 = "no native bf16: bf16 autocast is emulated and slower than fp32"
    return f"CPU {_model_name()}, {torch.backends.cpu.get_cpu_capability()}, {bf16}"
