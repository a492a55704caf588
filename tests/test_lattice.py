"""Crystal builders, bond lists with image shifts (equal to jax-md's neighbour list), and scene validation."""

import dataclasses
import math
import warnings

import numpy as np
import pytest

import gcjax
from gcjax import ContactLaw, chain, hcp, hexagonal, make_scene

R = 3.175e-3


@pytest.mark.parametrize("lattice,contacts", [
    (chain(6), 5), (hexagonal(4, 5), 50), (hcp(4, 3, 4), 252), (hexagonal(3, 5, periodic=False), 0)])
def test_bond_counts_and_lengths(lattice, contacts):
    scene = make_scene(lattice, "ss302")
    i, j, d0 = scene.bonds
    np.testing.assert_allclose(np.linalg.norm(d0, axis=1), 2 * R, rtol=1e-12)
    if contacts:
        assert len(i) == contacts
    coordination = np.bincount(i, minlength=lattice.n_particles) + np.bincount(j, minlength=lattice.n_particles)
    assert coordination.max() <= lattice.expected_coordination().max()


def _jax_md_bonds(lattice, margin=1e-3):
    """The bond search as jax-md's OrderedSparse neighbour list finds it (the k-d tree's reference)."""
    import jax.numpy as jnp

    from gcjax import _lattice

    space, partition = _lattice._jax_md_geometry()
    cutoff, side, shifted = _lattice._search_cell(lattice.positions, lattice.radius, lattice.periodic, lattice.box,
                                                  margin)
    neighbor_fn = partition.neighbor_list(space.periodic(jnp.asarray(side))[0], jnp.asarray(side), cutoff,
                                          format=partition.NeighborListFormat.OrderedSparse, disable_cell_list=True)
    with warnings.catch_warnings():  # jax-md's own int64 -> int32 scatter inside the allocation
        warnings.simplefilter("ignore", FutureWarning)
        i, j = np.asarray(neighbor_fn.allocate(jnp.asarray(shifted)).idx)
    keep = (i < lattice.n_particles) & (j < lattice.n_particles)
    return _lattice._close_bonds(i[keep], j[keep], lattice.radius, side, shifted, margin)


def _jostled(lattice, seed):
    """The lattice stretched by 0.09 % (box too), centres moved by up to 1e-4 R and radii shrunk by up to 0.02 % at
    random: every gap near the bond margin (0.1 % of R_i + R_j) and the search's cutoff, some pairs kept, some not."""
    rng = np.random.default_rng(seed)
    positions = lattice.positions * (1.0 + 9e-4) + rng.uniform(-1e-4, 1e-4, lattice.positions.shape) * R
    radius = lattice.radius * (1.0 - rng.uniform(0.0, 2e-4, lattice.n_particles))
    return dataclasses.replace(lattice, positions=positions, radius=radius, box=lattice.box * (1.0 + 9e-4))


@pytest.mark.parametrize("lattice", [
    chain(40), hexagonal(6, 8), hexagonal(5, 7, periodic=False), hexagonal(6, 5, rows="normal"),
    hcp(4, 4, 4), hcp(3, 5, 3, periodic=False), hcp(4, 4, 4, basal="normal"), gcjax.fcc(4, 4, 4, face="100"),
    _jostled(hexagonal(8, 6), 1), _jostled(hcp(5, 4, 4), 2)],
    ids=["chain", "hexagonal", "hexagonal-free", "hexagonal-rows-normal", "hcp", "hcp-free", "hcp-basal-normal",
         "fcc-100", "hexagonal-jostled", "hcp-jostled"])
def test_bond_search_equals_jax_md_neighbour_list(lattice):
    """scipy's periodic k-d tree finds the bonds jax-md's neighbour list finds: the same pairs in the same order,
    the same vectors d0 bit for bit."""
    from gcjax._lattice import _search_bonds

    found = _search_bonds(lattice.positions, lattice.radius, lattice.periodic, lattice.box, 1e-3)
    reference = _jax_md_bonds(lattice)
    assert len(found[0]) > 0
    for mine, theirs in zip(found, reference):
        np.testing.assert_array_equal(mine, theirs)


def test_periodic_image_shift_in_bond_vectors():
    lattice = hexagonal(2, 4)
    i, j, d0 = make_scene(lattice, "ss302").bonds
    # the in-row bond across the periodic boundary points by +2R along x (through the image), not -6R
    across = [(a, b) for a, b in zip(i, j) if {a, b} == {0, 3}]
    assert len(across) == 1
    k = [n for n, (a, b) in enumerate(zip(i, j)) if {a, b} == {0, 3}][0]
    assert abs(abs(d0[k, 0]) - 2 * R) < 1e-12 and abs(d0[k, 2]) < 1e-15


def test_geometry_factors():
    assert hexagonal(3, 5).geometry_factor == pytest.approx(3 / (2 * math.sqrt(2)), rel=1e-14)
    assert hcp(3, 3, 4).geometry_factor == pytest.approx(2 / math.sqrt(3), rel=1e-14)
    assert hcp(3, 3, 4).layer_spacing == pytest.approx(2 * R * math.sqrt(2 / 3), rel=1e-14)


def test_material_layout_by_index_and_weights():
    lattice = chain(4)
    scene = make_scene(lattice, ["ss440c", "al2017"], [0, 1, 0, 1])
    mat = scene.particle_material()
    np.testing.assert_allclose(mat.density, [7650, 2700, 7650, 2700])
    soft = make_scene(lattice, ["ss440c", "al2017"], np.full((4, 2), 0.5)).particle_material()
    np.testing.assert_allclose(soft.density, 0.5 * (7650 + 2700))


@pytest.mark.parametrize("build,match", [
    (lambda: make_scene(chain(3), "vibranium"), "unknown material"),
    (lambda: chain(0), "layers"),
    (lambda: hexagonal(3, 2), "width"),
    (lambda: hcp(3, 3, 5), "even"),
    (lambda: make_scene(chain(3), "ss302", [0, 1, 0]), "layout"),
    (lambda: make_scene(chain(3), "ss302", displacement=np.zeros((2, 3))), "displacement"),
])
def test_bad_scenes_clear_errors(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_overlapping_particles_rejected():
    lattice = chain(3)
    squeezed = gcjax.Lattice(lattice.kind, lattice.positions * 0.99, lattice.radius, lattice.layer, lattice.periodic,
                             lattice.box, lattice.layer_spacing, 1, 1.0, 0)
    with pytest.raises(ValueError, match="particles 0 and 1 overlap"):
        make_scene(squeezed, "ss302")


def test_impactor_footprint_selects_particles():
    lattice = hcp(1, 10, 10, periodic=False)
    center = lattice.positions[:, :2].mean(axis=0)
    flat = gcjax.impactor(lattice, mass=1.0, speed=1.0, footprint=gcjax.hexagon(12.7e-3, center))
    scene = make_scene(lattice, "ss302", flats=[flat], law=ContactLaw())
    from gcjax._scene import flat_contacts
    particles, _, gaps = flat_contacts(scene)
    inside = np.linalg.norm(lattice.positions[particles, :2] - center, axis=1)
    assert 0 < len(particles) < lattice.n_particles
    assert inside.max() <= 12.7e-3 + 1e-12  # within the hexagon's circumradius
    np.testing.assert_allclose(gaps, 0.0, atol=1e-15)


@pytest.mark.parametrize("cells", [9, 10, 14])
def test_drop_tower_tip_strikes_the_19_spheres_on_and_inside_its_hexagon(cells):
    """Seed Fig. 1b: a hexagon of 2-diameter sides centred on a top sphere, edges along the rows, covers
    1 + 6 + 12 sphere centres, 12 of them on its boundary (where the even-odd test alone decides by
    round-off); the tolerance admits all of them, at any sample size and centre."""
    from gcjax._scene import flat_contacts
    lattice = hcp(2, cells, cells, periodic=False)
    centre = lattice.positions[gcjax.central_sphere(lattice)]
    assert lattice.layer[gcjax.central_sphere(lattice)] == 0
    tip = gcjax.impactor(lattice, mass=2.3, speed=3.0, footprint=gcjax.hexagon(4 * 3.175e-3, centre[:2]))
    particles, _, _ = flat_contacts(make_scene(lattice, "brass260", flats=[tip]))
    assert len(particles) == 19 and np.all(lattice.layer[particles] == 0)
    distance = np.linalg.norm(lattice.positions[particles, :2] - centre[:2], axis=1) / (2 * 3.175e-3)
    np.testing.assert_allclose(np.sort(distance), np.sort([0] + [1] * 6 + [2] * 6 + [np.sqrt(3)] * 6), atol=1e-12)


def test_footprint_tolerance_is_a_distance_to_the_edge_in_radii():
    from gcjax._scene import flat_contacts
    lattice = chain(1)
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]) * 1e-2
    for offset, tolerance, struck in [(-1e-6, 0.0, 1), (0.0, 1e-3, 1), (0.5e-3, 1e-3, 1), (2e-3, 1e-3, 0)]:
        footprint = square + np.array([offset * 3.175e-3, -0.5e-2])  # the sphere at x = 0: offset radii outside
        tip = gcjax.impactor(lattice, mass=1.0, speed=1.0, footprint=footprint, footprint_tolerance=tolerance)
        assert len(flat_contacts(make_scene(lattice, "ss302", flats=[tip]))[0]) == struck, (offset, tolerance)
    with pytest.raises(ValueError, match="footprint_tolerance: got -1"):
        gcjax.impactor(lattice, mass=1.0, speed=1.0, footprint=square, footprint_tolerance=-1.0)


def test_jax_md_loaded_lightly_and_full_import_still_works():
    import subprocess
    import sys

    code = ("import sys, gcjax; gcjax.make_scene(gcjax.chain(3), 'ss302');"
            "assert 'jax_md.partition' in sys.modules and 'jax_md.rigid_body' not in sys.modules;"
            "import jax_md; assert jax_md.partition is sys.modules['jax_md.partition'];"
            "assert callable(jax_md.energy.soft_sphere)")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_drop_tower_tip_on_square_fcc_100_layers_strikes_11_spheres():
    """The same tip on a square FCC (100) top layer (spacing 2R = half its side): the 11 centres at distances
    0, 1 (4), sqrt(2) (4) and 2 (2, the hexagon's vertices along x) spacings, all in the top layer."""
    from gcjax._scene import flat_contacts
    from gcjax.studies.droptower import _sample

    lattice = _sample("fcc100", 12, False)
    centre = lattice.positions[gcjax.central_sphere(lattice)]
    tip = gcjax.impactor(lattice, mass=2.3, speed=3.0, footprint=gcjax.hexagon(4 * 3.175e-3, centre[:2]))
    particles, _, _ = flat_contacts(make_scene(lattice, "brass260", flats=[tip]))
    assert np.all(lattice.layer[particles] == 0)
    distance = np.linalg.norm(lattice.positions[particles, :2] - centre[:2], axis=1) / (2 * 3.175e-3)
    np.testing.assert_allclose(np.sort(distance), np.sort([0] + [1] * 4 + [np.sqrt(2)] * 4 + [2] * 2), atol=1e-12)
    with pytest.raises(ValueError, match="orientation: got 'bcc'"):
        _sample("bcc", 12, False)


def test_drop_tower_tip_on_basal_normal_hcp_strikes_9_spheres():
    """The tip on the (11-20) face of HCP (basal planes 2R sqrt(2/3) apart along x, each with every other
    close-packed row in the top layer): 9 centres, at 0, 2R (the two in-layer neighbours, in the next planes),
    2 sqrt(2) R (next planes, the other row), 4 sqrt(2/3) R (two planes over) and 2 sqrt(3) R (the same plane,
    on the tip's edges, kept by the footprint tolerance); all in the top layer."""
    from gcjax._scene import flat_contacts
    from gcjax.studies.droptower import _sample

    lattice = _sample("basal_normal", 12, False)
    assert lattice.n_layers == 3 and lattice.n_particles == 3 * 14 * 6
    centre = lattice.positions[gcjax.central_sphere(lattice)]
    tip = gcjax.impactor(lattice, mass=2.3, speed=3.0, footprint=gcjax.hexagon(4 * 3.175e-3, centre[:2]))
    particles, _, _ = flat_contacts(make_scene(lattice, "brass260", flats=[tip]))
    assert np.all(lattice.layer[particles] == 0)
    distance = np.linalg.norm(lattice.positions[particles, :2] - centre[:2], axis=1) / 3.175e-3
    expected = [0, 2, 2, 2 * np.sqrt(2), 2 * np.sqrt(2), 4 * np.sqrt(2 / 3), 4 * np.sqrt(2 / 3), 2 * np.sqrt(3),
                2 * np.sqrt(3)]
    np.testing.assert_allclose(np.sort(distance), np.sort(expected), atol=1e-12)
