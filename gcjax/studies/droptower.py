"""Seed sections 2-3 and 4.1, Fig. 2: the drop tower. Two HCP layers of 6.35 mm spheres on a fixed
rigid base, struck by a 2.3 kg rigid flat with a regular-hexagon tip of 12.7 mm sides centred on the
sample, at 3 and 4 m/s; the force on the impactor against time, its peak and the impact duration.

Lateral extent: the seed simulates one quarter of its sample by symmetry (Fig. 1b) and gives no sample
size. gcjax simulates a whole finite sample (free lateral edges, no symmetry plane), 14 x 14 spheres a
layer by default (88.9 x 77.0 mm, about 3.5 times the tip's 25.4 mm width). With free edges the sample
spreads sideways under the tip, so the peak force grows with the sample's size; ``extent_series`` runs
10, 14 and 18 spheres a side with free edges and 14 with periodic sides (an unbounded sample) and reports
the peak forces. Contacts are the static bonds of the initial packing (DESIGN.md), so the result is
meaningful while the largest displacement stays well below a radius; ``max_displacement`` reports it.
"""

from __future__ import annotations

import numpy as np

from .._analysis import pulse_duration
from .._contact import ContactLaw
from .._lattice import hcp
from .._materials import material
from .._rollout import Observe, simulate
from .._scene import base_flat, hexagon, impactor, make_scene

__all__ = ["drop_tower", "extent_series", "IMPACTOR_MASS", "TIP_SIDE"]

IMPACTOR_MASS = 2.3  # kg
TIP_SIDE = 12.7e-3  # m
DURATION = 4e-4  # s simulated (the impact lasts about 0.2-0.3 ms)


def drop_tower(mat, velocity: float, *, law: ContactLaw = ContactLaw(), cells: int = 14,
               periodic: bool = False, duration: float = DURATION) -> dict:
    """Force on the impactor (N) at every step; peak force (N); duration (s) while the force exceeds
    1 % of its peak; energy dissipated in the spheres (J)."""
    mat = material(mat)
    lattice = hcp(2, cells, cells, periodic=periodic)
    center = 0.5 * (lattice.positions[:, :2].min(axis=0) + lattice.positions[:, :2].max(axis=0))
    flats = [base_flat(lattice),
             impactor(lattice, mass=IMPACTOR_MASS, speed=velocity, footprint=hexagon(TIP_SIDE, center))]
    scene = make_scene(lattice, mat, law=law, flats=flats)
    every = 200
    result = simulate(scene, duration=duration, observe=Observe(peak_force=True, energy=True, frames_every=every))
    force = np.asarray(result.observables.flat_force)[:, 1]
    above = np.flatnonzero(force > 0.01 * force.max())
    energy = np.asarray(result.observables.energy)
    frames = result.observables.frames
    in_contact = np.asarray(frames.step) <= above[-1] + every
    displacement = np.linalg.norm(np.asarray(frames.displacement)[in_contact], axis=-1).max()
    return dict(material=mat.name, velocity=velocity, law=law.kind, time=result.times, force=force,
                peak_force=float(force.max()), duration=pulse_duration(force, result.dt),
                dissipated=float(energy[-1, 2]), rebound_speed=float(result.observables.flat_velocity[1]),
                particles=lattice.n_particles, dt=result.dt, steps=result.steps,
                max_displacement=float(displacement / lattice.radius.max()),
                peak_force_map=np.asarray(result.observables.peak_force), lattice=lattice)


def extent_series(mat="brass260", velocity: float = 3.0) -> list[dict]:
    """Peak force and duration against the sample's lateral extent (plastic law)."""
    rows = []
    for cells, periodic in ((10, False), (14, False), (18, False), (14, True)):
        r = drop_tower(mat, velocity, cells=cells, periodic=periodic)
        rows.append(dict(cells=cells, periodic=periodic, peak_force=r["peak_force"], duration=r["duration"],
                         max_displacement=r["max_displacement"]))
    return rows
