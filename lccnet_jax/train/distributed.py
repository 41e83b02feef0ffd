"""Data parallelism over a one-axis mesh, on one or many processes.

- :func:`initialize` starts ``jax.distributed`` from the config (or the
  ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``
  environment variables); a single process needs nothing.
- :func:`make_mesh`: all devices of all processes on the ``data`` axis.
- :func:`global_batch`: each process hands its shard of the batch (its
  ``batch_size / process_count`` examples) to
  ``jax.make_array_from_process_local_data``; the result is one global array
  sharded over ``data``.
- :func:`jit_train_step`: the train step jitted with the batch sharded, the
  state replicated and donated. The same code runs on 1 or N devices: the
  step is written for the global batch and XLA partitions it, all-reducing the
  gradients. BatchNorm statistics are those of the global batch (the mean
  over the batch axis of a sharded array is a global mean).
"""

from __future__ import annotations

import os
from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from lccnet_jax.errors import ConfigError

DATA_AXIS = "data"


def initialize(*, coordinator_address: str = "", num_processes: int = 0, process_id: int = -1) -> bool:
    """Starts multi-process JAX when asked to; returns True when it did.

    Arguments left at their defaults are read from ``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``. Without a coordinator address
    this is a no-op (one process). On CPU the collectives go through gloo.

    Raises:
      ConfigError: a coordinator address without a valid process count / id.
    """
    address = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS", "")
    if not address:
        return False
    n = int(num_processes or os.environ.get("JAX_NUM_PROCESSES", "0"))
    pid = int(process_id if process_id >= 0 else os.environ.get("JAX_PROCESS_ID", "-1"))
    if n < 1 or not 0 <= pid < n:
        raise ConfigError(
            f"distributed: coordinator {address!r} needs num_processes >= 1 and 0 <= process_id < num_processes, "
            f"got num_processes={n}, process_id={pid} (set distributed.* or JAX_NUM_PROCESSES / JAX_PROCESS_ID)"
        )
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU backend only; harmless elsewhere
    jax.distributed.initialize(address, num_processes=n, process_id=pid)
    return True


def make_mesh(devices=None) -> Mesh:
    """A one-axis ``data`` mesh over ``devices`` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over ``data``."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array."""
    return NamedSharding(mesh, PartitionSpec())


def local_batch_size(global_batch_size: int, mesh: Mesh) -> int:
    """This process's share of the global batch.

    Raises:
      ConfigError: the batch does not split evenly over the devices.
    """
    n_dev = mesh.devices.size
    if global_batch_size % n_dev:
        raise ConfigError(f"batch size {global_batch_size} is not divisible by the {n_dev} devices of the mesh")
    return global_batch_size // jax.process_count()


def global_batch(local: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Assembles the global batch from every process's local shard (sharded over ``data``)."""
    sharding = batch_sharding(mesh)
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local.items()}


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places a host pytree (the same on every process) replicated on the mesh."""
    sharding = replicated(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def gather(tree: Any) -> Any:
    """A pytree of global arrays as host numpy arrays (all processes get everything)."""
    if jax.process_count() == 1:
        return jax.tree_util.tree_map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def jit_train_step(train_step: Callable, mesh: Mesh, state_template: Any) -> Callable:
    """``jax.jit`` of ``train_step(state, batch, learning_rate)``: batch sharded, state replicated and donated."""
    rep = replicated(mesh)
    state_sharding = jax.tree_util.tree_map(lambda _: rep, state_template)
    return jax.jit(
        train_step,
        in_shardings=(state_sharding, batch_sharding(mesh), rep),
        out_shardings=(state_sharding, rep),
        donate_argnums=(0,),
    )


def jit_eval_step(eval_step: Callable, mesh: Mesh) -> Callable:
    """``jax.jit`` of ``eval_step(variables, batch)``: batch and outputs sharded, variables replicated."""
    return jax.jit(eval_step, in_shardings=(replicated(mesh), batch_sharding(mesh)), out_shardings=batch_sharding(mesh))


def jit_init(init_fn: Callable, mesh: Mesh) -> Callable:
    """``jax.jit`` of a state constructor whose every output is replicated on the mesh."""
    return jax.jit(init_fn, out_shardings=replicated(mesh))
