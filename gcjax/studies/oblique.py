"""Oblique impacts (seed section 5: "the influence of oblique impacts"): a free-sided 2D hexagonal crystal
of SS440c on a fixed base (:func:`gcjax.studies.impact.impact_scene`, 13 rows x 25), struck on its top-centre
sphere by an SS440c sphere at 5 m/s, at ``angle_deg`` from straight down, tilted towards +x.

Per impact: the peak contact force on the striker (N, its largest in-step contact force); the impact
duration (s, from first touch to final separation, sampled every ``EVERY`` steps; the force has a second
hump where the struck spheres bounce back off their supports) and the number of separate contacts
within it (``contacts``); the
impulse the striker delivers, J = m_s (v_in - v_out) (N s; exact: the only forces on the striker are its
contacts), with its normal part J_z and its direction atan(J_x / -J_z) from -z (the crystal's momentum at
separation, the base pushing only along z); the impulse on the base over the run (N s; it includes the
crystal's own bounce off the base, not held down by gravity); and where the wave
lands on the base: the steering angle of the peak-force-weighted centroid of the base contacts
(:func:`gcjax.transmitted_angle`). The spheres are frictionless (normal forces only, DESIGN.md): the striker
keeps its tangential velocity except where a contact normal tilts, so it slides over the struck sphere
into its +x neighbour. Contacts are the striker's static bonds to the spheres within its capture distance
(``Striker.capture``); ``striker_travel`` reports how far it moved sideways while in contact (radii).
"""

from __future__ import annotations

import math

import numpy as np

from .._contact import ContactLaw
from .._design import transmitted_angle
from .._friction import Friction
from .._materials import sphere_mass
from .._rollout import Observe
from .._simulate import simulate_many
from . import defaults_of
from .impact import RADIUS, impact_scene

__all__ = ["oblique_impact", "oblique_impacts", "oblique_series", "ANGLES", "EVERY"]

ANGLES = (0.0, 15.0, 30.0, 45.0, 60.0)  # degrees from the surface normal
EVERY = 4  # steps between the samples of the striker's contact force
TARGETS = {"sphere": 0.0, "valley": RADIUS}  # the striker's offset along +x from the top-centre sphere, m


def oblique_impact(angle_deg: float, *, target: str = "valley", law: ContactLaw = ContactLaw(), speed: float = 5.0,
                   rows: int = 13, width: int = 25, duration: float = 1.5e-4, friction: float | None = None) -> dict:
    """One oblique impact on the top-centre ``target``: 'sphere' (on top of it) or 'valley' (between it and
    its +x neighbour, touching both); the measures of the module docstring. ``friction``: a Coulomb
    coefficient for every contact (:class:`gcjax.Friction`), or None (frictionless); with it the result adds
    the striker's final ``spin`` about y (rad/s)."""
    return oblique_impacts([dict(angle_deg=angle_deg, target=target, law=law, speed=speed, rows=rows, width=width,
                                 duration=duration, friction=friction)])[0]


def oblique_impacts(cases) -> list[dict]:
    """:func:`oblique_impact` of each case (a dict of its arguments), the runs side by side on the host devices
    (:func:`gcjax.simulate_many`); the same results as one :func:`oblique_impact` at a time (to round-off where
    runs of one structure share a compiled program)."""
    cases = [{**defaults_of(oblique_impact), **case} for case in cases]
    for case in cases:
        if case["target"] not in TARGETS:
            raise ValueError(f"target: got {case['target']!r}; use 'sphere' or 'valley'")
    scenes = [impact_scene(rows=case["rows"], width=case["width"], materials=("ss440c",), striker_speed=case["speed"],
                           striker_angle_deg=case["angle_deg"], striker_offset=TARGETS[case["target"]],
                           law=case["law"], friction=None if case["friction"] is None else Friction(case["friction"]))
              for case in cases]
    runs = simulate_many([(scene, dict(duration=case["duration"])) for case, scene in zip(cases, scenes)],
                         observe=Observe(peak_force=True, flat_contacts=True, frames_every=EVERY))
    return [_impact_result(case, scene, result) for case, scene, result in zip(cases, scenes, runs)]


def _impact_result(case, scene, result) -> dict:
    """What :func:`oblique_impact` reports of a run of ``scene``."""
    obs = result.observables
    speed = case["speed"]
    mass = float(sphere_mass(scene.materials[0].density, RADIUS))
    v_in = speed * scene.striker.direction()
    v_out = np.asarray(obs.velocity)[-1]
    delivered = mass * (v_in - v_out)
    force = np.asarray(obs.frames.contact_force)[:, -1]
    in_contact = np.flatnonzero(force > 0.01 * force.max())
    lateral = np.asarray(obs.frames.displacement)[in_contact[0]:in_contact[-1] + 1, -1, 0]
    base_angle = transmitted_angle(scene, weight="peak")
    return dict(angle_deg=float(case["angle_deg"]), target=case["target"], law=case["law"].kind, speed=speed,
                friction=case["friction"], spin=None if obs.spin is None else float(np.asarray(obs.spin)[-1, 1]),
                time=np.asarray(obs.frames.step) * result.dt,
                striker_force=force, peak_force=float(np.asarray(obs.peak_force)[-1]),
                **_contact_episodes(force, EVERY * result.dt),
                normal_impulse=float(-delivered[2]), delivered_impulse=delivered,
                impulse_angle_deg=math.degrees(math.atan2(delivered[0], -delivered[2])),
                base_impulse=float(np.sum(obs.flat_contact_impulse)),
                base_angle_deg=math.degrees(float(base_angle(obs, None, result.dt))),
                rebound_velocity=v_out, separated=bool(force[-1] == 0.0),
                striker_travel=float(np.ptp(lateral) / RADIUS),
                crystal_momentum=mass * np.sum(np.asarray(obs.velocity)[:-1], axis=0))  # uniform SS440c


def _contact_episodes(force, dt):
    """``duration`` (s): from the first sample where the striker touches the crystal (force > 0) to the
    last; ``contacts``: the separate episodes of touching within it (a sliding striker can leave a sphere
    and meet it, or its neighbour, again)."""
    touching = np.concatenate([[False], force > 0.0, [False]])
    starts, ends = np.flatnonzero(~touching[:-1] & touching[1:]), np.flatnonzero(touching[:-1] & ~touching[1:])
    return dict(duration=float((ends[-1] - starts[0]) * dt), contacts=len(starts))


def oblique_series(angles=ANGLES, *, laws=("plastic", "hertz"), targets=("valley", "sphere"), **options) -> list[dict]:
    """:func:`oblique_impact` for every target, law and angle (side by side: :func:`oblique_impacts`)."""
    for angle in angles:
        if not (math.isfinite(angle) and 0.0 <= angle < 90.0):
            raise ValueError(f"angles: got {angle!r}; an impact angle from the surface normal is in [0, 90) degrees")
    for target in targets:
        if target not in TARGETS:
            raise ValueError(f"targets: got {target!r}; use 'sphere' or 'valley'")
    return oblique_impacts([dict(options, angle_deg=angle, target=target, law=ContactLaw(kind=kind))
                            for target in targets for kind in laws for angle in angles])
