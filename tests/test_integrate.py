"""The step interpolant: the Hermite peak used for the plastic history and the peak-force observer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import ContactLaw, chain, collide, make_scene, simulate
from gcjax._integrate import _hermite_peak, hermite, hermite_peak, hermite_value


def test_hermite_peak_is_the_maximum_of_the_cubic():
    rng = np.random.default_rng(0)
    y0, y1 = rng.normal(size=500), rng.normal(size=500)
    d0, d1 = rng.normal(size=500) * 3, rng.normal(size=500) * 3
    h = 0.7
    peak, slope = hermite_peak(y0, d0, y1, d1, h)
    s = np.linspace(0.0, 1.0, 20001)[:, None]
    dense = np.max(np.asarray(hermite_value(hermite(y0, d0, y1, d1, h), s)), axis=0)
    turning = (d0 > 0) & (d1 <= 0)  # rising then falling: one interior maximum
    np.testing.assert_allclose(peak[turning], dense[turning], rtol=0, atol=1e-8)
    np.testing.assert_array_equal(slope[turning], 0.0)
    # elsewhere the larger end (rising or falling over the step)
    monotone = (d0 > 0) & (d1 > 0) | (d0 <= 0) & (d1 <= 0)
    np.testing.assert_array_equal(peak[monotone & ~turning], np.maximum(y0, y1)[monotone & ~turning])


def test_hermite_peak_derivative_is_the_chain_rule_through_the_root():
    """The peak's custom derivative (the cubic's at fixed s: the envelope theorem) equals JAX's derivative of the
    formula itself (through the root and the clip) for 2000 random steps, interior maxima and ends, in each of
    y0, d0, y1, d1 and h: to 1e-11 of the largest entry (measured 5e-14; the two differ by dy/ds ds, dy/ds = 0 at
    the root up to round-off); the slope's derivative equal too."""
    rng = np.random.default_rng(5)
    rows = jnp.asarray(np.column_stack([rng.normal(size=2000), 3 * rng.normal(size=2000), rng.normal(size=2000),
                                        3 * rng.normal(size=2000), rng.uniform(0.1, 1.0, 2000)]))
    turning = np.asarray((rows[:, 1] > 0) & (rows[:, 3] <= 0))
    assert 300 < turning.sum() < 1700  # both kinds of step

    for output in (0, 1):
        custom, chain_rule = (jax.vmap(jax.grad(lambda r, f=f: f(*r)[output]))(rows)
                              for f in (hermite_peak, _hermite_peak))
        np.testing.assert_allclose(custom, chain_rule, rtol=0, atol=1e-11 * float(jnp.max(jnp.abs(chain_rule))))
    jvp = jax.jvp(hermite_peak, tuple(rows.T), tuple(jnp.ones_like(rows.T)))[1][0]
    assert np.all(np.isfinite(np.asarray(jvp))) and float(jnp.max(jnp.abs(jvp))) > 0


def test_hermite_peak_is_fourth_order_and_differentiable():
    def error(h):  # peak of sin(t) = 1 inside a step [pi/2 - 0.3 h, pi/2 + 0.7 h]
        t0 = jnp.pi / 2 - 0.3 * h
        peak, _ = hermite_peak(jnp.sin(t0), jnp.cos(t0), jnp.sin(t0 + h), jnp.cos(t0 + h), h)
        return abs(float(peak) - 1.0)

    orders = [np.log2(error(h) / error(h / 2)) for h in (0.4, 0.2, 0.1)]
    assert min(orders) > 3.8, orders  # measured 4.0
    # finite gradients at the degenerate data of a bond at rest (all zeros)
    grad = jax.grad(lambda x: hermite_peak(x[0], x[1], x[2], x[3], 1e-7)[0])(jnp.zeros(4))
    assert np.all(np.isfinite(grad))


@pytest.mark.parametrize("law", [ContactLaw(kind="hertz"), ContactLaw()], ids=["hertz", "plastic"])
def test_rollout_peak_force_and_history_take_the_in_step_peak(law):
    """Two spheres in a rollout at the default dt against `collide` (dt = t_c / 4000, peak on the
    Hermite cubic): peak force and the plastic delta_max within 2e-5 (measured 8e-6 and 4e-6)."""
    velocity = np.zeros((2, 3))
    velocity[0, 2] = -1.0
    scene = make_scene(chain(2), "ss302", law=law, velocity=velocity)
    reference = collide("ss302", velocity=1.0, law=law)
    result = simulate(scene, duration=3 * float(reference.contact_time))
    obs = result.observables
    assert float(obs.peak_force[0]) == pytest.approx(float(reference.peak_force), rel=2e-5)
    if law.has_history:
        assert float(obs.history[0][0]) == pytest.approx(float(reference.max_overlap), rel=2e-5)
    assert result.dt == pytest.approx(gcjax.default_time_step(scene))
