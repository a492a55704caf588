"""Materials of the seed paper's Table 1 and user-defined elastic-perfectly-plastic materials.

Units are SI: Young's modulus and yield stress in Pa, density in kg/m^3. The strain-rate constant
``rate_constant`` is the Johnson-Cook-type constant C of PHYSICS.md section 2 (dimensionless).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

__all__ = ["Material", "material", "custom_material", "MATERIALS", "mix_materials"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Material:
    """An isotropic elastic-perfectly-plastic sphere material (a pytree; ``name`` is static).

    Fields may be scalars or arrays of the same shape (one entry per particle or per design).
    """

    youngs_modulus: jax.Array | float  # E, Pa
    poisson_ratio: jax.Array | float  # nu, -
    density: jax.Array | float  # rho, kg/m^3
    yield_stress: jax.Array | float  # sigma_y, Pa
    rate_constant: jax.Array | float = 0.0  # C of PHYSICS.md section 2, -
    name: str = dataclasses.field(default="custom", metadata=dict(static=True))


# Seed Table 1 (rho kg/m^3, E GPa, sigma_y MPa), nu = 0.3 (the authors' value, PHYSICS.md section 0 item 2);
# rate constants from PHYSICS.md section 2 (Brass 260 is rate-insensitive: C = 0).
_TABLE = {
    "ss440c": (7650.0, 200e9, 1896e6, 0.035),
    "ss302": (7860.0, 200e9, 600e6, 0.025),
    "al2017": (2700.0, 75e9, 400e6, 0.003),
    "brass260": (8530.0, 110e9, 670e6, 0.0),
}

MATERIALS: dict[str, Material] = {
    key: Material(youngs_modulus=E, poisson_ratio=0.3, density=rho, yield_stress=sy, rate_constant=c, name=key)
    for key, (rho, E, sy, c) in _TABLE.items()
}


def material(name: str | Material) -> Material:
    """The seed Table-1 material ``name`` (case-insensitive: ss440c, ss302, al2017, brass260)."""
    if isinstance(name, Material):
        return name
    key = str(name).strip().lower().replace(" ", "").replace("-", "").replace("_", "")
    if key not in MATERIALS:
        raise ValueError(f"material: unknown material {name!r}; choose one of {', '.join(MATERIALS)} "
                         "or define one with custom_material(...)")
    return MATERIALS[key]


def _check_positive(field: str, value, *, allow_zero: bool = False) -> None:
    values = np.atleast_1d(np.asarray(value, dtype=float))
    bad = ~np.isfinite(values) | ((values < 0) if allow_zero else (values <= 0))
    if np.any(bad):
        first = values[np.argmax(bad)]
        need = "finite and >= 0" if allow_zero else "finite and > 0"
        raise ValueError(f"{field}: got {first!r}; it must be {need} (SI units)")


def custom_material(*, youngs_modulus, poisson_ratio=0.3, density, yield_stress, rate_constant=0.0,
                    name: str = "custom") -> Material:
    """A validated user-defined material (SI units).

    Besides positivity, the Burgoyne-Daraio fits must be valid for the identical-sphere contact:
    delta_p > delta_y and c1 > 0 (PHYSICS.md section 1a: E*/sigma_y greater than about 2.4).
    """
    _check_positive("youngs_modulus", youngs_modulus)
    _check_positive("density", density)
    _check_positive("yield_stress", yield_stress)
    _check_positive("rate_constant", rate_constant, allow_zero=True)
    nu = np.atleast_1d(np.asarray(poisson_ratio, dtype=float))
    if np.any(~np.isfinite(nu) | (nu <= -1.0) | (nu >= 0.5)):
        raise ValueError(f"poisson_ratio: got {poisson_ratio!r}; it must lie in (-1, 0.5)")
    mat = Material(youngs_modulus=youngs_modulus, poisson_ratio=poisson_ratio, density=density,
                   yield_stress=yield_stress, rate_constant=rate_constant, name=name)
    from ._contact import check_law_validity, contact_parameters

    check_law_validity(contact_parameters(mat, mat, 3.175e-3, 3.175e-3), what=f"material {name!r}")
    return mat


def mix_materials(materials: list[Material], weights) -> Material:
    """Per-particle properties as weighted means over ``materials`` (weights of shape (..., M), rows sum to 1).

    The interpolation of each property is linear in the weights, so it is differentiable for design.
    """
    import jax.numpy as jnp

    if np.shape(weights)[-1] != len(materials):
        raise ValueError(f"weights: last axis has {np.shape(weights)[-1]} entries but there are "
                         f"{len(materials)} materials")
    chosen = _one_hot_choice(weights)

    def mix(field):
        values = np.array([float(getattr(m, field)) for m in materials])
        if chosen is not None:  # the weighted mean is exactly the chosen entry; no per-shape compile
            return jax.device_put(values[chosen])
        return jnp.asarray(weights) @ jnp.asarray(values)

    return Material(youngs_modulus=mix("youngs_modulus"), poisson_ratio=mix("poisson_ratio"),
                    density=mix("density"), yield_stress=mix("yield_stress"),
                    rate_constant=mix("rate_constant"), name="mixed")


def _one_hot_choice(weights):
    """The material index of each row where ``weights`` is a concrete (host) array whose rows are one-hot (a
    layout by index, as scenes build it), else None. Each one-hot row's weighted mean, 1 x p + 0 x q + ..., is its
    entry exactly (finite properties), so it is taken as such: the matmul compiled one program per particle
    count (13 in ``gcjax paper``: 2.2 s, 2026-12-24)."""
    if isinstance(weights, jax.core.Tracer) or not isinstance(weights, (np.ndarray, jax.Array)):
        return None
    weights = np.asarray(weights)
    if weights.ndim < 1 or not np.all((weights == 0.0) | (weights == 1.0)) or not np.all(weights.sum(-1) == 1.0):
        return None
    return np.argmax(weights, axis=-1)


def gather_material(mat: Material, index) -> Material:
    """The per-particle properties ``mat`` ((N,) fields) at ``index``: one entry per contact (differentiable)."""
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[index], mat)


def sphere_mass(density, radius):
    """m = (4/3) pi R^3 rho, kg."""
    return (4.0 / 3.0) * math.pi * radius ** 3 * density
