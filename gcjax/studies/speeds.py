"""Higher impact speeds (seed section 5: "much higher impact velocities"): how fast a sphere can strike a
crystal before the contact law's range check stops the run (an overlap beyond 0.5 r*, the rollout's error
code 2), per material.

Scene (:func:`gcjax.studies.impact.impact_scene`): a sphere of the crystal's material strikes head on the
top-centre sphere of a free-sided ``rows`` x ``width`` hexagonal crystal of that material on a fixed base,
plastic law by default; its contacts come from a :class:`gcjax.NeighbourList` (at these speeds the struck
spheres are driven into new neighbours). One compiled rollout serves every speed of a material: the speed
is a traced factor on the initial velocities (``make_rollout``'s ``speed_scale``) and dt follows it (the
stability limit / 20 of the scene at that speed); each run lasts ``CONTACT_TIMES`` Hertz contact times of a
free pair at the reference speed, which covers the striker's first compression, where the largest overlap
of the run occurs.

Per speed: ``peak_overlap_ratio`` = max over the run and all contacts of delta / (0.5 r*) (>= 1 stops the
run), whether it stopped and the message it stopped with, the striker's peak contact force and how often
the neighbour list was rebuilt. The stop speed is bracketed to ``tolerance`` by a secant search on
log(ratio) against log(speed) from the closed-form estimate for two free spheres meeting head on,
v = 2 sqrt(W_load(0.5 r*) / m) (:func:`pair_stop_speed`; the crystal behind the struck sphere changes it by
a factor of order one); runs at fixed fractions ``CURVE`` of that estimate trace the ratio below it, and
where it crosses 0.2 (0.1 r*, the law's stated range of validity) is interpolated (log-log) and reported
beside the free pair's speed for 0.1 r* (:func:`gcjax._validity.validity_limits`).
"""

from __future__ import annotations

import math

import jax
import numpy as np

from .._collision import hertz_contact_time
from .._contact import ContactLaw, contact_parameters, loading_work
from .._materials import material, sphere_mass
from .._neighbours import NeighbourList
from .._rollout import DEFAULT_SAFETY, ERROR_CODES, Observe, make_rollout, stability_limit
from .._validity import validity_limits
from .impact import RADIUS, impact_scene

__all__ = ["pair_stop_speed", "stop_speed", "stop_speeds", "MATERIALS", "STOP_OVERLAP"]

MATERIALS = ("ss440c", "ss302", "al2017", "brass260")
STOP_OVERLAP = 0.5  # delta / r* where the range check stops a run (MAX_OVERLAP_RATIO of the rollout)
CONTACT_TIMES = 2.0  # run length in Hertz contact times of a free pair at the reference speed
MAX_RUNS = 14  # runs of the search before it gives up
CURVE = (0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.85)  # further runs at these fractions of the pair estimate
VALIDITY_RATIO = 0.2  # 0.1 r* / 0.5 r*: the law's stated range of validity on the range check's scale


def pair_stop_speed(name: str, *, radius: float = RADIUS, law: ContactLaw = ContactLaw()) -> float:
    """Relative speed (m/s) at which two free spheres of material ``name`` meeting head on reach 0.5 r*:
    m v^2 / 4 = W(0.5 r*), the loading work of the plastic law (0.4 k_H delta^2.5 for Hertz)."""
    mat = material(name)
    params = contact_parameters(mat, mat, radius, radius, constants=law.constants)
    delta = STOP_OVERLAP * float(params.effective_radius)
    work = (0.4 * float(params.hertz_coefficient) * delta ** 2.5 if law.kind == "hertz"
            else float(loading_work(delta, params)))
    return 2.0 * math.sqrt(work / float(sphere_mass(float(mat.density), radius)))


def _speed_runner(name, *, law, rows, width, reference):
    """``run(speed) -> dict`` of one impact at ``speed`` m/s, all speeds through one compiled rollout."""
    option = NeighbourList(skin=0.2)

    def scene_at(speed):
        return impact_scene(rows=rows, width=width, materials=(name,), striker_material=name, striker_speed=speed,
                            law=law, neighbour_list=option)

    scene = scene_at(reference)
    mat = material(name)
    params = contact_parameters(mat, mat, RADIUS, RADIUS, constants=law.constants)
    mass = float(sphere_mass(float(mat.density), RADIUS))
    duration = CONTACT_TIMES * hertz_contact_time(0.5 * mass, float(params.hertz_coefficient), reference)
    dt_reference = stability_limit(scene) / DEFAULT_SAFETY
    steps = int(math.ceil(duration / dt_reference))
    run = make_rollout(scene, steps=steps, dt=dt_reference, observe=Observe(peak_speed=False, flat_force=False))
    materials = scene.particle_material()
    compiled = jax.jit(lambda m, dt, scale: run(m, dt=dt, speed_scale=scale)).lower(materials, dt_reference,
                                                                                     1.0).compile()

    def at(speed):
        dt = stability_limit(scene_at(speed)) / DEFAULT_SAFETY
        obs = compiled(materials, dt, speed / reference)
        step, code, index = (int(x) for x in np.asarray(obs.error))
        row = dict(speed=float(speed), peak_overlap_ratio=float(obs.peak_overlap_ratio), stopped=bool(code),
                   striker_peak_force=float(np.asarray(obs.peak_force)[-1]), rebuilds=int(obs.rebuilds),
                   dt=float(dt), steps=steps)
        if code:
            pairs = np.asarray(obs.contact_pairs)
            where = f" at particles {pairs[0][index]}-{pairs[1][index]}" if code == 2 else ""
            row.update(stop_step=step, stop_code=code, stop_message=f"{ERROR_CODES[code]}{where}, step {step}")
        return row

    return at, steps


def _next_speed(runs, tolerance):
    """The next speed of the search: the power-law estimate of ratio = 1 from the two fastest runs that
    completed, kept inside the bracket; None once the bracket is narrower than ``tolerance``."""
    done = sorted((r for r in runs if not r["stopped"]), key=lambda r: r["speed"])
    stopped = sorted((r for r in runs if r["stopped"]), key=lambda r: r["speed"])
    low = done[-1]["speed"] if done else None
    high = stopped[0]["speed"] if stopped else None
    if low is not None and high is not None and high <= low * (1.0 + tolerance):
        return None
    if low is None:
        return high / 1.5
    slope = 1.0
    if len(done) >= 2 and done[-1]["peak_overlap_ratio"] > done[-2]["peak_overlap_ratio"] > 0:
        slope = math.log(done[-1]["peak_overlap_ratio"] / done[-2]["peak_overlap_ratio"]) / math.log(
            done[-1]["speed"] / done[-2]["speed"])
    estimate = low * done[-1]["peak_overlap_ratio"] ** (-1.0 / max(slope, 0.2))
    if high is None:
        return max(estimate * (1.0 + 0.5 * tolerance), low * (1.0 + tolerance))
    inside = low * (1.0 + 0.25 * tolerance) < estimate < high / (1.0 + 0.25 * tolerance)
    return estimate if inside else math.sqrt(low * high)


def stop_speed(name: str, *, law: ContactLaw = ContactLaw(), tolerance: float = 0.01, rows: int = 9,
               width: int = 15) -> dict:
    """The speed (m/s) of a head-on strike on the crystal of material ``name`` at which the range check
    stops the run, bracketed to ``tolerance`` (relative): ``speed_completed`` (the fastest run that
    completed) and ``speed_stopped`` (the slowest that stopped), with every run of the search."""
    if not (math.isfinite(tolerance) and 0 < tolerance < 1):
        raise ValueError(f"tolerance: got {tolerance!r}; use a relative bracket width in (0, 1), e.g. 0.01")
    pair = pair_stop_speed(name, law=law)
    at, steps = _speed_runner(name, law=law, rows=rows, width=width, reference=pair)
    runs = [at(pair)]
    for _ in range(MAX_RUNS - 1):
        speed = _next_speed(runs, tolerance)
        if speed is None:
            break
        runs.append(at(speed))
    searched = len(runs)
    if _next_speed(runs, tolerance) is not None:
        raise RuntimeError(f"{name}: the stop speed was not bracketed to {tolerance:g} in {len(runs)} runs; "
                           f"runs: {[(round(r['speed'], 2), r['stopped']) for r in runs]}")
    runs += [at(fraction * pair) for fraction in CURVE]
    done = [r for r in runs if not r["stopped"]]
    stopped = [r for r in runs if r["stopped"]]
    fastest = max(done, key=lambda r: r["speed"])
    first_stop = min(stopped, key=lambda r: r["speed"])
    validity = validity_limits(material(name), RADIUS, law)["pair_speed"]
    return dict(material=name, law=law.kind, rows=rows, width=width, steps=steps,
                speed_completed=fastest["speed"], speed_stopped=first_stop["speed"],
                pair_stop_speed=pair, validity_pair_speed=validity, validity_speed=_crossing(done, VALIDITY_RATIO),
                peak_overlap_ratio_completed=fastest["peak_overlap_ratio"],
                striker_peak_force=fastest["striker_peak_force"], rebuilds=fastest["rebuilds"],
                stop_message=first_stop["stop_message"], search_runs=searched,
                runs=sorted(runs, key=lambda r: r["speed"]))


def _crossing(runs, ratio):
    """Speed (m/s) where the completed ``runs`` cross ``ratio``, interpolated in log-log; None outside them."""
    runs = sorted(runs, key=lambda r: r["speed"])
    for a, b in zip(runs, runs[1:]):
        if a["peak_overlap_ratio"] <= ratio <= b["peak_overlap_ratio"]:
            t = math.log(ratio / a["peak_overlap_ratio"]) / math.log(b["peak_overlap_ratio"] / a["peak_overlap_ratio"])
            return a["speed"] * (b["speed"] / a["speed"]) ** t
    return None


def stop_speeds(materials=MATERIALS, **options) -> list[dict]:
    """:func:`stop_speed` of each material."""
    for name in materials:
        material(name)  # an unknown name is refused before anything runs
    return [stop_speed(name, **options) for name in materials]
