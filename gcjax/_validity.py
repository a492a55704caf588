"""The contact law's range of validity, checked before a run (a warning, not an error).

The Burgoyne-Daraio law (and Hertz's) is a small-strain law: Hertz's geometry needs a contact radius
a = sqrt(r* delta) much smaller than the radii, and the FEM fits of PHYSICS.md section 1 were calibrated on
small indentations of hemispheres. gcjax takes the range of validity to be overlaps delta <= 0.1 r* (a <= 0.32 r*,
0.16 R for equal spheres, r* = R / 2); runs stop outright at delta > 0.5 r* (``ERROR_CODES`` 2 and 3).

Before a run, three energy (or force) bounds estimate whether a scene can stay in that range:

- an initial velocity v: two spheres of mass m meeting head on at relative speed v (reduced mass m / 2)
  stop at the overlap where W_load(delta) = m v^2 / 4, so delta <= 0.1 r* needs v <= 2 sqrt(W_load(0.1 r*) / m);
- a moving flat at speed v: a sphere struck by a heavy flat is compressed like a sphere hitting a rigid
  flat, m v^2 / 2 = W_wall(delta_w) = W_load(2 delta_w) / 2 (F_wall(delta_w) = F_pair(2 delta_w)), so
  2 delta_w <= 0.1 r* needs v <= sqrt(W_load(0.1 r*) / m);
- a load F on a sphere is passed on to the next layer through the n_c contacts at angle theta to the drive
  axis (``Lattice.contacts_to_next_layer``, ``cos_theta``), each carrying |F| / (n_c cos theta) once the
  wave has formed (the seed's wave drive is defined by that force, 2 F_p), so |F| / (n_c cos theta) <=
  F_load(0.1 r*); where contacts reach farther layers too, n_c cos theta is ``Lattice.load_sharing``. The transient overshoot at switch-on is not counted (at most 2x for a single contact,
  less in a crystal).

These are estimates (a crystal behind the struck sphere, or several contacts sharing a load, change them by
factors of order one), which is why they warn rather than stop.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from ._contact import contact_parameters, hertz_force, loading_force, loading_work
from ._materials import sphere_mass
from ._scene import TOUCHING, flat_contacts

__all__ = ["ValidityWarning", "SMALL_STRAIN_OVERLAP", "validity_limits", "validity_problems", "warn_validity"]

SMALL_STRAIN_OVERLAP = 0.1  # delta / r*: the contact law's stated range of validity


class ValidityWarning(UserWarning):
    """A scene asks the contact law for more than its range of validity (module :mod:`gcjax._validity`)."""


def validity_limits(material, radius: float, law) -> dict:
    """For spheres of ``material`` and ``radius`` (m) in contact with each other: the largest initial
    relative speed (m/s), impactor-flat speed (m/s) and force on one contact (N) that keep the estimated
    overlap within ``SMALL_STRAIN_OVERLAP`` r*."""
    params = contact_parameters(material, material, radius, radius, constants=law.constants)
    delta = SMALL_STRAIN_OVERLAP * float(params.effective_radius)
    if law.kind == "hertz":
        work = 0.4 * float(params.hertz_coefficient) * delta ** 2.5
        force = float(hertz_force(delta, params))
    else:
        work, force = float(loading_work(delta, params)), float(loading_force(delta, params))
    mass = float(sphere_mass(float(material.density), radius))
    return dict(pair_speed=2.0 * math.sqrt(work / mass), flat_speed=math.sqrt(work / mass), load=force)


def validity_problems(scene) -> list[str]:
    """What in ``scene`` exceeds :func:`validity_limits` of the materials it touches (empty if nothing)."""
    lat = scene.lattice
    dominant = np.asarray(scene.layout).argmax(axis=1)
    cache = {}

    def limits(particles):  # the weakest of the materials and radii among ``particles``
        keys = {(int(dominant[p]), float(lat.radius[p])) for p in np.atleast_1d(particles)}
        for key in keys - cache.keys():
            cache[key] = validity_limits(scene.materials[key[0]], key[1], scene.law)
        return {name: min(cache[k][name] for k in keys) for name in ("pair_speed", "flat_speed", "load")}

    problems = []
    bound = f"overlap {SMALL_STRAIN_OVERLAP:g} r*, the contact law's small-strain range"
    if scene.velocity is not None and np.any(scene.velocity):
        speed = np.linalg.norm(np.asarray(scene.velocity), axis=1)
        fastest = int(speed.argmax())
        limit = limits(fastest)["pair_speed"]
        if speed[fastest] > limit:
            problems.append(f"initial speed {speed[fastest]:.4g} m/s of particle {fastest} is above {limit:.4g} m/s, "
                            f"where two of its spheres meeting head on reach {bound}")
    contact_particle, contact_flat, _ = flat_contacts(scene, margin=TOUCHING)
    for k, flat in enumerate(scene.flats):
        struck = contact_particle[contact_flat == k]
        if flat.moving and flat.velocity and struck.size:
            limit = limits(struck)["flat_speed"]
            if abs(flat.velocity) > limit:
                problems.append(f"flat {flat.name!r} speed {abs(flat.velocity):.4g} m/s is above {limit:.4g} m/s, "
                                f"where a sphere it strikes reaches {bound}")
    sharing = lat.load_sharing  # contacts that carry a load on to the layers below
    for k, load in enumerate(scene.loads):
        force = float(np.linalg.norm(load.force))
        limit = limits(load.particles)["load"] * sharing
        if force > limit:
            problems.append(f"load #{k + 1} of {force:.4g} N per particle is above {limit:.4g} N, where its "
                            f"force shared by the contacts to the layers below reaches {bound}")
    return problems


def warn_validity(scene, *, stacklevel: int = 3) -> list[str]:
    """Issue a :class:`ValidityWarning` for each of :func:`validity_problems`; returns them."""
    problems = validity_problems(scene)
    for problem in problems:
        warnings.warn(f"{problem}; results beyond it are outside what the law was calibrated for "
                      "(runs stop at 0.5 r*)", ValidityWarning, stacklevel=stacklevel)
    return problems
