"""Compute ceilings for the benchmarks: XLA's FLOP count and the machine's matmul peak.

A benchmark's figure means more next to what the machine could do at best.
``compiled_gflop`` reads the FLOP count XLA's cost analysis gives for a
compiled function; ``matmul_peak_gflops`` times a large matmul on the default device
(float32 unless asked otherwise), the fastest dense kernel XLA has there. ``floor_ms =
GFLOP / peak`` is then a lower bound on the time of a call whose work is all
convolutions and matmuls (direct algorithms; no Winograd/FFT), whatever the
framework.

Used by ``bench_latency.py`` and ``bench_train.py``; not part of the library.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np


def compiled_gflop(compiled) -> float:
    """FLOPs (in units of 1e9) of a ``jax.stages.Compiled``, NaN if XLA gives none."""
    try:
        analysis = compiled.cost_analysis()
    except Exception:  # some backends do not implement it
        return float("nan")
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0] if analysis else {}
    flops = (analysis or {}).get("flops")
    return float(flops) / 1e9 if flops else float("nan")


def matmul_peak_gflops(n: int | None = None, repeats: int = 10, dtype=jnp.float32) -> float:
    """Median GFLOP/s of an ``(n, n) @ (n, n)`` jitted matmul on the default device.

    ``n`` defaults to 2048 on a CPU and 8192 on an accelerator (where a smaller
    product is too short to time one call at a time). On NVIDIA GPUs JAX runs
    float32 matmuls as TF32 by default, so the float32 figure there is TF32's.
    """
    if n is None:
        n = 2048 if jax.default_backend() == "cpu" else 8192
    key_a, key_b = jax.random.split(jax.random.key(0))
    a = jax.random.normal(key_a, (n, n), dtype)
    b = jax.random.normal(key_b, (n, n), dtype)
    matmul = jax.jit(jnp.dot).lower(a, b).compile()
    for _ in range(2):
        jax.block_until_ready(matmul(a, b))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(matmul(a, b))
        times.append(time.perf_counter() - start)
    return 2.0 * n**3 / float(np.median(times)) / 1e9


def peak_label(dtype=jnp.float32) -> str:
    """What :func:`matmul_peak_gflops` measured, for printed tables."""
    name = jnp.dtype(dtype).name
    n = 2048 if jax.default_backend() == "cpu" else 8192
    tf32 = " (TF32 by default)" if name == "float32" and jax.default_backend() == "gpu" else ""
    return f"{name}{tf32} matmul peak ({n}^3, jitted)"
