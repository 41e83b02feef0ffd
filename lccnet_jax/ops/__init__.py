"""Pure-jnp operators used by the models: the correlation (cost volume) layer."""

from lccnet_jax.ops.correlation import (
    correlation,
    correlation_matmul,
    correlation_patches,
    correlation_rows,
    correlation_shifts,
    correlation_tiled,
)

__all__ = [
    "correlation",
    "correlation_matmul",
    "correlation_patches",
    "correlation_rows",
    "correlation_shifts",
    "correlation_tiled",
]
