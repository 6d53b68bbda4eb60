"""What machine a benchmark ran on (printed in every benchmark's JSON)."""
from __future__ import annotations

import os
import platform

import torch


# instruction sets that decide how fast reduced-precision products run (bfloat16 products
# are ~2.5x faster than float32 where the CPU has AVX512-BF16, and far slower where it has none)
_REDUCED_PRECISION_FLAGS = ("avx512_bf16", "amx_bf16", "avx512_fp16", "amx_tile")


def machine_info() -> dict:
    """CPU model, core count, its bfloat16/float16 instruction sets, torch version and thread
    count."""
    cpu, flags = None, set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:  # the first processor's entries
                if line.startswith("model name") and cpu is None:
                    cpu = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    cpu = cpu or platform.processor() or platform.machine()
    return {
        "cpu": cpu,
        "cpu_reduced_precision_flags": [f for f in _REDUCED_PRECISION_FLAGS if f in flags],
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
