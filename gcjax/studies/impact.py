"""Localized impacts on finite crystals (seed sections 4.3 and 5: direct an impact "away from sensitive
areas of materials and towards less sensitive areas"): a free-sided 2D hexagonal crystal on a fixed base
flat, struck at the top centre by a :class:`gcjax.Striker` sphere; the first ``frozen_rows`` rows stay
SS440c (the impact zone), the rows below are designed.

What reaches the base is read per sphere from ``Observe(flat_contacts=True)`` (peak force and impulse of
every sphere-base contact), and the studies' physical measures (:func:`impact_metrics`) are

* ``steering_angle_deg``: atan(offset / depth) of the peak-force-weighted centroid of the base contacts
  from the impact point (positive towards +x; ``steering_angle_impulse_deg`` with impulse weights);
* ``protected_peak_force``: the largest peak force on the protected patch of the base, the base spheres
  within ``patch_half_width`` of the point under the impact (N);
* ``base_peak_force``: the largest peak force anywhere on the base (N); ``transmitted_impulse`` (N s);
* ``mass``: the crystal's mass without the striker (kg); ``base_peak_forces``: every base sphere's peak force (N).

:func:`plate_scene` is the same impact on a 3D HCP plate with free sides (or its 2D analogue, a hexagonal
crystal of the same depth and width), struck over the top sphere nearest the centre; :func:`plate_layouts`
are its hand-made baselines, defined by the distance from the impact axis so that they mean the same in
2D and 3D.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from .._contact import ContactLaw
from .._design import base_patch, transmitted_angle
from .._lattice import hcp, hexagonal
from .._scene import Striker, base_flat, make_scene
from .guide import stripe_layout

__all__ = ["impact_scene", "impact_metrics", "hand_layouts", "plate_scene", "plate_layouts", "RADIUS"]

RADIUS = 3.175e-3


def impact_scene(*, rows: int = 13, width: int = 25, materials=("ss440c", "al2017"), layout=None,
                 striker_speed: float = 5.0, striker_material: str = "ss440c", striker_radius: float | None = None,
                 shift: int = 0, striker_angle_deg: float = 0.0, striker_offset: float = 0.0,
                 law: ContactLaw = ContactLaw(), neighbour_list=None, friction=None):
    """``rows`` x ``width`` free-sided hexagonal crystal of 6.35 mm spheres on a fixed base, a striker sphere
    (the last particle) on the top-row sphere ``width // 2 + shift`` moving at ``striker_speed`` (m/s),
    ``striker_angle_deg`` from straight down, tilted towards +x, its centre ``striker_offset`` (m) along +x
    from that sphere's (R: over the valley between it and its +x neighbour, touching both);
    ``neighbour_list`` (a :class:`gcjax.NeighbourList`) for contacts that form during the run; ``friction`` (a
    :class:`gcjax.Friction`) for tangential forces and rotations."""
    lattice = hexagonal(rows, width, radius=RADIUS, periodic=False)
    top = np.flatnonzero(lattice.layer == 0)
    centre = width // 2 + shift
    if not 0 <= centre < width:
        raise ValueError(f"shift: got {shift!r}; the impact must stay on the top row (|shift| <= {width // 2})")
    striker = Striker(x=float(lattice.positions[top[centre], 0]) + striker_offset, speed=striker_speed,
                      material=striker_material,
                      radius=striker_radius, angle_deg=striker_angle_deg)
    return make_scene(lattice, list(materials), layout, law=law, flats=[base_flat(lattice)], striker=striker,
                      neighbour_list=neighbour_list, friction=friction)


def impact_metrics(scene, *, patch_half_width: float):
    """``metrics(observables, mass, dt) -> dict`` of the physical measures in the module docstring."""
    angle_peak = transmitted_angle(scene, weight="peak")
    angle_impulse = transmitted_angle(scene, weight="impulse")
    patch = np.flatnonzero(base_patch(scene, half_width=patch_half_width))
    crystal = slice(None, -1) if scene.striker is not None else slice(None)

    def metrics(observables, mass, dt):
        peak = observables.flat_contact_peak_force
        return dict(steering_angle_deg=jnp.degrees(angle_peak(observables, mass, dt)),
                    steering_angle_impulse_deg=jnp.degrees(angle_impulse(observables, mass, dt)),
                    protected_peak_force=jnp.max(peak[patch]), base_peak_force=jnp.max(peak),
                    transmitted_impulse=jnp.sum(observables.flat_contact_impulse), mass=jnp.sum(mass[crystal]),
                    base_peak_forces=peak)

    return metrics


def hand_layouts(scene, free) -> dict:
    """Simple hand-made baselines (material 0 SS440c, 1 Al2017 on the ``free`` spheres; the striker, last,
    SS440c): uniform, all soft, the seed's 30 degree stripes, the half at x < impact soft, a stiff 30 degree
    band (5 spheres wide) from the impact point in soft material, and a soft band in stiff material."""
    lattice = scene.lattice
    crystal = dataclasses.replace(lattice, positions=lattice.positions[:-1], radius=lattice.radius[:-1],
                                  layer=lattice.layer[:-1] - 1,
                                  box=np.array([2 * RADIUS * np.count_nonzero(lattice.layer == 1), 0.0, 0.0]))
    stripes = np.append(stripe_layout(crystal, first_row=0), 0).astype(bool)
    x, depth = lattice.positions[:, 0], -lattice.positions[:, 2]
    impact = lattice.positions[-1, 0]
    band = np.abs(x - impact - math.tan(math.radians(30.0)) * depth) <= 2.5 * RADIUS
    soft = {"uniform SS440c": np.zeros_like(free), "uniform Al2017": free, "30 deg stripes": free & stripes,
            "soft half x < impact": free & (x < impact), "stiff 30 deg band": free & ~band,
            "soft 30 deg band": free & band}
    return {name: mask.astype(int) for name, mask in soft.items()}


def plate_scene(*, dimension: int = 3, layers: int = 7, nx: int = 9, ny: int = 10, materials=("ss440c", "al2017"),
                layout=None, striker_speed: float = 5.0, striker_material: str = "ss440c", shift: int = 0,
                law: ContactLaw = ContactLaw()):
    """A plate on a fixed base struck by a sphere: ``dimension`` 3, an HCP plate of ``layers`` close-packed
    planes of ``nx`` x ``ny`` spheres (free sides); 2, its analogue, a hexagonal crystal of ``layers`` rows of
    ``nx`` spheres (free sides). The striker (the last particle, ``striker_speed`` m/s down the drive axis)
    lands on the top sphere nearest the centre of the top layer, moved ``shift`` spheres (2R) along +x."""
    if dimension not in (2, 3):
        raise ValueError(f"dimension: got {dimension!r}; use 2 (hexagonal analogue) or 3 (HCP plate)")
    lattice = (hcp(layers, nx, ny, radius=RADIUS, periodic=False) if dimension == 3
               else hexagonal(layers, nx, radius=RADIUS, periodic=False))
    top = lattice.positions[lattice.layer == 0]
    centre = top[np.argmin(np.linalg.norm(top[:, :2] - top[:, :2].mean(axis=0), axis=1))]
    target = centre[:2] + np.array([2.0 * RADIUS * shift, 0.0])
    struck = top[np.argmin(np.linalg.norm(top[:, :2] - target, axis=1))]
    if np.linalg.norm(struck[:2] - target) > 0.5 * RADIUS:
        raise ValueError(f"shift: got {shift!r}; the impact must stay on the top layer ({nx} spheres along x)")
    striker = Striker(x=float(struck[0]), y=float(struck[1]), speed=striker_speed, material=striker_material)
    return make_scene(lattice, list(materials), layout, law=law, flats=[base_flat(lattice)], striker=striker)


def plate_layouts(scene, free) -> dict:
    """Hand-made baselines of a plate (material 0 SS440c, 1 Al2017 on the ``free`` spheres), defined by the
    lateral distance r from the impact axis and the depth d below the striker's centre: uniform, all soft,
    30 degree slabs (soft where round(((x - x_s) cos 30 - d sin 30) / (sqrt(3) R)) is even: in 2D the seed's
    stripes through the impact point), a stiff 30 degree cone in soft material (stiff where
    |r - d tan 30| <= 2.5 R) and a soft column under the impact (r <= 2.5 R)."""
    positions = scene.lattice.positions
    impact = positions[-1]
    x, depth = positions[:, 0] - impact[0], impact[2] - positions[:, 2]
    r = np.linalg.norm(positions[:, :2] - impact[:2], axis=1)
    slope = math.tan(math.radians(30.0))
    line = np.rint((x * math.cos(math.radians(30.0)) - depth * 0.5) / (math.sqrt(3.0) * RADIUS)).astype(int)
    cone = np.abs(r - slope * depth) <= 2.5 * RADIUS
    soft = {"uniform SS440c": np.zeros_like(free), "uniform Al2017": free, "30 deg slabs": free & (line % 2 == 0),
            "stiff 30 deg cone": free & ~cone, "soft column": free & (r <= 2.5 * RADIUS)}
    return {name: mask.astype(int) for name, mask in soft.items()}
