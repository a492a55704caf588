"""Two-sphere and sphere-flat collisions against closed forms and energy oracles."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

import gcjax
from gcjax import ContactLaw, collide, contact_parameters, material

R = 3.175e-3
NAMES = ["ss440c", "ss302", "al2017", "brass260"]
HERTZ = ContactLaw(kind="hertz")


@pytest.mark.parametrize("velocity,delta_max,force_max,contact_time", [
    (0.1, 1.0494e-6, 6.276, 30.887e-6), (1.0, 6.6214e-6, 99.47, 19.488e-6), (3.0, 1.5946e-5, 371.7, 15.644e-6)])
def test_hertz_collision_closed_form(velocity, delta_max, force_max, contact_time):
    """PHYSICS.md section 5 (SS302): delta_max = (5 m* v^2 / (4 k_H))^(2/5), t_c = 2.943275 delta_max / v."""
    result = collide("ss302", velocity=velocity, law=HERTZ)
    p = contact_parameters(material("ss302"), material("ss302"), R, R)
    m_star = gcjax.sphere_mass(7860.0, R) / 2
    exact_delta = (5 * m_star * velocity ** 2 / (4 * float(p.hertz_coefficient))) ** 0.4
    exact_force = float(p.hertz_coefficient) * exact_delta ** 1.5
    assert float(result.max_overlap) == pytest.approx(exact_delta, rel=1e-6)
    assert float(result.peak_force) == pytest.approx(exact_force, rel=1e-6)
    assert float(result.contact_time) == pytest.approx(2.943275 * exact_delta / velocity, rel=1e-6)
    assert float(result.restitution) == pytest.approx(1.0, abs=1e-9)
    # and the printed rounded values of PHYSICS.md
    assert float(result.max_overlap) == pytest.approx(delta_max, rel=1e-4)
    assert float(result.peak_force) == pytest.approx(force_max, rel=1e-3)
    assert float(result.contact_time) == pytest.approx(contact_time, rel=1e-4)


def test_hertz_wall_collision_closed_form():
    """Sphere on a flat: k = (4/3) E/(1 - nu^2) sqrt(R), m* = m."""
    velocity = 0.5
    result = collide("ss440c", velocity=velocity, law=HERTZ, wall=True)
    k = 4 / 3 * 200e9 / (1 - 0.09) * math.sqrt(R)
    m = gcjax.sphere_mass(7650.0, R)
    exact_delta = (5 * m * velocity ** 2 / (4 * k)) ** 0.4
    assert float(result.max_overlap) == pytest.approx(exact_delta, rel=1e-6)
    assert float(result.peak_force) == pytest.approx(k * exact_delta ** 1.5, rel=1e-6)
    assert float(result.contact_time) == pytest.approx(2.943275 * exact_delta / velocity, rel=1e-6)


SPEEDS = [0.01, 0.03, 0.1, 0.3, 0.6, 1.0, 3.0, 10.0, 50.0]


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("wall", [False, True])
def test_restitution_at_most_one_with_guard(name, wall):
    restitutions = [float(collide(name, velocity=v, wall=wall).restitution) for v in SPEEDS]
    assert max(restitutions) <= 1 + 1e-9
    assert restitutions[-1] < 0.7  # 50 m/s is deep in the plastic regime


def test_raw_unloading_creates_energy_near_yield():
    """PHYSICS.md section 3 defect 3: SS302 pairs at 0.021-0.055 m/s give e > 1 with the raw curve."""
    raw = collide("ss302", velocity=0.035, law=ContactLaw(energy_guard=False))
    guarded = collide("ss302", velocity=0.035)
    assert float(raw.restitution) > 1.005
    assert float(guarded.restitution) <= 1 + 1e-9


def energy_restitution(name, velocity, *, wall=False):
    """e = sqrt(W_el / W_load) at the delta_max where W_load = (1/2) m* v^2 (closed-form works)."""
    mat = material(name)
    p = contact_parameters(mat, mat, R, R)
    m = gcjax.sphere_mass(float(mat.density), R)
    # pair: (1/2)(m/2) v^2 = W(delta); wall: (1/2) m v^2 = W_pair(2 delta_w)/2
    kinetic = 0.5 * (m / 2 if not wall else m) * velocity ** 2 * (1 if not wall else 2)
    delta = brentq(lambda d: float(gcjax.loading_work(jnp.array(d), p)) - kinetic, 1e-12, 1e-2, xtol=1e-22,
                   rtol=1e-15)
    d = jnp.array(delta)
    return math.sqrt(float(gcjax.stored_energy(d, d, gcjax.loading_force(d, p), p)) / kinetic)


@pytest.mark.parametrize("name,velocity", [("ss440c", 2.0), ("ss302", 0.5), ("al2017", 5.0),
                                           ("brass260", 20.0), ("ss302", 0.035)])
@pytest.mark.parametrize("wall", [False, True])
def test_restitution_matches_energy_oracle(name, velocity, wall):
    simulated = float(collide(name, velocity=velocity, wall=wall).restitution)
    assert simulated == pytest.approx(energy_restitution(name, velocity, wall=wall), rel=1e-6)


def test_restitution_converges_to_oracle_with_dt():
    oracle = energy_restitution("ss302", 1.0)
    base = float(collide("ss302", velocity=1.0).dt)
    errors = [abs(float(collide("ss302", velocity=1.0, dt=base * f).restitution) / oracle - 1) for f in (64, 16, 1)]
    # measured 5.8e-6, 1.1e-6, 3.5e-8: the history switch (delta_max sampled at step ends) limits the order
    assert errors[2] < 1e-7 and errors[2] < errors[1] < errors[0]


def test_peak_force_gradient_wrt_yield_stress():
    def peak(yield_stress):
        m = gcjax.Material(youngs_modulus=200e9, poisson_ratio=0.3, density=7860.0, yield_stress=yield_stress)
        p = contact_parameters(m, m, R, R)
        mass = gcjax.sphere_mass(7860.0, R)
        _, result = gcjax.collision_observables(p, mass / 2, 2.0, 2e-9, ContactLaw())
        return result.peak_force

    sy, h = 600e6, 6e5
    derivative = float(jax.jacfwd(peak)(sy))
    fd = (float(peak(sy + h)) - float(peak(sy - h))) / (2 * h)
    assert np.isfinite(derivative) and derivative > 0
    assert derivative == pytest.approx(fd, rel=1e-5)


def test_collide_rejects_bad_input():
    with pytest.raises(ValueError, match="velocity"):
        collide("ss302", velocity=-1.0)
    with pytest.raises(ValueError, match="unknown material"):
        collide("unobtainium", velocity=1.0)
    with pytest.raises(ValueError, match="radius1"):
        collide("ss302", velocity=1.0, radius1=0.0)
