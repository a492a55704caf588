"""The Burgoyne-Daraio elastic-plastic contact law between two spheres, with plastic history.

Everything here is a pure, jit-able function of the overlap ``delta`` (m, the total approach of the
two centres), the per-contact history ``(delta_max, force_max)`` and a :class:`ContactParameters`
record, so it vectorises over any number of contacts. The equations are those of ``PHYSICS.md``:

* loading (seed Eq. (3) with the factor pi, PHYSICS.md section 1)::

      F = (4/3) E* sqrt(r*) delta^(3/2)          delta <= delta_y   (Hertz)
        = delta (alpha + beta ln delta)          delta_y < delta <= delta_p
        = pi c1 sigma_y (2 r* delta + c2)        delta > delta_p

* unloading and reloading below ``delta_max`` (PHYSICS.md section 3, Thornton-type Hertz curve)::

      a_p^2 = (2 F_max + F_y) / (2 pi p_y),  R_p = 4 E* a_p^3 / (3 F_max),  p_y = 1.6 sigma_y
      delta_r = delta_max - a_p^2 / R_p,     F_un = (4/3) E* sqrt(R_p) (delta - delta_r)^(3/2)

  with F = 0 for delta <= max(delta_r, 0) and, by default, the energy guard of section 0 item 4:
  delta_r >= delta_max - 2.5 W_load(delta_max) / F_max, R_p refitted so F_un(delta_max) = F_max;
* rigid flat: F_wall(delta_w) = F_pair(2 delta_w) with the sphere's own material (section 1b);
* optional strain-rate dependence: sigma_y -> sigma_y max(1, 1 + C ln(eps_dot / 1e-3 s^-1)),
  eps_dot = max(0, v_rel) / (r1 + r2) (section 2), applied to the loading curve.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._friction import effective_shear_modulus
from ._materials import Material

__all__ = [
    "ContactLaw", "ContactParameters", "contact_parameters", "check_law_validity", "loading_force",
    "loading_work", "hertz_force", "unloading_curve", "contact_force", "update_history",
    "stored_energy", "dissipated_energy", "effective_modulus", "rate_factor", "wall_parameters", "wall_force",
    "REFERENCE_RADIUS",
]

REFERENCE_RADIUS = 0.0015875  # r_ref of the FEM fits, m (= r* of two 6.35 mm spheres; the seed rounds to 0.00159)
YIELD_PRESSURE_FACTOR = 1.6  # p_y = 1.6 sigma_y, von Mises first yield under Hertz pressure (nu ~ 0.3)
REFERENCE_STRAIN_RATE = 1e-3  # 1/s, PHYSICS.md section 2
SWITCH_FLOOR = 1e-3  # the smoothed unloading/loading switch sits at max(delta_max, 1e-3 delta_y)

# (delta_p: a, b; c1: a, b, c; c2: a, b) of the FEM fits:
#   delta_p = [a (E*/sy)^-1 + b] (r*/r_ref),  c1 = a (E*/sy)^b + c,  c2 = [a (E*/sy)^-1 + b] (r*/r_ref)^2
_CONSTANTS = {
    "seed": ((0.0043, 1.47e-5), (-6.76, -0.137, 6.30), (-3.99e-6, 1.01e-9)),
    "2013": ((0.0067, -3.082e-6), (-5.972, -0.1637, 5.487), (-4.104e-6, 3.999e-9)),
}


@dataclasses.dataclass(frozen=True)
class ContactLaw:
    """Static choice of contact law (hashable, so it selects what is compiled).

    Attributes:
      kind: ``"plastic"`` (Burgoyne-Daraio with history) or ``"hertz"`` (elastic, no history).
      energy_guard: apply the energy-consistent unloading of PHYSICS.md section 0 item 4 (default);
        ``False`` gives the raw section-3 curve (which returns e > 1 just above yield).
      rate_dependent: strain-rate dependent yield stress (PHYSICS.md section 2), off by default.
      smoothing: relative width w of the smooth regime switches at delta_y, delta_p and delta_max
        (each switch is a C1 cubic blend over [s - w s/2, s + w s/2]); 0 is the exact piecewise law.
      constants: ``"seed"`` FEM-fit constants (default) or the authors' ``"2013"`` set.
    """

    kind: str = "plastic"
    energy_guard: bool = True
    rate_dependent: bool = False
    smoothing: float = 0.0
    constants: str = "seed"

    def __post_init__(self):
        if self.kind not in ("plastic", "hertz"):
            raise ValueError(f"law: got kind={self.kind!r}; use 'plastic' or 'hertz'")
        if not (math.isfinite(self.smoothing) and 0.0 <= self.smoothing < 1.0):
            raise ValueError(f"smoothing: got {self.smoothing!r}; it must lie in [0, 1) (0 = exact law)")
        if self.constants not in _CONSTANTS:
            raise ValueError(f"constants: got {self.constants!r}; use one of {', '.join(_CONSTANTS)}")

    @property
    def has_history(self) -> bool:
        return self.kind == "plastic"


class ContactParameters(NamedTuple):
    """Per-contact parameters of the loading law (SI units); every field has the shape of the contact set."""

    effective_modulus: jnp.ndarray  # E*, Pa
    effective_radius: jnp.ndarray  # r*, m
    yield_stress: jnp.ndarray  # sigma_y = min of the two, Pa
    delta_y: jnp.ndarray  # m
    force_y: jnp.ndarray  # N
    delta_p: jnp.ndarray  # m
    force_p: jnp.ndarray  # N
    stiffness: jnp.ndarray  # K = 2 pi c1 sigma_y r*, N/m
    alpha: jnp.ndarray  # N/m
    beta: jnp.ndarray  # N/m
    c1: jnp.ndarray  # -
    c2: jnp.ndarray  # m^2
    hertz_coefficient: jnp.ndarray  # (4/3) E* sqrt(r*), N/m^1.5
    rate_constant: jnp.ndarray  # C = min(C1, C2), -
    radius_sum: jnp.ndarray  # r1 + r2, m (strain rate)
    shear_modulus: jnp.ndarray  # G* of Mindlin's tangential stiffness, Pa (gcjax._friction)


def effective_modulus(e1, nu1, e2, nu2):
    """E* = [(1 - nu1^2)/E1 + (1 - nu2^2)/E2]^-1 (seed section 2)."""
    return 1.0 / ((1.0 - nu1 ** 2) / e1 + (1.0 - nu2 ** 2) / e2)


def _law_parameters(e_star, r_star, yield_stress, constants: str):
    """delta_y, F_y, delta_p, F_p, K, alpha, beta, c1, c2 from E*, r*, sigma_y (PHYSICS.md sections 1, 1a)."""
    (dp_a, dp_b), (c1_a, c1_b, c1_c), (c2_a, c2_b) = _CONSTANTS[constants]
    ratio = e_star / yield_stress
    scale = r_star / REFERENCE_RADIUS
    p_y = YIELD_PRESSURE_FACTOR * yield_stress
    delta_y = r_star * (jnp.pi * p_y / (2.0 * e_star)) ** 2
    force_y = (r_star / e_star) ** 2 * (jnp.pi * p_y) ** 3 / 6.0
    delta_p = (dp_a / ratio + dp_b) * scale
    c1 = c1_a * ratio ** c1_b + c1_c
    c2 = (c2_a / ratio + c2_b) * scale ** 2
    force_p = jnp.pi * c1 * yield_stress * (2.0 * r_star * delta_p + c2)
    stiffness = 2.0 * jnp.pi * c1 * yield_stress * r_star
    log_ratio = jnp.log(delta_p / delta_y)
    beta = (force_p / delta_p - force_y / delta_y) / log_ratio
    alpha = force_y / delta_y - beta * jnp.log(delta_y)
    return delta_y, force_y, delta_p, force_p, stiffness, alpha, beta, c1, c2


def contact_parameters(material1: Material, material2: Material, radius1, radius2, *,
                       constants: str = "seed") -> ContactParameters:
    """Parameters of the contact between spheres of ``material1`` (radius1, m) and ``material2`` (radius2, m).

    Vectorised: material fields and radii may be arrays (one entry per contact). Differentiable with
    respect to every material property. sigma_y is the smaller yield stress (seed section 2).
    """
    e_star = effective_modulus(jnp.asarray(material1.youngs_modulus), material1.poisson_ratio,
                               jnp.asarray(material2.youngs_modulus), material2.poisson_ratio)
    radius1 = jnp.asarray(radius1, dtype=e_star.dtype)
    radius2 = jnp.asarray(radius2, dtype=e_star.dtype)
    r_star = radius1 * radius2 / (radius1 + radius2)
    yield_stress = jnp.minimum(jnp.asarray(material1.yield_stress), jnp.asarray(material2.yield_stress))
    rate = jnp.minimum(jnp.asarray(material1.rate_constant), jnp.asarray(material2.rate_constant))
    law = _law_parameters(e_star, r_star, yield_stress, constants)
    shape = jnp.broadcast_shapes(e_star.shape, r_star.shape, yield_stress.shape)
    g_star = effective_shear_modulus(jnp.asarray(material1.youngs_modulus), material1.poisson_ratio,
                                     jnp.asarray(material2.youngs_modulus), material2.poisson_ratio)
    fields = (e_star, r_star, yield_stress, *law, (4.0 / 3.0) * e_star * jnp.sqrt(r_star), rate,
              radius1 + radius2, g_star)
    return ContactParameters(*(jnp.broadcast_to(f, shape) for f in fields))


def check_law_validity(params: ContactParameters, *, what: str = "contact") -> None:
    """Raise ValueError where the fits leave their range: delta_p <= delta_y, c1 <= 0 or non-finite values."""
    ratio = np.atleast_1d(np.asarray(params.effective_modulus / params.yield_stress))
    for field in ("delta_y", "force_y", "delta_p", "force_p", "stiffness", "alpha", "beta", "c1"):
        values = np.atleast_1d(np.asarray(getattr(params, field)))
        if not np.all(np.isfinite(values)):
            k = int(np.argmax(~np.isfinite(values)))
            raise ValueError(f"{what}: {field} is {values[k]!r} (E*/sigma_y = {ratio[k % ratio.size]:.4g}); "
                             "check youngs_modulus and yield_stress")
    c1 = np.atleast_1d(np.asarray(params.c1))
    if np.any(c1 <= 0):
        k = int(np.argmax(c1 <= 0))
        raise ValueError(f"{what}: c1 = {c1[k]:.4g} <= 0 at E*/sigma_y = {ratio[k % ratio.size]:.4g}; the "
                         "Burgoyne-Daraio fit needs E*/sigma_y > 1.67: lower yield_stress or raise youngs_modulus")
    dy = np.atleast_1d(np.asarray(params.delta_y))
    dp = np.atleast_1d(np.asarray(params.delta_p))
    if np.any(dp <= dy):
        k = int(np.argmax(dp <= dy))
        raise ValueError(f"{what}: delta_p = {dp[k]:.4g} m <= delta_y = {dy[k]:.4g} m at E*/sigma_y = "
                         f"{ratio[k % ratio.size]:.4g}; the law needs E*/sigma_y > about 2.4: lower yield_stress "
                         "or raise youngs_modulus")


# ----------------------------------------------------------------------------------------------- helpers

def _positive(x):
    """(x > 0, x where positive else 1): the double-where guard that keeps sqrt/log gradients finite."""
    positive = x > 0
    return positive, jnp.where(positive, x, 1.0)


def _pow15(x):
    """x^(3/2) for x > 0, else 0, written x sqrt(x) (twice as fast as x**1.5) with a finite gradient at 0."""
    positive, safe = _positive(x)
    return jnp.where(positive, safe * jnp.sqrt(safe), 0.0)


def _pow25(x):
    positive, safe = _positive(x)
    return jnp.where(positive, safe * safe * jnp.sqrt(safe), 0.0)


def _switch(x, at, below, above, width):
    """``below`` for x < at, ``above`` for x >= at; with width > 0 a C1 cubic blend over at*(1 -/+ width/2)."""
    if width == 0.0:
        return jnp.where(x < at, below, above)
    half = 0.5 * width * at
    t = jnp.clip((x - (at - half)) / jnp.where(half > 0, 2.0 * half, 1.0), 0.0, 1.0)
    s = t * t * (3.0 - 2.0 * t)
    return below + s * (above - below)


def rate_factor(params: ContactParameters, approach_speed):
    """sigma_y,dyn / sigma_y = max(1, 1 + C ln(eps_dot / 1e-3 s^-1)), eps_dot = max(0, v_rel) / (r1 + r2)
    (PHYSICS.md section 2); the logarithm is evaluated only above the reference rate (finite gradients)."""
    strain_rate = jnp.maximum(approach_speed, 0.0) / params.radius_sum
    fast, excess = _positive(strain_rate / REFERENCE_STRAIN_RATE - 1.0)
    return jnp.where(fast, 1.0 + params.rate_constant * jnp.log1p(excess), 1.0)


def _dynamic(params: ContactParameters, approach_speed, constants: str) -> ContactParameters:
    """Parameters of the loading curve with the rate-dependent yield stress."""
    yield_stress = params.yield_stress * rate_factor(params, approach_speed)
    law = _law_parameters(params.effective_modulus, params.effective_radius, yield_stress, constants)
    return params._replace(yield_stress=yield_stress, **dict(zip(
        ("delta_y", "force_y", "delta_p", "force_p", "stiffness", "alpha", "beta", "c1", "c2"), law)))


# ------------------------------------------------------------------------------------------------- laws

def hertz_force(delta, params: ContactParameters):
    """Elastic Hertz law F = (4/3) E* sqrt(r*) delta^(3/2), N (seed Fig. 1a green); 0 for delta <= 0."""
    return params.hertz_coefficient * _pow15(delta)


def _plastic_branches(delta, safe, params: ContactParameters):
    """The transition delta (alpha + beta ln delta) (``safe``: delta guarded positive) and linear
    pi c1 sigma_y (2 r* delta + c2) branches of the loading curve, N."""
    transition = safe * (params.alpha + params.beta * jnp.log(safe))
    linear = jnp.pi * params.c1 * params.yield_stress * (2.0 * params.effective_radius * delta + params.c2)
    return transition, linear


def loading_force(delta, params: ContactParameters, *, smoothing: float = 0.0):
    """Virgin loading curve of seed Eq. (3) with the factor pi (PHYSICS.md section 1), N; 0 for delta <= 0.

    The transition branch is evaluated at ``where(delta > delta_y / 2, delta, delta_y)``: it is selected
    (or blended, smoothing < 1) only above delta_y (1 - smoothing / 2) > delta_y / 2, so the values are the same,
    and its forward-mode tangent stays finite on far precursors (at delta ~ 1e-302 m, (beta / delta) delta
    overflows to inf, which a switch weight of 0 turned into NaN: ``jax.jvp`` of the smoothed law)."""
    positive = delta > 0
    hertz = params.hertz_coefficient * _pow15(delta)
    transition, linear = _plastic_branches(delta, jnp.where(delta > 0.5 * params.delta_y, delta, params.delta_y),
                                           params)
    force = _switch(delta, params.delta_y, hertz, transition, smoothing)
    force = _switch(delta, params.delta_p, force, linear, smoothing)
    return jnp.where(positive, force, 0.0)


def _transition_primitive(x, params):
    """G(x) = integral of x (alpha + beta ln x) dx = alpha x^2/2 + beta x^2 (ln x / 2 - 1/4)."""
    _, safe = _positive(x)
    return params.alpha * safe ** 2 / 2.0 + params.beta * safe ** 2 * (jnp.log(safe) / 2.0 - 0.25)


def loading_work(delta, params: ContactParameters):
    """Closed-form work W_load(delta) = integral_0^delta F_load, J (exact piecewise law)."""
    dy, dp = params.delta_y, params.delta_p
    hertz = 0.4 * params.hertz_coefficient * _pow25(jnp.minimum(delta, dy))
    g_y = _transition_primitive(dy, params)
    # each regime's share is exactly 0 before it starts (compiled, G(clip(delta)) - G(delta_y) may differ
    # in its last bit: a contact at rest would hold -1e-18 J of plastic work)
    transition = jnp.where(delta > dy, _transition_primitive(jnp.clip(delta, dy, dp), params) - g_y, 0.0)
    beyond = jnp.maximum(delta, dp)
    linear = jnp.where(delta > dp, 0.5 * params.stiffness * (beyond ** 2 - dp ** 2)
                       + jnp.pi * params.c1 * params.yield_stress * params.c2 * (beyond - dp), 0.0)
    return hertz + transition + linear


def unloading_curve(delta_max, force_max, params: ContactParameters, *, energy_guard: bool = True):
    """(k_un, delta_r) of the unloading curve F_un = k_un (delta - delta_r)^(3/2) after loading to
    (delta_max, force_max) (PHYSICS.md section 3 with the guard of section 0 item 4).

    Below first yield (delta_max <= delta_y) unloading is Hertz itself: (k_H, 0).
    """
    return _unloading(delta_max, force_max, params, energy_guard)[:2]


def _curve_and_dissipation(delta_max, force_max, params: ContactParameters, *, energy_guard: bool = True):
    """(k_un, delta_r, W_p): :func:`unloading_curve` and the plastic work W_p = W_load(delta_max) -
    integral of F_un from max(delta_r, 0) to delta_max (:func:`dissipated_energy`, exactly 0 below first
    yield), J, sharing the loading work that the energy guard needs (one logarithm for both)."""
    k_un, delta_r, work, plastic = _unloading(delta_max, force_max, params, energy_guard)
    if work is None:
        work = loading_work(delta_max, params)
    stored = _stored_on_curve(delta_max, k_un, delta_r)
    return k_un, delta_r, jnp.where(plastic, work - stored, 0.0)


def _unloading(delta_max, force_max, params, energy_guard):
    """(k_un, delta_r, the loading work at the guarded delta_max (None without the guard), plastic)."""
    plastic = delta_max > params.delta_y
    # double where: off the plastic branch the curve is evaluated at (delta_p, F_p), where every operation
    # below is well conditioned. A history of a far precursor (delta_max ~ 1e-200 m, F_max ~ 1e-280 N)
    # would otherwise give width^1.5 = 0 and an infinite derivative that the outer where turns into NaN.
    at = jnp.where(plastic, delta_max, params.delta_p)
    _, f_safe = _positive(jnp.where(plastic, force_max, params.force_p))
    p_y = YIELD_PRESSURE_FACTOR * params.yield_stress
    a_p2 = (2.0 * f_safe + params.force_y) / (2.0 * jnp.pi * p_y)
    a_p = jnp.sqrt(a_p2)
    delta_r = at - 3.0 * f_safe / (4.0 * params.effective_modulus * a_p)  # delta_max - a_p^2 / R_p
    work = None
    if energy_guard:
        work = loading_work(at, params)
        delta_r = jnp.maximum(delta_r, at - 2.5 * work / f_safe)
    _, width = _positive(at - delta_r)
    k_un = f_safe / (width * jnp.sqrt(width))  # F_un(delta_max) = F_max; equals (4/3) E* sqrt(R_p) unguarded
    return (jnp.where(plastic, k_un, params.hertz_coefficient), jnp.where(plastic, delta_r, 0.0),
            work, plastic)


def _stored_on_curve(delta, k_un, delta_r):
    """Integral of k_un (x - delta_r)^(3/2) from max(delta_r, 0) to delta (0 below), J."""
    floor = 0.4 * k_un * _pow25(-delta_r)  # F_un is cut at delta = 0 where delta_r < 0
    return jnp.where(delta > jnp.maximum(delta_r, 0.0), 0.4 * k_un * _pow25(delta - delta_r) - floor, 0.0)


def contact_force(delta, delta_max, force_max, params: ContactParameters, law: ContactLaw = ContactLaw(), *,
                  approach_speed=None, curve=None):
    """Contact force F(delta; delta_max, F_max), N: the loading curve for delta >= delta_max, else the
    unloading curve of (delta_max, F_max); 0 for delta <= max(delta_r, 0).

    ``approach_speed`` (m/s, d delta/dt) is needed only with ``law.rate_dependent``. ``curve`` may pass
    the precomputed ``unloading_curve(delta_max, force_max, params)`` (it depends on the history only, so
    a time stepper computes it once per step rather than once per stage).
    """
    if law.kind == "hertz":
        return hertz_force(delta, params)
    load_params = _dynamic(params, approach_speed, law.constants) if law.rate_dependent else params
    if curve is None:
        curve = unloading_curve(delta_max, force_max, params, energy_guard=law.energy_guard)
    k_un, delta_r = curve
    if not law.smoothing:
        return _exact_force(delta, delta_max, k_un, delta_r, load_params)
    load = loading_force(delta, load_params, smoothing=law.smoothing)
    unload = k_un * _pow15(delta - delta_r)
    # the blend at delta_max; below SWITCH_FLOOR delta_y both sides are the same Hertz curve, so the blend
    # sits at that floor instead (a window of width ~ delta_max ~ 1e-300 m has a derivative 1 / width that
    # overflows)
    floor = SWITCH_FLOOR * params.delta_y
    force = _switch(delta, jnp.where(delta_max > floor, delta_max, floor), unload, load, law.smoothing)
    return jnp.where(delta > 0, force, 0.0)


def _exact_force(delta, delta_max, k_un, delta_r, params: ContactParameters):
    """The exact piecewise law with one square root: the unloading curve (delta < delta_max) and virgin
    Hertz loading (delta < delta_y) are both k (x)^(3/2), with x = delta - delta_r or delta, so one
    ``_pow15`` serves both; the transition and linear branches need none (the same values as
    ``where(delta < delta_max, k_un (delta - delta_r)^(3/2), loading_force(delta))``, tested)."""
    unloading = delta < delta_max
    elastic = unloading | (delta < params.delta_y)
    k = jnp.where(unloading, k_un, params.hertz_coefficient)
    elastic_force = k * _pow15(jnp.where(unloading, delta - delta_r, delta))
    positive, safe = _positive(delta)

    def with_plastic_loading():
        transition, linear = _plastic_branches(delta, safe, params)
        return jnp.where(elastic, elastic_force, jnp.where(delta < params.delta_p, transition, linear))

    # the logarithm of the transition branch only where some contact loads beyond first yield (XLA:CPU's
    # float64 log costs ~5 sqrt; the law's logs were half of a plastic chain step: README, Performance)
    force = _unless_all(elastic | ~positive, lambda: elastic_force, with_plastic_loading)
    return jnp.where(positive, force, 0.0)


def _unless_all(mask, cheap, full):
    """``cheap()`` if every entry of ``mask`` holds (``cheap`` and ``full`` agree there), else ``full()``:
    one ``lax.cond`` on the whole array, so the expensive branch runs only on steps that need it (under
    ``vmap`` both run and are selected). Called eagerly (not traced), ``full()``: a cond would compile its
    branches at every call."""
    if not isinstance(mask, jax.core.Tracer):
        return full()
    return jax.lax.cond(jnp.all(mask), cheap, full)


def update_history(delta, delta_max, force_max, params: ContactParameters, law: ContactLaw = ContactLaw(), *,
                   approach_speed=None):
    """History after a step: delta_max <- max(delta_max, delta), F_max <- F_load(delta) where it grew."""
    load_params = _dynamic(params, approach_speed, law.constants) if law.rate_dependent else params
    grew = delta > delta_max

    def loading():
        return loading_force(delta, load_params, smoothing=law.smoothing)

    if law.smoothing or law.rate_dependent:
        force = loading()
    else:  # below first yield the loading curve is Hertz: no logarithm unless a contact grew past it
        force = _unless_all(~grew | (delta < params.delta_y), lambda: hertz_force(delta, params), loading)
    return jnp.where(grew, delta, delta_max), jnp.where(grew, force, force_max)


def stored_energy(delta, delta_max, force_max, params: ContactParameters, *, energy_guard: bool = True):
    """Recoverable elastic energy at delta <= delta_max, J: integral of F_un from max(delta_r, 0) to delta."""
    return _stored_on_curve(delta, *unloading_curve(delta_max, force_max, params, energy_guard=energy_guard))


def dissipated_energy(delta_max, force_max, params: ContactParameters, *, energy_guard: bool = True):
    """Plastic work of a contact loaded to delta_max: W_load(delta_max) - stored_energy(delta_max), J."""
    return _curve_and_dissipation(delta_max, force_max, params, energy_guard=energy_guard)[2]


def wall_parameters(sphere_material: Material, radius, *, constants: str = "seed") -> ContactParameters:
    """Parameters of a sphere-rigid-flat contact: the pair law of the sphere with an identical sphere
    (PHYSICS.md section 1b), to be evaluated at twice the sphere-flat overlap (see :func:`wall_force`)."""
    return contact_parameters(sphere_material, sphere_material, radius, radius, constants=constants)


def wall_force(delta_wall, delta_max, force_max, params: ContactParameters, law: ContactLaw = ContactLaw(), *,
               approach_speed=None):
    """F_wall(delta_w) = F_pair(2 delta_w), N, with the history kept in pair units (2 delta_w) and the
    mirror-image approach speed 2 v for the strain rate (PHYSICS.md section 1b)."""
    speed = None if approach_speed is None else 2.0 * approach_speed
    return contact_force(2.0 * delta_wall, delta_max, force_max, params, law, approach_speed=speed)
