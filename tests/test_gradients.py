"""Finite gradients everywhere (issue 10): the contact-law functions at exactly delta = 0, at an empty history
(delta_max = F_max = 0), at far-precursor values (1e-300 m, denormals), at delta < 0, delta_y, delta_p and
beyond; and gradients of whole rollouts with respect to the per-particle materials for every lattice kind,
periodic and free, with and without flats and loads, both laws, smoothing 0 and 0.02, crystals at rest ahead
of the wave included, equal to central differences in a few directions.

The regression these guard against: touching gaps are exactly 0, so the Hertzian precursor ahead of a wave
decays to overlaps of 1e-200 m and below within a few steps; an operation on the side of a ``where`` that the
forward pass never selects (the unloading curve of such a history: width^1.5 underflowed to 0) had an
infinite derivative, and 0 * inf = NaN reached every material gradient.
"""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import (ContactLaw, contact_force, contact_parameters, dissipated_energy, loading_force, loading_work,
                   material, stored_energy, unloading_curve, update_history, wall_force)
from gcjax._integrate import hermite_peak

R = 3.175e-3
STEEL = material("ss440c")
P = contact_parameters(STEEL, STEEL, R, R)
DY, DP = float(P.delta_y), float(P.delta_p)
TINY = float(np.finfo(np.float64).tiny)
# overlaps (m): below contact, exactly touching, denormal / far-precursor, below yield, the switches, beyond
OVERLAPS = [-1e-6, 0.0, 5e-324, 1e-310, 1e-300, 1e-200, 1e-30, 0.5 * DY, DY, 2 * DY, DP, 2 * DP]


def _histories():
    """(delta_max, F_max) pairs: empty, precursor (F_max underflowed to 0 or denormal), elastic, plastic."""
    law = ContactLaw()
    pairs = [(0.0, 0.0), (1e-300, 0.0), (1e-200, 5e-320)]
    # a precursor's own history, (delta_max, F_load(delta_max)), at every scale down to underflow (the
    # regression: 1e-112 m, 2e-158 N and 1e-128 m, 1e-182 N came out of a 6-step hexagonal run)
    pairs += [(dm, float(loading_force(dm, P))) for dm in 10.0 ** np.arange(-300.0, -10.0, 8.0)]
    for dm in (0.5 * DY, DY, 2 * DY, DP, 2 * DP):
        pairs.append((dm, float(loading_force(dm, P, smoothing=law.smoothing))))
    return pairs


def _cases():
    return [(d, dm, fm) for d in OVERLAPS for dm, fm in _histories()]


LAWS = [ContactLaw(), ContactLaw(smoothing=0.02), ContactLaw(kind="hertz"), ContactLaw(energy_guard=False),
        ContactLaw(rate_dependent=True, smoothing=0.02)]


def _finite_tree(tree):
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


@pytest.mark.parametrize("law", LAWS, ids=["plastic", "smoothed", "hertz", "unguarded", "rate"])
def test_contact_functions_have_finite_values_and_gradients_everywhere(law):
    cases = np.array(_cases())
    speeds = np.array([0.0, 1e-300, 2.0])

    def functions(params, delta, delta_max, force_max, speed):
        curve = unloading_curve(delta_max, force_max, params, energy_guard=law.energy_guard)
        return jnp.stack([
            contact_force(delta, delta_max, force_max, params, law, approach_speed=speed),
            wall_force(0.5 * delta, delta_max, force_max, params, law, approach_speed=speed),
            *update_history(delta, delta_max, force_max, params, law, approach_speed=speed),
            loading_force(delta, params, smoothing=law.smoothing), loading_work(delta, params),
            curve[0] * 1e-12, curve[1],
            stored_energy(delta, delta_max, force_max, params, energy_guard=law.energy_guard),
            dissipated_energy(delta_max, force_max, params, energy_guard=law.energy_guard),
        ])

    for speed in speeds:
        values = jax.vmap(lambda c: functions(P, c[0], c[1], c[2], speed))(jnp.asarray(cases))
        assert _finite_tree(values)
        # reverse mode through every output at once, with respect to the parameters and all three inputs
        jac = jax.vmap(jax.jacrev(lambda p, d, dm, fm: functions(p, d, dm, fm, speed), argnums=(0, 1, 2, 3)),
                       in_axes=(None, 0, 0, 0))(P, *jnp.asarray(cases.T))
        assert _finite_tree(jac), f"non-finite derivative at speed {speed}"


def test_hermite_peak_is_finite_at_zero_tiny_and_huge_scales():
    h = 1e-7
    grid = [0.0, 5e-324, 1e-310, 1e-300, 1e-200, 1e-160, 1e-150, 1e-9, 1.0]
    rows = []
    for scale, sign0, sign1 in itertools.product(grid, (1.0, 0.0, -1.0), (1.0, 0.0, -1.0)):
        rows.append((scale, sign0 * scale / h, 0.5 * scale, sign1 * scale / h))
        rows.append((0.0, sign0 * scale / h, 0.0, sign1 * 1e-9 / h))  # one slope tiny, the other not
    rows = jnp.asarray(rows)
    peak = jax.vmap(lambda r: hermite_peak(*r, h))(rows)
    grads = jax.vmap(jax.jacrev(lambda r: jnp.stack(hermite_peak(*r, h))))(rows)
    assert _finite_tree(peak) and _finite_tree(grads)
    # away from underflow the peak is the stationary point of the cubic: y0 = 0, slopes +v and -v
    # (symmetric) peak at s = 1/2 with value h v / 4
    v = 2.0
    value, slope = hermite_peak(0.0, v, 0.0, -v, h)
    assert float(value) == pytest.approx(h * v / 4, rel=1e-14) and float(slope) == 0.0


def test_hermite_peak_scaling_does_not_change_the_root():
    rng = np.random.default_rng(3)
    h = 1e-7
    for _ in range(50):
        y0, y1 = rng.uniform(0, 1e-6, 2)
        d0, d1 = rng.uniform(0, 10), -rng.uniform(0, 10)
        ref, _ = hermite_peak(y0, d0, y1, d1, h)
        for scale in (1e-120, 1e-60, 1e60):
            scaled, _ = hermite_peak(scale * y0, scale * d0, scale * y1, scale * d1, h)
            assert float(scaled) == pytest.approx(scale * float(ref), rel=1e-12)


def test_hermite_peak_below_the_resolution_floor_is_the_larger_end():
    h = 1e-7
    floor = np.sqrt(TINY)
    # slopes so small that h * slope is below sqrt(tiny): the end values are returned exactly
    value, _ = hermite_peak(2e-170, 1e-162, 1e-170, -1e-162, h)
    assert float(value) == 2e-170
    assert 2e-170 < floor  # the case is below the floor


# ------------------------------------------------------------------------------------------ whole rollouts

STEEL_FP = float(P.force_p)


def _scene(kind, *, periodic=True, flats=False, loads=True, law=ContactLaw(), size="small"):
    small = size == "small"
    if kind == "chain":
        lattice = gcjax.chain(8 if small else 20)
    elif kind == "hexagonal":
        lattice = gcjax.hexagonal(*((6, 3) if small else (8, 6)), periodic=periodic)
    else:
        lattice = gcjax.hcp(*((4, 3, 2) if small else (6, 4, 4)), periodic=periodic)
    extra = {}
    if flats:
        extra["flats"] = [gcjax.base_flat(lattice)]
    if loads:
        extra["loads"] = [gcjax.wave_drive(lattice, 2 * STEEL_FP, duration=20e-6)]
    else:  # an impact instead: the top layer moving down at 2 m/s into the crystal at rest
        velocity = np.zeros((lattice.n_particles, 3))
        velocity[lattice.layer == 0, 2] = -2.0
        extra["velocity"] = velocity
    return gcjax.make_scene(lattice, ["ss440c", "al2017"], (lattice.layer % 3 == 2).astype(int), law=law, **extra)


def _loss_and_gradient(scene, steps, observe=gcjax.Observe()):
    run = gcjax.make_rollout(scene, steps=steps, dt=gcjax.default_time_step(scene), observe=observe)
    m0 = scene.particle_material()

    def loss(youngs, yield_stress, density):
        out = run(dataclasses.replace(m0, youngs_modulus=youngs, yield_stress=yield_stress, density=density))
        value = jnp.sum(out.velocity ** 2)
        if out.peak_force is not None:
            value = value + 1e-8 * jnp.sum(out.peak_force)
        if out.flat_force is not None:
            value = value + 1e-8 * jnp.sum(out.flat_force)
        return value

    args = tuple(jnp.asarray(x) for x in (m0.youngs_modulus, m0.yield_stress, m0.density))
    return jax.jit(loss), jax.jit(jax.grad(loss, argnums=(0, 1, 2))), args


# (kind, periodic, flats, loads, law, size, steps): each is one compile; the table of issue 10 is included
# (hexagonal(8, 6), chain(8) with a base flat, hcp(6, 4, 4)), the others cover the remaining axes
ROLLOUTS = [
    ("chain", True, True, True, ContactLaw(), "small", 20),
    ("hexagonal", True, False, True, ContactLaw(), "large", 20),
    ("hexagonal", False, True, False, ContactLaw(smoothing=0.02), "large", 30),
    ("hexagonal", True, True, True, ContactLaw(kind="hertz"), "small", 25),
    ("hcp", True, False, True, ContactLaw(), "large", 12),
    ("hcp", False, True, False, ContactLaw(rate_dependent=True), "small", 15),
]


# the free-sided impacts (smoothed 2D, rate-dependent 3D) compile for ~40 s each: in the slow run (CI runs both;
# the smoothed law's gradient is also compared with central differences in test_design.py's default run)
# so do the periodic 3D crystal and the Hertz case (~30-40 s each; the default run keeps the 1D and 2D repro)
ROLLOUTS = [pytest.param(*r, marks=pytest.mark.slow) if not r[1] or r[0] == "hcp" or r[4].kind == "hertz" else r
            for r in ROLLOUTS]


@pytest.mark.parametrize("kind,periodic,flats,loads,law,size,steps", ROLLOUTS,
                         ids=[f"{r[0]}-{'periodic' if r[1] else 'free'}-{'flat' if r[2] else 'noflat'}-"
                              f"{'load' if r[3] else 'impact'}-{r[4].kind}{r[4].smoothing:g}"
                              f"{'-rate' if r[4].rate_dependent else ''}-{r[5]}-{r[6]}"
                              for r in (p.values if hasattr(p, "values") else p for p in ROLLOUTS)])
def test_rollout_gradients_are_finite_and_match_central_differences(kind, periodic, flats, loads, law, size,
                                                                    steps):
    scene = _scene(kind, periodic=periodic, flats=flats, loads=loads, law=law, size=size)
    loss, gradient, args = _loss_and_gradient(scene, steps)
    grads = gradient(*args)
    for name, g in zip(("youngs_modulus", "yield_stress", "density"), grads):
        g = np.asarray(g)
        assert np.all(np.isfinite(g)), f"d/d{name}: {int(np.sum(~np.isfinite(g)))} of {g.size} non-finite"
    # central differences along two random relative directions of each field
    rng = np.random.default_rng(0)
    for _ in range(2):
        directions = [rng.normal(size=a.shape) * np.asarray(a) for a in args]
        h = 1e-6
        plus = float(loss(*(a + h * d for a, d in zip(args, directions))))
        minus = float(loss(*(a - h * d for a, d in zip(args, directions))))
        fd = (plus - minus) / (2 * h)
        ad = sum(float(jnp.sum(g * d)) for g, d in zip(grads, directions))
        # exact switches (history maximum, regime changes) make the loss piecewise smooth: 1e-4 relative
        assert fd == pytest.approx(ad, rel=1e-4, abs=1e-12 * float(loss(*args)))
