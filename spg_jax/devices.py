"""Batches across devices: a vmapped batch (study members, calibration conditions) split along
its batch axis over a one-dimensional ``jax.sharding.Mesh`` of the visible devices.

Each device advances its share of the members; the members do not interact, so the compiled
program needs no communication beyond gathering results on the host. A batch is padded to a
multiple of the device count with copies of its first member (``padded``), whose results are
dropped. On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before JAX
starts) splits the host into N devices.

Several processes (hosts) share one batch after ``initialize_processes`` (``jax.distributed``):
every process sets up the same batch, the mesh spans the devices of all of them, each process
feeds the members on its own devices (``place``) and every process gets every member's results
(``fetch``), so the host checks run alike everywhere; a stop requested in one process (SIGINT /
SIGTERM) stops all of them at the same chunk boundary (``any_process``). A calibration's batch
of process conditions returns its curves on every device (``replicate``), and process 0 shares
what its output folder holds (``share_bytes``).
"""
from __future__ import annotations

import math

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def initialize_processes(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join a run of ``num_processes`` processes (``jax.distributed.initialize``): coordinator
    "host:port" of process 0, this process's id 0 .. num_processes - 1. Call it before any JAX
    computation. CPU processes exchange data through gloo."""
    if not (isinstance(num_processes, int) and num_processes >= 1 and 0 <= process_id < num_processes):
        raise ValueError(f"process id {process_id!r} of {num_processes!r} processes: give 0 <= id < processes")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)


def batch_devices(size: int, devices: int | None = None) -> list:
    """The devices a batch of ``size`` members runs on: the first ``devices`` visible ones (None:
    all), at most one per member. Raises ValueError for a count the machine does not have."""
    visible = jax.devices()
    count = len(visible) if devices is None else devices
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= len(visible):
        raise ValueError(f"devices = {devices!r}: this process sees {len(visible)} {visible[0].platform} device(s); "
                         f"give 1 to {len(visible)} (on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N "
                         f"before starting splits the host into N)")
    if jax.process_count() > 1:  # every process takes part in every batch: all devices, the batch padded
        if count != len(visible):
            raise ValueError(f"devices = {devices!r}: with {jax.process_count()} processes a batch spans all "
                             f"{len(visible)} devices (leave the count out)")
        return visible
    return visible[:max(1, min(count, size))]


def padded(members: list, devices: list) -> list:
    """``members`` padded with copies of the first to a multiple of the device count."""
    return list(members) + [members[0]] * (math.ceil(len(members) / len(devices)) * len(devices) - len(members))


def batch_sharding(devices: list) -> NamedSharding | None:
    """The sharding that splits a leading batch axis over ``devices`` (None for one device)."""
    if len(devices) == 1:
        return None
    return NamedSharding(Mesh(np.array(devices), (BATCH_AXIS,)), PartitionSpec(BATCH_AXIS))


def place(tree, devices: list):
    """Put a stacked pytree (every leaf with a leading batch axis, a multiple of the device
    count) on ``devices``, split along the batch axis (host side)."""
    sharding = batch_sharding(devices)
    if sharding is None:
        return tree
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    # every process holds the whole batch on its host and feeds the members of its own devices
    return jax.tree_util.tree_map(
        lambda a: jax.make_array_from_callback(np.shape(a), sharding, lambda index: np.asarray(a)[index]), tree)


def fetch(tree):
    """Every member's values of a batch's results, on this process's host (with several
    processes, gathered from all of them)."""
    return tree if jax.process_count() == 1 else multihost_utils.process_allgather(tree, tiled=True)


def any_process(flag: bool) -> bool:
    """Whether ``flag`` holds in any process (host side). With several processes this is a
    collective: every process calls it at the same point of the same loop, so that all of them
    take the same branch (e.g. all stop when one of them got SIGINT)."""
    if jax.process_count() == 1:
        return bool(flag)
    return bool(np.any(multihost_utils.process_allgather(np.asarray([flag], np.int32))))


def share_bytes(payload: bytes) -> bytes:
    """Process 0's ``payload`` in every process (host side; a collective: every process calls
    it at the same point, each with its own payload, which only process 0's replaces)."""
    if jax.process_count() == 1:
        return payload
    size = multihost_utils.broadcast_one_to_all(np.asarray(len(payload), np.int64))
    buffer = np.zeros(int(size), np.uint8)
    if jax.process_index() == 0:
        buffer[:] = np.frombuffer(payload, np.uint8)
    return np.asarray(multihost_utils.broadcast_one_to_all(buffer)).tobytes()


def replicate(tree, devices: list):
    """Inside a traced function: every device of ``devices`` holds all of ``tree`` (the results
    of a batch split over them, so that each process can read them)."""
    if len(devices) == 1:
        return tree
    return jax.lax.with_sharding_constraint(tree, NamedSharding(Mesh(np.array(devices), (BATCH_AXIS,)), PartitionSpec()))


def constrain(tree, devices: list):
    """Inside a traced function: split a stacked pytree's batch axis over ``devices``."""
    sharding = batch_sharding(devices)
    return tree if sharding is None else jax.lax.with_sharding_constraint(tree, sharding)
