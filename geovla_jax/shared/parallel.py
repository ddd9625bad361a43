"""Device mesh, the FSDP partition rule, and multi-host start-up (DESIGN §3).

One mesh with axes ('data', 'fsdp'). The batch is split over both axes; every parameter (and
optimizer moment) of at least `min_bytes` is split along its largest dimension divisible by the
fsdp size, everything else is replicated. XLA then all-gathers weights before use and
reduce-scatters gradients, which is FSDP/ZeRO-3 expressed as shardings on a plain `jax.jit`.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from geovla_jax.shared.errors import MeshError  # noqa: F401  (re-exported: parallel.MeshError)

BATCH_AXES = ("data", "fsdp")


def initialize_distributed() -> None:
    """`jax.distributed.initialize()` when launched as one of several processes.

    Detected from JAX's own cluster environments (SLURM, TPU, ...) or the explicit
    JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID variables; a no-op otherwise,
    so the same entry point runs on a laptop.
    """
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
            process_id=int(os.environ["JAX_PROCESS_ID"]),
        )
    elif os.environ.get("SLURM_NTASKS", "1") != "1":
        jax.distributed.initialize()
    logging.info("process %d of %d, %d local / %d global devices", jax.process_index(), jax.process_count(),
                 jax.local_device_count(), jax.device_count())


_BARRIER_IDS = itertools.count()


def barrier(name: str, timeout_s: float = 3600.0) -> None:
    """Block until every process reaches this point; a no-op in a single process.

    Why not a device collective (`multihost_utils.sync_global_devices`): CPU (gloo) collectives give up
    when a peer is 30 s late, and processes that compile the same step on a loaded host finish minutes
    apart. The coordination service's barrier (reached through orbax's public multihost API) waits as
    long as we allow, so callers meet here after compiling and before the first collective runs.
    """
    if jax.process_count() == 1:
        return
    from orbax.checkpoint import multihost

    sync = multihost.get_barrier_sync_fn()
    sync(key=f"geovla/{name}/{next(_BARRIER_IDS)}", timeout_ms=int(timeout_s * 1000))


def make_mesh(mesh_config, devices=None) -> Mesh:
    """Mesh ('data', 'fsdp') from config.train.mesh; -1 in one axis takes the remaining devices."""
    devices = np.asarray(jax.devices() if devices is None else devices)
    n = devices.size
    data, fsdp = int(mesh_config.data), int(mesh_config.fsdp)
    if data == -1 and fsdp == -1:
        raise MeshError("train.mesh: at most one of data/fsdp may be -1")
    if fsdp == -1:
        fsdp = n // data if data > 0 and n % data == 0 else 0
    elif data == -1:
        data = n // fsdp if fsdp > 0 and n % fsdp == 0 else 0
    if data <= 0 or fsdp <= 0 or data * fsdp != n:
        raise MeshError(f"train.mesh data={mesh_config.data} x fsdp={mesh_config.fsdp} does not match the "
                        f"{n} available devices; set --config.train.mesh.data/fsdp so that data*fsdp == {n}")
    return Mesh(devices.reshape(data, fsdp), BATCH_AXES)


def fsdp_spec(shape, dtype, fsdp_size: int, min_bytes: int) -> P:
    """PartitionSpec for one array: split the largest dim divisible by fsdp_size if big enough."""
    nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if fsdp_size <= 1 or nbytes < min_bytes or not shape:
        return P()
    for axis in sorted(range(len(shape)), key=lambda i: -shape[i]):
        if shape[axis] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[axis] = "fsdp"
            return P(*spec)
    return P()


def fsdp_shardings(tree, mesh: Mesh, min_bytes: int):
    """NamedShardings for a pytree of arrays or ShapeDtypeStructs under the FSDP rule."""
    size = mesh.shape["fsdp"]
    return jax.tree.map(lambda x: NamedSharding(mesh, fsdp_spec(x.shape, x.dtype, size, min_bytes)), tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis over ('data', 'fsdp'); the rest replicated."""
    return NamedSharding(mesh, P(BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def to_global_array(local_batch: dict, mesh: Mesh, sharding=None) -> dict:
    """This process's rows -> global jax.Arrays (`jax.make_array_from_process_local_data`).

    sharding: a jax.sharding.Sharding, a PartitionSpec on `mesh`, or None = leading (batch) axis split
    over all mesh axes. Non-numeric entries (frame ids) are dropped. (The trainer places its batches
    itself, `Trainer.global_batch`, with the shapes it compiled for.)
    """
    if sharding is None:
        sharding = P(tuple(mesh.axis_names))
    if isinstance(sharding, P):
        sharding = NamedSharding(mesh, sharding)
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
            for k, v in local_batch.items() if np.asarray(v).dtype.kind in "biuf"}


def check_batch_divisible(global_batch: int, mesh: Mesh) -> None:
    n = mesh.devices.size
    if global_batch % n:
        raise MeshError(f"train.global_batch={global_batch} is not divisible by the {n} devices of the mesh")
    if global_batch % jax.process_count():
        raise MeshError(f"train.global_batch={global_batch} is not divisible by the {jax.process_count()} processes")


_ACTIVATION_MESH: list = []  # the mesh whose batch axes activations are pinned to while tracing


@contextlib.contextmanager
def activation_mesh(mesh: Mesh):
    """While tracing under this context, `constrain_activations` pins batch axes to `mesh`."""
    _ACTIVATION_MESH.append(mesh)
    try:
        yield
    finally:
        _ACTIVATION_MESH.pop()


def constrain_activations(x):
    """Pin an activation's leading (batch) axis to ('data', 'fsdp') inside a traced train step.

    Called at the input of every LLM block, so that XLA keeps activations batch-sharded instead of
    gathering them beside the FSDP weights. A no-op outside `activation_mesh` (inference, tests of
    single modules) and when the batch does not divide over the mesh.
    """
    if not _ACTIVATION_MESH:
        return x
    mesh = _ACTIVATION_MESH[-1]
    if mesh.devices.size == 1 or x.shape[0] % mesh.devices.size:
        return x
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, P(BATCH_AXES)))
