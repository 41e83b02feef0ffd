"""XLA workarounds for the generator: a fusion barrier and a vmap-friendly gather.

Why the generator needs it: XLA's CPU fusion copies a cheap element-wise
producer into every consumer fusion, so a ray cast (thousands of element-wise
operations per ray) read by several consumers, or by a blur at shifted
positions, is recomputed each time, and a long chain fused into a fusion that
also gathers is no longer vectorised. ``lax.optimization_barrier`` does not
prevent this on CPU. A scatter's result is never fused into its consumers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


@jax.custom_batching.custom_vmap
def materialize(x: jax.Array) -> jax.Array:
    """Returns ``x`` (any shape and dtype) unchanged, computed once into its own buffer.

    An identity scatter over all elements (about one memory pass). Under
    ``vmap`` each batch element gets its own scatter: one batched scatter
    makes XLA lay the batch axis minor and lose the vectorisation over rays.
    """
    flat = x.reshape(-1)
    n = flat.shape[0]
    out = flat.at[jnp.arange(n)].set(flat, unique_indices=True, indices_are_sorted=True)
    return out.reshape(x.shape)


@materialize.def_vmap
def _materialize_vmap(axis_size, in_batched, x):
    if not in_batched[0]:
        return materialize(x), False
    return jnp.stack([materialize(x[b]) for b in range(axis_size)]), True


@jax.custom_batching.custom_vmap
def take(values: jax.Array, index: jax.Array) -> jax.Array:
    """``values[index]`` for a 1-D table; under ``vmap`` one flat gather.

    Args:
      values: ``(P,)`` table.
      index: integer array (any shape) of rows in ``[0, P)``.

    Returns:
      ``values[index]``, the shape of ``index``.

    A batched gather (batched table and batched indices) is several times
    slower on CPU than a gather from the flattened table at offset indices.
    """
    return values[index]


@take.def_vmap
def _take_vmap(axis_size, in_batched, values, index):
    values_b, index_b = in_batched
    if not values_b:
        return take(values, index), index_b
    if not index_b:
        index = jnp.broadcast_to(index, (axis_size,) + index.shape)
    offsets = (jnp.arange(axis_size, dtype=index.dtype) * values.shape[1]).reshape((axis_size,) + (1,) * (index.ndim - 1))
    return take(values.reshape(-1), index + offsets), True


def materialize_many(arrays):
    """:func:`materialize` for a list of same-shape arrays with one scatter of whole rows.

    Cheaper than one :func:`materialize` each: the scatter indices are one per
    array instead of one per element.
    """
    arrays = list(arrays)
    if not arrays:
        return []
    stacked = jnp.stack([a.reshape(-1) for a in arrays])
    out = _materialize_rows(stacked)
    return [out[i].reshape(arrays[i].shape) for i in range(len(arrays))]


@jax.custom_batching.custom_vmap
def _materialize_rows(stacked: jax.Array) -> jax.Array:
    rows = stacked.shape[0]
    return stacked.at[jnp.arange(rows)].set(stacked, unique_indices=True, indices_are_sorted=True)


@_materialize_rows.def_vmap
def _materialize_rows_vmap(axis_size, in_batched, stacked):
    if not in_batched[0]:
        return _materialize_rows(stacked), False
    return jnp.stack([_materialize_rows(stacked[b]) for b in range(axis_size)]), True
