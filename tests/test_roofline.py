"""The FLOP count the benchmarks report (benchmarks/roofline.py) against hand counts."""

from __future__ import annotations

import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
from roofline import compiled_gflop, matmul_peak_gflops  # noqa: E402


def test_matmul_and_conv_flops_match_hand_counts():
    a, b = jnp.ones((64, 96)), jnp.ones((96, 32))
    assert compiled_gflop(jax.jit(jnp.dot).lower(a, b).compile()) * 1e9 == 2 * 64 * 96 * 32
    x, w = jnp.ones((2, 16, 24, 8)), jnp.ones((3, 3, 8, 12))
    conv = jax.jit(lambda x, w: jax.lax.conv_general_dilated(
        x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")))
    flops = compiled_gflop(conv.lower(x, w).compile()) * 1e9
    # XLA counts the multiply-adds whose input pixel is inside the image (not the zero padding).
    taps = sum(1 for i in range(16) for j in range(24) for di in (-1, 0, 1) for dj in (-1, 0, 1)
               if 0 <= i + di < 16 and 0 <= j + dj < 24)
    np.testing.assert_allclose(flops, 2 * 2 * taps * 8 * 12, rtol=1e-6)
    assert flops < 2 * 2 * 16 * 24 * 9 * 8 * 12  # below the padded count: a floor, not an overestimate


def test_peak_is_the_matmul_flops_over_the_median_call_time(monkeypatch):
    """A fake clock instead of timing: the five timed calls last 10, 50, 20, 40, 30 ms, so the median is
    30 ms and the rate 2 n^3 / 0.03 s, whatever the machine (warm-up calls read no clock)."""
    import roofline

    stamps, t = [], 100.0
    for ms in (10, 50, 20, 40, 30):
        stamps += [t, t + ms / 1e3]
        t += 1.0
    monkeypatch.setattr(roofline.time, "perf_counter", iter(stamps).__next__)
    n = 32
    assert matmul_peak_gflops(n=n, repeats=5) == pytest.approx(2.0 * n**3 / 0.03 / 1e9, rel=1e-9)
