"""Pure-jnp operators used by the models: the correlation (cost volume) layer."""

from lccnet_jax.ops.correlation import correlation, correlation_reference

__all__ = ["correlation", "correlation_reference"]
