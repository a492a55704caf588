"""The seed's wave-speed measurement (sections 2 and 4.2; PHYSICS.md section 6) as one call."""

from __future__ import annotations

import functools
import math

import numpy as np

from ._analysis import local_wave_speeds, mean_wave_speed, normalized_speed, series_arrival_times
from ._contact import ContactLaw, contact_parameters
from ._lattice import Lattice, chain, fcc, hcp, hexagonal
from ._materials import Material, material
from ._rollout import Observe
from ._simulate import simulate
from ._scene import make_scene, wave_drive

__all__ = ["ORIENTATIONS", "wave_lattice", "wave_scene", "wave_duration", "wave_speed", "analyse_wave", "WAVE_OBSERVE", "ARRIVAL_FRACTION",
           "DRIVE_DURATION"]

ARRIVAL_FRACTION = 0.005  # arrival: 0.5 % of the particle's peak speed (seed section 2)
DRIVE_DURATION = 100e-6  # s, seed section 2
ORIENTATIONS = {  # crystal cut -> the dimension it belongs to ("hcp": the seed's crystal of every dimension)
    "hcp": (1, 2, 3),  # chain; hexagonal rows parallel to the face; HCP basal plane parallel to the face
    "rows_normal": (2,),  # hexagonal, close-packed rows normal to the face
    "basal_normal": (3,),  # HCP, basal plane normal to the face (the (11-20) face)
    "fcc111": (3,),
    "fcc100": (3,),
}


def wave_lattice(dim: int, layers: int = 50, *, width: int | None = None, radius: float = 3.175e-3,
                 orientation: str = "hcp") -> Lattice:
    """The seed's crystals: a chain (1D); hexagonal rows of ``width`` (default 5) spheres (2D); HCP
    layers in a periodic 3 x 4 cell of 24 spheres, or ``width`` x ``width + width % 2`` (3D). Other
    ``orientation``s (:data:`ORIENTATIONS`): 2D "rows_normal" (close-packed rows along the drive, ``width``
    spheres a layer); 3D "fcc111" or "fcc100" (an FCC crystal with that face normal to the drive, the same
    cells; (100): ``width`` x ``width`` square layers) and "basal_normal" (HCP with its basal planes normal
    to the face, ``width + width % 2`` planes (default 4) of 2 spheres a layer each)."""
    if dim not in (1, 2, 3):
        raise ValueError(f"dim: got {dim!r}; use 1, 2 or 3")
    if orientation not in ORIENTATIONS or dim not in ORIENTATIONS[orientation]:
        fits = [name for name, dims in ORIENTATIONS.items() if dim in dims]
        raise ValueError(f"orientation: got {orientation!r} for dim = {dim}; use one of {', '.join(fits)}")
    if dim == 1:
        return chain(layers, radius=radius)
    if dim == 2:
        return hexagonal(layers, width or 5, radius=radius, rows="normal" if orientation == "rows_normal" else
                         "parallel")
    nx = width or 3
    if orientation == "fcc100":
        return fcc(layers, nx, nx, face="100", radius=radius)
    if orientation == "basal_normal":
        planes = width or 4
        return hcp(layers, planes + planes % 2, 2, radius=radius, basal="normal")
    build = hcp if orientation == "hcp" else functools.partial(fcc, face="111")
    return build(layers, nx, max(4, nx + nx % 2), radius=radius)


def wave_scene(dim: int, mat: Material | str, *, law: ContactLaw = ContactLaw(), layers: int = 50,
               width: int | None = None, force_per_contact: float | None = None,
               drive_duration: float = DRIVE_DURATION, radius: float = 3.175e-3, small_strain: bool = False,
               orientation: str = "hcp"):
    """The seed's wave-speed scene and a run duration: the drive plus twice the travel time to layer 27
    at the slower of the linear-regime and Hertz (Nesterenko) speed estimates. Returns (scene, duration)."""
    mat = material(mat)
    if int(layers) < 7:
        raise ValueError(f"layers: got {layers}; a wave speed needs at least 7 layers (the seed uses 50)")
    lattice = wave_lattice(dim, layers, width=width, radius=radius, orientation=orientation)
    params = contact_parameters(mat, mat, radius, radius, constants=law.constants)
    force = 2.0 * float(params.force_p) if force_per_contact is None else float(force_per_contact)
    scene = make_scene(lattice, mat, law=law, loads=[wave_drive(lattice, force, duration=drive_duration)],
                       small_strain=small_strain)
    return scene, wave_duration(lattice, mat, force, drive_duration=drive_duration, radius=radius,
                                stiffness=float(params.stiffness))


def wave_duration(lattice: Lattice, mat: Material, force_per_contact: float, *, drive_duration: float,
                  stiffness: float, radius: float = 3.175e-3) -> float:
    """Run time for a wave measurement: the drive plus twice the travel time to layer 27 at the slower
    of the linear-regime speed A sqrt(K/(R rho)) and the Hertz (Nesterenko) estimate at that force."""
    density = float(mat.density)
    linear = lattice.geometry_factor * math.sqrt(stiffness / (radius * density))
    e, nu = float(mat.youngs_modulus), float(mat.poisson_ratio)
    nesterenko = (0.6802 * (2 * e / (2 * radius * density ** 1.5 * (1 - nu ** 2))) ** (1 / 3)
                  * force_per_contact ** (1 / 6))
    estimate = min(linear, lattice.geometry_factor * nesterenko)
    return drive_duration + 2.0 * min(lattice.n_layers, 27) * lattice.layer_spacing / estimate


WAVE_OBSERVE = Observe(peak_speed=False, peak_force=False, flat_force=False, layer_speed=True)


def analyse_wave(layer_speed, dt: float, lattice: Lattice, *, stiffness: float, density: float,
                 radius: float = 3.175e-3) -> dict:
    """Arrival times (0.5 % of each layer's peak speed), local speeds (over ``lattice.contact_reach`` layers:
    1 in the seed's crystals), their mean over layers 5-25 and
    the seed Eq. (5) normalisation V / (A sqrt(K / (R rho))), from a (T, n_layers) record of layer speeds."""
    times = series_arrival_times(layer_speed, dt, ARRIVAL_FRACTION)
    local = local_wave_speeds(times, lattice.layer_spacing, stride=lattice.contact_reach)
    speed = mean_wave_speed(local, stride=lattice.contact_reach)
    return dict(speed=speed, local_speeds=local, arrival_times=times, stiffness=stiffness,
                normalized_speed=float(normalized_speed(speed, stiffness=stiffness, radius=radius, density=density,
                                                        geometry_factor=lattice.geometry_factor)))


def wave_speed(dim: int, mat: Material | str, *, law: ContactLaw = ContactLaw(), layers: int = 50,
               width: int | None = None, force_per_contact: float | None = None,
               drive_duration: float = DRIVE_DURATION, duration: float | None = None, dt: float | None = None,
               radius: float = 3.175e-3, small_strain: bool = False, symmetry: bool = True,
               orientation: str = "hcp") -> dict:
    """Wave speed of the seed's protocol (sections 2 and 4.2): every top-layer particle is pushed for
    ``drive_duration`` so that each layer-1/layer-2 contact carries ``force_per_contact`` (default
    2 F_p). Returns the per-layer arrival times (s), local speeds (m/s), their mean over layers 5-25,
    seed Eq. (5)'s normalised speed, K, the step count and dt. In a plane wave every particle of a
    layer moves alike, so the layer's mean speed gives its arrival time in a single pass. ``orientation``
    (3D): the crystal of :func:`wave_lattice`."""
    mat = material(mat)
    scene, auto = wave_scene(dim, mat, law=law, layers=layers, width=width, force_per_contact=force_per_contact,
                             drive_duration=drive_duration, radius=radius, small_strain=small_strain,
                             orientation=orientation)
    result = simulate(scene, duration=auto if duration is None else duration, dt=dt, observe=WAVE_OBSERVE,
                      symmetry=symmetry)
    stiffness = float(contact_parameters(mat, mat, radius, radius, constants=law.constants).stiffness)
    out = analyse_wave(np.asarray(result.observables.layer_speed), result.dt, scene.lattice, stiffness=stiffness,
                       density=float(mat.density), radius=radius)
    return dict(out, steps=result.steps, dt=result.dt, geometry_factor=scene.lattice.geometry_factor,
                duration=result.steps * result.dt, simulated_particles=result.simulated_particles)
