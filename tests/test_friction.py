"""Friction (issue 13 item 5): Mindlin tangential springs with Coulomb sliding and sphere rotations, against
closed forms (rigid-body gross sliding, angular momentum about the contact point), the energy ledger, the
frictionless path, the neighbour list's slip carried by pair identity, gradients and LAMMPS."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gcjax import (ContactLaw, Friction, NeighbourList, Observe, Striker, base_flat, chain, default_time_step,
                   hexagonal, impactor, load_scene_file, make_rollout, make_scene, simulate, sphere_mass)
from gcjax._bench import _load_lammps
from gcjax._friction import returned_slip
from gcjax.cli import main
from gcjax.studies import friction

HERTZ = ContactLaw(kind="hertz")
RADIUS = float(chain(1).radius[0])


def _bounce(angle_deg, coefficient, *, law=HERTZ, material="ss440c", speed=1.0, dt_divisor=1, observe=Observe()):
    """One sphere on a fixed base at ``angle_deg`` from the normal: the final velocity, spin and observables."""
    scene = friction.impact_scene("flat", angle_deg, coefficient=coefficient, law=law, material=material, speed=speed)
    duration = friction._duration("flat", material, speed, angle_deg)
    obs = simulate(scene, duration=duration, dt=default_time_step(scene) / dt_divisor, observe=observe).observables
    return np.asarray(obs.velocity)[0], np.asarray(obs.spin)[0], obs


def test_gross_sliding_is_the_rigid_body_coulomb_answer():
    """tan(theta) = 1.73 > 7/2 mu (1 + e) = 0.7 (mu 0.1, Hertz e = 1): the contact slides throughout, so the
    tangential impulse is mu times the normal one: v_t' = v_t - 2 mu v_n, R w = 5 mu v_n (to 2e-4 of v, the
    normal restitution of the Hertz law being 1 to that accuracy)."""
    velocity, spin, _ = _bounce(60.0, 0.1)
    normal, tangential = math.cos(math.radians(60.0)), math.sin(math.radians(60.0))
    assert velocity[2] == pytest.approx(normal, rel=1e-4)
    assert velocity[0] == pytest.approx(tangential - 2 * 0.1 * normal, abs=2e-4)
    assert spin[1] * RADIUS == pytest.approx(5 * 0.1 * normal, abs=2e-4)


@pytest.mark.parametrize("angle", [10.0, 30.0])
def test_angular_momentum_about_the_contact_point_is_kept(angle):
    """The base's forces act at the contact point: m v_x + I w_y / R is conserved (to 1e-10 of m v) whether
    the contact sticks or slides; the spin is nonzero, so the test could fail."""
    velocity, spin, _ = _bounce(angle, 0.3)
    tangential = math.sin(math.radians(angle))
    assert velocity[0] + 0.4 * RADIUS * spin[1] == pytest.approx(tangential, abs=1e-10)
    assert abs(spin[1]) * RADIUS > 0.01 * tangential


def test_zero_friction_equals_the_frictionless_path():
    """mu = 0: the translational state equals the frictionless scene's (1e-13) and nothing spins."""
    lat = hexagonal(3, 5, periodic=False)
    striker = Striker(x=float(lat.positions[2, 0]), speed=5.0, angle_deg=30.0)
    scenes = [make_scene(lat, "ss302", flats=[base_flat(lat)], striker=striker, friction=option)
              for option in (None, Friction(0.0))]
    plain, zero = (simulate(scene, steps=600, dt=4e-8, observe=Observe(energy=True)).observables for scene in scenes)
    for field in ("displacement", "velocity", "peak_force", "flat_force", "energy"):
        np.testing.assert_allclose(getattr(zero, field), getattr(plain, field), rtol=0, err_msg=field,
                                   atol=1e-13 * float(np.max(np.abs(getattr(plain, field)))))
    assert plain.spin is None and np.all(np.asarray(zero.spin) == 0.0)


def test_the_ledger_closes_with_friction_in_a_plastic_crystal():
    """Plastic law, an oblique striker on a small crystal on a base, mu 0.3: kinetic (with rotation) + elastic
    (with the tangential springs) + dissipated (plastic and by sliding) stays constant to 1e-6 of the
    energy given; friction dissipates a share (> 1 %) and the striker spins."""
    lat = hexagonal(3, 5, periodic=False)
    striker = Striker(x=float(lat.positions[2, 0]), speed=10.0, angle_deg=40.0)
    scene = make_scene(lat, "brass260", flats=[base_flat(lat)], striker=striker, friction=Friction(0.3))
    frictionless = scene.replace(friction=None)
    obs, plain = (simulate(s, steps=800, dt=4e-8, observe=Observe(energy=True)).observables
                  for s in (scene, frictionless))
    energy = np.asarray(obs.energy)
    total = energy[:, 0] + energy[:, 1] + energy[:, 2] - energy[:, 3]
    assert np.max(np.abs(total - total[0])) < 1e-6 * total[0]
    assert energy[-1, 2] > 1.01 * float(np.asarray(plain.energy)[-1, 2])
    assert np.linalg.norm(np.asarray(obs.spin)[-1]) > 100.0


def test_slip_history_moves_with_its_pair_through_rebuilds():
    """A striker from a distance with friction: the neighbour list (rebuilt >= 5 times) equals static bonds
    wide enough to hold every pair from the start, spins and slips included (1e-12)."""
    lat = hexagonal(4, 6, periodic=False)
    radius = float(lat.radius[0])
    runs = []
    for option, margin, capture in ((NeighbourList(skin=0.1), 1e-3, 0.5), (None, 0.8, 1.9)):
        striker = Striker(x=float(lat.positions[2, 0]), speed=20.0, angle_deg=45.0, standoff=0.2 * radius,
                          capture=capture)
        scene = make_scene(lat, "brass260", flats=[base_flat(lat)], bond_margin=margin, striker=striker,
                           neighbour_list=option, friction=Friction(0.3))
        runs.append(simulate(scene, steps=1500, dt=9e-8, observe=Observe(energy=True)).observables)
    listed, wide = runs
    assert int(listed.rebuilds) >= 5
    for field in ("velocity", "spin", "energy"):
        reference = np.asarray(getattr(wide, field))
        np.testing.assert_allclose(getattr(listed, field), reference, rtol=0, atol=1e-12 * np.max(np.abs(reference)),
                                   err_msg=field)
    assert np.max(np.abs(np.asarray(wide.spin))) > 100.0


def test_gradients_of_the_spin_match_finite_differences():
    """d(final spin of a sphere bounced off the base)/d(Young's modulus), Hertz, mu 0.3 (the contact sticks
    and slides): jax.grad equals a central difference to 1e-5 and is finite."""
    scene = friction.impact_scene("flat", 30.0)
    run = make_rollout(scene, steps=300, dt=1e-7)
    material = scene.particle_material()

    def spin(modulus):
        mat = material.__class__(**{**material.__dict__, "youngs_modulus": modulus})
        return run(mat).spin[0, 1]

    modulus = jnp.asarray(material.youngs_modulus)
    gradient = jax.grad(lambda e: spin(e).sum())(modulus)
    step = 1e-4 * float(modulus[0])
    central = (float(spin(modulus + step).sum()) - float(spin(modulus - step).sum())) / (2 * step)
    assert np.isfinite(float(gradient[0])) and abs(central) > 0
    assert float(gradient[0]) == pytest.approx(central, rel=1e-5)


def test_the_slip_starts_at_the_contact_onset():
    """A pair closing at 2 m/s that is 1 um apart reaches contact in 0.5 us: its slip at the step start is
    -v_t x 0.5 us (it is 0 at the onset); a pair that moves apart, or is farther than one step away, has 0;
    a touching pair is capped at mu F_n / k_t."""
    normal = jnp.array([[0.0, 0.0, 1.0]] * 4)
    rate = jnp.array([[1.0, 0.0, 0.0]] * 4)
    slip = jnp.array([[5.0, 0.0, 0.0]] * 4)
    overlap = jnp.array([-1e-6, -1e-6, -1e-6, 1e-6])
    approach = jnp.array([2.0, -2.0, 0.1, 2.0])
    out = returned_slip(slip, normal, overlap, jnp.array([0.0, 0.0, 0.0, 10.0]), 1e10, 1e-3, 0.3, slip_rate=rate,
                        approach_rate=approach, dt=1e-6)
    np.testing.assert_allclose(out[:3, 0], [-0.5e-6, 0.0, -1e-6], rtol=1e-12)
    cap = 0.3 * 10.0 / (8 * 1e10 * math.sqrt(1e-3 * 1e-6))
    assert float(out[3, 0]) == pytest.approx(cap, rel=1e-12)


def test_bad_friction_input_is_refused():
    with pytest.raises(ValueError, match="friction: coefficient is -0.1"):
        Friction(-0.1)
    with pytest.raises(ValueError, match="torque_arm"):
        Friction(0.1, torque_arm="contact")
    with pytest.raises(ValueError, match="friction: got 0.3"):
        make_scene(chain(2), friction=0.3)
    with pytest.raises(ValueError, match="small_strain"):
        make_scene(chain(2), friction=Friction(0.1), small_strain=True)
    with pytest.raises(ValueError, match="verlet"):
        make_rollout(make_scene(chain(2), friction=Friction(0.1)), steps=2, dt=1e-8, integrator="verlet")


def test_scene_file_friction_section(tmp_path):
    path = tmp_path / "bounce.toml"
    path.write_text('[lattice]\nkind = "chain"\nlayers = 1\n[materials]\nnames = ["ss440c"]\n'
                    '[law]\nkind = "hertz"\n[[flats]]\nkind = "base"\n[[velocities]]\nparticles = [0]\n'
                    'velocity = [0.5, 0.0, -0.866]\n[friction]\ncoefficient = 0.3\nflat_coefficient = 0.1\n'
                    '[run]\nduration = 4e-5\n')
    scene, _, _ = load_scene_file(path)
    assert scene.friction == Friction(0.3, flat_coefficient=0.1)
    path.write_text(path.read_text().replace("coefficient = 0.3\n", ""))
    with pytest.raises(ValueError, match=r"\[friction\] coefficient: missing"):
        load_scene_file(path)


LAMMPS = _load_lammps()
needs_lammps = pytest.mark.skipif(LAMMPS is None, reason="LAMMPS (the bench extra) is not installed")


@needs_lammps
def test_sphere_on_a_flat_matches_lammps():
    """Oblique bounce at 30 deg, mu 0.3 (sticks, then slides): rebound speed, angle and spin within 1 % of
    LAMMPS's fix wall/gran (measured: 2e-5, 1e-4 and 2e-4)."""
    ours = friction.gcjax_rebound("flat", 30.0)
    theirs = friction.lammps_rebound(LAMMPS, "flat", 30.0)
    for key in ("speed", "angle_deg", "spin"):
        assert ours[key][0] == pytest.approx(theirs[key][0], rel=1e-2), key


@needs_lammps
def test_sphere_on_a_sphere_matches_lammps():
    """A sphere strikes a free sphere at 30 deg, mu 0.3: both spheres' speeds, angles and spins within 1 % of
    LAMMPS's pair_style granular (measured 3e-4 for the spin, from LAMMPS's torque arm R - delta/2); with that
    arm (torque_arm="lammps") the equations are the same, and they agree to 1e-3 (measured 3e-4)."""
    theirs = friction.lammps_rebound(LAMMPS, "sphere", 30.0)
    for arm, tolerance in (("radius", 1e-2), ("lammps", 1e-3)):
        ours = friction.gcjax_rebound("sphere", 30.0, torque_arm=arm)
        for key in ("speed", "angle_deg", "spin"):
            np.testing.assert_allclose(ours[key], theirs[key], rtol=tolerance, err_msg=f"{arm}: {key}")


@needs_lammps
def test_friction_command_writes_the_comparison(tmp_path, capsys):
    main(["friction", "--angles", "40", "--hertz-only", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert "largest difference, flat" in printed and (tmp_path / "friction.png").exists()
    import json

    study = json.loads((tmp_path / "friction.json").read_text())
    assert study["largest_difference"]["flat"]["speed"] < 1e-3
    assert study["largest_difference"]["sphere, LAMMPS's torque arm"]["striker_spin"] < 1e-3


def test_an_oblique_flat_impactor_drags_the_crystal_and_keeps_the_momentum():
    """A 50 g flat at 2 m/s, 40 deg from straight down, on a free crystal (no base), mu 0.3: the lateral
    momentum of the flat and the spheres stays the flat's initial one (1e-12 of it), the crystal is dragged
    along +x, the flat slows sideways, and the ledger (with the flat's sideways kinetic energy) closes to 1e-6."""
    lat = hexagonal(3, 6, periodic=False)
    flat = impactor(lat, mass=0.05, speed=2.0, angle_deg=40.0)
    scene = make_scene(lat, "ss302", law=HERTZ, flats=[flat], friction=Friction(0.3))
    obs = simulate(scene, steps=600, dt=5e-8, observe=Observe(energy=True)).observables
    mass = np.asarray(sphere_mass(scene.materials[0].density, lat.radius))
    lateral = 0.05 * flat.lateral_velocity[0]
    crystal = float(np.sum(mass * np.asarray(obs.velocity)[:, 0]))
    assert crystal + 0.05 * float(obs.flat_lateral_velocity[0, 0]) == pytest.approx(lateral, rel=1e-12)
    assert crystal > 1e-3 * lateral and float(obs.flat_lateral_velocity[0, 0]) < flat.lateral_velocity[0]
    energy = np.asarray(obs.energy)
    total = energy[:, 0] + energy[:, 1] + energy[:, 2] - energy[:, 3]
    assert np.max(np.abs(total - total[0])) < 1e-6 * total[0]


def test_a_sideways_flat_needs_friction():
    lat = hexagonal(3, 4, periodic=False)
    with pytest.raises(ValueError, match="acts only through friction"):
        make_scene(lat, flats=[impactor(lat, mass=0.1, speed=1.0, angle_deg=30.0)])
    with pytest.raises(ValueError, match="angle_deg"):
        impactor(lat, mass=0.1, speed=1.0, angle_deg=90.0)


def test_a_friction_run_saves_its_spins(tmp_path):
    """The labelled dataset of a run with friction holds the spins and the flats' sideways velocities."""
    from gcjax import load_result, save_result

    result = simulate(friction.impact_scene("flat", 30.0), steps=200, dt=1e-7)
    data = load_result(save_result(result, tmp_path / "results.nc"))
    np.testing.assert_array_equal(data["spin"].values, np.asarray(result.observables.spin))
    assert data["spin"].attrs["units"] == "rad/s" and data["flat_lateral_velocity"].shape == (1, 2)
