"""The smallest periodic cell of a layer-uniform scene (issue 11 item 4).

A periodic crystal whose materials, initial state, loads and flats are the same for every particle of
a layer, and in which every particle of a layer sees the same contacts (the same reference vectors d0
to the same layers, the same flats at the same gaps), has a solution in which every particle of a layer
moves alike; RK4 preserves it, so the rollout of one particle per layer reproduces the full one.

The reduced scene is the quotient of the bond graph by the lateral translations: one particle per layer
(its mass unchanged), one bond per orbit of bonds (the members whose first particle is its layer's
representative; d0 unchanged), bonds inside a layer dropped (both ends move alike, so their overlap
stays the reference gap >= 0 and their force is zero), each moving flat's mass divided by the number
of copies (it is pushed by one contact per column instead of ``copies``). Extensive records (flat
forces, energies) are multiplied back by ``copies``; per-particle and per-bond records are copied to
every member of their orbit.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from ._scene import Load, Scene, flat_contacts

__all__ = ["Reduction", "reduce_scene", "expand_observables"]

KEY_RESOLUTION = 1e-6  # reference vectors and gaps are compared in units of 1e-6 R


class Reduction(NamedTuple):
    """How a reduced scene maps onto the full one (host arrays)."""

    copies: int  # particles per layer in the full scene (each reduced particle stands for that many)
    representative: np.ndarray  # (n_layers,) full index of each reduced particle
    orbit: np.ndarray  # (N,) reduced particle of each full particle
    bond_orbit: np.ndarray  # (B,) reduced bond of each full bond, -1 for bonds inside a layer
    bond_representative: np.ndarray  # (B_reduced,) a full bond of each reduced bond
    wall_orbit: np.ndarray  # (W,) reduced sphere-flat contact of each full one


def _keys(vectors, scale):
    return np.round(np.asarray(vectors, float) / (KEY_RESOLUTION * scale)).astype(np.int64)


def _stars_agree(owner, rows, group, n):
    """True if every particle's sorted multiset of ``rows`` (its contacts, encoded as integer rows) equals
    that of the first particle of its ``group`` (its layer)."""
    order = np.lexsort(tuple(rows.T[::-1]) + (owner,))
    owner, rows = owner[order], rows[order]
    starts = np.searchsorted(owner, np.arange(n + 1))
    star = [rows[starts[p]:starts[p + 1]].tobytes() for p in range(n)]
    first = {}
    for p in range(n):
        if first.setdefault(int(group[p]), star[p]) != star[p]:
            return False
    return True


def _uniform_rows(values, layer, representative):
    """True if every row of ``values`` (N, ...) equals its layer representative's row."""
    values = np.asarray(values)
    return bool(np.allclose(values, values[representative][layer], rtol=1e-12, atol=0.0))


def reduce_scene(scene: Scene):
    """``(reduced_scene, Reduction)`` for a layer-uniform periodic scene, or ``(None, reason)`` where the
    scene has no such symmetry (a free side, a layout or a load that varies in a layer, a flat with a
    footprint) or nothing to gain (one particle per layer)."""
    lat = scene.lattice
    if scene.neighbour_list is not None:
        return None, "contacts form during the run (a neighbour list)"
    if scene.friction is not None:
        return None, "friction (the spheres rotate)"
    layer, n = lat.layer, lat.n_particles
    counts = np.bincount(layer, minlength=lat.n_layers)
    if counts.max() == 1:
        return None, "one particle per layer already"
    if counts.min() != counts.max():
        return None, "the layers hold different numbers of particles"
    copies = int(counts[0])
    representative = np.array([np.flatnonzero(layer == k)[0] for k in range(lat.n_layers)])
    if any(flat.footprint is not None for flat in scene.flats):
        return None, "a flat has a footprint"
    for name, values in (("layout", scene.layout), ("velocity", scene.velocity),
                         ("displacement", scene.displacement), ("radius", lat.radius)):
        if values is not None and not _uniform_rows(values, layer, representative):
            return None, f"the {name} varies within a layer"
    loads = np.zeros((len(scene.loads), n, 3))
    for k, load in enumerate(scene.loads):
        loads[k, np.asarray(load.particles)] = np.asarray(load.force, float)
    if not _uniform_rows(loads.transpose(1, 0, 2), layer, representative):
        return None, "a load acts on part of a layer"
    i, j, d0 = scene.bonds
    flip = layer[i] > layer[j]  # orient every bond from the upper layer down (a bond (j, i, -d0) is the same)
    i, j, d0 = np.where(flip, j, i), np.where(flip, i, j), np.where(flip[:, None], -d0, d0)
    scale = float(lat.radius.min())
    d0_key = _keys(d0, scale)
    rows = np.concatenate([np.column_stack([layer[j], d0_key]), np.column_stack([layer[i], -d0_key])])
    if not _stars_agree(np.concatenate([i, j]), rows, layer, n):
        return None, "the particles of a layer see different contacts (a free side)"
    wall_particle, wall_flat, wall_gap = flat_contacts(scene)
    wall_rows = np.column_stack([wall_flat, _keys(wall_gap, scale)[:, None]]).astype(np.int64)
    if not _stars_agree(wall_particle, wall_rows, layer, n):
        return None, "the particles of a layer see different flats"

    inter = layer[i] != layer[j]
    kept = np.flatnonzero(inter & (i == representative[layer[i]]))
    key_of = {(int(layer[i[b]]), int(layer[j[b]]), *d0_key[b]): r for r, b in enumerate(kept)}
    bond_orbit = np.array([key_of[(int(layer[i[b]]), int(layer[j[b]]), *d0_key[b])] if inter[b] else -1
                           for b in range(len(i))], dtype=np.int64)
    bonds = (layer[i[kept]].astype(np.int32), layer[j[kept]].astype(np.int32), d0[kept])
    reduced_lattice = dataclasses.replace(lat, positions=lat.positions[representative],
                                          radius=lat.radius[representative], layer=np.arange(lat.n_layers))
    flats = tuple(dataclasses.replace(flat, mass=flat.mass / copies) if math.isfinite(flat.mass) else flat
                  for flat in scene.flats)
    reduced_loads = tuple(Load(particles=np.unique(layer[np.asarray(load.particles)]), force=load.force,
                               duration=load.duration, start=load.start) for load in scene.loads)
    pick = (lambda x: None if x is None else np.asarray(x)[representative])  # noqa: E731
    reduced = scene.replace(lattice=reduced_lattice, layout=scene.layout[representative], bonds=bonds, flats=flats,
                            loads=reduced_loads, velocity=pick(scene.velocity), displacement=pick(scene.displacement))
    reduced_wall = {(int(p), int(k)): w for w, (p, k) in enumerate(zip(*flat_contacts(reduced)[:2]))}
    wall_orbit = np.array([reduced_wall[(int(layer[p]), int(k))] for p, k in zip(wall_particle, wall_flat)],
                          dtype=np.int64)
    return reduced, Reduction(copies, representative, layer.astype(np.int64), bond_orbit, kept, wall_orbit)


def expand_observables(observables, reduction: Reduction):
    """The full scene's :class:`~gcjax.Observables` from those of its reduced scene."""
    orbit, copies = reduction.orbit, reduction.copies

    def per_bond(values, index):
        values = np.asarray(values)
        if values.size == 0:
            return np.zeros(len(index), values.dtype)
        return np.where(index >= 0, values[np.clip(index, 0, None)], 0.0)

    def scaled(x):
        return None if x is None else np.asarray(x) * copies

    def particles(x, axis=0):
        return None if x is None else np.take(np.asarray(x), orbit, axis=axis)

    frames = observables.frames
    if frames is not None:
        frames = frames._replace(displacement=particles(frames.displacement, 1),
                                 velocity=particles(frames.velocity, 1),
                                 contact_force=particles(frames.contact_force, 1))
    history = tuple(per_bond(h, reduction.bond_orbit) for h in observables.history[:2]) + tuple(
        per_bond(h, reduction.wall_orbit) for h in observables.history[2:])
    step, code, index = (int(x) for x in np.asarray(observables.error))
    if code == 2:
        index = int(reduction.bond_representative[index])
    elif code:
        index = int(reduction.representative[index])
    walls = (lambda x: None if x is None else per_bond(x, reduction.wall_orbit))  # noqa: E731
    return observables._replace(
        flat_contact_peak_force=walls(observables.flat_contact_peak_force),
        flat_contact_impulse=walls(observables.flat_contact_impulse),
        peak_speed=particles(observables.peak_speed), arrival_time=particles(observables.arrival_time),
        peak_force=particles(observables.peak_force), flat_force=scaled(observables.flat_force),
        energy=scaled(observables.energy), frames=frames,
        displacement=particles(observables.displacement), velocity=particles(observables.velocity),
        history=history, error=np.array([step, code, index], dtype=np.int32))

