"""Design studies (``design/``): a study file names a kind and its parameters; this module builds the
design problem, runs the optax loop and compares the result with baseline layouts, all re-simulated with
hard materials and the exact (unsmoothed) law.

Study files (TOML)::

    [study]
    kind = "stripe_guide"     # | "protect" | "graded_chain" | "steer" | "shield" | "plate"
    iterations = 12
    learning_rate = 0.3
    sharpness = [1.0, 8.0]    # projection sharpness, raised geometrically over the iterations
    smoothing = 0.02          # smooth-switch width of the contact law while optimising
    [parameters]              # kind-specific, see the builders below
"""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
import time
import tomllib
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._contact import ContactLaw, contact_parameters
from .._design import (Design, base_patch, flat_peak_force, mass_penalty, optimize, patch_peak_force, steering_angle,
                       transmitted_angle)
from .._lattice import chain, hexagonal
from .._materials import material, mix_materials, sphere_mass
from .._rollout import Observe, default_time_step, make_rollout
from .._simulate import _loops_over_members
from .._scene import base_flat, make_scene, wave_drive
from .guide import FIRST_STRIPED_ROW, guide_scene, stripe_layout
from .impact import RADIUS, hand_layouts, impact_metrics, impact_scene, plate_layouts, plate_scene

__all__ = ["Problem", "load_study", "run_study", "cli_summary", "STUDY_KINDS"]


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """A design problem: the design, its objective, the rollout settings and baseline layouts."""

    design: Design
    objective: Callable
    steps: int
    dt: float
    observe: Observe
    baselines: dict  # name -> material index per particle
    penalties: tuple = ()
    baseline: str | None = None  # the baseline the study compares against
    initial: np.ndarray | None = None  # layout the logits start from (None: uniform mixture)
    notes: dict = dataclasses.field(default_factory=dict)
    barrier: float = 0.0  # objective units: + barrier * relu(peak overlap ratio - 0.8)^2 keeps designs in range
    metrics: Callable | None = None  # (observables, mass, dt) -> dict of named physical measures
    mass_budget: float | None = None  # kg (Design.mass): heavier hard layouts are infeasible
    variants: Callable | None = None  # () -> {name: Problem}: the same design in changed scenes (robustness)

    def loss(self, law: ContactLaw, *, checkpoint: str = "sqrt"):
        """``loss(logits, sharpness)``: the objective of the soft design under ``law`` plus penalties."""
        scene = self.design.scene.replace(law=law)
        run = make_rollout(scene, steps=self.steps, dt=self.dt, observe=self.observe, checkpoint=checkpoint)

        def loss(logits, sharpness):
            observables = run(self.design.material(logits, sharpness))
            value = self.objective(observables, self.design.particle_mass(logits, sharpness), self.dt)
            # a design whose contacts leave the law's range stops the rollout (the state freezes, which
            # would look like perfect protection): keep the optimiser away from that edge
            value = value + self.barrier * jnp.maximum(observables.peak_overlap_ratio - 0.8, 0.0) ** 2
            return value + sum(p(logits, sharpness) for p in self.penalties)

        return loss

    def evaluator(self, batch: int):
        """``evaluate(layouts)``: (batch, N) hard layouts -> dict of (batch,) numpy arrays: ``objective`` (no
        penalty), ``ok`` (the run finished in the law's range), ``feasible`` (ok and within the mass budget),
        ``search`` (the objective, inf where not feasible) and the problem's metrics. Exact law, one
        compiled program: a loop over the layouts (``lax.map``) where the compiled bond kernel runs, else
        ``vmap``. A vmapped batch of bond-table scenes runs 1.5-1.7x slower on this 2-core CPU than the same
        members one after another (8 layouts, 2026-12-18: protect 2.52 against 1.52 s, plate_2d 0.25 against
        0.15 s, steer 0.79 against 0.52 s, objectives equal to 7e-15)."""
        scene = self.design.scene.replace(law=dataclasses.replace(self.design.scene.law, smoothing=0.0))
        run = make_rollout(scene, steps=self.steps, dt=self.dt, observe=self.observe)
        materials = list(scene.materials)
        eye = np.eye(len(materials))

        def one(weights):
            mass = sphere_mass(mix_materials(materials, weights).density, scene.lattice.radius)
            observables = run(mix_materials(materials, weights))
            measures = {} if self.metrics is None else self.metrics(observables, mass, self.dt)
            return dict(objective=self.objective(observables, mass, self.dt), code=observables.error[1],
                        total_mass=jnp.sum(mass), **measures)

        compiled = jax.jit((lambda w: jax.lax.map(one, w)) if _loops_over_members(run) else jax.vmap(one))

        def evaluate(layouts):
            layouts = np.asarray(layouts)
            if layouts.shape[0] != batch:
                raise ValueError(f"evaluate: got {layouts.shape[0]} layouts for a batch of {batch}")
            out = {k: np.asarray(v) for k, v in compiled(jnp.asarray(eye[layouts])).items()}
            out["ok"] = out.pop("code") == 0
            within = np.ones(batch, bool) if self.mass_budget is None else \
                out["total_mass"] <= self.mass_budget * (1 + 1e-12)
            out["feasible"] = out["ok"] & within
            out["search"] = np.where(out["feasible"], out["objective"], np.inf)
            return out

        return evaluate

    def hard_objectives(self, layouts: dict, *, metrics: bool = False) -> dict:
        """Objective (no penalty) of each hard layout with the exact law: one compiled program (:meth:`evaluator`).
        A layout whose run stopped (overlap beyond the law's range, non-finite state) gets None. With
        ``metrics``: name -> dict of the objective, the metrics and feasibility."""
        names = list(layouts)
        out = self.evaluator(len(names))(np.stack([layouts[name] for name in names]))
        if not metrics:
            return {name: (float(out["objective"][k]) if out["ok"][k] else None) for k, name in enumerate(names)}
        return {name: {key: _plain(v[k]) for key, v in out.items()} for k, name in enumerate(names)}


def _plain(value):
    """A JSON value: bool, float, None for a non-finite float, a list for an array."""
    value = np.asarray(value)
    if value.ndim:
        return [_plain(v) for v in value]
    if value.dtype == bool:
        return bool(value)
    return float(value) if np.isfinite(value) else None


# ------------------------------------------------------------------------------------------ studies

def stripe_guide_problem(*, layers: int = 25, width: int = 15, duration: float = 1.1e-4, frames: int = 60,
                         target_deg: float = 30.0, window=(4.8e-5, 1.0e-4), smoothing: float = 0.02) -> Problem:
    """Steer the wave: the seed's 25 x 15 scene, rows 10-24 free (SS440c or Al2017), the momentum-weighted
    velocity direction of rows 10-24 between ``window`` (s; the arrival at rows 12 and 22 in the seed's
    striped layout) towards ``target_deg``. Baselines: the seed's stripes, uniform SS440c, uniform Al2017."""
    scene = guide_scene(law=ContactLaw(smoothing=smoothing), layers=layers, width=width)
    lattice = scene.lattice
    free = lattice.layer >= FIRST_STRIPED_ROW
    dt = default_time_step(scene)
    steps = int(math.ceil(duration / dt))
    observe = Observe(peak_force=False, peak_speed=False, flat_force=False,
                      frames_every=max(1, steps // frames))
    objective = steering_angle(free, window, target_deg=target_deg)
    stripes = stripe_layout(lattice)
    baselines = {"seed stripes": stripes, "uniform SS440c": np.zeros(lattice.n_particles, int),
                 "uniform Al2017": np.where(free, 1, 0)}
    return Problem(Design(scene, free), objective, steps, dt, observe, baselines, baseline="seed stripes",
                   initial=stripes, notes=dict(target_deg=target_deg, window=list(window)), barrier=10.0)


def protect_problem(*, layers: int = 16, width: int = 8, duration: float = 3e-4, smoothing: float = 0.02,
                    temperature: float = 50.0, mass_weight: float = 3.0, drive_material: str = "al2017") -> Problem:
    """Protect the base: a 2D crystal on a fixed base flat, the 2 F_p drive of ``drive_material`` on the
    top row for 100 us; all rows below the first 3 free (SS440c or Al2017); minimise the smooth maximum of
    the force on the base (temperature in N) with the total mass held to that of 30 degree stripes.
    (The seed's 2 F_p SS440c drive pushes SS440c-Al2017 contacts beyond the law's range, delta > 0.5 r*,
    when Al2017 sits three rows under the impact; the Al2017 drive keeps every layout in range.)"""
    lattice = hexagonal(layers, width)
    driver = material(drive_material)
    force = 2.0 * float(contact_parameters(driver, driver, 3.175e-3, 3.175e-3).force_p)
    free = lattice.layer >= 3
    stripes = stripe_layout(lattice, first_row=3)
    scene = make_scene(lattice, ["ss440c", "al2017"], stripes, law=ContactLaw(smoothing=smoothing),
                       flats=[base_flat(lattice)], loads=[wave_drive(lattice, force)])
    design = Design(scene, free)
    dt = default_time_step(scene)
    steps = int(math.ceil(duration / dt))
    observe = Observe(peak_force=False, peak_speed=False, flat_force=True)
    target = float(design.mass(design.logits_of(stripes)))
    baselines = {"stripes": stripes, "uniform SS440c": np.zeros(lattice.n_particles, int),
                 "uniform Al2017": np.where(free, 1, 0)}
    return Problem(design, flat_peak_force(0, temperature=temperature), steps, dt, observe, baselines,
                   penalties=(mass_penalty(design, target, weight=mass_weight * 1e4),), baseline="stripes",
                   initial=stripes, notes=dict(mass_budget_kg=target, temperature_N=temperature), barrier=1e6)


def graded_chain_problem(*, beads: int = 50, materials=("ss440c", "ss302", "brass260", "al2017"),
                         striker_speed: float = 2.0, duration: float = 1.5e-3, smoothing: float = 0.02,
                         temperature: float = 20.0, objective: str = "smooth_max", dt_factor: float = 1.0) -> Problem:
    """A chain of ``beads`` spheres on a wall (fixed flat at the far end), struck at ``striker_speed`` by an
    SS440c sphere moving into bead 0; beads 1.. free over ``materials``; minimise the peak force on the wall:
    ``objective = "peak"`` the largest force of the wall contact (at the in-step peak overlap, from
    ``Observe(flat_contacts=True)``), ``"smooth_max"`` the smooth maximum over the steps of the wall force
    (temperature in N; it exceeds the maximum by up to temperature x log(steps), which dominates when the
    peak is not far above the temperature). Baselines: each uniform chain (bead 0 SS440c), graded stiff to
    soft. Metrics: ``wall_peak_force`` (N) and the chain's ``mass`` (kg, striker excluded). Robustness variants
    (``objective = "peak"``): striker speed x0.8 and x1.2, dt / 2 (a chain has no other impact point)."""
    if objective not in ("peak", "smooth_max"):
        raise ValueError(f"objective: got {objective!r}; use 'peak' or 'smooth_max'")
    lattice = chain(beads + 1)  # bead 0 is the striker
    velocity = np.zeros((beads + 1, 3))
    velocity[0, 2] = -striker_speed
    scene = make_scene(lattice, list(materials), np.zeros(beads + 1, int), law=ContactLaw(smoothing=smoothing),
                       flats=[base_flat(lattice)], velocity=velocity)
    free = np.arange(beads + 1) >= 1
    dt = default_time_step(scene) * dt_factor
    steps = int(math.ceil(duration / dt))
    baselines = {f"uniform {name}": np.where(free, k, 0) for k, name in enumerate(materials)}
    graded = np.zeros(beads + 1, int)  # stiff, heavy near the impact; soft, light near the wall
    graded[1:] = np.minimum(np.arange(beads) * len(materials) // beads, len(materials) - 1)
    baselines["graded (stiff to soft)"] = graded
    if objective == "smooth_max":  # the study file of design/graded_chain before 2026-12-16, kept reproducible
        observe = Observe(peak_force=False, peak_speed=False, flat_force=True)
        return Problem(Design(scene, free), flat_peak_force(0, temperature=temperature), steps, dt, observe,
                       baselines, baseline="uniform ss440c", notes=dict(temperature_N=temperature), barrier=1e5)
    observe = Observe(peak_force=False, peak_speed=False, flat_force=False, flat_contacts=True)

    def wall_peak(observables, mass, dt):
        return observables.flat_contact_peak_force[0]  # the one sphere-wall contact: the last bead

    def metrics(observables, mass, dt):
        return dict(wall_peak_force=wall_peak(observables, mass, dt), mass=jnp.sum(mass[1:]))

    parameters = dict(beads=beads, materials=materials, striker_speed=striker_speed, duration=duration,
                      smoothing=smoothing, objective=objective, dt_factor=dt_factor)

    def variants():
        changed = {f"speed x{f:g}": dict(striker_speed=striker_speed * f) for f in (0.8, 1.2)}
        changed["dt / 2"] = dict(dt_factor=dt_factor / 2)
        return {name: graded_chain_problem(**{**parameters, **change}) for name, change in changed.items()}

    return Problem(Design(scene, free), wall_peak, steps, dt, observe, baselines, baseline="uniform ss440c",
                   notes=dict(striker_speed=striker_speed, objective="peak"), barrier=1e5, metrics=metrics,
                   variants=variants)


def _impact_problem(objective_of, *, scene, frozen_rows, duration, striker_speed, shift, dt_factor,
                    patch_half_width, mass_budget: str | None, barrier, notes, builder, parameters,
                    layouts=hand_layouts, initial="30 deg stripes"):
    """The common part of the localized-impact studies (:mod:`gcjax.studies.impact`): ``scene`` has its
    striker last; the layers below ``frozen_rows`` are free; ``layouts(scene, free)`` gives the baselines,
    ``initial`` names the one start 0 leans to, ``mass_budget`` the one whose mass bounds the design."""
    n = scene.n_particles
    free = (scene.lattice.layer > frozen_rows) & (np.arange(n) < n - 1)  # layer 0 is the striker
    design = Design(scene, free)
    dt = default_time_step(scene) * dt_factor
    steps = int(math.ceil(duration / dt))
    baselines = layouts(scene, free)
    budget = None if mass_budget is None else float(design.mass(design.logits_of(baselines[mass_budget])))
    penalties = () if budget is None else (mass_penalty(design, budget, weight=1e4, upper=True),)

    def variants():
        changed = {f"speed x{f:g}": dict(striker_speed=striker_speed * f) for f in (0.8, 1.2)}
        changed.update({f"impact shifted {d:+d} sphere": dict(shift=shift + d) for d in (-1, 1)})
        changed["dt / 2"] = dict(dt_factor=dt_factor / 2)
        return {name: builder(**{**parameters, **change}) for name, change in changed.items()}

    observe = Observe(peak_force=False, peak_speed=False, flat_force=False, flat_contacts=True)
    return Problem(design, objective_of(scene), steps, dt, observe, baselines, penalties=penalties,
                   baseline="uniform SS440c", initial=baselines[initial],
                   notes=dict(notes, mass_budget_kg=budget, striker_speed=striker_speed, frozen_rows=frozen_rows,
                              duration=duration, particles=n - 1, steps=steps),
                   barrier=barrier, metrics=impact_metrics(scene, patch_half_width=patch_half_width),
                   mass_budget=budget, variants=variants)


def _patch_objective(patch_half_width, temperature):
    """``objective_of(scene)``: the smooth maximum of the peak forces on the base patch under the impact."""
    return lambda scene: patch_peak_force(base_patch(scene, half_width=patch_half_width), temperature=temperature)


def steer_problem(*, rows: int = 13, width: int = 25, frozen_rows: int = 2, duration: float = 1.5e-4,
                  striker_speed: float = 5.0, smoothing: float = 0.02, shift: int = 0, dt_factor: float = 1.0,
                  weight: str = "peak") -> Problem:
    """Steer a localized impact: a free-sided ``rows`` x ``width`` crystal on a fixed base, an SS440c striker
    sphere at ``striker_speed`` on the top centre, the rows below ``frozen_rows`` free (SS440c or Al2017);
    maximise the steering angle of what reaches the base (``weight``: per-sphere peak force or impulse),
    i.e. minimise minus the angle in degrees. Baselines: uniform, the 30 degree stripes, hand-made layouts."""
    parameters = dict(rows=rows, width=width, frozen_rows=frozen_rows, duration=duration, striker_speed=striker_speed,
                      smoothing=smoothing, shift=shift, dt_factor=dt_factor, weight=weight)

    def objective_of(scene):
        angle = transmitted_angle(scene, weight=weight)
        return lambda observables, mass, dt: -jnp.degrees(angle(observables, mass, dt))

    scene = impact_scene(rows=rows, width=width, striker_speed=striker_speed, shift=shift,
                         law=ContactLaw(smoothing=smoothing))
    return _impact_problem(objective_of, scene=scene, frozen_rows=frozen_rows, duration=duration,
                           striker_speed=striker_speed, shift=shift, dt_factor=dt_factor,
                           patch_half_width=4.5 * RADIUS, mass_budget=None, barrier=1e3,
                           notes=dict(target_deg=30.0, weight=weight, rows=rows, width=width), builder=steer_problem,
                           parameters=parameters)


def shield_problem(*, rows: int = 13, width: int = 25, frozen_rows: int = 2, duration: float = 1.5e-4,
                   striker_speed: float = 5.0, smoothing: float = 0.02, shift: int = 0, dt_factor: float = 1.0,
                   patch_half_width: float = 4.5 * RADIUS, temperature: float = 2.0) -> Problem:
    """Shield a patch of the base: the scene of :func:`steer_problem`; minimise the smooth maximum
    (``temperature`` in N) of the peak forces on the base spheres within ``patch_half_width`` (m) of the
    point under the impact, with the crystal no heavier than the 30 degree stripes (a penalty while
    optimising, a hard constraint on the reported layouts)."""
    parameters = dict(rows=rows, width=width, frozen_rows=frozen_rows, duration=duration, striker_speed=striker_speed,
                      smoothing=smoothing, shift=shift, dt_factor=dt_factor, patch_half_width=patch_half_width,
                      temperature=temperature)

    scene = impact_scene(rows=rows, width=width, striker_speed=striker_speed, shift=shift,
                         law=ContactLaw(smoothing=smoothing))
    return _impact_problem(_patch_objective(patch_half_width, temperature), scene=scene, frozen_rows=frozen_rows,
                           duration=duration, striker_speed=striker_speed, shift=shift, dt_factor=dt_factor,
                           patch_half_width=patch_half_width, mass_budget="30 deg stripes", barrier=1e4,
                           notes=dict(target_ratio=0.5, temperature_N=temperature, rows=rows, width=width),
                           builder=shield_problem, parameters=parameters)


def plate_problem(*, dimension: int = 3, layers: int = 7, nx: int = 9, ny: int = 10, frozen_layers: int = 1,
                  duration: float = 8e-5, striker_speed: float = 5.0, smoothing: float = 0.02, shift: int = 0,
                  dt_factor: float = 1.0, patch_half_width: float = 4.5 * RADIUS, temperature: float = 2.0) -> Problem:
    """Shield the centre of the base of a plate (:func:`gcjax.studies.impact.plate_scene`: an HCP plate with
    free sides, ``dimension`` 3, or its 2D hexagonal analogue, ``dimension`` 2) struck by an SS440c sphere at
    ``striker_speed`` over the centre: minimise the smooth maximum (``temperature``, N) of the peak forces on
    the base spheres within ``patch_half_width`` (m, radially) of the point under the impact, the layers below
    ``frozen_layers`` free between SS440c and Al2017, no heavier than the 30 degree slabs
    (:func:`gcjax.studies.impact.plate_layouts`)."""
    parameters = dict(dimension=dimension, layers=layers, nx=nx, ny=ny, frozen_layers=frozen_layers, duration=duration,
                      striker_speed=striker_speed, smoothing=smoothing, shift=shift, dt_factor=dt_factor,
                      patch_half_width=patch_half_width, temperature=temperature)
    scene = plate_scene(dimension=dimension, layers=layers, nx=nx, ny=ny, striker_speed=striker_speed, shift=shift,
                        law=ContactLaw(smoothing=smoothing))

    return _impact_problem(_patch_objective(patch_half_width, temperature), scene=scene, frozen_rows=frozen_layers,
                           duration=duration, striker_speed=striker_speed, shift=shift, dt_factor=dt_factor,
                           patch_half_width=patch_half_width, mass_budget="30 deg slabs", barrier=1e4,
                           notes=dict(target_ratio=0.5, temperature_N=temperature, dimension=dimension,
                                      layers=layers, nx=nx, ny=ny if dimension == 3 else None),
                           builder=plate_problem, parameters=parameters, layouts=plate_layouts,
                           initial="30 deg slabs")


STUDY_KINDS = {"stripe_guide": stripe_guide_problem, "protect": protect_problem,
               "graded_chain": graded_chain_problem, "steer": steer_problem, "shield": shield_problem,
               "plate": plate_problem}


_STUDY_KEYS = {"kind": str, "name": str, "iterations": int, "learning_rate": float, "sharpness": list,
               "smoothing": float, "starts": int, "max_iterations": int, "tolerance": float, "polish_rounds": int,
               "population": int, "gradient_free": bool, "robustness": bool, "seed": int}


def load_study(path):
    """(problem, settings) from a study file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"study file {str(path)!r} does not exist")
    data = tomllib.loads(path.read_text())
    study = data.get("study", {})
    kind = study.get("kind")
    if kind not in STUDY_KINDS:
        raise ValueError(f"[study] kind: got {kind!r}; use one of {', '.join(STUDY_KINDS)}")
    unknown = set(study) - set(_STUDY_KEYS)
    if unknown:
        raise ValueError(f"[study]: unknown key {sorted(unknown)[0]!r}; known keys: {', '.join(_STUDY_KEYS)}")
    for key, value in study.items():
        expected = _STUDY_KEYS[key]
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        ok = {float: number, int: number and isinstance(value, int)}.get(expected, isinstance(value, expected))
        if not ok:
            raise ValueError(f"[study] {key}: got {value!r}; expected a {expected.__name__}")
    parameters = dict(data.get("parameters", {}))
    if "smoothing" in study:
        parameters["smoothing"] = float(study["smoothing"])
    try:
        problem = STUDY_KINDS[kind](**parameters)
    except TypeError as error:
        raise ValueError(f"[parameters]: {error}") from None
    settings = dict(iterations=int(study.get("iterations", 10)), learning_rate=float(study.get("learning_rate", 0.2)),
                    sharpness=tuple(float(x) for x in study.get("sharpness", (1.0, 8.0))), kind=kind,
                    name=study.get("name", path.parent.name), starts=int(study.get("starts", 1)),
                    max_iterations=study.get("max_iterations"), tolerance=study.get("tolerance"),
                    polish_rounds=int(study.get("polish_rounds", 0)), population=int(study.get("population", 16)),
                    gradient_free=bool(study.get("gradient_free", False)),
                    robustness=bool(study.get("robustness", False)), seed=int(study.get("seed", 0)))
    for key in ("starts", "population"):
        if settings[key] < 1:
            raise ValueError(f"[study] {key}: got {settings[key]}; use at least 1")
    if (settings["polish_rounds"] or settings["gradient_free"]) and settings["starts"] < 2:
        raise ValueError("[study] starts: polish_rounds and gradient_free use the multi-start loop; set starts >= 2")
    return problem, settings


def _multi_start_logits(problem, starts: int, seed: int):
    """Start 0 leans towards the problem's initial layout; the others are random (normal logits, std 1): the
    symmetry of the scene is broken by the draws, not only by round-off."""
    design = problem.design
    first = design.initial_logits(problem.initial, strength=1.0, seed=seed)
    rng = np.random.default_rng(seed + 1)
    others = rng.normal(size=(starts - 1,) + first.shape)
    return jnp.concatenate([first[None], jnp.asarray(others)])


def _polish(problem, layout, grad_at, evaluate, *, rounds: int, candidates: int, progress, began: float) -> tuple:
    """Discrete polish of a hard layout: single-sphere flips ranked by the gradient of the soft loss at the
    layout (the predicted change g_pb - g_pa of flipping sphere p from a to b), the ``candidates`` best
    re-simulated hard in one batch, the best accepted only if it improves the hard objective (feasible);
    stops when no candidate improves. Returns (layout, trace of dicts; ``elapsed`` is seconds since ``began``)."""
    free = np.flatnonzero(problem.design.free)
    current = evaluate(np.repeat(layout[None], candidates, axis=0))["search"][0]
    trace = []
    for round_ in range(rounds):
        grad, weights = grad_at(layout)
        gain = np.asarray(grad) / np.maximum(np.asarray(weights), 1e-12)  # ~ g_pb - g_pa for b != a
        gain[np.arange(len(free)), layout[free]] = np.inf
        order = np.argsort(gain, axis=None)[:candidates]
        flips = np.stack(np.unravel_index(order, gain.shape), axis=1)
        trial = np.repeat(layout[None], candidates, axis=0)
        trial[np.arange(candidates), free[flips[:, 0]]] = flips[:, 1]
        values = evaluate(trial)["search"]
        k = int(np.argmin(values))
        accepted = bool(values[k] < current)
        trace.append(dict(round=round_ + 1, best_candidate=float(values[k]), accepted=accepted,
                          objective=float(min(current, values[k])), elapsed=time.perf_counter() - began))
        progress(f"polish round {round_ + 1}: best flip {values[k]:.6g} against {current:.6g}"
                 f" ({'accepted' if accepted else 'rejected; stop'})")
        if not accepted:
            break
        layout, current = trial[k], values[k]
    return layout, trace


def _elapsed_before(checkpoint) -> float:
    """Seconds of optimisation recorded in ``checkpoint``'s history (0 without one)."""
    if checkpoint is None or not checkpoint.exists():
        return 0.0
    with open(checkpoint, "rb") as handle:
        history = pickle.load(handle)["history"]
    return float(history[-1].get("elapsed", 0.0)) if history else 0.0


def _optimise_multi_start(problem, settings, out, resume, progress):
    """Several starts in one vmapped program, the sharpness continuation, the hard objective of every start's
    projection after each iteration; then the discrete polish of the best hard layout."""
    design = problem.design
    starts = settings["starts"]
    loss = problem.loss(design.scene.law)

    def loss_all(logits, sharpness):
        values = jax.vmap(loss, in_axes=(0, None))(logits, sharpness)
        return jnp.sum(values), values

    value_and_grad = jax.jit(jax.value_and_grad(loss_all, has_aux=True))
    evaluate_starts = problem.evaluator(starts)
    # a resumed run counts the wall time of the iterations before it (the gradient-free baselines get the total)
    began = time.perf_counter() - _elapsed_before(out / "checkpoint.pkl" if resume else None)

    def on_iteration(logits):
        hard = evaluate_starts(np.stack([design.hard_layout(theta) for theta in logits]))["search"]
        return dict(hard=[float(v) for v in hard], hard_best=float(np.min(hard)), elapsed=time.perf_counter() - began)

    logits = _multi_start_logits(problem, starts, settings["seed"])
    result = optimize(loss_all, logits, iterations=settings["iterations"],
                      optimizer=optax.adam(settings["learning_rate"]), sharpness=settings["sharpness"],
                      checkpoint=out / "checkpoint.pkl", resume=resume, progress=progress,
                      max_iterations=settings["max_iterations"], tolerance=settings["tolerance"],
                      value_and_grad=value_and_grad, on_iteration=on_iteration)
    last = result.history[-1]
    best_start = int(np.argmin(last["hard"]))
    layout = design.hard_layout(result.logits[best_start])
    polish_trace = []
    if settings["polish_rounds"]:
        evaluate = problem.evaluator(settings["population"])

        def grad_at(hard):
            theta = design.logits_of(hard, strength=3.0)
            grads = value_and_grad(jnp.broadcast_to(theta, (starts,) + theta.shape), 1.0)[1]
            return grads[0], jax.nn.softmax(theta, axis=-1)

        layout, polish_trace = _polish(problem, layout, grad_at, evaluate, rounds=settings["polish_rounds"],
                                       candidates=settings["population"], progress=progress, began=began)
    return result, layout, polish_trace, time.perf_counter() - began


def _gradient_free(problem, settings, seconds, progress) -> dict:
    """CMA-ES and random search on the hard objective with the gradient run's wall time (``seconds``)."""
    from .._search import cma_es_search, decode_logits, random_search

    design = problem.design
    free = np.flatnonzero(design.free)
    n_materials = len(design.scene.materials)
    population = settings["population"]
    evaluate_all = problem.evaluator(population)
    base = design.hard_layout(design.logits_of(problem.baselines[problem.baseline]))

    def evaluate(layouts):
        return evaluate_all(layouts)["search"]

    def expand(free_layouts):
        layouts = np.repeat(base[None], len(free_layouts), axis=0)
        layouts[:, free] = free_layouts
        return layouts

    def sample(rng, count):
        return expand(rng.integers(0, n_materials, size=(count, len(free))))

    def decode(vectors):
        return expand(decode_logits(vectors, len(free), n_materials))

    initial = np.asarray(problem.initial)[free] if problem.initial is not None else np.zeros(len(free), int)
    mean = np.eye(n_materials)[initial][:, 1:] * 2.0 - 1.0  # +1 for the initial material, -1 for the others
    progress(f"gradient-free baselines: CMA-ES and random search, {seconds:.0f} s each, populations of {population}")
    cma = cma_es_search(evaluate, decode, mean.ravel(), population=population, seconds=seconds, seed=settings["seed"])
    rand = random_search(evaluate, sample, batch=population, seconds=seconds, seed=settings["seed"])
    return {"cma_es": dict(best=cma.value, layout=cma.layout.tolist(), trace=cma.trace),
            "random_search": dict(best=rand.value, layout=rand.layout.tolist(), trace=rand.trace)}


def _robustness(problem, layout, progress) -> dict:
    """The hard layout re-simulated in each of the problem's variant scenes: objective and metrics, and
    their spread (max - min over the nominal scene and the variants)."""
    progress("robustness: re-simulating the optimised layout at changed speed, impact point and time step")
    rows = {"nominal": problem.hard_objectives({"x": layout}, metrics=True)["x"]}
    for name, variant in problem.variants().items():
        rows[name] = variant.hard_objectives({"x": layout}, metrics=True)["x"]
    keys = tuple(k for k, v in rows["nominal"].items() if isinstance(v, float) and k not in _INTERNAL)
    rows = {name: {k: row[k] for k in keys + ("ok",)} for name, row in rows.items()}
    ran = [row for row in rows.values() if row["ok"]]
    spread = {k: max(r[k] for r in ran) - min(r[k] for r in ran) for k in keys}
    return dict(cases=rows, spread=spread, all_ran=len(ran) == len(rows))


_INTERNAL = ("search", "total_mass")  # evaluator outputs that are not physical measures of a layout


def cli_summary(summary: dict) -> dict:
    """What ``gcjax design --json`` prints: the objectives, and where the study has them the named
    ``metrics`` of every layout, the ``robustness`` spread and the ``gradient_free`` results (no traces)."""
    keys = ("objective_initial", "objective_final", "objective_baseline", "hard_objective_final",
            "hard_objective_baseline", "iterations", "wall_time")
    out = {k: summary[k] for k in keys}
    if "metrics" in summary:
        out["metrics"] = {name: {k: v for k, v in row.items() if k not in _INTERNAL and not isinstance(v, list)}
                          for name, row in summary["metrics"].items()}
    if "robustness" in summary:
        out["robustness"] = dict(spread=summary["robustness"]["spread"], cases=summary["robustness"]["cases"])
    if "gradient_free" in summary:
        out["gradient_free"] = {name: dict(best=r["best"], simulations=r["trace"][-1]["simulations"],
                                           seconds=r["trace"][-1]["seconds"])
                                for name, r in summary["gradient_free"].items()}
    return out


def run_study(path, out_dir=None, *, resume: bool = False, progress=print) -> dict:
    """Optimise, project, re-simulate; write ``result.json``, ``history.json``, ``checkpoint.pkl`` and figures."""
    problem, settings = load_study(path)
    out = _results_folder(path, out_dir)
    out.mkdir(parents=True, exist_ok=True)
    design = problem.design
    start = time.perf_counter()
    polish_trace = []
    if settings["starts"] == 1:
        logits = design.initial_logits(problem.initial, strength=1.0)
        loss = problem.loss(design.scene.law)
        initial_value = float(jax.jit(loss)(logits, settings["sharpness"][0]))
        result = optimize(loss, logits, iterations=settings["iterations"],
                          optimizer=optax.adam(settings["learning_rate"]), sharpness=settings["sharpness"],
                          checkpoint=out / "checkpoint.pkl", resume=resume, progress=progress,
                          max_iterations=settings["max_iterations"], tolerance=settings["tolerance"])
        final_value = float(jax.jit(loss)(result.logits, settings["sharpness"][1]))
        layout = design.hard_layout(result.logits)
        objective_baseline = (float(jax.jit(loss)(design.logits_of(problem.baselines[problem.baseline]),
                                                  settings["sharpness"][1])) if problem.baseline else None)
        gradient_seconds = time.perf_counter() - start
    else:
        result, layout, polish_trace, gradient_seconds = _optimise_multi_start(problem, settings, out, resume, progress)
        initial_value, final_value = result.history[0]["objective"], result.history[-1]["objective"]
        objective_baseline = None
    progress("re-simulating the hard designs with the exact law")
    layouts = {"optimised": layout, **problem.baselines}
    rows = problem.hard_objectives(layouts, metrics=True)
    hard = {name: (row["objective"] if row["ok"] else None) for name, row in rows.items()}
    summary = dict(study=settings["name"], kind=settings["kind"], objective_initial=initial_value,
                   objective_final=final_value, objective_baseline=objective_baseline,
                   hard_objective_final=hard["optimised"],
                   hard_objective_baseline=hard.get(problem.baseline) if problem.baseline else None,
                   hard_objectives=hard, iterations=result.iterations, starts=settings["starts"],
                   population=settings["population"],
                   wall_time=time.perf_counter() - start, gradient_wall_time=gradient_seconds, layout=layout.tolist(),
                   fractions=np.bincount(layout[design.free], minlength=len(design.scene.materials)).tolist(),
                   materials=[m.name for m in design.scene.materials], notes=problem.notes,
                   mass_optimised=float(design.mass(design.logits_of(layout))))
    if problem.metrics is not None:
        summary["metrics"] = rows
    if polish_trace:
        summary["polish"] = polish_trace
    if settings["gradient_free"]:
        summary["gradient_free"] = _gradient_free(problem, settings, gradient_seconds, progress)
    if settings["robustness"] and problem.variants is not None:
        summary["robustness"] = _robustness(problem, layout, progress)
    summary["wall_time"] = time.perf_counter() - start
    (out / "result.json").write_text(json.dumps(summary, indent=1))
    (out / "history.json").write_text(json.dumps(result.history, indent=1))
    _figure(design, settings, summary, result.history, out / "design.png")
    return summary


def _figure(design, settings, summary, history, path):
    """``design.png``: the multi-start figure (starts > 1) or the single-start one."""
    from .._plot import plot_design, plot_search_design

    layout = np.asarray(summary["layout"])
    if settings["starts"] > 1:
        return plot_search_design(design.scene, layout, history, summary, path)
    return plot_design(design.scene.lattice, layout, history, summary["hard_objectives"], path,
                       materials=summary["materials"], title=settings["name"])


def replot_study(path, out_dir=None) -> Path:
    """Redraw ``design.png`` from a finished study's ``result.json`` and ``history.json`` (in ``out_dir``,
    default ``results/`` beside the study file) without simulating: for figures made before a change of the
    plotting code. Returns the figure's path."""
    problem, settings = load_study(path)
    out = _results_folder(path, out_dir)
    files = [out / "result.json", out / "history.json"]
    for file in files:
        if not file.exists():
            raise FileNotFoundError(f"--replot: {str(file)!r} does not exist; run the study first "
                                    f"(gcjax design {path}{'' if out_dir is None else f' --out {out_dir}'})")
    summary, history = (json.loads(file.read_text()) for file in files)
    n_particles = problem.design.scene.lattice.n_particles
    if summary.get("kind") != settings["kind"] or len(summary["layout"]) != n_particles:
        raise ValueError(f"--replot: {str(files[0])!r} is a {summary.get('kind')!r} study of "
                         f"{len(summary['layout'])} particles, not this study file's {settings['kind']!r} of "
                         f"{n_particles}; give its own study file")
    return _figure(problem.design, settings, summary, history, out / "design.png")


def _results_folder(path, out_dir) -> Path:
    """A study's output folder: ``out_dir``, default ``results/`` beside the study file ``path``."""
    return Path(out_dir) if out_dir else Path(path).parent / "results"
