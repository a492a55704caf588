"""Localized impacts: the striker sphere (placement, contacts, initial velocity, validation), the objectives of
what reaches a flat (steering angle, protected patch, impulse) and the gradient-free searches."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax as g
from gcjax._search import cma_es_search, decode_logits, random_search

R = 3.175e-3


def test_striker_touches_the_crystal_and_gets_its_contacts():
    lattice = g.hexagonal(4, 7, periodic=False)
    top = np.flatnonzero(lattice.layer == 0)
    x = 0.5 * (lattice.positions[top[2], 0] + lattice.positions[top[3], 0])  # over the hollow of two spheres
    scene = g.make_scene(lattice, ["ss440c", "al2017"], striker=g.Striker(x=x, speed=3.0, radius=1.5 * R,
                                                                          material="al2017"))
    n = lattice.n_particles
    assert scene.n_particles == n + 1 and scene.lattice.radius[-1] == 1.5 * R
    gaps = np.linalg.norm(lattice.positions - scene.lattice.positions[-1], axis=1) - 2.5 * R
    assert gaps.min() == pytest.approx(0.0, abs=1e-12 * R)  # touching, overlapping nothing
    assert np.sort(np.flatnonzero(gaps < 1e-9 * R)).tolist() == [top[2], top[3]]
    i, j, d0 = scene.bonds
    struck = i[j == n]
    assert set(struck) == set(np.flatnonzero(gaps <= 0.5 * 2.5 * R))  # the capture distance
    np.testing.assert_allclose(d0[j == n], scene.lattice.positions[-1] - lattice.positions[struck], rtol=1e-14)
    np.testing.assert_array_equal(scene.velocity[-1], [0.0, 0.0, -3.0])
    assert not np.any(scene.velocity[:-1])
    np.testing.assert_array_equal(scene.layout[-1], [0.0, 1.0])  # Al2017
    np.testing.assert_array_equal(scene.lattice.layer, np.append(lattice.layer + 1, 0))


def test_striker_direction_and_validation():
    striker = g.Striker(x=0.0, speed=2.0, angle_deg=30.0, azimuth_deg=90.0)
    np.testing.assert_allclose(striker.direction(), [0.0, 0.5, -math.sqrt(3) / 2], atol=1e-15)
    lattice = g.hexagonal(3, 5, periodic=False)
    with pytest.raises(ValueError, match=r"striker x: 1.0 m .* is not above any sphere"):
        g.make_scene(lattice, striker=g.Striker(x=1.0, speed=1.0))
    with pytest.raises(ValueError, match="x-z plane"):
        g.make_scene(lattice, striker=g.Striker(x=0.0, y=1e-3, speed=1.0))
    with pytest.raises(ValueError, match="not among the scene's materials"):
        g.make_scene(lattice, "ss302", striker=g.Striker(x=0.0, speed=1.0, material="brass260"))
    with pytest.raises(ValueError, match="striker angle_deg: got 95"):
        g.make_scene(lattice, striker=g.Striker(x=0.0, speed=1.0, angle_deg=95.0))
    with pytest.raises(ValueError, match=r"velocity: expected shape \(15, 3\) for the crystal or \(16, 3\)"):
        g.make_scene(lattice, striker=g.Striker(x=0.0, speed=1.0), velocity=np.zeros((4, 3)))


def test_a_striker_on_a_periodic_crystal_runs_the_whole_cell():
    """A striker breaks the lateral uniformity: the smallest-periodic-cell reduction must not apply; its
    contacts across the periodic side carry the image shift."""
    lattice = g.hexagonal(4, 6)
    scene = g.make_scene(lattice, flats=[g.base_flat(lattice)], striker=g.Striker(x=0.0, speed=1.0))
    i, j, d0 = scene.bonds
    assert np.any(d0[j == lattice.n_particles][:, 0] > 0)  # the neighbour at x = -2R is the image of x = 10R
    assert g.simulate(scene, steps=20).reduction is None


def test_striker_on_a_chain_equals_a_moving_first_bead():
    """A striker on a chain is the same physics as a chain one bead longer whose first bead moves (to 1e-12)."""
    law = g.ContactLaw()
    struck = g.make_scene(g.chain(6), ["ss440c", "al2017"], [1, 0, 1, 0, 1, 0],
                          striker=g.Striker(x=0.0, speed=4.0), law=law)
    velocity = np.zeros((7, 3))
    velocity[0, 2] = -4.0
    longer = g.make_scene(g.chain(7), ["ss440c", "al2017"], [0, 1, 0, 1, 0, 1, 0], velocity=velocity, law=law)
    dt = g.default_time_step(longer)
    a = g.simulate(struck, steps=1500, dt=dt).observables
    b = g.simulate(longer, steps=1500, dt=dt).observables
    order = np.r_[6, 0:6]  # the striker is the last particle of the struck scene, the first bead of the longer
    scale = 4.0
    np.testing.assert_allclose(np.asarray(a.velocity)[order], np.asarray(b.velocity), atol=1e-12 * scale)
    np.testing.assert_allclose(np.asarray(a.peak_force)[order], np.asarray(b.peak_force), rtol=1e-12)


@pytest.mark.parametrize("law", [g.ContactLaw(kind="hertz"), g.ContactLaw()])
def test_striker_on_one_sphere_rebounds_as_the_pair_collision(law):
    """A striker on a single free sphere: the outgoing relative speed is e times the incoming one, with e from
    :func:`gcjax.collide` (an independent integration of the same pair); momentum is conserved."""
    lattice = g.hexagonal(1, 1, periodic=False)
    scene = g.make_scene(lattice, ["ss440c", "al2017"], [1], law=law, striker=g.Striker(x=0.0, speed=2.0))
    pair = g.collide("ss440c", "al2017", velocity=2.0, law=law)
    dt = g.default_time_step(scene) / 4  # RK4 error ~ dt^4: 2e-5 in e at the default dt, ~1e-7 here
    steps = int(3 * float(pair.contact_time) / dt)
    velocity = np.asarray(g.simulate(scene, steps=steps, dt=dt).observables.velocity)
    relative = velocity[1, 2] - velocity[0, 2]  # striker minus sphere, along z: positive after the rebound
    assert relative / 2.0 == pytest.approx(float(pair.restitution), rel=1e-6)
    mass = np.asarray(g.sphere_mass(scene.particle_material().density, scene.lattice.radius))
    np.testing.assert_allclose(mass @ velocity, mass @ np.asarray(scene.velocity), atol=1e-12 * mass[1] * 2.0)


def test_oblique_striker_conserves_momentum_and_energy():
    """Hertz, a free crystal (no flats), a striker at 40 degrees: momentum to round-off, energy to 1e-6."""
    lattice = g.hexagonal(3, 6, periodic=False)
    x = lattice.positions[np.flatnonzero(lattice.layer == 0)[2], 0]
    scene = g.make_scene(lattice, law=g.ContactLaw(kind="hertz"),
                         striker=g.Striker(x=x, speed=3.0, angle_deg=40.0))
    result = g.simulate(scene, steps=3000, observe=g.Observe(energy=True))
    mass = np.asarray(g.sphere_mass(scene.particle_material().density, scene.lattice.radius))
    momentum = mass @ np.asarray(result.observables.velocity)
    np.testing.assert_allclose(momentum, mass @ scene.velocity, atol=1e-12 * mass[-1] * 3.0)
    assert momentum[0] > 0.5 * mass[-1] * 3.0 * math.sin(math.radians(40.0))  # the crystal took the sideways push
    energy = np.asarray(result.observables.energy)
    total = energy[:, 0] + energy[:, 1]
    assert np.max(np.abs(total - total[0])) < 1e-6 * total[0]


class _Fake:
    """Observables with only the per-sphere flat records (what the objectives read)."""

    def __init__(self, peak, impulse):
        self.flat_contact_peak_force, self.flat_contact_impulse = jnp.asarray(peak), jnp.asarray(impulse)


def _struck_scene():
    lattice = g.hexagonal(5, 9, periodic=False)
    x = lattice.positions[np.flatnonzero(lattice.layer == 0)[4], 0]
    return g.make_scene(lattice, flats=[g.base_flat(lattice)], striker=g.Striker(x=x, speed=1.0))


def test_transmitted_angle_and_patch_objectives_against_hand_computation():
    scene = _struck_scene()
    particle, _, _ = g.flat_contacts(scene)
    positions = scene.lattice.positions
    rng = np.random.default_rng(0)
    peak, impulse = rng.uniform(1, 100, len(particle)), rng.uniform(0, 1e-3, len(particle))
    offset = positions[particle, 0] - positions[-1, 0]
    depth = positions[-1, 2] - positions[particle, 2].mean()
    for weight, w in (("peak", peak), ("impulse", impulse)):
        angle = g.transmitted_angle(scene, weight=weight)(_Fake(peak, impulse), None, None)
        assert float(angle) == pytest.approx(math.atan(np.sum(w * offset) / np.sum(w) / depth), rel=1e-13)
    patch = g.base_patch(scene, half_width=2.5 * R)
    assert np.count_nonzero(patch) == np.count_nonzero(np.abs(offset) <= 2.5 * R) >= 2
    assert float(g.patch_impulse(patch)(_Fake(peak, impulse), None, None)) == pytest.approx(impulse[patch].sum())
    smooth = float(g.patch_peak_force(patch, temperature=1e-3)(_Fake(peak, impulse), None, None))
    assert peak[patch].max() <= smooth <= peak[patch].max() + 1e-3 * math.log(patch.sum())
    with pytest.raises(ValueError, match="weight: got 'mass'"):
        g.transmitted_angle(scene, weight="mass")
    with pytest.raises(ValueError, match="widen the patch"):
        g.base_patch(scene, half_width=0.1 * R, center=(1.0, 0.0))


def test_transmitted_angle_before_anything_arrives_is_zero_with_finite_gradients():
    """A run too short for the wave to reach the base leaves only far precursors on it (peak forces ~1e-200 N or
    0): the angle is 0 and its gradient finite (it was NaN: d centroid / dw = (offset - centroid) / total with
    total ~1e-300); where a force arrived the angle is the centroid's, with a finite nonzero gradient."""
    scene = _struck_scene()
    count = len(g.flat_contacts(scene)[0])
    angle = g.transmitted_angle(scene)
    w = jnp.asarray(np.random.default_rng(1).uniform(0.5, 1.0, count))
    for scale in (0.0, 1e-300, 1e-200):
        value, grad = jax.value_and_grad(lambda x: angle(_Fake(scale * x, x), None, None))(w)
        assert float(value) == 0.0 and np.all(np.asarray(grad) == 0.0), scale
    value, grad = jax.value_and_grad(lambda x: angle(_Fake(10.0 * x, x), None, None))(w)
    assert float(value) != 0.0 and np.all(np.isfinite(np.asarray(grad))) and float(jnp.max(jnp.abs(grad))) > 0


@pytest.mark.slow  # ~20 s of compiles
def test_steering_angle_of_a_mirror_image_layout_changes_sign():
    """Physics check of the measure: soft spheres on one side steer the transmitted force away from them, and
    the mirror-image layout steers it by the opposite angle (the crystal of odd width with even rows is
    mirror-symmetric about the struck top sphere up to the row shift, so the two agree to ~10 %)."""
    scene = _struck_scene()
    lattice = scene.lattice
    free = (lattice.layer >= 2) & (np.arange(scene.n_particles) < scene.n_particles - 1)
    x = lattice.positions[:, 0] - lattice.positions[-1, 0]
    run = g.make_rollout(scene.replace(materials=(g.material("ss440c"), g.material("al2017")),
                                       layout=np.eye(2)[np.zeros(scene.n_particles, int)]),
                         steps=700, dt=g.default_time_step(scene), observe=g.Observe(flat_contacts=True))
    angle = g.transmitted_angle(scene)
    values = []
    for soft in (free & (x < 0), free & (x > 0)):
        mats = g.mix_materials([g.material("ss440c"), g.material("al2017")], np.eye(2)[soft.astype(int)])
        values.append(math.degrees(float(angle(run(mats), None, None))))
    assert values[0] > 2.0 and values[1] < -2.0
    assert values[0] == pytest.approx(-values[1], rel=0.1)


def test_random_search_and_cma_es_find_a_hidden_layout():
    """Gradient-free searches on a toy objective (mismatches to a hidden binary layout of 12 spheres)."""
    hidden = np.random.default_rng(3).integers(0, 2, 12)

    def evaluate(layouts):
        return np.sum(np.asarray(layouts) != hidden, axis=1).astype(float)

    cma = cma_es_search(evaluate, lambda v: decode_logits(v, 12, 2), np.zeros(12), population=8, simulations=800)
    assert cma.value == 0.0 and np.array_equal(cma.layout, hidden)
    rand = random_search(evaluate, lambda rng, k: rng.integers(0, 2, (k, 12)), batch=8, simulations=64)
    assert rand.value == min(t["best"] for t in rand.trace) and 0 < rand.value <= 6
    assert [t["simulations"] for t in rand.trace] == list(range(8, 72, 8))
    np.testing.assert_array_equal(decode_logits(np.array([[0.5, -1.0, 2.0, 3.0]]), 2, 3), [[1, 2]])
    with pytest.raises(ValueError, match="give a budget"):
        random_search(evaluate, None, batch=4)


@pytest.mark.parametrize("dimension", [2, 3])
def test_plate_scene_strikes_the_centre_and_its_shift_moves_one_sphere(dimension):
    from gcjax.studies.impact import plate_scene

    scene = plate_scene(dimension=dimension, layers=3, nx=7, ny=6)
    lattice = scene.lattice
    top = lattice.positions[lattice.layer == 1]
    striker = lattice.positions[-1]
    struck = top[np.argmin(np.linalg.norm(top[:, :2] - striker[:2], axis=1))]
    np.testing.assert_allclose(striker[:2], struck[:2], atol=1e-15)  # straight over a top sphere
    assert np.linalg.norm(striker - struck) == pytest.approx(2 * R, rel=1e-12)  # touching it
    centre = top[:, :2].mean(axis=0)
    assert np.linalg.norm(struck[:2] - centre) <= np.min(np.linalg.norm(top[:, :2] - centre, axis=1)) + 1e-15
    moved = plate_scene(dimension=dimension, layers=3, nx=7, ny=6, shift=1).lattice.positions[-1]
    np.testing.assert_allclose(moved - striker, [2 * R, 0.0, 0.0], atol=1e-15)
    assert lattice.kind == {2: "hexagonal", 3: "hcp"}[dimension] and not any(lattice.periodic)
    with pytest.raises(ValueError, match="shift: got 9"):
        plate_scene(dimension=dimension, layers=3, nx=7, ny=6, shift=9)


def test_plate_layouts_mean_the_same_in_2d_as_the_seed_stripes():
    """The 30 degree slabs, defined by distance from the impact axis, are in 2D the seed's stripes of close-packed
    lines (one line per slab, alternating), up to which family is soft; the cone and column are symmetric."""
    from gcjax.studies.guide import stripe_layout
    from gcjax.studies.impact import plate_layouts, plate_scene

    scene = plate_scene(dimension=2, layers=6, nx=12)  # even: stripe_layout wraps lines modulo the width
    n = scene.n_particles
    free = (scene.lattice.layer > 1) & (np.arange(n) < n - 1)
    layouts = plate_layouts(scene, free)
    crystal = g.hexagonal(6, 12, periodic=False)
    stripes = stripe_layout(crystal, first_row=0)[free[:-1]]
    slabs = layouts["30 deg slabs"][:-1][free[:-1]]
    assert np.all(slabs == stripes) or np.all(slabs == 1 - stripes)
    assert 0.3 < slabs.mean() < 0.7
    offset = scene.lattice.positions[:-1] - scene.lattice.positions[-1]
    keys = list(zip(np.round(np.abs(offset[:, 0]) / R, 6), np.round(offset[:, 2] / R, 6)))
    for name in ("stiff 30 deg cone", "soft column"):
        groups = {}
        for key, soft, is_free in zip(keys, layouts[name][:-1], free[:-1]):
            if is_free:
                groups.setdefault(key, set()).add(int(soft))
        assert all(len(v) == 1 for v in groups.values())  # a function of |x| and depth: mirror-symmetric
    assert len(set(keys)) < 0.7 * len(keys)  # most spheres have a mirror image in the crystal
    assert not np.any(layouts["uniform Al2017"][~free]) and np.all(layouts["uniform Al2017"][free] == 1)


def test_region_kinetic_energy_of_an_equal_mass_collision():
    """Closed form: a Hertz collision of two equal free spheres hands all the striker's velocity to the
    struck one, so the energy reaching it is m v^2 / 2 (to 1e-6: 3e-7 measured at dt/4, where the onset of the
    delta^(3/2) contact limits RK4's order) and the striker's
    peak forward speed is its initial one; a mask and an index array select the same region."""
    velocity = np.zeros((2, 3))
    velocity[0, 2] = -1.5
    scene = g.make_scene(g.chain(2), "ss440c", law=g.ContactLaw(kind="hertz"), velocity=velocity)
    dt = g.default_time_step(scene) / 4
    result = g.simulate(scene, steps=int(4e-5 / dt), dt=dt)
    mass = g.sphere_mass(g.material("ss440c").density, scene.lattice.radius)
    expected = 0.5 * mass[1] * 1.5 ** 2
    energy = g.region_kinetic_energy(np.array([False, True]))(result.observables, jnp.asarray(mass), dt)
    assert float(energy) == pytest.approx(expected, rel=1e-6)
    both = g.region_kinetic_energy([0, 1])(result.observables, jnp.asarray(mass), dt)
    assert float(both) == pytest.approx(2 * expected, rel=1e-6)
    with pytest.raises(ValueError, match="region: no particle selected"):
        g.region_kinetic_energy(np.zeros(2, bool))
