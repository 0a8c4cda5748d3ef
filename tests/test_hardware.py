"""The CPU's bf16 verdict used by the training script's warning and the benchmark headers."""

import pytest
import torch

from torchrl_dmwm.hardware import cpu_description, cpu_has_native_bf16


@pytest.mark.parametrize(
    ("amx", "avx512_bf16", "native", "verdict"),
    [
        (True, False, True, "bf16 native (AMX)"),
        (False, True, True, "bf16 native (AVX512-BF16)"),
        (False, False, False, "no native bf16"),
    ],
)
def test_bf16_verdict_follows_the_cpu_flags(monkeypatch, amx, avx512_bf16, native, verdict):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    assert cpu_has_native_bf16() is native
    description = cpu_description()
    assert verdict in description
    assert torch.backends.cpu.get_cpu_capability() in description
