"""One run split over several devices: the particles partitioned spatially, a halo exchanged at
every neighbour access.

The particles are ordered along the longest axis of their bounding box (slabs of a
``jax.sharding.Mesh`` of devices, one axis ``PARTICLE_AXIS``) and padded with inert particles to
a multiple of the device count; device d holds the rows d n_local ... (d + 1) n_local - 1 of
every particle array. The step itself is the single-device step (``integrate.run_chunk``),
compiled for arrays split along their particle axis: element-wise work stays on each device and
XLA adds the all-reduces of the sums and extrema (energies, the stable step, the status). The
neighbour accesses, the only reads of another particle's values, are the operators' gathers
(``shape.Ell.apply`` of P and D, ``shape.SlotTranspose.sum`` of their transpose); here they are
``HaloEll`` and ``HaloTranspose``, which first exchange a halo (``jax.lax.all_to_all`` inside
``jax.shard_map``):

* a row gather reads the values at the particles its rows' neighbour lists name; device d
  receives from each device the values of the particles of that device its rows name (at most
  ``Halo.width`` per pair), appended to its own rows: its column indices point into its rows
  followed by the received blocks;
* a transposed gather reads per-slot values of the rows whose neighbour lists name a particle;
  device d receives, from each device, the slot values of that device's rows that name one of d's
  particles.

The halo is planned on the host from the operators' neighbour lists (``plan``), once per set of
operators: with the kernel of the set-up for the whole run (total Lagrangian, no kernel
updates) the lists, and so the halo, do not change however far particles move.

An inert padding particle has no neighbours and is no one's neighbour: a zero row of P and D, no
transposed slot, no volume of integration, no stabilization, no velocity, no prescribed motion,
no probe; its mass is that of a real particle (so its acceleration is 0 / m, not 0 / 0) and it
sits at the real particle farthest along the wall's normal (clear of a wall). It exerts and
feels no force and adds nothing to any record. Between chunks the host holds states in the
problem's own particle order without the padding (``split_state`` / ``gather_state``), so its
checks, frames and checkpoints are those of a one-device run; the records are the same, to
round-off (sums add in another order). With several processes (``jax.distributed``) the mesh
spans the devices of all of them: each process feeds its own devices' rows and gathers all rows.

Not split yet: kernel updates and bond failure (the rebuilt lists would need the halo planned
again inside the compiled loop, and the partition redrawn as particles move), the tool's
contact, finite-element parts and heat conduction (``supported`` refuses them).
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .devices import batch_devices, fetch
from .shape import Ell, SlotTranspose

PARTICLE_AXIS = "particles"


def _on_slabs(local, mesh: Mesh, *arrays):
    """``local`` applied by every device of ``mesh`` to its rows of ``arrays`` (each split along
    its first axis), the result split alike (``jax.shard_map``)."""
    split = PartitionSpec(PARTICLE_AXIS)
    return jax.shard_map(local, mesh=mesh, in_specs=(split,) * len(arrays), out_specs=split)(*arrays)


def _exchange(local, send):
    """Inside shard_map: local [n, ...] this device's values, send [D x H] the local indices sent
    to each device (H per device) -> [n + D x H, ...], its values followed by those received
    from each device in device order."""
    received = jax.lax.all_to_all(local[send], PARTICLE_AXIS, 0, 0, tiled=True)
    return jnp.concatenate([local, received])


@partial(jax.tree_util.register_dataclass, data_fields=["cols", "vals", "send"], meta_fields=["mesh"])
@dataclasses.dataclass(frozen=True)
class HaloEll:
    """``shape.Ell`` with its rows split over ``mesh``: ``(A f)[r] = sum_k vals[r, k] f[col]``.

    cols: [N, K] int32, per device block the index into its rows (0 .. n - 1) followed by its
    received halo (n + s H + h: entry h of device s); vals: [N, K] or [N, K, C] as in ``Ell``;
    send: [D, D H] int32, row s: the local indices device s sends, H to each device; mesh: the
    devices (one axis ``PARTICLE_AXIS``). f and the result are split along their first axis.
    """

    cols: jax.Array
    vals: jax.Array
    send: jax.Array
    mesh: Mesh

    def apply(self, f):
        return _on_slabs(lambda cols, vals, send, f: Ell(cols, vals).apply(_exchange(f, send[0])), self.mesh,
                         self.cols, self.vals, self.send, f)


@partial(jax.tree_util.register_dataclass, data_fields=["slot", "mask", "send"], meta_fields=["mesh"])
@dataclasses.dataclass(frozen=True)
class HaloTranspose:
    """``shape.SlotTranspose`` with its rows split over ``mesh``.

    slot: [N, KT] int32, per device block the flat index into its rows' slots (m K + k, m local)
    followed by its received halo (n K + s H + h); mask: [N, KT] bool; send: [D, D H] int32, row
    s: the flat local slot indices device s sends, H to each device.
    """

    slot: jax.Array
    mask: jax.Array
    send: jax.Array
    mesh: Mesh

    def sum(self, w):
        def local(slot, mask, send, w):
            flat = w.reshape((-1,) + w.shape[2:])
            return SlotTranspose(slot, mask).sum(_exchange(flat, send[0])[:, None])

        return _on_slabs(local, self.mesh, self.slot, self.mask, self.send, w)


@dataclasses.dataclass(frozen=True)
class Halo:
    """A halo plan (host side): send [D, D H] local indices, and the remapped indices [N, K] of
    the gather that reads the halo; width H; entries: the values received over all devices
    (without the padding of the plan)."""

    send: np.ndarray
    remapped: np.ndarray
    width: int
    entries: int


def plan(targets, block: int, devices: int, unit: int = 1) -> Halo:
    """Plan the halo of a gather whose rows are split in blocks of ``block`` rows.

    targets: [N, K] int, the global index each row's slot reads, into a source array whose rows
    are split in blocks of block x unit entries (unit = 1: a particle array; unit = K: the flat
    slots of a particle array); returns the send lists and the targets remapped to each block's
    own entries followed by its received halo."""
    targets = np.asarray(targets, np.int64)
    span = block * unit  # source entries per device
    owner = targets // span
    row_device = np.arange(targets.shape[0]) // block
    needs = [[np.unique(targets[row_device == d][owner[row_device == d] == s]) if s != d else np.zeros(0, np.int64)
              for s in range(devices)] for d in range(devices)]  # needs[d][s]: global entries of s that d reads
    width = max(1, max(len(n) for row in needs for n in row))
    send = np.zeros((devices, devices * width), np.int64)
    remapped = targets - owner * span  # own entries: the local index
    for d in range(devices):
        rows = row_device == d
        for s in range(devices):
            if s == d or not len(needs[d][s]):
                continue
            send[s, d * width:d * width + len(needs[d][s])] = needs[d][s] - s * span
            remote = rows[:, None] & (owner == s)
            remapped[remote] = span + s * width + np.searchsorted(needs[d][s], targets[remote])
    return Halo(send.astype(np.int32), remapped.astype(np.int32), width,
                int(sum(len(n) for row in needs for n in row)))


def particle_devices(devices: int | None) -> list:
    """The first ``devices`` visible devices (None: all) for one run, checked as a batch's
    (``devices.batch_devices``: with several processes all of them); ValueError for a count the
    machine does not have."""
    return batch_devices(len(jax.devices()), devices)


def spatial_order(x) -> np.ndarray:
    """The particles x [N, 3] (m) in slab order: sorted along the longest side of their bounding
    box (stable, so a lattice keeps its order within a layer); returns [N] indices."""
    x = np.asarray(x, float)
    return np.argsort(x[:, int(np.argmax(np.ptp(x, axis=0)))], kind="stable")


def supported(model) -> None:
    """Refuse what a split run does not handle yet, with the reason."""
    unsupported = [(model.kernel is not None, "kernel updates or bond failure (the halo is planned once)"),
                   (model.tool, "a tool (its contact search reads every particle)"),
                   (model.fem, "hexahedron parts"), (bool(model.thermal_substeps), "heat conduction")]
    found = [why for bad, why in unsupported if bad]
    if found:
        raise ValueError("a run split over devices supports a fixed kernel (total Lagrangian) with an elastic or "
                         "Johnson-Cook material, walls, prescribed motion and probes; this scene has "
                         + ", ".join(found) + ": run it on one device")


@dataclasses.dataclass(frozen=True)
class Partition:
    """How one run's particles lie on the devices (host side).

    order: [N] the problem's index of each partition row (the first N rows; the rest pad);
    n_local: rows per device; mesh: the devices; halo_entries: values received per row gather
    and per transposed gather, summed over the devices; halo_width: (row, transposed) entries
    per device pair.
    """

    order: np.ndarray
    n_local: int
    mesh: Mesh
    halo_entries: tuple
    halo_width: tuple

    @property
    def devices(self) -> int:
        return self.mesh.devices.size

    @property
    def n_rows(self) -> int:
        """Particle rows with the padding (devices x n_local)."""
        return self.devices * self.n_local

    @property
    def sharding(self) -> NamedSharding:
        """Split along the first (particle) axis."""
        return NamedSharding(self.mesh, PartitionSpec(PARTICLE_AXIS))

    def rows(self, a, fill=None):
        """A particle array a [N, ...] of the problem in partition rows [n_rows, ...], padded with
        ``fill`` (default: copies of the first partition row)."""
        a = np.asarray(a)[self.order]
        pad = self.n_rows - a.shape[0]
        tail = np.repeat(a[:1], pad, axis=0) if fill is None else np.full((pad,) + a.shape[1:], fill, a.dtype)
        return np.concatenate([a, tail])

    def unrows(self, a):
        """Partition rows [n_rows, ...] -> the problem's particle order [N, ...]."""
        a = np.asarray(a)
        out = np.empty((self.order.size,) + a.shape[1:], a.dtype)
        out[self.order] = a[:self.order.size]
        return out

    def place(self, tree):
        """Put a pytree of partition-row arrays on the devices, split along the particle axis;
        scalars and other leaves replicated (host side)."""
        n = self.n_rows
        split, whole = self.sharding, NamedSharding(self.mesh, PartitionSpec())

        def put(a):
            target = split if np.ndim(a) and np.shape(a)[0] == n else whole
            if jax.process_count() == 1:
                return jax.device_put(a, target)
            return jax.make_array_from_callback(np.shape(a), target, lambda index: np.asarray(a)[index])

        return jax.tree_util.tree_map(put, tree)


def build(static, state, model, devices: list) -> tuple:
    """Split a run over ``devices``: returns (Partition, the particle at which the padding sits,
    the Static in partition rows with halo operators, placed on the devices). static, state: ``integrate.Static`` and ``State`` of the
    problem (one device); model: its ``integrate.Model``. Raises ValueError for a scene a split
    run does not handle."""
    supported(model)
    if static.materials is not None or static.spg_share is not None:
        raise ValueError("a run split over devices supports one material and SPG particles only")
    x = np.asarray(state.x, float)
    n, count = x.shape[0], len(devices)
    order = spatial_order(x)
    n_local = -(-n // count)
    mesh = Mesh(np.array(devices), (PARTICLE_AXIS,))
    ops = static.ops
    k = ops.P.cols.shape[1]
    inverse = np.empty(n, np.int64)
    inverse[order] = np.arange(n)
    n_rows = n_local * count
    pad = n_rows - n
    own = np.arange(n, n_rows)
    # the gather lists in partition rows: a padding row reads itself, with zero values
    cols = np.concatenate([inverse[np.asarray(ops.P.cols)[order]], np.repeat(own[:, None], k, axis=1)])
    slot_global = np.asarray(ops.T.slot)[order]
    slot = inverse[slot_global // k] * k + slot_global % k
    kt = slot.shape[1]
    slot = np.concatenate([slot, own[:, None] * k + np.zeros((pad, kt), np.int64)])
    mask = np.concatenate([np.asarray(ops.T.mask)[order], np.zeros((pad, kt), bool)])
    gather_halo = plan(cols, n_local, count)
    slot_halo = plan(np.where(mask, slot, np.arange(n_rows)[:, None] * k), n_local, count, unit=k)
    partition = Partition(order, n_local, mesh, (gather_halo.entries, slot_halo.entries),
                          (gather_halo.width, slot_halo.width))
    normal = np.asarray(static.wall_normal, float)
    far = int(np.argmax(x @ normal)) if np.any(normal) else int(order[0])
    rows = partition.rows
    ops_rows = dataclasses.replace(
        ops,
        P=HaloEll(gather_halo.remapped, rows(ops.P.vals, 0), gather_halo.send, mesh),
        D=HaloEll(gather_halo.remapped, rows(ops.D.vals, 0), gather_halo.send, mesh),
        T=HaloTranspose(slot_halo.remapped, mask, slot_halo.send, mesh),
        volume=rows(ops.volume, 0), kappa_geo=rows(ops.kappa_geo, 0), degenerate=rows(ops.degenerate, False),
        weight=rows(ops.weight, 0))
    split = dataclasses.replace(
        static, ops=ops_rows, volume=rows(static.volume), added_mass=rows(static.added_mass),
        bc_mask=rows(static.bc_mask, False), bc_entry=rows(static.bc_entry, -1), bc_ramp_s=rows(static.bc_ramp_s, 0),
        bc_stop_s=rows(static.bc_stop_s, np.inf), f_ext=rows(static.f_ext, 0),
        probe_sets=tuple(rows(p, False) for p in static.probe_sets),
        x_initial=_at_far(rows(static.x_initial), n, np.asarray(static.x_initial)[far]))
    return partition, far, partition.place(split)


def _at_far(a, n: int, value):
    a = np.array(a)
    a[n:] = value
    return a


def split_state(partition: Partition, state, far: int):
    """A problem ``integrate.State`` in partition rows, placed on the devices (the padding: at
    rest at the particle ``far``, unstrained, stress-free)."""
    n = partition.order.size
    rows = partition.rows
    eye = np.eye(3, dtype=np.asarray(state.F).dtype)
    at_far = lambda a: _at_far(rows(a), n, np.asarray(a)[far])
    split = dataclasses.replace(
        state, x=at_far(state.x), x_ref=at_far(state.x_ref), v=rows(state.v, 0),
        F=_at_far(rows(state.F), n, eye), sigma=rows(state.sigma, 0), q=rows(state.q, 0),
        history={k: rows(v) for k, v in state.history.items()})
    return partition.place(split)


def gather_state(partition: Partition, split, template):
    """A state in partition rows back in the problem's particle order (host arrays; the padding
    dropped, the first non-finite particle's index mapped back). template: a problem State whose
    scalars and structure the result takes from ``split``."""
    split = fetch(split)  # with several processes, the rows of every process
    un = partition.unrows
    particle = int(split.error_particle)
    particle = int(partition.order[particle]) if particle < partition.order.size else particle
    return dataclasses.replace(
        template, x=un(split.x), x_ref=un(split.x_ref), v=un(split.v), F=un(split.F), sigma=un(split.sigma),
        q=un(split.q), history={k: un(v) for k, v in split.history.items()},
        time=np.asarray(split.time), dt_prev=np.asarray(split.dt_prev), step=np.asarray(split.step),
        e_int=np.asarray(split.e_int), e_stab=np.asarray(split.e_stab), w_ext=np.asarray(split.w_ext),
        status=np.asarray(split.status), error_step=np.asarray(split.error_step),
        error_particle=np.asarray(particle, np.int32))


__all__ = ["PARTICLE_AXIS", "HaloEll", "HaloTranspose", "Halo", "Partition", "plan", "particle_devices", "spatial_order", "supported", "build",
           "split_state", "gather_state"]
