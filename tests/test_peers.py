"""Independent references for the Hertz dynamics: LAMMPS (pair_style granular, hertz/material, when the
optional `bench` extra is installed) and the plain NumPy RK4 chain of the benchmark."""

import jax
import numpy as np
import pytest

from gcjax import Observe, chain, contact_parameters, hcp, make_rollout, material, sphere_mass, stability_limit
from gcjax._bench import RADIUS, _hertz_impact_scene, _lammps_hertz, _load_lammps, _numpy_hertz_chain


def _ours(scene, steps, integrator):
    dt = stability_limit(scene) / 20
    run = jax.jit(make_rollout(scene, steps=steps, dt=dt, observe=Observe(peak_force=False, peak_speed=False),
                               integrator=integrator))
    out = run(scene.particle_material())
    return dt, np.asarray(out.displacement), np.asarray(out.velocity)


@pytest.mark.parametrize("lattice", [chain(40), hcp(8, 3, 4)], ids=["chain", "hcp-periodic"])
def test_velocity_verlet_matches_lammps(lattice):
    """Same spheres, law, time step and integrator: gcjax and LAMMPS agree to 1e-8 of the largest
    velocity and displacement after 400 steps (measured 1e-10 to 1e-11)."""
    lammps = _load_lammps()
    if lammps is None:
        pytest.skip("LAMMPS not installed (pip install -e '.[bench]')")
    scene = _hertz_impact_scene(lattice)
    dt, u, v = _ours(scene, 400, "verlet")
    u_lammps, v_lammps, _ = _lammps_hertz(lammps, scene, dt, 400)
    assert np.max(np.abs(v - v_lammps)) < 1e-8 * np.max(np.abs(v))
    assert np.max(np.abs(u - u_lammps)) < 1e-8 * np.max(np.abs(u))


def test_rk4_matches_the_plain_numpy_chain():
    n, steps = 60, 400
    scene = _hertz_impact_scene(chain(n))
    dt, u, v = _ours(scene, steps, "rk4")
    mat = material("ss302")
    k = float(contact_parameters(mat, mat, RADIUS, RADIUS).hertz_coefficient)
    u_numpy, v_numpy = _numpy_hertz_chain(n, steps, dt, k, float(sphere_mass(float(mat.density), RADIUS)), 1.0)
    np.testing.assert_allclose(v[:, 2], v_numpy, rtol=0, atol=1e-10)
    np.testing.assert_allclose(u[:, 2], u_numpy, rtol=0, atol=1e-14)
