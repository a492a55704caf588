"""Contacts that form during a run (issue 13 item 2): a jax-md neighbour list rebuilt in the compiled loop.

The reference for every comparison is the static bond list made wide enough (``bond_margin``, the striker's
``capture``) to hold, from the start, every pair that will ever touch: then the two describe the same
physics and must agree to round-off, however often the list is rebuilt and however the slots move.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gcjax import (ContactLaw, Flat, NeighbourList, Observe, SimulationError, Striker, base_flat, chain,
                   flat_contacts, hcp, hexagonal, make_rollout, make_scene, simulate, wave_drive)
from gcjax._neighbours import carried, make_search, matching_slots, slot_table

ROUND_OFF = 1e-12  # relative, float64: the same sums in another order


def _relative(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(a)), 1e-300))


def test_matching_slots_carry_each_value_to_the_same_pair():
    n = 10
    old = jnp.array([3 * n + 4, 1 * n + 2, n * n, 0 * n + 9])  # slot 2 empty
    new = jnp.array([1 * n + 2, 5 * n + 6, 3 * n + 4, n * n, 0 * n + 9])  # (5, 6) is new, slot 3 empty
    slots = matching_slots(old, new, empty=n * n)
    np.testing.assert_array_equal(slots, [1, -1, 0, -1, 3])
    values = jnp.array([30.0, 10.0, 99.0, 90.0])
    np.testing.assert_array_equal(carried(values, slots, 0.0), [10.0, 0.0, 30.0, 0.0, 90.0])


def test_slot_table_sums_like_a_scatter_and_reports_a_crowded_sphere():
    i = jnp.array([0, 0, 1, 2, 0, 0], jnp.int32)
    j = jnp.array([1, 2, 2, 3, 0, 0], jnp.int32)
    valid = jnp.array([True, True, True, True, False, False])
    values = jnp.array([1.0, 2.0, 4.0, 8.0, 16.0, 32.0])  # empty slots carry values that must not count
    table, signs, crowded = slot_table(i, j, valid, 4, 3, jnp.float64)
    padded = jnp.concatenate([jnp.where(valid, values, 0.0), jnp.zeros(1)])
    np.testing.assert_array_equal(jnp.sum(signs * padded[table], axis=1), [-3.0, 1.0 - 4.0, 2.0 + 4.0 - 8.0, 8.0])
    assert not bool(crowded)
    assert bool(slot_table(i, j, valid, 4, 2, jnp.float64)[2])  # particles 0 and 2 have 3 contacts each


def _striker_scene(neighbour_list, *, wide=False, lattice=None, capture=0.5):
    """A brass striker at 20 m/s, 45 degrees from the vertical, from 0.2 R above the surface: it slides
    along the top layer into spheres it was not near at the start, and pushes them into new neighbours."""
    lat = hexagonal(4, 6, periodic=False) if lattice is None else lattice
    radius = float(lat.radius[0])
    striker = Striker(x=float(lat.positions[2, 0]), speed=20.0, angle_deg=45.0, standoff=0.2 * radius,
                      capture=1.9 if wide else capture)
    return make_scene(lat, "brass260", flats=[base_flat(lat)], bond_margin=0.8 if wide else 1e-3, striker=striker,
                      neighbour_list=neighbour_list)


@pytest.mark.parametrize("scene,option", [
    (_striker_scene(NeighbourList(skin=0.1)), NeighbourList(skin=0.1)),
    (make_scene(hexagonal(6, 8), "ss302", neighbour_list=NeighbourList()), NeighbourList()),
    (make_scene(hcp(4, 4, 4), "ss302", neighbour_list=NeighbourList(skin=0.5)), NeighbourList(skin=0.5))],
    ids=["striker", "hexagonal", "hcp"])
def test_the_pairs_counted_at_the_start_are_those_jax_md_lists(scene, option):
    """The capacity and the table width come from the k-d tree's pairs within reach at the start; the list's
    template, jax-md's allocation at those positions, holds exactly those pairs (so the sizes are what jax-md's
    own count gave)."""
    from gcjax._lattice import periodic_pairs
    from gcjax._neighbours import CAPACITY_EXTRA, CAPACITY_MARGIN, REACH_MARGIN, TABLE_EXTRA

    search = make_search(scene, option, constants=scene.law.constants)
    n = search.n_particles
    idx = np.asarray(search.template.idx)
    listed = {tuple(sorted(pair)) for pair in idx[:, idx[0] < n].T.tolist()}
    start = search.positions + (0.0 if scene.displacement is None else np.asarray(scene.displacement))
    cutoff = 2.0 * search.radius.max() * (1.0 + REACH_MARGIN) + option.skin * search.radius.max()
    i, j = periodic_pairs(np.mod(start - search.origin, search.side), search.side, cutoff)
    assert listed == set(zip(i.tolist(), j.tolist())) and len(listed) > 0
    assert search.table_width == np.bincount(np.concatenate([i, j]), minlength=n).max() + TABLE_EXTRA
    assert search.capacity == min(math.ceil(CAPACITY_MARGIN * len(listed)) + CAPACITY_EXTRA, n * (n - 1) // 2)


def test_contacts_form_during_the_run_and_keep_their_history():
    """Plastic law, 1500 steps of 90 ns: the listed run equals the wide static one to round-off through
    its rebuilds (plastic history and in-step peak records carried by pair identity)."""
    observe = Observe(energy=True)
    listed, wide = (simulate(scene, steps=1500, dt=9e-8, observe=observe).observables for scene in (
        _striker_scene(NeighbourList(skin=0.1)), _striker_scene(None, wide=True)))
    assert int(listed.rebuilds) >= 5
    for field in ("displacement", "velocity", "peak_force", "energy", "flat_force"):
        assert _relative(getattr(wide, field), getattr(listed, field)) < ROUND_OFF, field
    assert float(np.max(wide.energy[:, 2])) > 0.1 * float(wide.energy[0, 0])  # plastic contacts formed
    energy = np.asarray(listed.energy)
    total = energy[:, 0] + energy[:, 1] + energy[:, 2] - energy[:, 3]
    assert np.max(np.abs(total - total[0])) < 1e-5 * total[0]  # the ledger closes through the rebuilds
    pairs = np.asarray(listed.contact_pairs)
    assert np.all(pairs[0][pairs[0] >= 0] < pairs[1][pairs[0] >= 0])


def test_static_bonds_miss_a_striker_from_a_distance():
    """With static bonds of capture 0.05 (2 R), less than the 0.2 R standoff, the striker gets no contact
    and passes through the crystal at its launch velocity; the neighbour list stops it."""
    runs = [simulate(scene, steps=1500, dt=9e-8).observables for scene in (
        _striker_scene(None, capture=0.05), _striker_scene(NeighbourList(skin=0.1)))]
    launch = 20.0 * np.array([np.sin(np.pi / 4), 0.0, -np.cos(np.pi / 4)])
    np.testing.assert_allclose(runs[0].velocity[-1], launch, rtol=1e-12)
    assert _relative(launch, runs[1].velocity[-1]) > 0.1


@pytest.mark.parametrize("law", [ContactLaw(), ContactLaw(kind="hertz")], ids=["plastic", "hertz"])
def test_equal_to_static_bonds_where_nothing_rearranges(law):
    """A periodic 3D crystal driven by the seed's wave drive on a base: the list (rebuilt as the layers
    move) holds the crystal's bonds and pairs that never touch; every record equals the static bonds'."""
    lat = hcp(4, 4, 4)
    drive = wave_drive(lat, 50.0, duration=20e-6)
    scenes = [make_scene(lat, "ss302", law=law, flats=[base_flat(lat)], loads=[drive], neighbour_list=option)
              for option in (None, NeighbourList(skin=0.002))]
    observe = Observe(energy=True, flat_force=True)
    static, listed = (simulate(scene, steps=600, dt=5e-8, observe=observe, symmetry=False).observables
                      for scene in scenes)
    assert int(listed.rebuilds) >= 1
    for field in ("displacement", "velocity", "peak_force", "energy", "flat_force"):
        assert _relative(getattr(static, field), getattr(listed, field)) < ROUND_OFF, field


def test_gradients_flow_through_rebuilds():
    """d(final striker speed^2)/d(per-particle yield stress) through rebuilds of the list equals that of
    the wide static bonds (1e-10) and is finite."""
    lat = hexagonal(3, 4, periodic=False)
    grads = {}
    for name, scene in (("listed", _striker_scene(NeighbourList(skin=0.1), lattice=lat)),
                        ("wide", _striker_scene(None, wide=True, lattice=lat))):
        run = make_rollout(scene, steps=900, dt=9e-8, observe=Observe(peak_force=False, flat_force=False),
                           checkpoint="step")
        mat = scene.particle_material()

        def speed2(scale, run=run, mat=mat):
            return jnp.sum(run(dataclasses.replace(mat, yield_stress=mat.yield_stress * scale)).velocity[-1] ** 2)

        value, grad = jax.jit(jax.value_and_grad(speed2))(jnp.ones(scene.n_particles))
        grads[name] = (float(value), np.asarray(grad))
        if name == "listed":
            assert int(jax.jit(run)(mat).rebuilds) >= 2
    assert np.all(np.isfinite(grads["listed"][1])) and np.max(np.abs(grads["listed"][1])) > 0
    assert abs(grads["listed"][0] - grads["wide"][0]) < 1e-12 * grads["wide"][0]
    assert _relative(grads["wide"][1], grads["listed"][1]) < 1e-10


def test_overflow_stops_the_run_with_the_fix_and_keeps_what_was_computed():
    """A list exactly as large as the pairs within reach at the start overflows as the striker arrives."""
    lat = hexagonal(3, 4, periodic=False)
    start = make_search(_striker_scene(NeighbourList(skin=0.1), lattice=lat), NeighbourList(skin=0.1),
                        constants="seed")
    occupancy = int(np.sum(np.asarray(start.template.idx[0]) < start.n_particles))
    scene = _striker_scene(NeighbourList(skin=0.1, capacity=occupancy), lattice=lat)
    with pytest.raises(SimulationError, match=rf"neighbour list holds.*capacity={2 * occupancy}\)") as stop:
        simulate(scene, steps=1500, dt=9e-8, observe=Observe(energy=True))
    assert stop.value.code == 5 and 0 < stop.value.step < 1500
    energy = np.asarray(stop.value.result.observables.energy)
    assert np.all(np.isfinite(energy)) and np.all(energy[stop.value.step:] == energy[stop.value.step])


def test_bad_options_are_refused_before_anything_runs():
    with pytest.raises(ValueError, match="skin: got 0"):
        NeighbourList(skin=0)
    with pytest.raises(ValueError, match="capacity: got 2.5"):
        NeighbourList(capacity=2.5)
    with pytest.raises(ValueError, match=r"capacity: 5 pairs, but \d+ pairs are within reach"):
        simulate(_striker_scene(NeighbourList(capacity=5)), steps=10, dt=9e-8)
    with pytest.raises(ValueError, match="neighbour_list: got 'yes'"):
        make_scene(hexagonal(3, 4), neighbour_list="yes")
    with pytest.raises(ValueError, match="periodic side 0 .* smaller skin"):
        simulate(make_scene(hexagonal(3, 3), neighbour_list=NeighbourList(skin=2.0)), steps=10, dt=1e-8)


def test_a_flat_meets_spheres_that_start_away_from_it():
    """With a neighbour list a flat without a footprint takes every sphere on its side: two spheres falling at
    1 m/s onto a base 0.02 R below them bounce back up with their kinetic energy (Hertz, 1e-4); with static
    contacts the base holds only the spheres touching it at the start, and they fall through it."""
    lat = chain(2)
    radius = float(lat.radius[0])
    base = Flat(z=float(lat.positions[-1, 2]) - 1.02 * radius, normal=1)
    runs = []
    for option in (None, NeighbourList()):
        scene = make_scene(lat, "ss302", law=ContactLaw(kind="hertz"), flats=[base], velocity=[0.0, 0.0, -1.0],
                           neighbour_list=option)
        assert len(flat_contacts(scene)[0]) == (0 if option is None else 2)
        runs.append(simulate(scene, duration=1.5e-4, dt=2e-8).observables)
    np.testing.assert_allclose(np.asarray(runs[0].velocity)[:, 2], -1.0, rtol=1e-12)
    bounced = np.asarray(runs[1].velocity)[:, 2]
    assert np.all(bounced > 0) and float(np.sum(bounced ** 2)) == pytest.approx(2.0, rel=1e-4)  # elastic
