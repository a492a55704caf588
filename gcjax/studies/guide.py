"""Seed section 4.3, Fig. 4: the 30 degree stripe guide. 25 hexagonal rows of 15 spheres across a
periodic width, the 2 F_p drive of SS440c on the top row for 100 us; 10 rows of SS440c, then stripes of
alternating Al2017 and SS440c at 30 degrees to the drive axis.

The close-packed lines of the hexagonal crystal run at +-30 degrees to z, so each stripe is one such
line: sphere i of row k lies on line (i - k // 2) mod 15, and lines alternate Al2017 (even) and SS440c
(odd). With 15 lines across the periodic width, lines 14 and 0 are both even: one seam where two Al2017
lines meet. The stripes lean towards +x going down (+30 degrees).

The direction of motion in the striped region is one number: the momentum-weighted mean angle of the
particle velocities to the drive axis (positive towards +x, along the stripes), over the particles of
rows 10-24 and the frames between the wave's arrival at row 12 and at row 22 (arrival: 0.5 % of the
row's peak speed).
"""

from __future__ import annotations

import numpy as np

from .._analysis import momentum_weighted_angle, series_arrival_times
from .._contact import ContactLaw, contact_parameters
from .._lattice import hexagonal
from .._materials import material, sphere_mass
from .._rollout import Observe, default_time_step
from .._simulate import simulate_many
from .._scene import make_scene, wave_drive
from . import defaults_of

__all__ = ["stripe_layout", "guide_scene", "guide", "guides", "GUIDE_LAYERS", "GUIDE_WIDTH", "FIRST_STRIPED_ROW"]

GUIDE_LAYERS, GUIDE_WIDTH, FIRST_STRIPED_ROW = 25, 15, 10
WINDOW_ROWS = (12, 22)
RADIUS = 3.175e-3


def stripe_layout(lattice, first_row: int = FIRST_STRIPED_ROW, *, lines_per_stripe: int = 1) -> np.ndarray:
    """Material index per sphere: 0 = SS440c, 1 = Al2017 (stripes of ``lines_per_stripe`` close-packed
    lines, Al2017 first, from ``first_row`` on)."""
    width = int(round(lattice.box[0] / (2 * RADIUS)))
    row = lattice.layer
    column = np.rint((lattice.positions[:, 0] - RADIUS * (row % 2)) / (2 * RADIUS)).astype(int)
    line = (column - row // 2) % width
    return np.where((row >= first_row) & ((line // lines_per_stripe) % 2 == 0), 1, 0)


def guide_scene(*, law: ContactLaw = ContactLaw(), layers: int = GUIDE_LAYERS, width: int = GUIDE_WIDTH,
                layout=None):
    lattice = hexagonal(layers, width, radius=RADIUS)
    steel = material("ss440c")
    force = 2.0 * float(contact_parameters(steel, steel, RADIUS, RADIUS).force_p)
    layout = stripe_layout(lattice) if layout is None else layout
    return make_scene(lattice, ["ss440c", "al2017"], layout, law=law, loads=[wave_drive(lattice, force)])


def guide(*, law: ContactLaw = ContactLaw(), layers: int = GUIDE_LAYERS, width: int = GUIDE_WIDTH,
          duration: float = 2.6e-4, frames: int = 130, layout=None) -> dict:
    """Run the guide; returns the velocity angle (deg), the peak force per row (N) and the frames."""
    return guides([dict(law=law, layers=layers, width=width, duration=duration, frames=frames, layout=layout)])[0]


def guides(cases) -> list[dict]:
    """:func:`guide` of each case (a dict of its arguments), the runs side by side on the host devices
    (:func:`gcjax.simulate_many`); the same results as one :func:`guide` at a time."""
    runs = []
    for case in cases:
        case = {**defaults_of(guide), **case}
        scene = guide_scene(law=case["law"], layers=case["layers"], width=case["width"], layout=case["layout"])
        dt = default_time_step(scene)
        every = max(1, int(round(case["duration"] / dt / case["frames"])))
        runs.append((scene, dict(duration=case["duration"], dt=dt,
                                 observe=Observe(peak_force=True, layer_speed=True, frames_every=every))))
    return [_guide_result(scene, result) for (scene, _), result in zip(runs, simulate_many(runs))]


def _guide_result(scene, result) -> dict:
    """What :func:`guide` reports of a run of ``scene``: the velocity angle, the window, the peak forces."""
    lattice = scene.lattice
    obs = result.observables
    arrival = series_arrival_times(np.asarray(obs.layer_speed), result.dt, 0.005)
    frame_time = np.asarray(obs.frames.step) * result.dt
    lo, hi = (min(r, lattice.n_layers - 1) for r in WINDOW_ROWS)
    t0, t1 = arrival[lo], arrival[hi] if np.isfinite(arrival[hi]) else frame_time[-1]
    window = (frame_time >= t0) & (frame_time <= t1)
    region = lattice.layer >= FIRST_STRIPED_ROW
    mass = np.asarray(sphere_mass(np.asarray(scene.particle_material().density), lattice.radius))
    velocity = np.asarray(obs.frames.velocity)
    angle = momentum_weighted_angle(velocity[window][:, region], mass[region]) if window.any() else float("nan")
    peak = np.asarray(obs.peak_force)
    return dict(law=scene.law.kind, velocity_angle_deg=angle, window=(float(t0), float(t1)),
                peak_force_per_layer=np.array([peak[lattice.layer == k].max() for k in range(lattice.n_layers)]),
                peak_force=peak, layout=scene.layout.argmax(axis=1), lattice=lattice, frame_time=frame_time,
                frame_velocity=velocity, frame_displacement=np.asarray(obs.frames.displacement),
                frame_force=np.asarray(obs.frames.contact_force), arrival_times=arrival, dt=result.dt,
                steps=result.steps, mass=mass)
