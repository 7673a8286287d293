"""One run split over several devices: the particles partitioned spatially, a halo exchanged at
every neighbour access.

The particles are ordered along the longest axis of their bounding box (slabs of a
``jax.sharding.Mesh`` of devices, one axis ``PARTICLE_AXIS``) and padded with inert particles to
a multiple of the device count; device d holds the rows d n_local ... (d + 1) n_local - 1 of
every particle array. The step itself is the single-device step (``integrate.run_chunk``),
compiled for arrays split along their particle axis: element-wise work stays on each device and
XLA adds the all-reduces of the sums and extrema (energies, the stable step, the status). The
neighbour accesses of the step, its only reads of another particle's values, are the operators'
gathers (``shape.Ell.apply`` of P and D, ``shape.SlotTranspose.sum`` of their transpose); here
they are ``HaloEll`` and ``HaloTranspose``, which first exchange a halo (``jax.lax.all_to_all``
inside ``jax.shard_map``):

* a row gather reads the values at the particles its rows' neighbour lists name; device d
  receives from each device the values of the particles of that device its rows name (at most
  the halo width per pair), appended to its own rows: its column indices point into its rows
  followed by the received blocks;
* a transposed gather reads per-slot values of the rows whose neighbour lists name a particle;
  device d receives, from each device, the slot values of that device's rows that name one of d's
  particles.

The halo is planned from the operators' lists by ``localize``: for the operators a chunk starts
with, and inside the compiled loop again after every kernel rebuild (``kernel_update.update``),
at fixed widths per device pair; a rebuilt list that needs more sets ``status.HALO_OVERFLOW``, and the
host widens the halo and repeats the chunk, as for the other capacities. The rebuild's neighbour
search and bond check run on the split arrays as they are (XLA gathers the positions they read).
With kernel updates the particles are partitioned again from their current positions before
every chunk (``repartition``), so a slab keeps the particles that are near each other however
far they flow.

An inert padding particle has no neighbours and is no one's neighbour: a zero row of P and D, no
transposed slot, no volume of integration, no stabilization, no velocity, no prescribed motion,
no probe, a zero support (the rebuild's search finds it nowhere and gives it no list); its mass
is that of a real particle (so its acceleration is 0 / m, not 0 / 0) and it sits at the real
particle farthest along the wall's normal (clear of a wall). It exerts and feels no force and
adds nothing to any record. Between chunks the host holds states in the problem's own particle
order without the padding (``split_state`` / ``gather_state``), so its checks, frames and
checkpoints are those of a one-device run; the records are the same, to round-off (sums add in
another order). With several processes (``jax.distributed``) the mesh spans the devices of all
of them: each process feeds its own devices' rows and gathers all rows.

A rigid tool's contact is per particle (its broad phase and the reduction of the tool's force
and torque run on the split arrays); the padding takes no part (``integrate.Static.present``).

Not split yet (``run_devices`` refuses them): the pseudo-Lagrangian kernel and bond failure with
a total-Lagrangian kernel (their rebuild reads the previous transpose's global slots),
finite-element parts, several materials and heat conduction.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .devices import batch_devices, fetch
from .shape import Ell, SlotTranspose
from .status import HALO_OVERFLOW

PARTICLE_AXIS = "particles"
# halo width per device pair over the need when it is sized, with kernel updates (rebuilt lists
# read new particles of other slabs: over the Taylor bar's first 10 us with KERNEL 1 the
# transposed need grew 1.7x), rounded up to HALO_ROUND entries; the factor by which a halo that
# overflowed in a chunk grows
HALO_HEADROOM, HALO_ROUND, HALO_GROWTH = 2.0, 8, 1.5


def _on_slabs(local, mesh: Mesh, *arrays):
    """``local`` applied by every device of ``mesh`` to its rows of ``arrays`` (each split along
    its first axis), every result split alike (``jax.shard_map``)."""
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
    send: [D, D H] int32, row s: the local indices device s sends, H to each device (H, the halo
    width, is ``send``'s shape); mesh: the devices (one axis ``PARTICLE_AXIS``). f and the
    result are split along their first axis.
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


def _local_plan(targets, width: int, span: int, devices: int):
    """Inside shard_map, one device's halo plan. targets [n, K] int32: the global entry each of
    its rows' slots reads, of a source split in blocks of ``span`` entries per device. Returns
    (remapped [n, K]: its own entries' local index, a received one's n_span + s width + h;
    send [1, D width]: the local indices it sends each device; need [1]: the most entries it
    reads of one device; entries [1]: the entries it receives in all). An entry beyond the width
    is not received (need > width: the caller flags it)."""
    d = jax.lax.axis_index(PARTICLE_AXIS)
    owner = targets // span
    end = devices * span  # past every entry: the key of the own entries
    key = jnp.sort(jnp.where(owner == d, end, targets).ravel())
    first = (key < end) & jnp.concatenate([jnp.ones(1, bool), key[1:] != key[:-1]])
    source = jnp.minimum(key // span, devices)
    distinct = jnp.zeros(devices + 1, jnp.int32).at[source].add(first.astype(jnp.int32))[:devices]
    rank = jnp.cumsum(first.astype(jnp.int32)) - 1 - (jnp.cumsum(distinct) - distinct)[jnp.minimum(source, devices - 1)]
    place = jnp.where(first & (rank < width), source * width + rank, devices * width)
    # block s of the wanted entries, ascending, filled with the last entry of s: the whole list
    # stays ascending, so one search finds any entry in its block
    fill = jnp.repeat((jnp.arange(devices, dtype=targets.dtype) + 1) * span - 1, width)
    wanted = fill.at[place].set(key, mode="drop")
    remapped = jnp.where(owner == d, targets - d * span, span + jnp.searchsorted(wanted, targets).astype(targets.dtype))
    requests = wanted - jnp.repeat(jnp.arange(devices, dtype=targets.dtype) * span, width)
    send = jax.lax.all_to_all(requests, PARTICLE_AXIS, 0, 0, tiled=True)
    return remapped, send[None], jnp.max(distinct)[None], jnp.sum(distinct)[None]


@partial(jax.jit, static_argnames=("mesh", "widths"))
def localize(ops, mesh: Mesh, widths: tuple):
    """Halo operators from operators whose lists name global partition rows.

    ops: ``smoothing.SPGOperators`` split over ``mesh`` (P, D: ``Ell`` with global columns; T:
    ``SlotTranspose`` with global flat slots); widths: (row, transposed) halo entries per device
    pair. Returns (the operators with ``HaloEll`` / ``HaloTranspose``, need [2] int32: the most
    entries one device reads of another, row and transposed; above a width the plan misses
    entries, entries [2]: the entries received in all, over the devices)."""
    n_rows, k = ops.P.cols.shape
    devices = mesh.devices.size
    n_local = n_rows // devices

    def local(cols, slot, mask):
        rows = jax.lax.axis_index(PARTICLE_AXIS) * n_local + jnp.arange(n_local, dtype=slot.dtype)
        gather = _local_plan(cols, widths[0], n_local, devices)
        targets = jnp.where(mask, slot, rows[:, None] * k)  # an empty slot reads its row's first slot
        transposed = _local_plan(targets, widths[1], n_local * k, devices)
        return gather + transposed

    cols, send, need, entries, slot, slot_send, slot_need, slot_entries = _on_slabs(
        local, mesh, ops.P.cols, ops.T.slot, ops.T.mask)
    halo = dataclasses.replace(ops, P=HaloEll(cols, ops.P.vals, send, mesh), D=HaloEll(cols, ops.D.vals, send, mesh),
                               T=HaloTranspose(slot, ops.T.mask, slot_send, mesh))
    return halo, jnp.stack([jnp.max(need), jnp.max(slot_need)]), jnp.stack([jnp.sum(entries), jnp.sum(slot_entries)])


def halo_widths(ops) -> tuple | None:
    """(row, transposed) halo widths of halo operators, None for one device's."""
    if not isinstance(ops.P, HaloEll):
        return None
    devices = ops.P.mesh.devices.size
    return ops.P.send.shape[1] // devices, ops.T.send.shape[1] // devices


def like(new, old):
    """Rebuilt operators ``new`` (lists naming global rows) in the form of ``old``: localized at
    old's halo widths when old is split (in the compiled loop), else as they are. Returns (the
    operators, whether the halo overflowed)."""
    widths = halo_widths(old)
    if widths is None:
        return new, jnp.zeros((), bool)
    halo, need, _ = localize(new, old.P.mesh, widths)
    return halo, jnp.any(need > jnp.asarray(widths))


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
    from .kernel_update import EULERIAN, UPDATED_LAGRANGIAN  # the kernel schemes (kernel_update imports this module)

    cfg = model.kernel
    rebuilt = cfg is not None and cfg.active and cfg.scheme not in (UPDATED_LAGRANGIAN, EULERIAN)
    unsupported = [(rebuilt, "a pseudo-Lagrangian kernel or bond failure on a total-Lagrangian kernel (their "
                             "rebuild reads the previous transposed list)"),
                   (model.fem, "hexahedron parts"), (bool(model.thermal_substeps), "heat conduction")]
    found = [why for bad, why in unsupported if bad]
    if found:
        raise ValueError("a run split over devices supports a fixed kernel (total Lagrangian) or kernel updates "
                         "(KERNEL 0, 1, with or without bond failure) with one elastic or Johnson-Cook material, "
                         "walls, a rigid tool, prescribed motion and probes; this scene has " + ", ".join(found)
                         + ": run it on one device")


def run_devices(model, devices: int | None) -> list | None:
    """The devices of a run (``runner.run``'s devices argument), None for one device in one
    process; ValueError for a count this process does not see or a scene a split run does not
    handle."""
    if jax.process_count() == 1 and devices in (None, 1):
        return None
    found = particle_devices(devices)
    supported(model)
    return found


@dataclasses.dataclass(frozen=True)
class Partition:
    """How one run's particles lie on the devices (host side).

    order: [N] the problem's index of each partition row (the first N rows; the rest pad);
    n_local: rows per device; mesh: the devices; far: the problem's particle at which the padding
    sits; halo_width: (row, transposed) entries per device pair; halo_entries: the values the
    operators in use receive per row gather and per transposed gather, over the devices, when
    the widths were last fitted (``fitted``);
    moves: whether the lists change in the run (kernel updates: repartitioned every chunk).
    """

    order: np.ndarray
    n_local: int
    mesh: Mesh
    far: int
    halo_width: tuple
    halo_entries: tuple = (0, 0)
    moves: bool = False

    @property
    def devices(self) -> int:
        return self.mesh.devices.size

    @property
    def n_rows(self) -> int:
        """Particle rows with the padding (devices x n_local)."""
        return self.devices * self.n_local

    @property
    def inverse(self) -> np.ndarray:
        """[N] the partition row of each of the problem's particles."""
        inverse = np.empty(self.order.size, np.int64)
        inverse[self.order] = np.arange(self.order.size)
        return inverse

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

    def at_far(self, a, value=None):
        """Partition rows of a [N, ...] with the padding at the far particle's value (or ``value``)."""
        out = self.rows(a)
        out[self.order.size:] = np.asarray(a)[self.far] if value is None else value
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

    def lists(self, idx, valid):
        """Neighbour lists idx, valid [N, K] of the problem in partition rows: (idx [n_rows, K]
        naming partition rows, ascending over the valid slots, an empty slot naming its own row;
        valid [n_rows, K]; perm [n_rows, K]: the problem's slot each slot holds)."""
        idx, valid = np.asarray(idx)[self.order], np.asarray(valid)[self.order]
        n, k = idx.shape
        own = np.arange(self.n_rows)[:, None]
        mapped = np.where(valid, self.inverse[idx], own[:n])
        perm = np.argsort(np.where(valid, mapped, self.n_rows), axis=1, kind="stable")
        pad = self.n_rows - n
        return (np.concatenate([np.take_along_axis(mapped, perm, 1), np.repeat(own[n:], k, 1)]).astype(np.int32),
                np.concatenate([np.take_along_axis(valid, perm, 1), np.zeros((pad, k), bool)]),
                np.concatenate([perm, np.zeros((pad, k), perm.dtype)]))

    def slot_rows(self, a, perm, fill=0):
        """A per-slot array a [N, K, ...] of the problem in partition rows, its slots permuted as
        ``lists`` permuted them (padding rows: ``fill``)."""
        a = np.asarray(a)[self.order]
        a = np.take_along_axis(a, perm[:a.shape[0]].reshape(perm[:a.shape[0]].shape + (1,) * (a.ndim - 2)), 1)
        return np.concatenate([a, np.full((self.n_rows - a.shape[0],) + a.shape[1:], fill, a.dtype)])

    def transposed_rows(self, slot, mask, perm):
        """The transposed list slot, mask [N, KT] (flat slots m K + k of the problem) in
        partition rows, naming the partition's flat slots (``lists``' permutation applied)."""
        n, kt = np.asarray(slot).shape
        k = perm.shape[1]
        where_now = np.argsort(perm, axis=1)  # the partition slot of each of the problem's slots, per row
        slot, mask = np.asarray(slot)[self.order], np.asarray(mask)[self.order]
        m, j = slot // k, slot % k
        mapped = np.where(mask, self.inverse[m] * k + where_now[self.inverse[m], j], 0)
        pad = self.n_rows - n
        return (np.concatenate([mapped, np.zeros((pad, kt), mapped.dtype)]).astype(np.int32),
                np.concatenate([mask, np.zeros((pad, kt), bool)]))


def _ops_rows(partition: Partition, ops, valid=None):
    """One device's operators in partition rows (plain lists naming partition rows), host
    arrays, and the slot permutation. valid: [N, K] the list's slots (default: every slot whose
    P or D value is not zero, the column of the others immaterial)."""
    if valid is None:
        valid = (np.asarray(ops.P.vals) != 0) | np.any(np.asarray(ops.D.vals) != 0, axis=-1)
    cols, _, perm = partition.lists(ops.P.cols, valid)
    slot, mask = partition.transposed_rows(ops.T.slot, ops.T.mask, perm)
    rows = partition.rows
    return dataclasses.replace(
        ops, P=Ell(cols, partition.slot_rows(ops.P.vals, perm)), D=Ell(cols, partition.slot_rows(ops.D.vals, perm)),
        T=SlotTranspose(slot, mask), volume=rows(ops.volume, 0), kappa_geo=rows(ops.kappa_geo, 0),
        degenerate=rows(ops.degenerate, False), weight=rows(ops.weight, 0)), perm


def _localized(partition: Partition, ops):
    """Plain operators in partition rows, on the devices, as halo operators at the partition's
    widths; returns (the operators, whether they overflow the widths)."""
    halo, need, _ = localize(partition.place(ops), partition.mesh, partition.halo_width)
    return halo, bool(np.any(np.asarray(fetch(need)) > np.asarray(partition.halo_width)))


def _round_width(need: int, headroom: float) -> int:
    return max(HALO_ROUND, HALO_ROUND * math.ceil(headroom * need / HALO_ROUND))


def build(static, state, model, devices: list) -> tuple:
    """Split a run over ``devices``: returns (Partition, the Static in partition rows with halo
    operators, placed on the devices). static, state: ``integrate.Static`` and ``State`` of the
    problem (one device); model: its ``integrate.Model``. Raises ValueError for a scene a split
    run does not handle."""
    supported(model)
    if static.materials is not None or static.spg_share is not None:
        raise ValueError("a run split over devices supports one material and SPG particles only")
    x = np.asarray(state.x, float)
    n, count = x.shape[0], len(devices)
    normal = np.asarray(static.wall_normal, float)
    moves = model.kernel is not None and model.kernel.rebases
    layout = Partition(spatial_order(x), -(-n // count), Mesh(np.array(devices), (PARTICLE_AXIS,)),
                       int(np.argmax(x @ normal)) if np.any(normal) else 0, (0, 0), moves=moves)
    layout = fitted(layout, state, static)
    return layout, split_static(layout, static)


def fitted(partition: Partition, state, static) -> Partition:
    """The partition with halo widths that hold what the operators in use read in its order (the
    kernel's of ``state`` when the lists move, else the set-up's of ``static``): a width that
    holds its need is kept (the compiled chunk stays valid), one that does not becomes the need
    times HALO_HEADROOM when the lists move (the need when they do not)."""
    ops = _ops_rows(partition, state.kernel.ops if partition.moves else static.ops)[0]
    _, need, entries = localize(partition.place(ops), partition.mesh, (1, 1))  # the need does not depend on the widths
    need, entries = (tuple(int(v) for v in np.asarray(fetch(a))) for a in (need, entries))
    headroom = HALO_HEADROOM if partition.moves else 1.0
    widths = tuple(old if w <= old else _round_width(w, headroom) for old, w in zip(partition.halo_width, need))
    return dataclasses.replace(partition, halo_width=widths, halo_entries=entries)


def repartition(partition: Partition, state, static) -> Partition:
    """The partition redrawn from the positions of ``state`` (the problem's order) when the run's
    lists move (``fitted`` to the new order), else ``partition``; static: the problem's Static."""
    if not partition.moves:
        return partition
    return fitted(dataclasses.replace(partition, order=spatial_order(np.asarray(state.x, float))), state, static)


def widened(partition: Partition) -> Partition:
    """The partition with its halo widths grown by HALO_GROWTH (after ``status.HALO_OVERFLOW``)."""
    return dataclasses.replace(partition, halo_width=tuple(_round_width(w, HALO_GROWTH) for w in partition.halo_width))


def split_static(partition: Partition, static):
    """The problem's ``integrate.Static`` in partition rows with halo operators, on the devices."""
    rows = partition.rows
    geometry = static.kernel_geometry
    if geometry is not None:  # a padding particle: zero support, found by no search and finding none
        geometry = dataclasses.replace(geometry, support0=rows(geometry.support0, 0), spacing0=rows(geometry.spacing0),
                                       volume0=rows(geometry.volume0), bonds0=rows(geometry.bonds0, 0))
    split = dataclasses.replace(
        static, volume=rows(static.volume), added_mass=rows(static.added_mass),
        bc_mask=rows(static.bc_mask, False), bc_entry=rows(static.bc_entry, -1), bc_ramp_s=rows(static.bc_ramp_s, 0),
        bc_stop_s=rows(static.bc_stop_s, np.inf), f_ext=rows(static.f_ext, 0),
        probe_sets=tuple(rows(p, False) for p in static.probe_sets),
        x_initial=partition.at_far(static.x_initial), kernel_geometry=geometry,
        present=rows(np.ones(partition.order.size, bool), False))
    split = partition.place(dataclasses.replace(split, ops=None))
    if partition.moves:  # the state's kernel holds the operators in use
        return split
    ops, overflow = _localized(partition, _ops_rows(partition, static.ops)[0])
    if overflow:
        raise ValueError(f"halo widths {partition.halo_width} too narrow for the set-up's operators (fitted sizes them)")
    return dataclasses.replace(split, ops=ops)


def _kernel_rows(partition: Partition, ks):
    """A ``kernel_update.KernelState`` of the problem in partition rows (host arrays, plain
    operators)."""
    rows = partition.rows
    idx, valid, perm = partition.lists(ks.idx, ks.valid)
    ops, _ = _ops_rows(partition, ks.ops, ks.valid)
    n = partition.order.size
    broken = np.asarray(ks.broken)[partition.order]
    broken = np.sort(np.where(broken < n, partition.inverse[np.minimum(broken, n - 1)], partition.n_rows), axis=1)
    broken = np.concatenate([broken, np.full((partition.n_rows - n, broken.shape[1]), partition.n_rows)]).astype(np.int32)
    slots = partition.slot_rows
    return dataclasses.replace(
        ks, ops=ops, idx=idx, valid=valid, alive=slots(ks.alive, perm, False), bond=slots(ks.bond, perm),
        rest=slots(ks.rest, perm), broken=broken, n_broken=rows(ks.n_broken, 0), kappa=rows(ks.kappa, 0),
        scale=rows(ks.scale, 1), mode=rows(ks.mode, 0), q_carried=rows(ks.q_carried, 0))


def split_state(partition: Partition, state):
    """A problem ``integrate.State`` in partition rows, placed on the devices (the padding: at
    rest at the far particle, unstrained, stress-free; its kernel with halo operators, and
    ``status.HALO_OVERFLOW`` set when they overflow the partition's widths)."""
    rows = partition.rows
    eye = np.eye(3, dtype=np.asarray(state.F).dtype)
    kernel, ops, overflow = None, None, False
    if state.kernel is not None:
        kernel = _kernel_rows(partition, state.kernel)
        ops, overflow = _localized(partition, kernel.ops)
        kernel = dataclasses.replace(kernel, ops=None)
    split = dataclasses.replace(
        state, x=partition.at_far(state.x), x_ref=partition.at_far(state.x_ref), v=rows(state.v, 0),
        F=partition.at_far(state.F, eye), sigma=rows(state.sigma, 0), q=rows(state.q, 0),
        history={k: rows(v) for k, v in state.history.items()}, kernel=kernel,
        status=np.asarray(state.status) | (HALO_OVERFLOW if overflow else 0))
    split = partition.place(split)
    return split if ops is None else dataclasses.replace(split, kernel=dataclasses.replace(split.kernel, ops=ops))


def _global(partition: Partition, targets, send, span: int):
    """Halo-remapped targets [n_rows, K] back to global entries (host), span: source entries per
    device."""
    width = send.shape[1] // partition.devices
    out = np.empty_like(targets)
    for d in range(partition.devices):
        block = targets[d * partition.n_local:(d + 1) * partition.n_local]
        table = np.concatenate([s * span + send[s, d * width:(d + 1) * width] for s in range(partition.devices)])
        out[d * partition.n_local:(d + 1) * partition.n_local] = np.where(
            block < span, d * span + block, table[np.maximum(block - span, 0)])
    return out


def _kernel_unrows(partition: Partition, ks, template):
    """A split KernelState (host arrays) in the problem's order, with plain operators."""
    n, k = partition.order.size, ks.idx.shape[1]
    order = partition.order
    un = partition.unrows
    idx, valid = un(ks.idx), un(ks.valid)
    if np.any(valid & (idx >= n)):
        raise AssertionError("a padding particle in a neighbour list")
    mapped = np.where(valid, order[np.minimum(idx, n - 1)], np.arange(n)[:, None]).astype(np.int32)
    perm = np.argsort(np.where(valid, mapped, n), axis=1, kind="stable")
    slot_of = lambda a: np.take_along_axis(un(a), perm.reshape(perm.shape + (1,) * (np.ndim(a) - 2)), 1)
    # the transposed list: global flat slots of partition rows -> the problem's flat slots
    slot = un(_global(partition, np.asarray(ks.ops.T.slot), np.asarray(ks.ops.T.send), partition.n_local * k))
    mask = un(ks.ops.T.mask)
    user_row = order[np.minimum(slot // k, n - 1)]
    where_now = np.argsort(perm, axis=1)  # the new slot of each of a row's partition slots
    t_slot = np.where(mask, user_row * k + where_now[user_row, slot % k], 0).astype(np.int32)
    broken = un(ks.broken)
    broken = np.sort(np.where(broken < n, order[np.minimum(broken, n - 1)], n), axis=1).astype(np.int32)
    ops = dataclasses.replace(
        template.ops, P=Ell(np.take_along_axis(mapped, perm, 1), slot_of(ks.ops.P.vals)),
        D=Ell(np.take_along_axis(mapped, perm, 1), slot_of(ks.ops.D.vals)), T=SlotTranspose(t_slot, mask),
        volume=un(ks.ops.volume), kappa_geo=un(ks.ops.kappa_geo), degenerate=un(ks.ops.degenerate),
        weight=un(ks.ops.weight))
    return dataclasses.replace(
        template, ops=ops, idx=np.take_along_axis(mapped, perm, 1), valid=np.take_along_axis(valid, perm, 1),
        alive=slot_of(ks.alive), bond=slot_of(ks.bond), rest=slot_of(ks.rest), broken=broken, n_broken=un(ks.n_broken),
        kappa=un(ks.kappa), scale=un(ks.scale), step_factor=np.asarray(ks.step_factor), mode=un(ks.mode),
        q_carried=un(ks.q_carried))


def gather_state(partition: Partition, split, template):
    """A state in partition rows back in the problem's particle order (host arrays; the padding
    dropped, the first non-finite particle's index mapped back). template: a problem State whose
    scalars and structure the result takes from ``split``."""
    split = fetch(split)  # with several processes, the rows of every process
    un = partition.unrows
    particle = int(split.error_particle)
    particle = int(partition.order[particle]) if particle < partition.order.size else particle
    kernel = None if split.kernel is None else _kernel_unrows(partition, split.kernel, template.kernel)
    return dataclasses.replace(
        template, x=un(split.x), x_ref=un(split.x_ref), v=un(split.v), F=un(split.F), sigma=un(split.sigma),
        q=un(split.q), history={k: un(v) for k, v in split.history.items()}, kernel=kernel,
        time=np.asarray(split.time), dt_prev=np.asarray(split.dt_prev), step=np.asarray(split.step),
        e_int=np.asarray(split.e_int), e_stab=np.asarray(split.e_stab), w_ext=np.asarray(split.w_ext),
        status=np.asarray(split.status), error_step=np.asarray(split.error_step),
        error_particle=np.asarray(particle, np.int32))


__all__ = ["PARTICLE_AXIS", "HALO_HEADROOM", "HaloEll", "HaloTranspose", "Partition", "localize", "halo_widths", "like",
           "particle_devices", "spatial_order", "supported", "run_devices", "build", "fitted", "repartition", "widened",
           "split_static", "split_state", "gather_state"]
