"""The RK4 rollout: conservation laws, convergence order, oracles, batching, dtype and errors."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import ContactLaw, Observe, chain, hcp, hexagonal, make_scene, simulate

R = 3.175e-3
HERTZ = ContactLaw(kind="hertz")


def striker(n, speed=1.0):
    v = np.zeros((n, 3))
    v[0, 2] = -speed
    return v


def energy_total(result):
    e = np.asarray(result.observables.energy)
    return e, e[:, 0] + e[:, 1] + e[:, 2] - e[:, 3]


def test_hertz_chain_conserves_energy():
    scene = make_scene(chain(30), "ss302", law=HERTZ, velocity=striker(30))
    e, total = energy_total(simulate(scene, duration=300e-6, observe=Observe(energy=True)))
    drift = np.max(np.abs(total - total[0])) / total[0]
    assert drift < 1e-5  # measured 6e-6 at the default dt (stability limit / 20)
    assert e[:, 1].max() > 0.3 * total[0] and e[0, 1] < 1e-25  # energy went through the contacts


def test_hertz_3d_crystal_conserves_energy():
    lattice = hcp(6, 3, 4)
    v = np.zeros((lattice.n_particles, 3))
    v[lattice.layer == 0, 2] = -0.5
    v[lattice.layer == 0, 0] = 0.1  # an oblique push makes the in-layer contacts work too
    scene = make_scene(lattice, "ss440c", law=HERTZ, velocity=v)
    _, total = energy_total(simulate(scene, duration=150e-6, observe=Observe(energy=True)))
    assert np.max(np.abs(total - total[0])) / total[0] < 1e-5


@pytest.mark.parametrize("lattice", [chain(12), hcp(5, 3, 4)], ids=["chain", "hcp"])
def test_energy_balance_closes_with_plasticity_flats_and_loads(lattice):
    top = np.flatnonzero(lattice.layer == 0)
    load = gcjax.Load(particles=top, force=np.array([0.0, 0.0, -800.0]), duration=40e-6)
    flats = [gcjax.base_flat(lattice), gcjax.impactor(lattice, mass=0.05, speed=2.0)]
    scene = make_scene(lattice, "ss302", flats=flats, loads=[load])
    e, total = energy_total(simulate(scene, duration=150e-6, observe=Observe(energy=True)))
    assert e[-1, 2] > 0.1 * e[-1, 3]  # plasticity dissipated a good part of the input
    scale = np.max(np.abs(e))
    assert np.max(np.abs(total - total[0])) / scale < 1e-5


def test_momentum_conserved_with_periodic_sides():
    lattice = hcp(4, 3, 4)
    rng = np.random.default_rng(0)
    v = rng.normal(scale=0.3, size=(lattice.n_particles, 3))
    for law in (HERTZ, ContactLaw()):
        scene = make_scene(lattice, "brass260", law=law, velocity=v)
        result = simulate(scene, duration=100e-6, observe=Observe())
        mass = np.asarray(gcjax.sphere_mass(8530.0, lattice.radius))
        p0 = np.sum(mass[:, None] * v, axis=0)
        p1 = np.sum(mass[:, None] * np.asarray(result.observables.velocity), axis=0)
        assert np.max(np.abs(p1 - p0)) < 1e-14 * np.sum(mass * np.linalg.norm(v, axis=1))


def test_rk4_fourth_order_on_a_precompressed_chain():
    """A chain squeezed by end loads (0.52 N, constant) oscillates with all contacts closed: no switch,
    so the final state converges at 4th order in dt."""
    n = 6
    lattice = chain(n)
    p = gcjax.contact_parameters(gcjax.material("ss302"), gcjax.material("ss302"), R, R)
    squeeze = 2e-7
    force = float(p.hertz_coefficient) * squeeze ** 1.5
    loads = [gcjax.Load(np.array([0]), np.array([0.0, 0.0, -force]), duration=1.0),
             gcjax.Load(np.array([n - 1]), np.array([0.0, 0.0, force]), duration=1.0)]
    u0 = np.zeros((n, 3))
    u0[:, 2] = squeeze * (np.arange(n) - (n - 1) / 2)
    v0 = np.zeros((n, 3))
    v0[:, 2] = 0.002 * np.sin(np.arange(n))
    scene = make_scene(lattice, "ss302", law=HERTZ, velocity=v0, displacement=u0, loads=loads)
    base = 2e-6  # omega dt ~ 0.12 for the stiffest mode
    finals = [np.asarray(simulate(scene, steps=400 * k, dt=base / k).observables.displacement) for k in (1, 2, 4, 32)]
    errors = [np.max(np.abs(f - finals[-1])) for f in finals[:-1]]
    orders = [math.log2(errors[k] / errors[k + 1]) for k in range(2)]
    assert all(3.8 < q < 4.2 for q in orders), orders


def test_nesterenko_solitary_wave_speed():
    """PHYSICS.md section 5: a 1 m/s identical striker on an uncompressed Hertz chain gives
    F_m = 84.34 N and a solitary wave 1.0125 x the long-wave formula, 667.9 m/s."""
    n = 120
    scene = make_scene(chain(n), "ss302", law=HERTZ, velocity=striker(n))
    result = simulate(scene, duration=1.2e-3, observe=Observe(arrival_fraction=0.005))
    arrival = np.asarray(result.observables.arrival_time)
    force = float(np.median(np.asarray(result.observables.peak_force)[40:100]))
    speed = 2 * R * 60 / (arrival[100] - arrival[40])
    long_wave = 0.6802 * (2 * 200e9 / (2 * R * 7860 ** 1.5 * (1 - 0.09))) ** (1 / 3) * force ** (1 / 6)
    assert force == pytest.approx(84.34, rel=2e-3)
    assert speed == pytest.approx(1.0125 * long_wave, rel=2e-3)
    assert speed == pytest.approx(667.9, rel=2e-3)


MODEL = dict(youngs_modulus=100e9, density=5000.0, yield_stress=500e6)


def _ratios(**options):
    mat = gcjax.custom_material(**MODEL)
    speeds = {}
    for dim in (1, 2, 3):
        lattice = gcjax.wave_lattice(dim, 28)
        drive = 100e-6 / (math.sqrt(lattice.contacts_to_next_layer) * lattice.cos_theta)
        speeds[dim] = gcjax.wave_speed(dim, mat, layers=28, drive_duration=drive, **options)["speed"]
    return speeds[2] / speeds[1], speeds[3] / speeds[1]


@pytest.mark.slow  # four 3D wave runs, ~25 s
def test_plane_wave_ratios_with_scaled_drive():
    """PHYSICS.md section 4: V_nD / V_1D = sqrt(n_c) cos^2(theta) when each layer-1/2 contact carries 2 F_p
    and the drive lasts 100 us / (sqrt(n_c) cos(theta)); model material sigma_y = 500 MPa, rho = 5000.

    The reduction to a chain is exact for linearised (small-strain) contact kinematics. With exact
    geometry a row approach dz compresses an oblique bond by dz cos(theta) - dz^2 sin^2(theta) / (2 d),
    a relative softening of delta tan^2(theta) / (2 d) (delta/d = 0.015 here: 2.6e-3 in 2D, 3.8e-3 in 3D),
    which the exact-geometry ratios show (measured -2.4e-3 and -3.7e-3).
    """
    two, three = _ratios(small_strain=True)
    assert two == pytest.approx(3 / (2 * math.sqrt(2)), rel=1e-3)
    assert three == pytest.approx(2 / math.sqrt(3), rel=1e-3)
    two, three = _ratios()
    assert -4e-3 < two / (3 / (2 * math.sqrt(2))) - 1 < -1.5e-3
    assert -5.5e-3 < three / (2 / math.sqrt(3)) - 1 < -2.5e-3


@pytest.mark.parametrize("lattice,bound", [(chain(20), 1e-4), (hcp(6, 3, 4), 1e-4)], ids=["chain", "hcp"])
def test_float32_close_to_float64(lattice, bound):
    top = np.flatnonzero(lattice.layer == 0)
    load = gcjax.Load(particles=top, force=np.array([0.0, 0.0, -1000.0]), duration=30e-6)
    scene = make_scene(lattice, "ss440c", loads=[load])
    runs = {dt: simulate(scene, duration=80e-6, dtype=dt) for dt in (jnp.float64, jnp.float32)}
    u64, u32 = (np.asarray(runs[k].observables.displacement) for k in (jnp.float64, jnp.float32))
    f64, f32 = (np.asarray(runs[k].observables.peak_force) for k in (jnp.float64, jnp.float32))
    assert u32.dtype == np.float32
    # measured: displacements ~1e-6 and peak forces ~1e-6 relative to the largest value
    assert np.max(np.abs(u32 - u64)) / np.max(np.abs(u64)) < bound
    assert np.max(np.abs(f32 - f64)) / np.max(f64) < bound


def test_vmap_over_materials_equals_loop():
    lattice = hexagonal(6, 3)
    top = np.flatnonzero(lattice.layer == 0)
    scene = make_scene(lattice, "ss302", loads=[gcjax.Load(top, np.array([0, 0, -500.0]), 20e-6)])
    dt = gcjax.default_time_step(scene)
    run = gcjax.make_rollout(scene, steps=300, dt=dt, observe=Observe(arrival_fraction=0.005))
    base = scene.particle_material()
    yields = jnp.array([400e6, 600e6, 900e6])
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (3,) + x.shape), base)
    batch = gcjax.Material(batch.youngs_modulus, batch.poisson_ratio, batch.density,
                           yields[:, None] * jnp.ones_like(base.yield_stress), batch.rate_constant)
    batched = jax.jit(jax.vmap(run))(batch)
    for k in range(3):
        single = jax.jit(run)(jax.tree_util.tree_map(lambda x: x[k], batch))
        np.testing.assert_allclose(batched.displacement[k], single.displacement, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(batched.arrival_time[k], single.arrival_time, rtol=1e-12)
    assert not np.allclose(batched.peak_force[0], batched.peak_force[2])


def test_sphere_drop_on_base_matches_collision():
    """A sphere falling on the fixed base through the rollout = the two-body collision module."""
    lattice = chain(1)
    scene = make_scene(lattice, "al2017", flats=[gcjax.base_flat(lattice)], velocity=np.array([0.0, 0.0, -5.0]))
    reference = gcjax.collide("al2017", velocity=5.0, wall=True)
    dt = float(reference.dt)
    result = simulate(scene, duration=2 * float(reference.contact_time), dt=dt, observe=Observe())
    assert float(result.observables.velocity[0, 2]) == pytest.approx(5.0 * float(reference.restitution), rel=1e-6)
    assert float(np.max(result.observables.flat_force)) == pytest.approx(float(reference.peak_force), rel=1e-4)


@pytest.mark.parametrize("start", [0.0, 3.25e-6])
def test_load_impulse_is_exact_and_work_is_exact(start):
    lattice = chain(1)
    load = gcjax.Load(particles=np.array([0]), force=np.array([0.0, 0.0, -2.0]), duration=10.5e-6, start=start)
    scene = make_scene(lattice, "ss302", loads=[load])
    result = simulate(scene, steps=40, dt=1e-6, observe=Observe(energy=True))
    mass = float(gcjax.sphere_mass(7860.0, R))
    # the steps it covers in part carry the covered fraction: the impulse is F * duration exactly
    assert float(result.observables.velocity[0, 2]) == pytest.approx(-2.0 * 10.5e-6 / mass, rel=1e-12)
    e = np.asarray(result.observables.energy)
    assert e[-1, 0] == pytest.approx(e[-1, 3], rel=1e-12)


def test_time_step_above_stability_limit_is_rejected():
    scene = make_scene(chain(10), "ss302", velocity=striker(10))
    limit = gcjax.stability_limit(scene)
    with pytest.raises(ValueError, match="stability limit"):
        simulate(scene, duration=1e-4, dt=1.5 * limit)


def test_blow_up_stops_with_step_and_index():
    scene = make_scene(chain(10), "ss440c", velocity=striker(10, 20.0))
    limit = gcjax.stability_limit(scene)
    with pytest.raises(gcjax.SimulationError, match=r"stopped at step \d+ .* (particle|bond) \d+") as info:
        simulate(scene, duration=2e-3, dt=8 * limit, check_time_step=False, observe=Observe(energy=True))
    err = info.value
    assert err.step > 0 and err.code in (1, 2, 4)  # measured: 4, the kinetic-energy bound, at step 1
    # nothing already computed is lost: the record up to the failure (taken at step starts) is finite
    energy = np.asarray(err.result.observables.energy)[: err.step]
    assert np.all(np.isfinite(energy)) and np.all(np.isfinite(err.result.observables.displacement))


def test_frames_every_k_steps():
    scene = make_scene(chain(5), "ss302", velocity=striker(5))
    result = simulate(scene, steps=100, dt=1e-8, observe=Observe(frames_every=25))
    frames = result.observables.frames
    assert frames.displacement.shape == (4, 5, 3)
    np.testing.assert_array_equal(np.asarray(frames.step), [25, 50, 75, 100])
    np.testing.assert_allclose(frames.displacement[-1], result.observables.displacement)


@pytest.mark.parametrize("law", [gcjax.ContactLaw(), gcjax.ContactLaw(kind="hertz")], ids=["plastic", "hertz"])
def test_flat_contact_records_match_a_sphere_bouncing_on_a_flat(law):
    """Observe(flat_contacts=True): a sphere at 1 m/s on a fixed flat receives the impulse m v (1 + e) and
    the peak force of the independent head-on collision (gcjax.collide, dt = t_c / 4000), both to 5e-5 at the
    default dt (measured for Hertz: peak 1.1e-5, impulse 1.6e-5, a quadrature of the step-start forces);
    the per-contact impulses of a struck chain add up to the flat-force record."""
    result = gcjax.collide("ss302", velocity=1.0, wall=True, law=law)
    lattice = gcjax.chain(1)
    scene = gcjax.make_scene(lattice, "ss302", law=law, flats=[gcjax.base_flat(lattice)], velocity=(0.0, 0.0, -1.0))
    run = gcjax.simulate(scene, duration=3 * float(result.contact_time),
                         observe=gcjax.Observe(flat_contacts=True, peak_force=False))
    mass = float(gcjax.sphere_mass(gcjax.material("ss302").density, lattice.radius[0]))
    obs = run.observables
    np.testing.assert_allclose(float(obs.flat_contact_impulse[0]), mass * (1 + float(result.restitution)), rtol=5e-5)
    np.testing.assert_allclose(float(obs.flat_contact_peak_force[0]), float(result.peak_force), rtol=5e-5)

    chain = gcjax.chain(6)
    flats = [gcjax.base_flat(chain), gcjax.impactor(chain, mass=0.02, speed=1.0)]
    struck = gcjax.simulate(gcjax.make_scene(chain, "al2017", law=law, flats=flats), duration=1e-4,
                            observe=gcjax.Observe(flat_contacts=True, flat_force=True))
    particle, flat, _ = gcjax.flat_contacts(struck.scene)
    o = struck.observables
    for k in range(2):
        np.testing.assert_allclose(np.sum(np.asarray(o.flat_contact_impulse)[flat == k]),
                                   np.sum(np.asarray(o.flat_force)[:, k]) * struck.dt, rtol=1e-12)
        assert float(np.max(np.asarray(o.flat_contact_peak_force)[flat == k])) >= np.max(o.flat_force[:, k])


def test_the_guards_kinetic_energy_is_poisoned_by_a_non_finite_displacement_only():
    """The guard checks finiteness in the kinetic energy's pass: + 0 x the displacements is exact where they
    are finite (the same total, bit for bit, with negative displacements: -0) and NaN where one is not."""
    from gcjax._rollout import _State, _kinetic_energy
    rng = np.random.default_rng(0)
    arrays = {"flat_mass": jnp.array([2.0]), "radius": jnp.full(4, 1e-3)}
    mass, velocity = jnp.asarray(rng.uniform(1e-3, 2e-3, 4)), jnp.asarray(rng.normal(size=(4, 3)))
    displacement = jnp.asarray(rng.normal(size=(4, 3)) * 1e-6)
    state = _State(displacement, velocity, jnp.zeros(1), jnp.array([0.3]))
    plain = _kinetic_energy(arrays, mass, state)[1]
    assert float(_kinetic_energy(arrays, mass, state, poisoned=True)[1]) == float(plain) > 0
    for bad in (jnp.inf, -jnp.inf, jnp.nan):
        broken = state._replace(displacement=displacement.at[2, 1].set(bad))
        assert np.isfinite(float(_kinetic_energy(arrays, mass, broken)[1]))
        assert np.isnan(float(_kinetic_energy(arrays, mass, broken, poisoned=True)[1]))
