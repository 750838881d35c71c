"""Batch-axis sharding shared by sweeps and calibrations (issue 8).

A batch of independent members (sweep members, calibration velocities) lies along the leading
axis of every array. `shard` places that axis on a 1-D `jax.sharding.Mesh` named "batch" with
`NamedSharding(mesh, PartitionSpec("batch"))`, and `over_batch` wraps the vmapped per-member
function in a `jax.shard_map` over the same mesh, so each device computes its own slice of
members (the members are independent: the only communication is what a reduction over members
needs, e.g. a calibration loss, and the gathering of results).

Padding: a batch must be a multiple of the device count. `padded_batch` rounds the batch size
up, `pad_indices` fills the tail with copies of the batch's last member (valid parameters, so the
padded lanes run the same physics and cannot fail differently); callers drop the copies from
their results (sweep) or give them zero weight (calibration loss).

Multi-process / multi-host (`jax.distributed`): call `initialize(...)` (or
`jax.distributed.initialize()` directly) first in every process; `jax.devices()` then lists the
devices of all processes and the mesh spans them. Every process runs the same program on the same
host inputs (scene, member list: small), `shard` hands each process only the slices of its own
devices (`jax.make_array_from_callback`), and `to_local` gathers outputs that are not fully
addressable with `jax.experimental.multihost_utils.process_allgather`, so every process ends
with the complete results. Only the main process (`is_main_process`: process 0) writes the
summary and prints; the other processes compute their part and stay silent. With several
processes the batch is sharded over all devices (`device_count` refuses a subset: a process whose
devices are outside the mesh could not take part in the collectives).

On CPU, cross-process collectives need `jax_cpu_collectives_implementation = "gloo"` (XLA's CPU
client has none by default); `initialize` sets it before the backend starts.
"""
from __future__ import annotations

import math

import jax
import numpy as np

from ..scenes.scene import SceneError

AXIS = "batch"


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """`jax.distributed.initialize` with gloo CPU collectives. Arguments None: JAX's cluster
    auto-detection (SLURM, Open MPI, cloud TPU ...; JAX_COORDINATOR_ADDRESS). Must run before any
    JAX computation in the process."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)


def is_main_process() -> bool:
    return jax.process_index() == 0


def device_count(devices: int | None = None) -> int:
    """Number of devices to shard over: `devices` (1..visible) or all visible devices (None)."""
    total = len(jax.devices())
    n = total if devices is None else int(devices)
    if n < 1 or n > total:
        raise SceneError(f"--devices {devices}: allowed 1..{total} (visible devices)")
    if jax.process_count() > 1 and n != total:
        raise SceneError(f"--devices {devices}: with {jax.process_count()} processes the batch is "
                         f"sharded over all {total} devices of all processes; leave --devices out")
    return n


def padded_batch(n_members: int, ndev: int, batch: int | None = None) -> int:
    """Members per compiled batch: `batch` (default all members) rounded up to a multiple of ndev."""
    b = batch or n_members
    return max(ndev, int(math.ceil(b / ndev)) * ndev)


def pad_indices(idx: list, size: int) -> list:
    """idx (non-empty) filled to `size` with copies of its last entry."""
    return list(idx) + [idx[-1]] * (size - len(idx))


def batch_mesh(ndev: int):
    """1-D Mesh ("batch") over the first ndev devices; None for one device in one process (plain
    jit, no sharding)."""
    if ndev == 1 and jax.process_count() == 1:
        return None
    from jax.sharding import Mesh
    return Mesh(np.array(jax.devices()[:ndev]), (AXIS,))


def over_batch(fn, mesh, batched: tuple):
    """`fn` (already vmapped over the leading axis of its batched arguments) as a `jax.shard_map`
    over the mesh: each device applies fn to its own slice of members, with no communication.
    batched: per positional argument, True = batch-sharded, False = replicated (a pytree such as
    the Model); every output is batch-sharded. Unchanged when mesh is None.

    Why shard_map and not sharding propagation alone: outputs built from replicated data (the
    initial state from the Model's arrays) were found replicated (PartitionSpec()), and the
    partitioner then ran every member on every device; shard_map fixes the layout."""
    if mesh is None:
        return fn
    from jax.sharding import PartitionSpec
    specs = tuple(PartitionSpec(AXIS) if b else PartitionSpec() for b in batched)
    # check_vma off: the step's lax.cond / while_loop mix batch-varying and replicated values,
    # which the replication checker does not need to verify (the body has no collectives).
    return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(AXIS),
                         check_vma=False)


def shard(tree, mesh):
    """Arrays of `tree` (leading axis = batch, a multiple of the mesh size) sharded over the
    mesh; unchanged when mesh is None. Every process passes the same full host values."""
    if mesh is None:
        return tree
    from jax.sharding import NamedSharding, PartitionSpec
    s = NamedSharding(mesh, PartitionSpec(AXIS))
    if jax.process_count() == 1:
        return jax.device_put(tree, s)
    return _global(tree, s)


def replicate(tree, mesh):
    """Arrays of `tree` replicated on every device of the mesh (only needed with several
    processes, where a jitted program's arguments must be global arrays); unchanged otherwise."""
    if mesh is None or jax.process_count() == 1:
        return tree
    from jax.sharding import NamedSharding, PartitionSpec
    return _global(tree, NamedSharding(mesh, PartitionSpec()))


def _global(tree, s):
    """Global arrays with sharding `s` built from the same full host values in every process:
    each process places only the slices of its own devices."""
    def put(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, s, lambda index: a[index])
    return jax.tree_util.tree_map(put, tree)


def to_local(tree):
    """Leaves that are not fully addressable (global arrays of a multi-process run) gathered from
    every process into local arrays; other leaves unchanged. Collective: with several processes
    every process must call it on the same tree."""
    def get(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            from jax.experimental import multihost_utils
            return jax.numpy.asarray(multihost_utils.process_allgather(a, tiled=True))
        return a
    return jax.tree_util.tree_map(get, tree)
