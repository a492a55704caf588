"""Design studies (``design/``): a study file names a kind and its parameters; this module builds the
design problem, runs the optax loop and compares the result with baseline layouts, all re-simulated with
hard materials and the exact (unsmoothed) law.

Study files (TOML)::

    [study]
    kind = "stripe_guide"     # | "protect" | "graded_chain"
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
import time
import tomllib
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._contact import ContactLaw, contact_parameters
from .._design import (Design, flat_peak_force, mass_penalty, optimize, steering_angle)
from .._lattice import chain, hexagonal
from .._materials import material, mix_materials, sphere_mass
from .._rollout import Observe, default_time_step, make_rollout
from .._scene import base_flat, make_scene, wave_drive
from .guide import FIRST_STRIPED_ROW, guide_scene, stripe_layout

__all__ = ["Problem", "load_study", "run_study", "STUDY_KINDS"]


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

    def hard_objectives(self, layouts: dict) -> dict:
        """Objective (no penalty) of each hard layout with the exact law: one vmapped, compiled program.
        A layout whose run stopped (overlap beyond the law's range, non-finite state) gets None."""
        scene = self.design.scene.replace(law=dataclasses.replace(self.design.scene.law, smoothing=0.0))
        run = make_rollout(scene, steps=self.steps, dt=self.dt, observe=self.observe)
        names = list(layouts)
        logits = jnp.stack([self.design.logits_of(layouts[name]) for name in names])

        def one(theta):
            weights = jnp.round(self.design.weights(theta, 1.0))  # exactly one-hot
            mass = sphere_mass(mix_materials(list(scene.materials), weights).density, scene.lattice.radius)
            observables = run(mix_materials(list(scene.materials), weights))
            return self.objective(observables, mass, self.dt), observables.error[1]

        values, codes = jax.jit(jax.vmap(one))(logits)
        return {name: (float(v) if int(c) == 0 else None) for name, v, c in zip(names, values, codes)}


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
                         temperature: float = 20.0) -> Problem:
    """A chain of ``beads`` spheres on a wall (fixed flat at the far end), struck at ``striker_speed`` by an
    SS440c sphere moving into bead 0; beads 1.. free over ``materials``; minimise the smooth maximum of the
    wall force. Baselines: each uniform chain (bead 0 SS440c)."""
    lattice = chain(beads + 1)  # bead 0 is the striker
    velocity = np.zeros((beads + 1, 3))
    velocity[0, 2] = -striker_speed
    scene = make_scene(lattice, list(materials), np.zeros(beads + 1, int), law=ContactLaw(smoothing=smoothing),
                       flats=[base_flat(lattice)], velocity=velocity)
    free = np.arange(beads + 1) >= 1
    dt = default_time_step(scene)
    steps = int(math.ceil(duration / dt))
    observe = Observe(peak_force=False, peak_speed=False, flat_force=True)
    baselines = {f"uniform {name}": np.where(free, k, 0) for k, name in enumerate(materials)}
    graded = np.zeros(beads + 1, int)  # stiff, heavy near the impact; soft, light near the wall
    graded[1:] = np.minimum(np.arange(beads) * len(materials) // beads, len(materials) - 1)
    baselines["graded (stiff to soft)"] = graded
    return Problem(Design(scene, free), flat_peak_force(0, temperature=temperature), steps, dt, observe,
                   baselines, baseline="uniform ss440c", notes=dict(temperature_N=temperature), barrier=1e5)


STUDY_KINDS = {"stripe_guide": stripe_guide_problem, "protect": protect_problem,
               "graded_chain": graded_chain_problem}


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
    unknown = set(study) - {"kind", "iterations", "learning_rate", "sharpness", "smoothing", "name"}
    if unknown:
        raise ValueError(f"[study]: unknown key {sorted(unknown)[0]!r}")
    parameters = dict(data.get("parameters", {}))
    if "smoothing" in study:
        parameters["smoothing"] = float(study["smoothing"])
    try:
        problem = STUDY_KINDS[kind](**parameters)
    except TypeError as error:
        raise ValueError(f"[parameters]: {error}") from None
    settings = dict(iterations=int(study.get("iterations", 10)), learning_rate=float(study.get("learning_rate", 0.2)),
                    sharpness=tuple(float(x) for x in study.get("sharpness", (1.0, 8.0))), kind=kind,
                    name=study.get("name", path.parent.name))
    return problem, settings


def run_study(path, out_dir=None, *, resume: bool = False, progress=print) -> dict:
    """Optimise, project, re-simulate; write ``result.json``, ``history.json``, ``checkpoint.pkl`` and figures."""
    problem, settings = load_study(path)
    out = Path(out_dir) if out_dir else Path(path).parent / "results"
    out.mkdir(parents=True, exist_ok=True)
    design = problem.design
    logits = design.initial_logits(problem.initial, strength=1.0)
    loss = problem.loss(design.scene.law)
    start = time.perf_counter()
    initial_value = float(jax.jit(loss)(logits, settings["sharpness"][0]))
    result = optimize(loss, logits, iterations=settings["iterations"], optimizer=optax.adam(settings["learning_rate"]),
                      sharpness=settings["sharpness"], checkpoint=out / "checkpoint.pkl", resume=resume,
                      progress=progress)
    final_value = float(jax.jit(loss)(result.logits, settings["sharpness"][1]))
    progress("re-simulating the hard designs with the exact law")
    layout = design.hard_layout(result.logits)
    hard = problem.hard_objectives({"optimised": layout, **problem.baselines})
    summary = dict(study=settings["name"], kind=settings["kind"], objective_initial=initial_value,
                   objective_final=final_value,
                   objective_baseline=(float(jax.jit(loss)(design.logits_of(problem.baselines[problem.baseline]),
                                                           settings["sharpness"][1]))
                                       if problem.baseline else None),
                   hard_objective_final=hard["optimised"],
                   hard_objective_baseline=hard.get(problem.baseline) if problem.baseline else None,
                   hard_objectives=hard, iterations=settings["iterations"],
                   wall_time=time.perf_counter() - start, layout=layout.tolist(),
                   fractions=np.bincount(layout[design.free], minlength=len(design.scene.materials)).tolist(),
                   materials=[m.name for m in design.scene.materials], notes=problem.notes,
                   mass_optimised=float(design.mass(design.logits_of(layout))))
    (out / "result.json").write_text(json.dumps(summary, indent=1))
    (out / "history.json").write_text(json.dumps(result.history, indent=1))
    from .._plot import plot_design

    plot_design(design.scene.lattice, layout, result.history, hard, out / "design.png",
                materials=summary["materials"], title=settings["name"])
    return summary
