"""Timing shared by the benchmark scripts (imported from their own folder): medians, and the
machine line every printed time stands beside."""

from __future__ import annotations

import os
import platform
import statistics
import time
from pathlib import Path


def cpu_flags() -> str:
    """``/proc/cpuinfo`` (empty where there is none)."""
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def machine() -> str:
    """``2 cores, AMD EPYC ..., AVX2, no AVX-512 BF16, no AMX``: the cores, the processor and its
    vector units (Linux; elsewhere the platform's word for the processor)."""
    flags = cpu_flags()
    model = next((line.split(":", 1)[1].strip() for line in flags.splitlines() if line.startswith("model name")),
                 platform.processor() or platform.machine())
    vec = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
    bf16 = ("AVX-512 BF16" if "avx512_bf16" in flags else "no AVX-512 BF16") + (", AMX" if "amx_tile" in flags else ", no AMX")
    return f"{os.cpu_count()} cores, {model}, {vec}, {bf16}"


def median_seconds(fn, repeats: int, warmup: int = 0) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
