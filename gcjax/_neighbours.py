"""Contacts that form during a run: a jax-md neighbour list rebuilt inside the compiled loop.

Static bonds (the default) fix who touches whom when the scene is built: right where the crystal decides.
A scene with a :class:`NeighbourList` instead takes its contact candidates from jax-md's neighbour search
(``partition.neighbor_list``, ``OrderedSparse`` pairs i < j, in ``space.periodic`` geometry) over all pairs
within ``2 R_max (1 + 1e-3) + skin`` (Verlet list): the list is rebuilt at the start of a step whenever a
particle has moved more than half the skin since the last build, or could before the step ends (its travel
plus twice its speed times dt), so that no pair can come into contact between builds. Each contact keeps its
plastic history (delta_max, F_max) and its in-step peak record across rebuilds by the identity of its pair
(i, j); a pair that leaves the list (its gap grew beyond the skin) starts afresh if it returns. Pairs are
written in the displacement form of the bond list: the reference vector d0 = X0_j - X0_i minus the periodic
image shift chosen at the build, so the overlap is evaluated without cancellation exactly as for static bonds
(equal to them to round-off, tested).

Per-particle sums over the contacts are gathers through an (N, Z) table of slots built with the list (as
the static bonds' table; scatters over the pairs measured 1.37x slower per step on a 960-sphere crystal). More
pairs than the list's capacity, or more than Z contacts on one sphere, is an error (code 5 of the rollout),
never a silent drop: the run stops at the step before the list overflowed, with what it computed, and the
message names the fix.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._contact import ContactParameters, contact_parameters
from ._lattice import _jax_md_geometry, periodic_pairs
from ._materials import gather_material

__all__ = ["NeighbourList"]

REACH_MARGIN = 1e-3  # contact candidates reach 2 R_max (1 + 1e-3) + skin (the static bonds' margin)
CAPACITY_MARGIN, CAPACITY_EXTRA = 1.25, 32  # default capacity: 1.25 x the pairs within reach at the start + 32
TABLE_EXTRA = 6  # contacts per sphere the table holds beyond the most any sphere has within reach at the start
PAD_DISTANCE = 1.0  # m: the reference length of an empty slot (its overlap is -1 m: no force, no NaN)


@dataclasses.dataclass(frozen=True)
class NeighbourList:
    """Contacts from a jax-md neighbour list rebuilt during the run (see the module docstring).

    Attributes:
      skin: the Verlet skin, in radii of the largest sphere: pairs within 2 R_max + skin are listed, and the
        list is rebuilt when a particle has moved more than skin / 2 since the last build (default 0.2 R:
        a rebuild after 0.1 R of travel).
      capacity: pairs the list can hold (static: it sets the compiled shapes, and every slot costs a contact
        evaluation per step); None sizes it from the start, 1.25 x the pairs within reach (jax-md's own
        default margin) plus 32. More pairs than that stop the run with the fix (never a silent drop).
    """

    skin: float = 0.2
    capacity: int | None = None

    def __post_init__(self):
        if isinstance(self.skin, bool) or not (isinstance(self.skin, (int, float)) and math.isfinite(self.skin)
                                               and 0 < self.skin <= 2):
            raise ValueError(f"neighbour_list skin: got {self.skin!r}; use a skin in (0, 2] sphere radii, "
                             "e.g. 0.2")
        if self.capacity is not None and (isinstance(self.capacity, bool) or int(self.capacity) != self.capacity
                                          or self.capacity < 1):
            raise ValueError(f"neighbour_list capacity: got {self.capacity!r}; use a number of pairs >= 1, or "
                             "None to size it from the start")


class Contacts(NamedTuple):
    """The contact set carried through the loop (a pytree): the listed pairs in the bond list's form."""

    bond_i: jnp.ndarray  # (C,) int32, 0 in an empty slot
    bond_j: jnp.ndarray  # (C,) int32
    d0: jnp.ndarray  # (C, 3) reference vector of the pair, image shift included, m
    d0_norm: jnp.ndarray  # (C,) m
    gap0: jnp.ndarray  # (C,) reference gap |d0| - R_i - R_j, m (PAD_DISTANCE in an empty slot)
    key: jnp.ndarray  # (C,) int64 pair identity i N + j; N^2 in an empty slot
    table: jnp.ndarray  # (N, Z) int32 slots of each particle's contacts, C where there are fewer
    signs: jnp.ndarray  # (N, Z) +1 where the particle is the pair's j, -1 its i, 0 padding
    params: ContactParameters  # (C,) contact parameters of the pairs
    reference: jnp.ndarray  # (N, 3) displacements at the last build
    neighbours: object  # jax-md NeighborList
    rebuilds: jnp.ndarray  # int32: builds after the first
    overflow: jnp.ndarray  # bool: the last build found more pairs than the capacity, or a sphere beyond Z


@dataclasses.dataclass(frozen=True, eq=False)
class NeighbourSearch:
    """The compiled loop's neighbour search of one scene (host-side constants and jax-md's functions)."""

    functions: object  # jax-md NeighborListFns
    template: object  # a NeighborList allocated on the host at the start (its capacity is static)
    positions: np.ndarray  # (N, 3) reference sites X0, m
    radius: np.ndarray  # (N,) m
    periodic: np.ndarray  # (3,) bool
    box: np.ndarray  # (3,) periodic side lengths, m (1 on free axes)
    origin: np.ndarray  # (3,) the search cell's corner, m
    side: np.ndarray  # (3,) the search cell's sides, m
    threshold: float  # rebuild when a particle moved more than this since the last build, m
    capacity: int
    table_width: int  # Z: contacts per sphere the table holds
    constants: str

    @property
    def n_particles(self) -> int:
        return len(self.radius)

    def wrapped(self, displacement):
        """Positions X0 + u in the search cell [0, side) (no gradient flows into the search)."""
        position = jnp.asarray(self.positions) + jax.lax.stop_gradient(displacement)
        return jnp.mod(position - jnp.asarray(self.origin), jnp.asarray(self.side))

    def contacts(self, neighbours, displacement, mat, dtype, *, reference, rebuilds) -> Contacts:
        """The contact set of a built list at displacements ``displacement`` (N, 3)."""
        n = self.n_particles
        first, second = neighbours.idx[0], neighbours.idx[1]
        valid = (first < n) & (second < n)
        i = jnp.where(valid, jnp.minimum(first, second), 0).astype(jnp.int32)
        j = jnp.where(valid, jnp.maximum(first, second), 0).astype(jnp.int32)
        x0 = jnp.asarray(self.positions, dtype)
        u = jax.lax.stop_gradient(displacement)
        lattice_vector = x0[j] - x0[i]
        box = jnp.asarray(self.box, dtype)
        shift = jnp.where(jnp.asarray(self.periodic), jnp.round((lattice_vector + u[j] - u[i]) / box), 0.0)
        d0 = jnp.where(valid[:, None], lattice_vector - shift * box,
                       jnp.asarray([PAD_DISTANCE, 0.0, 0.0], dtype))
        d0_norm = jnp.linalg.norm(d0, axis=-1)
        radius = jnp.asarray(self.radius, dtype)
        reach = radius[i] + radius[j]
        gap = d0_norm - reach
        gap0 = jnp.where(valid, jnp.where(jnp.abs(gap) <= 1e-9 * reach, 0.0, gap), PAD_DISTANCE)
        key = jnp.where(valid, i.astype(jnp.int64) * n + j, n * n)
        params = contact_parameters(gather_material(mat, i), gather_material(mat, j), radius[i], radius[j],
                                    constants=self.constants)
        table, signs, crowded = slot_table(i, j, valid, n, self.table_width, dtype)
        overflow = ((neighbours.error.code & _overflow_bits()) != 0) | crowded
        return Contacts(i, j, d0, d0_norm, gap0, key, table, signs, params, reference, neighbours, rebuilds, overflow)

    def initial(self, displacement, mat, dtype) -> Contacts:
        """The contacts at the start of the run (traced: the allocation is static, its values are not)."""
        neighbours = self.functions.update(self.wrapped(displacement), self.template)
        return self.contacts(neighbours, displacement, mat, dtype, reference=jax.lax.stop_gradient(displacement),
                             rebuilds=jnp.zeros((), jnp.int32))

    def moved(self, contacts: Contacts, displacement, velocity, dt):
        """Whether a particle may move more than half the skin since the list was built before the step that
        starts now ends: its travel so far plus twice the largest speed times dt (RK4's stages reach a step
        ahead), so that no unlisted pair can touch within the step."""
        travel = jnp.sum((jax.lax.stop_gradient(displacement) - contacts.reference) ** 2, axis=-1)
        reach = 2.0 * jnp.sqrt(jnp.max(jnp.sum(jax.lax.stop_gradient(velocity) ** 2, axis=-1))) * dt
        return jnp.sqrt(jnp.max(travel)) + reach > self.threshold

    def rebuilt(self, contacts: Contacts, displacement, mat) -> tuple[Contacts, jnp.ndarray]:
        """The list built anew at ``displacement``, and for each new slot the old slot of the same pair
        (-1 where the pair is new)."""
        neighbours = self.functions.update(self.wrapped(displacement), contacts.neighbours)
        fresh = self.contacts(neighbours, displacement, mat, contacts.d0.dtype,
                              reference=jax.lax.stop_gradient(displacement), rebuilds=contacts.rebuilds + 1)
        return fresh, matching_slots(contacts.key, fresh.key, empty=self.n_particles ** 2)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def slot_table(i, j, valid, n, width, dtype):
    """(N, width) slots of each particle's listed contacts (padded with C), their signs (+1 at j, -1 at i,
    0 padding) and whether a particle has more than ``width`` (a sort by particle and a scatter, once per
    build)."""
    capacity = i.shape[0]
    owner = jnp.where(jnp.concatenate([valid, valid]), jnp.concatenate([i, j]), n)
    slot = jnp.concatenate([jnp.arange(capacity), jnp.arange(capacity)]).astype(jnp.int32)
    sign = jnp.concatenate([-jnp.ones(capacity, dtype), jnp.ones(capacity, dtype)])
    order = jnp.argsort(owner, stable=True)
    owner, slot, sign = owner[order], slot[order], sign[order]
    rank = jnp.arange(2 * capacity) - jnp.searchsorted(owner, owner, side="left")
    table = jnp.full((n, width), capacity, jnp.int32).at[owner, rank].set(slot, mode="drop")
    signs = jnp.zeros((n, width), dtype).at[owner, rank].set(sign, mode="drop")
    crowded = jnp.any((owner < n) & (rank >= width))
    return table, signs, crowded


def _overflow_bits() -> int:
    _, partition = _jax_md_geometry()
    codes = partition.PartitionErrorCode
    return int(codes.NEIGHBOR_LIST_OVERFLOW | codes.CELL_LIST_OVERFLOW)


def matching_slots(old_key, new_key, *, empty):
    """For each entry of ``new_key`` the index of the same key in ``old_key``, or -1 where it is absent or
    the slot is ``empty`` (a sort and a binary search: O(C log C), no C x C table)."""
    order = jnp.argsort(old_key)
    ranked = old_key[order]
    at = jnp.clip(jnp.searchsorted(ranked, new_key), 0, old_key.shape[0] - 1)
    found = (ranked[at] == new_key) & (new_key != empty)
    return jnp.where(found, order[at], -1)


def carried(values, slots, fill):
    """Per-slot ``values`` of the old list moved to the new slots (``fill`` where the pair is new)."""
    found = (slots >= 0).reshape(slots.shape + (1,) * (values.ndim - 1))
    return jnp.where(found, values[jnp.maximum(slots, 0)], fill)


def _allocate(functions, wrapped, extra_capacity=0):
    with warnings.catch_warnings():  # jax-md's own int64 -> int32 scatter inside the allocation
        warnings.simplefilter("ignore", FutureWarning)
        return functions.allocate(jnp.asarray(wrapped), extra_capacity=extra_capacity)


def make_search(scene, option: NeighbourList, *, constants: str) -> NeighbourSearch:
    """The neighbour search of ``scene`` (host side: the cell, the capacity, jax-md's functions)."""
    space, partition = _jax_md_geometry()
    lat = scene.lattice
    positions = np.asarray(lat.positions, float)
    radius = np.asarray(lat.radius, float)
    n = len(radius)
    skin = option.skin * float(radius.max())
    cutoff = 2.0 * float(radius.max()) * (1.0 + REACH_MARGIN) + skin
    periodic = np.asarray(lat.periodic, bool)
    for axis in np.flatnonzero(periodic):
        if lat.box[axis] <= 2.0 * cutoff:
            raise ValueError(f"neighbour_list: the periodic side {axis} is {lat.box[axis]:.4g} m, at most twice the "
                             f"reach {cutoff:.4g} m of the list; use a smaller skin (now {option.skin} R) or more "
                             "particles across the periodic width")
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    pad = (hi - lo) + 8.0 * cutoff  # free axes: room to move on every side before the cell could wrap
    origin = np.where(periodic, 0.0, lo - pad)
    side = np.where(periodic, lat.box, (hi - lo) + 2.0 * pad)
    displacement, _ = space.periodic(jnp.asarray(side))
    disable = n < 4096 or bool(np.any(side < 3.0 * cutoff))
    start = positions if scene.displacement is None else positions + np.asarray(scene.displacement, float)
    wrapped = np.mod(start - origin, side)

    def functions(multiplier):
        return partition.neighbor_list(displacement, jnp.asarray(side), cutoff, dr_threshold=0.0,
                                       capacity_multiplier=multiplier, disable_cell_list=disable,
                                       format=partition.NeighborListFormat.OrderedSparse)

    # the pairs within reach at the start, found by the crystal builder's k-d tree (jax-md's allocation of a probe
    # list compiled its ~67 small programs again: 0.4 s a scene); clipped below `side`, where np.mod of a coordinate
    # just below a periodic side's start rounds to it (the count is what matters here)
    listed = np.stack(periodic_pairs(np.minimum(wrapped, np.nextafter(side, 0.0)), side, cutoff))
    occupancy = listed.shape[1]
    capacity = option.capacity or int(math.ceil(CAPACITY_MARGIN * occupancy)) + CAPACITY_EXTRA
    capacity = min(capacity, n * (n - 1) // 2)
    if occupancy > capacity:
        raise ValueError(f"neighbour_list capacity: {capacity} pairs, but {occupancy} pairs are within reach at the "
                         f"start; use capacity >= {occupancy} (e.g. {int(1.5 * occupancy)}) or None")
    if occupancy:
        fns = functions((capacity + 0.5) / occupancy)
        template = _allocate(fns, wrapped)
    else:  # nothing within reach yet: jax-md sizes a sparse list by its particles
        fns = functions(1.0)
        template = _allocate(fns, wrapped, extra_capacity=-(-capacity // n))
    box = np.where(periodic, lat.box, 1.0)
    width = int(np.bincount(listed.ravel(), minlength=n).max(initial=0)) + TABLE_EXTRA
    return NeighbourSearch(fns, template, positions, radius, periodic, box, origin, side, 0.5 * skin,
                           int(template.idx.shape[1]), width, constants)
