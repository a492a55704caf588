"""Contact law: PHYSICS.md section 7 test vectors, continuity, history, walls, smoothing, gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import ContactLaw, contact_force, contact_parameters, loading_force, material

R = 3.175e-3
NAMES = ["ss440c", "ss302", "al2017", "brass260"]

# PHYSICS.md section 7 (printed to 5 significant digits): E*/sy, delta_y, F_y, delta_p, c1, c2, F_p, K, alpha, beta
TABLE = {
    "ss440c": (57.959, 2.9851e-06, 30.108, 8.8890e-05, 2.42386, -6.7832e-08, 3095.4, 4.5839e7, 1.0281e8, 7.2886e6),
    "ss302": (183.150, 2.9894e-07, 0.95416, 3.8178e-05, 2.98913, -2.0775e-08, 565.92, 1.7889e7, 3.9222e7, 2.3983e6),
    "al2017": (103.022, 9.4479e-07, 2.0104, 5.6439e-05, 2.71759, -3.7720e-08, 483.13, 1.0843e7, 2.3945e7, 1.5727e6),
    "brass260": (90.208, 1.2323e-06, 4.3921, 6.2367e-05, 2.65181, -4.3221e-08, 864.02, 1.7722e7, 3.9242e7, 2.6221e6),
}
FIELDS = ("delta_y", "force_y", "delta_p", "c1", "c2", "force_p", "stiffness", "alpha", "beta")
# yield sweep rows (E = 100 GPa, nu = 0.3): sy MPa, delta_y, F_y, delta_p, c1, c2, F_p, K, alpha, beta
SWEEP = [
    (100.0, 3.3215e-08, 1.7670e-02, 2.2526e-05, 3.45176, -6.2518e-09, 70.777, 3.4430e6, 7.4261e6, 4.0035e5),
    (900.0, 2.6904e-06, 12.881, 8.5134e-05, 2.45136, -6.4346e-08, 1427.5, 2.2006e7, 4.9265e7, 3.4678e6),
    (2500.0, 2.0759e-05, 276.09, 2.1035e-04, 1.87316, -1.8053e-07, 7169.4, 4.6710e7, 1.1007e8, 8.9749e6),
]
PRINTED = 6e-5  # half a unit in the 5th printed digit, relative


def reference_parameters(E1, nu1, sy1, E2, nu2, sy2, r1, r2):
    """Independent float64 restatement of PHYSICS.md section 1 / 1a (seed constants)."""
    es = 1.0 / ((1 - nu1 ** 2) / E1 + (1 - nu2 ** 2) / E2)
    rs = r1 * r2 / (r1 + r2)
    sy = min(sy1, sy2)
    ratio, s = es / sy, rs / 0.0015875
    dy = 0.25 * rs / es ** 2 * (1.6 * sy * math.pi) ** 2
    fy = (rs / es) ** 2 * (1.6 * sy * math.pi) ** 3 / 6
    dp = (0.0043 / ratio + 1.47e-5) * s
    c1 = -6.76 * ratio ** -0.137 + 6.30
    c2 = (-3.99e-6 / ratio + 1.01e-9) * s ** 2
    fp = math.pi * c1 * sy * (2 * rs * dp + c2)
    beta = (fp / dp - fy / dy) / math.log(dp / dy)
    alpha = fy / dy - beta * math.log(dy)
    return dict(delta_y=dy, force_y=fy, delta_p=dp, c1=c1, c2=c2, force_p=fp, stiffness=2 * math.pi * c1 * sy * rs,
                alpha=alpha, beta=beta, effective_modulus=es)


@pytest.mark.parametrize("name", NAMES)
def test_table1_vectors(name):
    mat = material(name)
    p = contact_parameters(mat, mat, R, R)
    E, sy = float(mat.youngs_modulus), float(mat.yield_stress)
    ref = reference_parameters(E, 0.3, sy, E, 0.3, sy, R, R)
    row = TABLE[name]
    assert float(p.effective_modulus / p.yield_stress) == pytest.approx(row[0], rel=PRINTED)
    for field, printed in zip(FIELDS, row[1:]):
        assert float(getattr(p, field)) == pytest.approx(printed, rel=PRINTED), field
        assert float(getattr(p, field)) == pytest.approx(ref[field], rel=1e-6), field


def test_dissimilar_and_sweep_vectors():
    p = contact_parameters(material("ss440c"), material("al2017"), R, R)
    printed = dict(delta_y=4.4656e-7, force_y=0.95024, delta_p=4.3395e-5, c1=2.89685, c2=-2.5617e-8,
                   force_p=408.31, stiffness=1.1558e7, alpha=2.5391e7, beta=1.5910e6)
    assert float(p.effective_modulus) == pytest.approx(59.940e9, rel=PRINTED)
    assert float(p.yield_stress) == 400e6
    for field, value in printed.items():
        assert float(getattr(p, field)) == pytest.approx(value, rel=PRINTED), field
    for sy, *row in SWEEP:
        mat = gcjax.custom_material(youngs_modulus=100e9, density=5000.0, yield_stress=sy * 1e6)
        q = contact_parameters(mat, mat, R, R)
        for field, value in zip(FIELDS, row):
            assert float(getattr(q, field)) == pytest.approx(value, rel=PRINTED), (sy, field)


def test_radius_scaling_and_vectorised():
    mats = gcjax.Material(youngs_modulus=jnp.array([200e9, 75e9]), poisson_ratio=0.3,
                          density=jnp.array([7650.0, 2700.0]), yield_stress=jnp.array([1896e6, 400e6]))
    p = contact_parameters(mats, mats, jnp.array([R, 2 * R]), jnp.array([R, 2 * R]))
    assert p.delta_p.shape == (2,)
    single = contact_parameters(material("al2017"), material("al2017"), 2 * R, 2 * R)
    assert float(p.delta_p[1]) == pytest.approx(float(single.delta_p))
    base = contact_parameters(material("al2017"), material("al2017"), R, R)
    assert float(single.delta_p / base.delta_p) == pytest.approx(2.0, rel=1e-12)  # delta_p ~ r*
    assert float(single.c2 / base.c2) == pytest.approx(4.0, rel=1e-12)  # c2 ~ r*^2
    ref = reference_parameters(200e9, 0.3, 1896e6, 75e9, 0.3, 400e6, R, 2 * R)
    q = contact_parameters(material("ss440c"), material("al2017"), R, 2 * R)
    for field in FIELDS:
        assert float(getattr(q, field)) == pytest.approx(ref[field], rel=1e-10)


@pytest.mark.parametrize("name", NAMES)
def test_loading_continuous_and_monotone(name):
    p = contact_parameters(material(name), material(name), R, R)
    for at in (float(p.delta_y), float(p.delta_p)):
        below, above = loading_force(jnp.array([at * (1 - 1e-12), at * (1 + 1e-12)]), p)
        assert abs(float(above - below)) <= 1e-9 * float(above)
    delta = jnp.geomspace(1e-9, 10 * float(p.delta_p), 20001)
    force = np.asarray(loading_force(delta, p))
    assert np.all(np.diff(force) > 0)
    assert float(loading_force(jnp.array(-1e-6), p)) == 0.0


@pytest.mark.parametrize("name", NAMES)
def test_loading_work_closed_form(name):
    p = contact_parameters(material(name), material(name), R, R)
    for top in (0.5 * float(p.delta_y), 3 * float(p.delta_y), 3 * float(p.delta_p)):
        x = np.linspace(0, top, 200001)
        f = np.asarray(loading_force(jnp.asarray(x), p))
        numeric = np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(x))
        assert float(gcjax.loading_work(jnp.array(top), p)) == pytest.approx(numeric, rel=1e-7)


def _load_then(name, factor):
    p = contact_parameters(material(name), material(name), R, R)
    dmax = jnp.array(factor * float(p.delta_p))
    return p, dmax, loading_force(dmax, p)


@pytest.mark.parametrize("name", NAMES)
def test_unloading_reloading_and_history(name):
    law = ContactLaw()
    p, dmax, fmax = _load_then(name, 2.0)
    k_un, delta_r = gcjax.unloading_curve(dmax, fmax, p)
    # continuous at delta_max, on the Hertz-shaped curve below it, zero below delta_r
    assert float(contact_force(dmax * (1 - 1e-12), dmax, fmax, p)) == pytest.approx(float(fmax), rel=1e-9)
    mid = 0.5 * (delta_r + dmax)
    assert float(contact_force(mid, dmax, fmax, p)) == pytest.approx(float(k_un * (mid - delta_r) ** 1.5), rel=1e-12)
    assert float(contact_force(delta_r * 0.999, dmax, fmax, p)) == 0.0
    # reload: along the unloading curve up to (delta_max, F_max), then along the loading curve
    beyond = dmax * 1.1
    assert float(contact_force(beyond, dmax, fmax, p)) == pytest.approx(float(loading_force(beyond, p)), rel=1e-12)
    # history survives separation (negative overlap) and the new contact reloads on the old curve
    hist = gcjax.update_history(jnp.array(-1e-5), dmax, fmax, p, law)
    assert float(hist[0]) == float(dmax) and float(hist[1]) == float(fmax)
    grown = gcjax.update_history(beyond, dmax, fmax, p, law)
    assert float(grown[0]) == float(beyond)
    assert float(grown[1]) == pytest.approx(float(loading_force(beyond, p)), rel=1e-14)
    assert float(contact_force(mid, *hist, p)) == pytest.approx(float(k_un * (mid - delta_r) ** 1.5), rel=1e-12)


def test_raw_unloading_matches_section3_and_guard_limits_energy():
    p, dmax, fmax = _load_then("ss302", 2.0)
    k_raw, dr_raw = gcjax.unloading_curve(dmax, fmax, p, energy_guard=False)
    e_star, py = float(p.effective_modulus), 1.6 * float(p.yield_stress)
    a_p = math.sqrt((2 * float(fmax) + float(p.force_y)) / (2 * math.pi * py))
    r_p = 4 * e_star * a_p ** 3 / (3 * float(fmax))
    assert float(k_raw) == pytest.approx(4 / 3 * e_star * math.sqrt(r_p), rel=1e-10)
    assert float(dr_raw) == pytest.approx(float(dmax) - a_p ** 2 / r_p, rel=1e-10)
    # just above yield the raw curve returns more energy than loading took; the guard caps it
    for factor in np.linspace(1.05, 3.0, 40):
        d = jnp.array(factor * float(p.delta_y))
        f = loading_force(d, p)
        w = float(gcjax.loading_work(d, p))
        raw = float(gcjax.stored_energy(d, d, f, p, energy_guard=False))
        guarded = float(gcjax.stored_energy(d, d, f, p))
        assert guarded <= w * (1 + 1e-12)
        assert guarded == pytest.approx(min(raw, w), rel=1e-9)
    d = jnp.array(1.3 * float(p.delta_y))
    f = loading_force(d, p)
    assert float(gcjax.stored_energy(d, d, f, p, energy_guard=False)) > float(gcjax.loading_work(d, p))


def test_dissipation_is_loading_work_less_stored_energy():
    """The plastic work that the energy observer carries with the unloading curves (one logarithm shared
    with the energy guard) is W_load(delta_max) - stored_energy(delta_max) of the loading and unloading
    curves, to 1e-13 of W_load (guard on and off); 0 below first yield."""
    for name in NAMES:
        p = contact_parameters(material(name), material(name), R, R)
        dmax = jnp.asarray(np.geomspace(0.002, 4.0, 40) * float(p.delta_p))
        fmax = loading_force(dmax, p)
        for guard in (True, False):
            work = np.asarray(gcjax.loading_work(dmax, p))
            stored = np.asarray(gcjax.stored_energy(dmax, dmax, fmax, p, energy_guard=guard))
            expected = np.where(np.asarray(dmax) > float(p.delta_y), work - stored, 0.0)
            got = np.asarray(jax.jit(lambda d, f: gcjax.dissipated_energy(d, f, p, energy_guard=guard))(dmax, fmax))
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-13 * work.max())
            if guard:  # the guard keeps the stored energy within the loading work
                assert np.all(got >= -1e-13 * work.max())


def test_elastic_history_unloads_on_hertz():
    p, _, _ = _load_then("ss440c", 1.0)
    dmax = 0.8 * p.delta_y
    fmax = loading_force(dmax, p)
    x = jnp.linspace(0, float(dmax), 11)
    np.testing.assert_allclose(contact_force(x, dmax, fmax, p), gcjax.hertz_force(x, p), rtol=1e-13)


@pytest.mark.parametrize("name", NAMES)
def test_wall_law_is_sphere_on_flat_hertz(name):
    mat = material(name)
    p = gcjax.wall_parameters(mat, R)
    delta_w = jnp.linspace(0, 0.45 * float(p.delta_y), 50)  # elastic: 2 delta_w < delta_y
    flat_hertz = 4 / 3 * float(mat.youngs_modulus) / (1 - 0.3 ** 2) * math.sqrt(R) * delta_w ** 1.5
    np.testing.assert_allclose(gcjax.wall_force(delta_w, 0.0, 0.0, p), flat_hertz, rtol=1e-12)
    plastic = jnp.array(2 * float(p.delta_p))
    assert float(gcjax.wall_force(plastic, 0.0, 0.0, p)) == pytest.approx(float(loading_force(2 * plastic, p)))


def test_hertz_law_has_no_history():
    p, dmax, fmax = _load_then("ss302", 2.0)
    law = ContactLaw(kind="hertz")
    x = jnp.linspace(-1e-6, float(dmax), 7)
    np.testing.assert_array_equal(contact_force(x, dmax, fmax, p, law), gcjax.hertz_force(x, p))


def test_rate_factors_match_physics_section2():
    # v_rel = 1 m/s and 10 m/s, d = 6.35 mm (PHYSICS.md section 2)
    expected = {"ss440c": (1.419, 1.499), "ss302": (1.299, 1.357), "al2017": (1.036, 1.043)}
    for name, (f1, f10) in expected.items():
        p = contact_parameters(material(name), material(name), R, R)
        assert float(gcjax.rate_factor(p, 1.0)) == pytest.approx(f1, abs=6e-4)
        assert float(gcjax.rate_factor(p, 10.0)) == pytest.approx(f10, abs=6e-4)
        assert float(gcjax.rate_factor(p, -3.0)) == 1.0 and float(gcjax.rate_factor(p, 1e-7)) == 1.0
    p, dmax, fmax = _load_then("ss440c", 2.0)
    fast = contact_force(dmax * 1.2, dmax, fmax, p, ContactLaw(rate_dependent=True), approach_speed=10.0)
    assert float(fast) > float(loading_force(dmax * 1.2, p))
    slow = contact_force(dmax * 1.2, dmax, fmax, p, ContactLaw(rate_dependent=True), approach_speed=0.0)
    assert float(slow) == pytest.approx(float(loading_force(dmax * 1.2, p)), rel=1e-14)


@pytest.mark.parametrize("name", NAMES)
def test_smoothing_zero_is_exact_and_converges(name):
    p, dmax, fmax = _load_then(name, 2.0)
    delta = jnp.concatenate([jnp.geomspace(1e-3, 3.0, 4001) * p.delta_p, jnp.linspace(0.5, 1.5, 2001) * dmax])
    exact = contact_force(delta, dmax, fmax, p)
    np.testing.assert_array_equal(contact_force(delta, dmax, fmax, p, ContactLaw(smoothing=0.0)), exact)
    errors = []
    for width in (1e-1, 1e-2, 1e-3, 1e-4):
        # sample the blend bands around every switch (delta_y, delta_p, delta_max), where the error lives
        band = jnp.linspace(-0.6, 0.6, 241) * width
        x = jnp.concatenate([s * (1 + band) for s in (p.delta_y, p.delta_p)])
        loading = jnp.abs(loading_force(x, p, smoothing=width) / loading_force(x, p) - 1)
        x = dmax * (1 + band)
        history = jnp.abs(contact_force(x, dmax, fmax, p, ContactLaw(smoothing=width))
                          / contact_force(x, dmax, fmax, p) - 1)
        errors.append(float(jnp.maximum(jnp.max(loading), jnp.max(history))))
    assert errors[-1] < 1e-4
    for coarse, fine in zip(errors, errors[1:]):  # first order in the width: each decade gains ~10x
        assert 0.05 * coarse < fine < 0.2 * coarse


@pytest.mark.parametrize("smoothing", [0.0, 0.05])
def test_gradients_finite_at_switches(smoothing):
    law = ContactLaw(smoothing=smoothing)
    mat = material("ss302")
    p0, dmax, fmax = _load_then("ss302", 2.0)
    points = [0.0, float(p0.delta_y), float(p0.delta_p), float(dmax), -1e-6,
              float(gcjax.unloading_curve(dmax, fmax, p0)[1])]

    def force(delta, yield_stress, youngs, dmax_, fmax_):
        m = gcjax.Material(youngs_modulus=youngs, poisson_ratio=0.3, density=7860.0, yield_stress=yield_stress)
        return contact_force(delta, dmax_, fmax_, contact_parameters(m, m, R, R), law)

    grad = jax.grad(force, argnums=(0, 1, 2, 3, 4))
    for d in points:
        for history in ((0.0, 0.0), (dmax, fmax)):
            g = grad(jnp.array(d), mat.yield_stress, mat.youngs_modulus, *(jnp.asarray(h) for h in history))
            assert all(np.isfinite(float(x)) for x in g), (d, history, g)


@pytest.mark.parametrize("smoothing", [0.0, 0.02])
def test_forward_mode_finite_on_far_precursors(smoothing):
    """jax.jvp and jax.grad of the law agree and are finite from far precursors (1e-302 m, where the transition
    branch's unguarded tangent (beta / delta) delta overflowed) through every branch, virgin and unloading."""
    law = ContactLaw(smoothing=smoothing)
    p0, dmax, fmax = _load_then("ss440c", 2.0)  # beta / delta overflows below ~2e-300 m for SS440c
    dy, dp = float(p0.delta_y), float(p0.delta_p)
    deltas = jnp.array([1e-306, 2e-302, 1e-200, 1e-12, 0.5 * dy, dy, 3.0 * dy, dp, 2.0 * dp])
    zero = jnp.zeros_like(deltas)
    for history in ((zero, zero), (zero + 1e-303, zero), (zero + dmax, zero + fmax)):  # virgin, a far precursor's, plastic
        force = lambda d, history=history: contact_force(d, *history, p0, law)  # noqa: E731
        _, tangent = jax.jvp(force, (deltas,), (jnp.ones_like(deltas),))
        slope = jax.vmap(jax.grad(lambda d, h0, h1: contact_force(d, h0, h1, p0, law)))(deltas, *history)
        assert np.all(np.isfinite(np.asarray(tangent))), (smoothing, tangent)
        np.testing.assert_allclose(tangent, slope, rtol=1e-12, atol=0)


def test_parameters_differentiable_in_material():
    def stiffness(yield_stress):
        m = gcjax.Material(youngs_modulus=200e9, poisson_ratio=0.3, density=7860.0, yield_stress=yield_stress)
        return contact_parameters(m, m, R, R).force_p

    sy, h = 600e6, 1e3
    fd = (stiffness(sy + h) - stiffness(sy - h)) / (2 * h)
    assert float(jax.grad(stiffness)(sy)) == pytest.approx(float(fd), rel=1e-7)


def test_one_root_exact_law_equals_the_composed_curves():
    """contact_force's exact (unsmoothed) path evaluates one square root per contact; it must equal the
    law as composed from its parts, where(delta < delta_max, unloading curve, loading curve), everywhere
    (to 1e-15: the plastic branch runs inside a lax.cond, compiled)."""
    from gcjax import unloading_curve

    for law in (ContactLaw(), ContactLaw(energy_guard=False), ContactLaw(rate_dependent=True)):
        for name in NAMES:
            m = material(name)
            p = contact_parameters(m, m, R, R)
            dy, dp = float(p.delta_y), float(p.delta_p)
            delta = jnp.concatenate([jnp.array([-1e-6, 0.0, 1e-300, dy, dp]), jnp.geomspace(1e-3 * dy, 5 * dp, 400)])
            for dm in (0.0, 0.5 * dy, dy, 3 * dy, dp, 2 * dp):
                fm = float(loading_force(dm, p))
                speed = jnp.full(delta.shape, 3.0)
                curve = unloading_curve(dm, fm, p, energy_guard=law.energy_guard)
                load_params = gcjax._contact._dynamic(p, speed, law.constants) if law.rate_dependent else p
                reference = jnp.where(delta < dm, curve[0] * gcjax._contact._pow15(delta - curve[1]),
                                      loading_force(delta, load_params))
                reference = jnp.where(delta > 0, reference, 0.0)
                got = contact_force(delta, dm, fm, p, law, approach_speed=speed)
                # to round-off: a lax.cond runs its branch compiled (fused), the reference op by op
                np.testing.assert_allclose(np.asarray(got), np.asarray(reference), rtol=1e-15, atol=0)


def test_virgin_contacts_hold_exactly_no_energy():
    """Compiled, a contact never loaded (or loaded elastically) has exactly zero plastic work and loading
    work at rest: round-off of -1e-18 J once made a crystal at rest trip the kinetic-energy bound."""
    from gcjax import dissipated_energy, loading_work

    for a in NAMES:
        for b in NAMES:
            p = contact_parameters(material(a), material(b), R, R)
            history = jnp.array([0.0, 1e-300, 0.5 * float(p.delta_y), float(p.delta_y)])
            force = loading_force(history, p)
            assert np.all(np.asarray(jax.jit(lambda d, f: dissipated_energy(d, f, p))(history, force)) == 0.0)
            assert float(jax.jit(lambda d: loading_work(d, p))(jnp.zeros(()))) == 0.0


@pytest.mark.parametrize("name", NAMES)
def test_elastic_shortcuts_equal_the_full_law(name):
    """contact_force and update_history skip the logarithm of the transition branch with one lax.cond when
    no contact loads beyond first yield: compiled, arrays that are all elastic (virgin below delta_y, or
    unloading) and the same arrays with one contact pushed into the transition or linear branch (the full
    branch) equal the law composed from its parts to round-off (1e-15; the cond's branches are fused
    differently from the composed reference)."""
    from gcjax import unloading_curve, update_history

    m = material(name)
    p = contact_parameters(m, m, R, R)
    dy, dp = float(p.delta_y), float(p.delta_p)
    rng = np.random.default_rng(3)
    dm = jnp.asarray(np.where(rng.random(300) < 0.5, rng.uniform(0, 0.99, 300) * dy, rng.uniform(1, 3, 300) * dp))
    fm = loading_force(dm, p)
    curve = unloading_curve(dm, fm, p)
    elastic = jnp.asarray(rng.uniform(-0.2, 0.99, 300)) * jnp.where(dm < dy, dy, dm)  # below delta_y or dm
    force = jax.jit(lambda d: contact_force(d, dm, fm, p))
    grow = jax.jit(lambda d: update_history(d, dm, fm, p))
    for beyond in (None, 0.5 * (dy + dp), 2 * dp):
        delta = elastic if beyond is None else elastic.at[7].set(max(beyond, float(dm[7]) * 1.01))
        composed = jnp.where(delta < dm, curve[0] * gcjax._contact._pow15(delta - curve[1]), loading_force(delta, p))
        exact = dict(rtol=1e-15, atol=0)
        np.testing.assert_allclose(np.asarray(force(delta)), np.asarray(jnp.where(delta > 0, composed, 0.0)), **exact)
        grew = delta > dm
        history = grow(delta)
        np.testing.assert_array_equal(np.asarray(history[0]), np.asarray(jnp.where(grew, delta, dm)))
        np.testing.assert_allclose(np.asarray(history[1]), np.asarray(jnp.where(grew, loading_force(delta, p), fm)),
                                   **exact)
