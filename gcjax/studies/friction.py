"""Oblique impacts with friction (issue 13 item 5), against LAMMPS: a sphere on a fixed rigid flat, and a sphere
on a free sphere at rest, touching at the start, struck at ``angle_deg`` from the line of centres (the flat's
normal), tilted towards +x: rebound speed, rebound angle (of the velocity from the normal) and spin of the
striking sphere, and the struck sphere's.

gcjax (RK4, its default dt) against LAMMPS (``pair_style granular`` / ``fix wall/gran granular`` with Hertz
normal force, ``tangential mindlin`` with the same k_t = 8 G* a and mu, no damping, velocity Verlet at
``LAMMPS_STEPS`` steps per contact time: converged to 1e-7). LAMMPS's wall takes the explicit Hertz and Mindlin
constants of a rigid flat (4/3 E/(1 - nu^2), 8 G/(2 - nu)), gcjax's flat being rigid; its pair
takes ``hertz/material`` (the mixed E*, G* are gcjax's). Beside them the rigid-body Coulomb answer for the
sphere on a flat (restitution 1): gross sliding where tan theta >= 7/2 mu (1 + e), v_t' = v_t - mu (1 + e) v_n,
R w = 5/2 mu (1 + e) v_n; else rolling, v_t' = R w = 5/7 v_t. Mindlin's compliance makes the tangential
velocity reverse below that angle (the contact point springs back), which rigid bodies cannot.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .._bench import _load_lammps
from .._collision import hertz_contact_time
from .._contact import ContactLaw, contact_parameters
from .._friction import Friction
from .._lattice import chain
from .._materials import material as get_material
from .._materials import sphere_mass
from .._simulate import simulate
from .._scene import base_flat, make_scene

__all__ = ["CASES", "ANGLES", "impact_scene", "rebound", "gcjax_rebound", "lammps_rebound", "rigid_rebound",
           "friction_study"]

CASES = ("flat", "sphere")
ANGLES = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0)  # degrees from the normal
CONTACT_TIMES = 3.0  # run length in Hertz contact times of the normal approach
LAMMPS_STEPS = 5000  # LAMMPS steps per contact time


def _velocity(angle_deg, speed):
    theta = math.radians(angle_deg)
    return [speed * math.sin(theta), 0.0, -speed * math.cos(theta)]


def _duration(case, name, speed, angle_deg):
    """CONTACT_TIMES Hertz contact times of the normal approach, s."""
    mat = get_material(name)
    radius = float(chain(1).radius[0])
    params = contact_parameters(mat, mat, radius, radius)
    mass = float(sphere_mass(mat.density, radius))
    reduced, coefficient = (0.5 * mass, float(params.hertz_coefficient)) if case == "sphere" else \
        (mass, 2.0 ** 1.5 * float(params.hertz_coefficient))  # F_wall(d) = F_pair(2 d)
    return CONTACT_TIMES * hertz_contact_time(reduced, coefficient, speed * math.cos(math.radians(angle_deg)))


def impact_scene(case: str, angle_deg: float, *, material: str = "ss440c", speed: float = 1.0,
                 coefficient: float = 0.3, law: ContactLaw = ContactLaw(kind="hertz"), torque_arm: str = "radius"):
    """The scene: 'flat' (one sphere on a fixed base) or 'sphere' (a sphere on a free sphere below it, chain(2));
    the striking sphere is particle 0."""
    if case not in CASES:
        raise ValueError(f"case: got {case!r}; use one of {', '.join(CASES)}")
    friction = Friction(coefficient, torque_arm=torque_arm)
    if case == "flat":
        lat = chain(1)
        return make_scene(lat, material, law=law, flats=[base_flat(lat)], velocity=[_velocity(angle_deg, speed)],
                          friction=friction)
    return make_scene(chain(2), material, law=law, velocity=[_velocity(angle_deg, speed), [0.0, 0.0, 0.0]],
                      friction=friction)


def rebound(velocity, spin) -> dict:
    """Speed (m/s), angle of the velocity from the z axis towards +x (deg, 0 along z either way) and spin about y
    (rad/s) of each sphere."""
    velocity, spin = np.asarray(velocity, float), np.asarray(spin, float)
    return dict(speed=np.linalg.norm(velocity, axis=-1).tolist(),
                angle_deg=np.degrees(np.arctan2(velocity[:, 0], np.abs(velocity[:, 2]))).tolist(),
                spin=spin[:, 1].tolist(), velocity=velocity.tolist())


def gcjax_rebound(case, angle_deg, *, material="ss440c", speed=1.0, coefficient=0.3,
                  law: ContactLaw = ContactLaw(kind="hertz"), torque_arm="radius") -> dict:
    """gcjax's rebound (:func:`rebound`) and the run's wall time (s, compilation included)."""
    start = time.perf_counter()
    scene = impact_scene(case, angle_deg, material=material, speed=speed, coefficient=coefficient, law=law,
                         torque_arm=torque_arm)
    obs = simulate(scene, duration=_duration(case, material, speed, angle_deg)).observables
    return dict(rebound(obs.velocity, obs.spin), seconds=time.perf_counter() - start)


def lammps_rebound(lammps, case, angle_deg, *, material="ss440c", speed=1.0, coefficient=0.3) -> dict:
    """LAMMPS's rebound (Hertz normal force, Mindlin tangential, no damping; module docstring)."""
    mat = get_material(material)
    modulus, poisson, density = float(mat.youngs_modulus), float(mat.poisson_ratio), float(mat.density)
    radius = float(chain(1).radius[0])
    duration = _duration(case, material, speed, angle_deg)
    steps = int(round(LAMMPS_STEPS * CONTACT_TIMES))
    dt = duration / steps
    lmp = lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
    box = 6 * radius
    commands = ["units si", "atom_style sphere", "atom_modify map array", "comm_modify vel yes", "boundary f f f",
                f"region cell block {-box!r} {box!r} {-box!r} {box!r} {-box!r} {box!r} units box",
                "create_box 1 cell", "create_atoms 1 single 0 0 0 units box"]
    if case == "sphere":
        commands.append(f"create_atoms 1 single 0 0 {-2 * radius!r} units box")
    commands += [f"set type 1 diameter {2 * radius!r}", f"set type 1 density {density!r}", "group striker id 1",
                 "velocity striker set {!r} {!r} {!r} units box".format(*_velocity(angle_deg, speed))]
    if case == "flat":  # a rigid flat: E* = E / (1 - nu^2), G* = G / (2 - nu), G = E / (2 (1 + nu))
        normal = 4.0 / 3.0 * modulus / (1.0 - poisson ** 2)
        tangential = 8.0 * modulus / (2.0 * (1.0 + poisson) * (2.0 - poisson))
        commands += ["pair_style zero {!r}".format(2 * radius), "pair_coeff * *",
                     f"fix wall all wall/gran granular hertz {normal!r} 0.0 damping velocity tangential mindlin "
                     f"{tangential!r} 0.0 {coefficient!r} zplane {-radius!r} NULL"]
    else:
        commands += ["pair_style granular",
                     f"pair_coeff * * hertz/material {modulus!r} 0.0 {poisson!r} tangential mindlin NULL 0.0 "
                     f"{coefficient!r}",
                     f"neighbor {0.2 * radius!r} bin", "neigh_modify delay 0 every 1 check yes"]
    start = time.perf_counter()
    lmp.commands_list(commands + ["fix integrate all nve/sphere", f"timestep {dt!r}", f"run {steps}"])
    seconds = time.perf_counter() - start
    n = 1 if case == "flat" else 2
    order = np.argsort(lmp.numpy.extract_atom("id")[:n])
    velocity = np.array(lmp.numpy.extract_atom("v")[:n][order])
    spin = np.array(lmp.numpy.extract_atom("omega")[:n][order])
    lmp.close()
    return dict(rebound(velocity, spin), seconds=seconds, dt=dt)


def rigid_rebound(angle_deg, *, speed=1.0, coefficient=0.3, restitution=1.0, radius=None) -> dict:
    """Rigid-body Coulomb rebound of a sphere on a flat (module docstring): speed, angle, spin."""
    radius = float(chain(1).radius[0]) if radius is None else radius
    theta = math.radians(angle_deg)
    normal, tangential = speed * math.cos(theta), speed * math.sin(theta)
    if math.tan(theta) >= 3.5 * coefficient * (1.0 + restitution):
        out, spin = tangential - coefficient * (1.0 + restitution) * normal, \
            2.5 * coefficient * (1.0 + restitution) * normal / radius
    else:
        out = 5.0 / 7.0 * tangential
        spin = out / radius
    return rebound([[out, 0.0, restitution * normal]], [[0.0, spin, 0.0]])


def _difference(ours, reference, key, scale):
    """Largest |ours - reference| of ``key`` over the spheres, relative to ``scale``."""
    return float(np.max(np.abs(np.subtract(ours[key], reference[key]))) / scale)


def _differences(ours, reference, speed, angle, radius):
    """Speed against the impact speed, angle in degrees, spin against the rolling spin v sin(theta) / R, and the
    striker's spin against its own."""
    rolling = max(speed * math.sin(math.radians(angle)) / radius, 1e-12)
    return dict(speed=_difference(ours, reference, "speed", speed),
                angle_deg=_difference(ours, reference, "angle_deg", 1.0),
                spin=_difference(ours, reference, "spin", rolling),
                striker_spin=abs(ours["spin"][0] / reference["spin"][0] - 1.0))


def friction_study(angles=ANGLES, *, material="ss440c", speed=1.0, coefficient=0.3, plastic=True) -> dict:
    """Every case and angle in gcjax (Hertz; plastic too if ``plastic``) and LAMMPS (if its module loads):
    ``rows`` with both rebounds and the relative differences (speed and spin against the striker's speed and
    its rolling spin v / R at that angle, the angle in degrees), and the largest differences per case."""
    lammps = _load_lammps()
    radius = float(chain(1).radius[0])
    rows = []
    for case in CASES:
        for angle in angles:
            options = dict(material=material, speed=speed, coefficient=coefficient)
            row = dict(case=case, angle_deg=float(angle), hertz=gcjax_rebound(case, angle, **options))
            if plastic:
                row["plastic"] = gcjax_rebound(case, angle, law=ContactLaw(), **options)
            if case == "flat":
                row["rigid"] = rigid_rebound(angle, speed=speed, coefficient=coefficient, radius=radius)
            if lammps is not None:
                reference = lammps_rebound(lammps, case, angle, **options)
                row["lammps"] = reference
                row["difference"] = _differences(row["hertz"], reference, speed, angle, radius)
                if case == "sphere":  # LAMMPS's own torque arm R - delta/2: the same equations
                    row["hertz_lammps_arm"] = gcjax_rebound(case, angle, torque_arm="lammps", **options)
                    row["difference_lammps_arm"] = _differences(row["hertz_lammps_arm"], reference, speed, angle,
                                                                radius)
            rows.append(row)
    summary = {}
    if lammps is not None:
        for case, key in (("flat", "difference"), ("sphere", "difference"), ("sphere", "difference_lammps_arm")):
            picked = [r[key] for r in rows if r["case"] == case]
            summary[case + ("" if key == "difference" else ", LAMMPS's torque arm")] = {
                field: max(d[field] for d in picked) for field in picked[0]}
    return dict(material=material, speed=speed, coefficient=coefficient, lammps=lammps is not None, rows=rows,
                largest_difference=summary)
