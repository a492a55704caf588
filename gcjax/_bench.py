"""``gcjax bench``: run time against error, throughput and scaling, gradients, batching, specialised
paths and a plain NumPy peer. Every time is a median of repeated runs after compilation; the report
quotes ratios measured in the same run (this machine's timings are noisy)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import _rollout
from ._contact import ContactLaw, contact_parameters
from ._friction import Friction
from ._lattice import chain, hcp, hexagonal
from ._materials import material, sphere_mass
from ._neighbours import NeighbourList
from ._rollout import CHECKPOINTS, DEFAULT_SAFETY, ERROR_CODES, Observe, make_rollout, stability_limit
from ._scene import Flat, Load, base_flat, make_scene, wave_drive

__all__ = ["run_bench"]

RADIUS = 3.175e-3
GRADIENT_MEMORY_LIMIT = 8 * 2 ** 30  # bytes of XLA temporaries above which a gradient is not run


def _median_time(function, *args, repeats: int = 3, warm_up: bool = True) -> float:
    """Median seconds of ``repeats`` calls ``function(*args)``, after one untimed call (``warm_up``)."""
    if warm_up:
        jax.block_until_ready(function(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(function(*args))
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _drive_scene(lattice, *, law=ContactLaw(), name="ss440c", **options):
    mat = material(name)
    force = 2.0 * float(contact_parameters(mat, mat, RADIUS, RADIUS).force_p)
    return make_scene(lattice, mat, law=law, loads=[wave_drive(lattice, force)], **options)


# --------------------------------------------------------------------------------- work-precision

def work_precision(quick: bool) -> list[dict]:
    """Error of arrival times, peak forces and the final state against a converged reference (RK4 at
    the stability limit / 320) against wall time, for RK4 and velocity Verlet over a range of dt. Every run of a
    scene ends at the same time, so its steps are multiples of the coarsest run's (``base``): each scene and
    integrator runs all its dt on one program, compiled for the finest (dt and steps its arguments, a frame every
    ``base`` steps and the blocks after a run's own steps skipped: :func:`gcjax.make_rollout`'s ``run``), 9
    compiles instead of 33 (quick; 72 CPU-seconds of the section's 66 s were compiles, 2026-12-24). Records equal
    to those of a program of the run's own to round-off (tested; bit for bit in the quick scenes' coarsest runs);
    a run's time includes its program's skipped blocks, at most 15 of 16 (quick): the coarsest chain run 1.047x
    its own program's time, 2D 1.019x, 3D 1.004x (medians of nine, one process, 2026-12-24). Programs compiled
    first, two at a time (:func:`_compiled_ahead`), then each run timed alone."""
    from ._analysis import series_arrival_times

    layers = 16 if quick else 30
    scenes = {"1D plastic chain": chain(layers), "2D hexagonal": hexagonal(layers, 5), "3D HCP": hcp(layers, 3, 4)}
    fractions = (5, 10, 20, 40, 80) if quick else (5, 10, 20, 40, 80, 160)
    observe = Observe(peak_force=True, layer_speed=True)
    plans, builders = [], []  # per scene: the reference, then per integrator its dt and steps on one program
    for label, lattice in scenes.items():
        scene = _drive_scene(lattice)
        limit = stability_limit(scene)
        # every run ends at the same time: steps = base * (fraction / 5), the reference 64x the coarsest
        base = int(round((layers * lattice.layer_spacing / 900.0 + 20e-6) / (limit / 5)))
        builders.append(functools.partial(_compiled_rollout, scene, 64 * base, observe, dt=limit / 320))
        for integrator in ("rk4", "verlet"):
            runs = [(limit / fraction, base * fraction // 5, fraction) for fraction in fractions]
            plans.append((label, limit / 320, integrator, runs))
            builders.append(functools.partial(_shared_rollout, scene, runs[-1][1], base, observe, dt=runs[-1][0],
                                              integrator=integrator))
    programs = iter(_compiled_ahead(builders))
    rows, reference = [], {}
    for label, reference_dt, integrator, runs in plans:
        if label not in reference:  # this scene's reference (not timed)
            compiled, mat, _, _ = next(programs)
            ref = compiled(mat)
            reference[label] = (series_arrival_times(np.asarray(ref.layer_speed), reference_dt),
                                np.asarray(ref.peak_force), np.asarray(ref.displacement))
        ref_arrival, ref_peak, ref_u = reference[label]
        compiled, mat = next(programs)
        for dt, steps, safety in runs:
            obs = jax.block_until_ready(compiled(mat, dt, None, None, steps))  # also the untimed first call
            seconds = _median_time(compiled, mat, dt, None, None, steps, repeats=1 if quick else 3, warm_up=False)
            arrival = series_arrival_times(np.asarray(obs.layer_speed)[:steps], dt)
            ok = np.isfinite(arrival) & np.isfinite(ref_arrival) & (ref_arrival > 0)
            rows.append(dict(
                scene=label, integrator=integrator, safety=safety, dt=dt, seconds=seconds,
                arrival_error=float(np.max(np.abs(arrival[ok] - ref_arrival[ok])) / np.max(ref_arrival[ok])),
                peak_force_error=float(np.max(np.abs(np.asarray(obs.peak_force) - ref_peak)) / ref_peak.max()),
                state_error=float(np.max(np.abs(np.asarray(obs.displacement) - ref_u)) / np.max(np.abs(ref_u)))))
    return rows


def _shared_rollout(scene, steps, block, observe, *, dt, **options):
    """(compiled rollout of ``steps`` steps, its material argument) taking ``(material, dt, None, None, steps)``:
    one program for runs of several dt and step counts (multiples of ``block``, a frame each)."""
    rollout = make_rollout(scene, steps=steps, dt=dt, observe=dataclasses.replace(observe, frames_every=block),
                           **options)
    material_ = scene.particle_material()
    return _compiled(rollout, material_, dt, None, None, steps), material_


def _compiled_ahead(builders, *, workers: int = 2) -> list:
    """``[build() for build in builders]`` (each compiles a program: :func:`_compiled_rollout` and the like),
    ``workers`` at a time in threads: XLA compiles one program on one core, outside Python's lock, so two
    compile in about the time of one on this 2-core machine. The bench compiles a section's programs so before
    timing any (each then timed alone); its compile times are measured one at a time (``step_cost``)."""
    import concurrent.futures

    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda build: build(), builders))


def _order_and_targets(rows):
    out = {}
    for key in sorted({(r["scene"], r["integrator"]) for r in rows}):
        sel = sorted((r for r in rows if (r["scene"], r["integrator"]) == key), key=lambda r: r["dt"])
        dt = np.array([r["dt"] for r in sel])
        err = np.array([r["state_error"] for r in sel])
        fit = err > 1e-12
        order = float(np.polyfit(np.log(dt[fit]), np.log(err[fit]), 1)[0]) if fit.sum() >= 2 else float("nan")
        at_default = next((r for r in sel if r["safety"] == 20), None)
        good = [r["dt"] for r in sel if max(r["state_error"], r["peak_force_error"], r["arrival_error"]) <= 1e-4]
        out[f"{key[0]} / {key[1]}"] = dict(
            observed_order=order, error_at_default_dt=None if at_default is None else max(
                at_default["state_error"], at_default["peak_force_error"], at_default["arrival_error"]),
            dt_for_1e4_error=max(good) if good else None,
            dt_for_1e4_error_over_default=(max(good) / at_default["dt"]) if good and at_default else None)
    return out


# ---------------------------------------------------------------------------------------- throughput

def throughput(quick: bool) -> list[dict]:
    """Particle-steps and bond-force evaluations per second against N, float64 and float32. Every program is
    compiled first, two at a time (:func:`_compiled_ahead`), then each timed alone."""
    sizes = {
        "1D": [chain(n) for n in ((100, 1000, 10000) if quick else (100, 1000, 10000, 100000))],
        "2D": [hexagonal(r, 10) for r in ((10, 100, 1000) if quick else (10, 100, 1000, 10000))],
        "3D": [hcp(l, 5, 4) for l in ((5, 50, 500) if quick else (5, 50, 500, 5000))],
    }
    steps, observe = 200, Observe(peak_force=False, peak_speed=False)
    cases = [(dim, lattice, scene, dtype) for dim, lattices in sizes.items() for lattice in lattices
             for scene in (_drive_scene(lattice),) for dtype in (jnp.float64, jnp.float32)]
    builders = [functools.partial(_compiled_rollout, scene, steps, observe, dtype=dtype)
                for _, _, scene, dtype in cases]
    rows = []
    for (dim, lattice, scene, dtype), (compiled, material_, _, _) in zip(cases, _compiled_ahead(builders)):
        seconds = _median_time(compiled, material_)
        n_bonds = len(scene.bonds[0])
        rows.append(dict(dim=dim, particles=lattice.n_particles, bonds=n_bonds, dtype=jnp.dtype(dtype).name,
                         seconds_per_step=seconds / steps,
                         particle_steps_per_second=lattice.n_particles * steps / seconds,
                         bond_evaluations_per_second=4 * n_bonds * steps / seconds))
    return rows


def _cost_exponents(rows):
    out = {}
    for dim in ("1D", "2D", "3D"):
        for dtype in ("float64", "float32"):
            sel = [r for r in rows if r["dim"] == dim and r["dtype"] == dtype]
            n = np.array([r["particles"] for r in sel], float)
            t = np.array([r["seconds_per_step"] for r in sel])
            big = n >= 1000
            out[f"{dim} {dtype}"] = dict(
                exponent=float(np.polyfit(np.log(n[big]), np.log(t[big]), 1)[0]) if big.sum() >= 2 else None,
                overhead_floor_seconds_per_step=float(t.min()))
    return out


# ------------------------------------------------------------------------------------------ gradients

def gradients(quick: bool) -> list[dict]:
    """Time and XLA temporary memory of the gradient of a peak-force objective against the forward run,
    per checkpointing scheme: a 100-bead chain on a fixed base under a constant load (from 5000 steps: its base
    force is 0 until the wave arrives, after ~3000), and a 240-sphere
    3D crystal (6 layers of 5 x 8) on a base under the F_p wave drive (smoothed plastic law, two candidate
    materials): the wave reaches the base within 500 steps and every run stays in the law's range (a 20-layer
    crystal under 2 F_p, used until 2026-12-17, had a base force of 0 at 500 steps and left the range at 1449).
    Every program is compiled first, two at a time (:func:`_compiled_ahead`); a case's forward and gradients
    are then timed in turn (:func:`_interleaved_times`). ``quick`` times the default scheme (``"auto"``: here
    ``"step"``, the smoothed law) and ``"sqrt"``; ``"none"`` too without it (two programs fewer: the quick
    section 72.8 -> 62.5 s in one hour, 2026-12-24)."""
    chain_lattice, crystal = chain(100), hcp(6, 5, 8)
    steel = material("ss440c")
    drive = float(contact_parameters(steel, steel, RADIUS, RADIUS).force_p)
    scenes = [("1D chain", chain_lattice, Load(np.array([0]), np.array([0.0, 0.0, -500.0]), 1.0),
               (5000,) if quick else (5000, 10000, 100000)),  # the load's wave reaches the base after ~3000 steps
              ("3D HCP", crystal, wave_drive(crystal, drive), (500,) if quick else (1000, 10000))]
    rounds = 3 if quick else 2  # of one call each, after one untimed call: as many calls as a median of three
    schemes = ("step", "sqrt") if quick else CHECKPOINTS
    cases, builders = [], []  # per scene and step count: the forward, then a gradient per scheme
    for label, lattice, load, step_counts in scenes:
        scene = make_scene(lattice, ["ss440c", "al2017"], np.zeros(lattice.n_particles, int),
                           flats=[base_flat(lattice)], loads=[load], law=ContactLaw(smoothing=0.02))
        dt = stability_limit(scene) / 20
        weight = jnp.full(lattice.n_particles, 0.3)
        for steps in step_counts:
            loss_of = functools.partial(_peak_force_loss, scene, steps, dt)
            cases.append((label, lattice.n_particles, steps, weight))
            # one forward for every scheme: checkpointing changes only what the reverse pass keeps
            builders.append(functools.partial(_compiled, loss_of("auto"), weight))
            builders += [functools.partial(_compiled, jax.grad(loss_of(scheme)), weight) for scheme in schemes]
    programs = iter(_compiled_ahead(builders))
    rows = []
    for label, particles, steps, weight in cases:
        forward = next(programs)
        objective = float(forward(weight))  # a zero objective would time nothing real
        gradient_programs = [next(programs) for _ in schemes]
        # a gradient whose temporaries would not fit (no checkpointing at 1e5 steps: ~24 GB) is compiled for its
        # memory figure but not run
        fits = [g.memory_analysis().temp_size_in_bytes < GRADIENT_MEMORY_LIMIT for g in gradient_programs]
        # the forward and the gradients timed in turn, each its least round: ratios of the same minutes (a median
        # of three of each, one case after the other, gave the 3D ratios 3.3-5.1 and 4.3-5.6 in two runs of one
        # hour, 2026-12-24)
        t_forward, *t_gradients = _interleaved_times([(forward, (weight,))] + [(g, (weight,)) for g, ok in
                                                                               zip(gradient_programs, fits) if ok],
                                                     rounds=rounds, repeats=1)
        t_gradients = iter(t_gradients)
        for scheme, gradient, ok in zip(schemes, gradient_programs, fits):
            t_gradient = next(t_gradients) if ok else math.nan
            rows.append(dict(scene=label, particles=particles, steps=steps, scheme=scheme,
                             objective_N=objective, forward_seconds=t_forward, gradient_seconds=t_gradient,
                             time_ratio=t_gradient / t_forward,
                             gradient_temp_bytes=int(gradient.memory_analysis().temp_size_in_bytes),
                             forward_temp_bytes=int(forward.memory_analysis().temp_size_in_bytes)))
    return rows


def _peak_force_loss(scene, steps, dt, scheme):
    """The gradients section's objective: the largest force on the base over ``steps`` as a function of the
    (N,) weights of the second material, on a rollout with the checkpointing ``scheme``."""
    run = make_rollout(scene, steps=steps, dt=dt, checkpoint=scheme,
                       observe=Observe(flat_force=True, peak_force=False, peak_speed=False))

    def loss(weight):
        mat = scene.particle_material(jnp.stack([1 - weight, weight], axis=1))
        return jnp.max(run(mat).flat_force)
    return loss


def _compiled(function, *args):
    """``jax.jit(function)`` compiled for ``args``."""
    return jax.jit(function).lower(*args).compile()


# ------------------------------------------------------------------------------------------- batching

def batching(quick: bool) -> list[dict]:
    """Seconds per simulation of a batch of copies of a 100-sphere crystal on one device (the compiled bond
    kernel, plastic), ``vmap`` against ``lax.map`` (one member after another: what ``run_batch`` does on each
    device for such a rollout, ``gcjax._simulate._loops_over_members``), per batch size, timed in turn."""
    lattice = hexagonal(20, 5)
    scene = _drive_scene(lattice)
    run = make_rollout(scene, steps=500, dt=stability_limit(scene) / 20, observe=Observe(peak_force=False))
    base = scene.particle_material()
    rows, calls = [], []
    for size in ((1, 4, 16) if quick else (1, 2, 4, 8, 16, 32, 64)):
        batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (size,) + x.shape), base)
        for mode, batched in (("vmap", jax.vmap(run)), ("lax.map", lambda b: jax.lax.map(run, b))):
            calls.append((jax.jit(batched), (batch,)))
            rows.append(dict(batch=size, mode=mode))
    for row, seconds in zip(rows, _interleaved_times(calls, rounds=2, repeats=1)):
        row["seconds_per_simulation"] = seconds / row["batch"]
    return rows


# ------------------------------------------------------------------------------------- step cost

def _bare_hertz_chain(n, steps, dt, k_hertz, mass):
    """The peer of issue 11: a bare plain-JAX RK4 of a Hertz chain along z, two shifted slices per force
    evaluation and ``d * sqrt(d)``; returns ``run(u, v) -> (u, v)`` (not jitted)."""
    def acceleration(u):
        d = u[:-1] - u[1:]
        positive = d > 0
        f = k_hertz * jnp.where(positive, d, 0.0) * jnp.sqrt(jnp.where(positive, d, 1.0))
        zero = jnp.zeros((1,), u.dtype)
        return (jnp.concatenate([zero, f]) - jnp.concatenate([f, zero])) / mass

    def step(carry, _):
        u, v = carry
        k1u, k1v = v, acceleration(u)
        k2u, k2v = v + 0.5 * dt * k1v, acceleration(u + 0.5 * dt * k1u)
        k3u, k3v = v + 0.5 * dt * k2v, acceleration(u + 0.5 * dt * k2u)
        k4u, k4v = v + dt * k3v, acceleration(u + dt * k3u)
        return (u + dt / 6 * (k1u + 2 * k2u + 2 * k3u + k4u), v + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)), None

    return lambda u, v: jax.lax.scan(step, (u, v), None, length=steps)[0]


def _loop_bodies(text: str) -> tuple[dict, list]:
    """(computation name -> its instruction lines, the innermost while loops' bodies) of an optimised HLO module."""
    import re

    bodies, current = {}, None
    for line in text.splitlines():
        header = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if header:
            current = bodies.setdefault(header.group(1), [])
        elif current is not None:
            current.append(line)
    loops = [name.lstrip("%") for name in re.findall(r"body=(%?[\w.\-]+)", text)]
    return bodies, [b for b in loops if not any(" while(" in line for line in bodies.get(b, []))]


def _step_passes(compiled, *, branches=min) -> int:
    """Fusions and custom calls (the compiled bond kernel's; separate passes over memory) in the body of the
    innermost loop of a compiled rollout, the step, parsed from the optimised HLO; each conditional in it (the
    plastic law's branches) adds the passes of the branch that ``branches`` (min: the elastic step, max: a
    step where contacts yield) picks."""
    import re

    bodies, inner = _loop_bodies(compiled.as_text())

    def passes(name):
        lines = bodies.get(name, [])
        count = sum(" fusion(" in line or " custom-call(" in line for line in lines)
        for line in lines:
            if " conditional(" in line:
                called = re.findall(r"(?:true_computation|false_computation)=%?([\w.\-]+)", line)
                listed = re.search(r"branch_computations=\{([^}]*)\}", line)
                called += [c.strip().lstrip("%") for c in listed.group(1).split(",")] if listed else []
                count += branches(passes(c) for c in called) if called else 0
        return count

    return max((passes(b) for b in inner), default=0)


# instructions XLA:CPU runs no thunk for
_NO_THUNK = ("parameter", "get-tuple-element", "tuple", "constant", "bitcast")


def _step_thunks(compiled) -> int:
    """The thunks of the step (the innermost loop's body): its instructions but parameters, tuples, constants and
    bitcasts, a conditional one (its branch runs in an executor of its own). XLA:CPU runs a body of at most 8 on
    the calling thread and a longer one through its thread pool (``ThunkExecutor``'s thresholds: 8 thunks, or
    buffers of at most 512 bytes): a loop of independent elementwise passes over 100-156 doubles took 0.16 us an
    iteration with 8 thunks and 1.4-1.6 us with 10-13 (one process, 2026-12-24)."""
    import re

    bodies, inner = _loop_bodies(compiled.as_text())

    def thunks(name):
        ops = (re.match(r"\s*(?:ROOT )?%?[\w.\-]+ = .*?\b([a-z\-]+)\(", line) for line in bodies.get(name, []))
        return sum(op is not None and op.group(1) not in _NO_THUNK for op in ops)

    return max((thunks(b) for b in inner), default=0)


def _compiled_rollout(scene, steps, observe, *, dt=None, **options):
    """(compiled rollout, its material argument, compile seconds, ``run.path``) of a jitted rollout (default
    dt: limit / 20)."""
    dt = stability_limit(scene) / DEFAULT_SAFETY if dt is None else dt
    rollout = make_rollout(scene, steps=steps, dt=dt, observe=observe, **options)
    material_ = scene.particle_material()
    start = time.perf_counter()
    compiled = _compiled(rollout, material_)
    return compiled, material_, time.perf_counter() - start, rollout.path


def _timed_rollout(scene, steps, observe, *, dt=None, **options):
    """(seconds per step, fusions per step, compile seconds, the path it runs on) of a jitted rollout (default
    dt: limit / 20)."""
    compiled, material_, compile_seconds, path = _compiled_rollout(scene, steps, observe, dt=dt, **options)
    return (*_step_time(compiled, material_, steps), compile_seconds, path)


def _step_time(compiled, material_, steps):
    """(seconds per step, fusions per step) of a compiled rollout of ``steps`` steps."""
    return _median_time(compiled, material_, repeats=5) / steps, _step_passes(compiled)


def _interleaved_times(calls, *, rounds: int = 5, repeats: int = 3) -> list[float]:
    """Seconds per call of each of ``calls`` (``(function, args)``, each run once before) timed in turn, ``rounds``
    times over, each round's median of ``repeats``; each call's least round. Ratios between them then compare
    times of the same minutes: this VM's speed swings up to 2x between processes and within one (README,
    the thread split's two speeds), so cases timed one after the other gave the 3D plastic / Hertz step ratio
    1.33-1.97 over runs of the same code (2026-12-19)."""
    for function, args in calls:
        jax.block_until_ready(function(*args))
    best = [math.inf] * len(calls)
    for _ in range(rounds):
        for k, (function, args) in enumerate(calls):
            best[k] = min(best[k], _median_time(function, *args, repeats=repeats, warm_up=False))
    return best


def step_cost(quick: bool) -> list[dict]:
    """Per-step time, passes over memory (fusions) and thunks (:func:`_step_thunks`) per step and compile time of the
    1000-bead chain on
    its structured path (z component only, shifted slices, no square root) and on the general bond table,
    beside the bare plain-JAX stencil of issue 11; of the 960-sphere periodic HCP crystal (bond table and
    compiled kernel, and the kernel's table step forced past its bond limit); and of 100-sphere scenes
    (:func:`_small_scenes`: the chosen path and, in 2D and 3D, the kernel's bond pass a stage in place of its table
    step, :func:`_table_step_bonds`), and for the plastic law the compiled chain and table steps with the history in
    calls of their own (:data:`gcjax._rollout.HISTORY_STEP` off). Every case is compiled first and
    then all are timed in turn (:func:`_interleaved_times`), so that each ratio compares the same minutes."""
    off = Observe(peak_speed=False, peak_force=False, flat_force=False)
    n, steps = 1000, 1000 if quick else 4000
    rows, calls = [], []
    hertz_chain = _struck_chain(n, ContactLaw(kind="hertz"))
    steel = material("ss440c")
    k_hertz = float(contact_parameters(steel, steel, RADIUS, RADIUS).hertz_coefficient)
    dt = stability_limit(hertz_chain) / DEFAULT_SAFETY
    bare = jax.jit(_bare_hertz_chain(n, steps, dt, k_hertz, float(sphere_mass(steel.density, RADIUS))))
    u0, v0 = jnp.zeros(n), jnp.zeros(n).at[0].set(1.0)
    start = time.perf_counter()
    compiled = bare.lower(u0, v0).compile()
    rows.append(dict(scene="1000-bead chain", case="bare plain-JAX Hertz stencil (the peer)", steps=steps,
                     fusions_per_step=_step_passes(compiled), thunks_per_step=_step_thunks(compiled),
                     compile_s=time.perf_counter() - start))
    calls.append((compiled, (u0, v0)))

    def add(scene_label, label, scene, case_steps, observe, *, table_step_bonds=None, history_step=True, **options):
        # table_step_bonds: the compiled table step's bond limit in place of TABLE_STEP_BONDS (0: the bond pass a
        # stage); history_step False: the plastic compiled steps' history in calls of its own; for the step that
        # decided each
        with _table_step_bonds(table_step_bonds, history_step=history_step):
            compiled, material_, compile_s, path = _compiled_rollout(scene, case_steps, observe, **options)
        if table_step_bonds is not None:
            path += ", forced past its bond limit" if table_step_bonds else ", no table step (the bond pass a stage)"
        if not history_step:
            path += ", the history in calls of its own"
        rows.append(dict(scene=scene_label, case=f"gcjax {label}, {path}", steps=case_steps,
                         fusions_per_step=_step_passes(compiled), thunks_per_step=_step_thunks(compiled),
                         compile_s=compile_s))
        calls.append((compiled, (material_,)))

    plastic_chain = _struck_chain(n, ContactLaw())
    # the path gcjax chooses (structured, kernel None), the general bond table (pure JAX) and, for the plastic
    # law, the pure-JAX slices whose whole-array lax.conds the compiled plastic law replaced; at 0.1 m/s no
    # contact yields (every step takes the conds' branches without logarithms), at 1 m/s the front yields at
    # every step
    chosen, table, jax_slices = (True, None), (False, False), (True, False)
    cases = [("hertz, observers off", hertz_chain, off, None, (chosen, table)),
             ("plastic, default observers", plastic_chain, Observe(), None, (chosen, jax_slices, table)),
             ("plastic at 0.1 m/s (never yields)", _struck_chain(n, ContactLaw(), speed=0.1), Observe(),
              stability_limit(plastic_chain) / DEFAULT_SAFETY, (chosen, jax_slices))]
    for label, scene, observe, step_dt, paths in cases:
        for structured, kernel in paths:
            add("1000-bead chain", label, scene, steps, observe, dt=step_dt, structured=structured, kernel=kernel)
        if scene.law.has_history:
            add("1000-bead chain", label, scene, steps, observe, dt=step_dt, history_step=False)
    crystal = hcp(12, 10, 8)
    for label, law in (("hertz", ContactLaw(kind="hertz")), ("plastic", ContactLaw())):
        scene = _drive_scene(crystal, law=law, name="ss302")
        for kernel in (False, True):
            add("960-sphere HCP", f"{label}, observers off", scene, 100 if quick else 400, off, kernel=kernel)
        add("960-sphere HCP", f"{label}, observers off", scene, 100 if quick else 400, off, kernel=True,
            table_step_bonds=10 ** 9)
    for scene_label, label, scene, observe in _small_scenes(off):
        add(scene_label, label, scene, 2000, observe)  # the path gcjax chooses
        if scene.lattice.dimension > 1:
            add(scene_label, label, scene, 2000, observe, table_step_bonds=0)
        if scene.law.has_history:
            add(scene_label, label, scene, 2000, observe, history_step=False)
    for row, seconds in zip(rows, _interleaved_times(calls)):
        row["seconds_per_step"] = seconds / row.pop("steps")
    stencil = rows[0]["seconds_per_step"]
    for row in rows:
        row["ratio_to_stencil"] = row["seconds_per_step"] / stencil
    return rows


def _struck_chain(n, law, *, speed=1.0):
    """The step-cost, progress-cost and kernel-variant chain: ``n`` SS440C beads under ``law``, the first moving at
    ``speed`` (m/s) along -z."""
    velocity = np.zeros((n, 3))
    velocity[0, 2] = -speed
    return make_scene(chain(n), "ss440c", law=law, velocity=velocity)


@contextlib.contextmanager
def _table_step_bonds(limit, *, history_step: bool = True):
    """:func:`make_rollout` with ``limit`` (None: as it is) in place of the compiled table step's bond limit
    (:data:`gcjax._rollout.TABLE_STEP_BONDS`): 0 runs the kernel's bond pass at each RK4 stage and the integrator in
    XLA, a large limit the table step at any size; ``history_step`` False: the plastic chain and table steps with the
    bonds' kinematics and history in calls of their own (:data:`gcjax._rollout.HISTORY_STEP`). The step-cost section
    measures each beside the chosen step."""
    chosen = _rollout.TABLE_STEP_BONDS, _rollout.HISTORY_STEP
    _rollout.TABLE_STEP_BONDS = chosen[0] if limit is None else limit
    _rollout.HISTORY_STEP = chosen[1] and history_step
    try:
        yield
    finally:
        _rollout.TABLE_STEP_BONDS, _rollout.HISTORY_STEP = chosen


def _small_scenes(off):
    """Issue 11's 100-sphere scenes (per-step floor): a 100-bead chain (axial path) and 100-sphere 2D
    hexagonal and 3D HCP crystals under the wave drive, Hertz with observers off and the plastic law with the
    default observers: (scene label, case label, scene, observers)."""
    out = []
    for scene_label, lattice in (("100-bead chain", chain(100)), ("100-sphere hexagonal 10 x 10", hexagonal(10, 10)),
                                 ("100-sphere HCP 5 x 5 x 4", hcp(5, 5, 4))):
        for label, law, observe in (("hertz, observers off", ContactLaw(kind="hertz"), off),
                                    ("plastic, default observers", ContactLaw(), Observe())):
            out.append((scene_label, label, _drive_scene(lattice, law=law), observe))
    return out


def progress_cost(quick: bool) -> list[dict]:
    """Seconds per step with the progress reports on and off (``make_rollout(progress=...)``: the steps
    in chunks of 1 %, a ``jax.debug.callback`` after each), timed alternately in one run, for the cheapest
    step (1000-bead Hertz chain, observers off) and a 3D crystal (960-sphere HCP, plastic, default
    observers); and the implied cost of one report. Each rollout is compiled once (the runs' compile time
    was most of this section's time); ``quick`` times fewer alternations."""
    from ._progress import REPORTS

    off = Observe(peak_speed=False, peak_force=False, flat_force=False)
    cases = [("1000-bead chain, hertz, observers off", _struck_chain(1000, ContactLaw(kind="hertz")), off, 8000),
             ("960-sphere HCP, plastic, default observers", _drive_scene(hcp(12, 10, 8), name="ss302"), Observe(), 800)]
    rows = []
    for label, scene, observe, steps in cases:
        runs = {progress: _compiled_rollout(scene, steps, observe, progress=progress)[:2] for progress in (False, True)}
        for compiled, material_ in runs.values():
            jax.block_until_ready(compiled(material_))  # once before: each round then times its calls alone
        times = {True: [], False: []}
        for _ in range(3 if quick else 5):  # compiled once each, timed alternately
            for progress, (compiled, material_) in runs.items():
                times[progress].append(_median_time(compiled, material_, repeats=3, warm_up=False) / steps)
        on, off_ = float(np.median(times[True])), float(np.median(times[False]))
        rows.append(dict(scene=label, steps=steps, seconds_per_step_off=off_, seconds_per_step_on=on,
                         ratio_on_to_off=on / off_, seconds_per_report=(on - off_) * steps / REPORTS))
    return rows


# ------------------------------------------------------------------------------------ specialisation

def specialisation(quick: bool) -> dict:
    """Speed-up of each compiled-out feature against the general path on the same 3D crystal, one feature
    at a time (the others as in the general path), then all of them; and the cost of the rate term (every
    program compiled first, two at a time: :func:`_compiled_ahead`)."""
    lattice = hcp(20 if quick else 50, 3, 4)
    steps = 400
    ledger, off = Observe(energy=True), Observe(peak_force=False, peak_speed=False, flat_force=False)
    flats = [base_flat(lattice)]
    variants = {
        "general (plastic, exact geometry, flats, energy ledger and peaks)":
            (_drive_scene(lattice, flats=flats), ledger),
        "no flats": (_drive_scene(lattice), ledger),
        "hertz law": (_drive_scene(lattice, law=ContactLaw(kind="hertz"), flats=flats), ledger),
        "small-strain kinematics": (_drive_scene(lattice, small_strain=True, flats=flats), ledger),
        "observers off": (_drive_scene(lattice, flats=flats), off),
        "all of these": (_drive_scene(lattice, law=ContactLaw(kind="hertz"), small_strain=True), off),
        "with the rate term (added)": (_drive_scene(lattice, law=ContactLaw(rate_dependent=True), flats=flats), ledger),
    }
    programs = _compiled_ahead([functools.partial(_compiled_rollout, scene, steps, observe)
                                for scene, observe in variants.values()])
    rows = {name: _median_time(compiled, mat) / steps for name, (compiled, mat, _, _) in zip(variants, programs)}
    general = rows[next(iter(rows))]
    return {name: dict(seconds_per_step=t, speedup=general / t) for name, t in rows.items()}


def neighbour_list(quick: bool) -> list[dict]:
    """What contacts that form during a run cost: the 960-sphere periodic HCP crystal (SS302, plastic, the
    wave drive, observers off) on its static bonds and on a neighbour list, with the default skin (rebuilt
    as rarely as the motion allows) and with a skin so small that it is rebuilt at every step (the cost of
    one rebuild: jax-md's search, the pair matching, the contact parameters). Ratios are to the static bonds
    on the same (pure-JAX) bond table; the static bonds on the compiled kernel are a row of their own. The run
    rebuilt at every step takes 20 steps with ``quick`` (~30 ms a step: at 100 steps, until 2026-12-24, its seven
    calls were 22 of the section's 35 s)."""
    crystal = hcp(12, 10, 8)
    off = Observe(peak_speed=False, peak_force=False, flat_force=False)
    steps = 100 if quick else 400
    rows = []
    for label, option, kernel, case_steps in (
            ("static bonds (bond table)", None, False, steps),
            ("static bonds (compiled bond kernel)", None, True, steps),
            ("neighbour list, skin 0.2 R", NeighbourList(), None, steps),
            ("neighbour list rebuilt every step (skin 1e-9 R)", NeighbourList(skin=1e-9), None,
             20 if quick else steps)):
        scene = _drive_scene(crystal, name="ss302", neighbour_list=option)
        compiled, material_, compile_s, _ = _compiled_rollout(scene, case_steps, off, kernel=kernel)
        seconds, fusions = _step_time(compiled, material_, case_steps)
        rebuilds = None if option is None else int(compiled(material_).rebuilds)  # the timed program's (until
        # session 34 a second one, compiled again: ~2 x 5 s)
        rows.append(dict(scene="960-sphere HCP, plastic", case=label, seconds_per_step=seconds,
                         fusions_per_step=fusions, compile_s=compile_s, rebuilds=rebuilds, steps=case_steps))
    for row in rows:
        row["ratio_to_static"] = row["seconds_per_step"] / rows[0]["seconds_per_step"]
    return rows


def friction(quick: bool) -> list[dict]:
    """What friction costs: the 960-sphere periodic HCP crystal (SS302, plastic, the wave drive, observers off)
    frictionless and with Friction(0.3) (tangential springs, slips and rotations in the state), at the same
    dt; seconds and fusions per step, compile seconds."""
    crystal = hcp(12, 10, 8)
    off = Observe(peak_speed=False, peak_force=False, flat_force=False)
    steps = 100 if quick else 400
    frictionless = _drive_scene(crystal, name="ss302")
    dt = stability_limit(frictionless) / DEFAULT_SAFETY
    rows = []
    for label, option in (("frictionless", None), ("friction, mu 0.3", Friction(0.3))):
        scene = frictionless.replace(friction=option)
        seconds, fusions, compile_s, _ = _timed_rollout(scene, steps, off, dt=dt)
        rows.append(dict(scene="960-sphere HCP, plastic", case=label, seconds_per_step=seconds,
                         fusions_per_step=fusions, compile_s=compile_s, steps=steps, dt=dt))
    for row in rows:
        row["ratio_to_frictionless"] = row["seconds_per_step"] / rows[0]["seconds_per_step"]
    return rows


# ------------------------------------------------------------------------------------------- cores

_CORES_CHILD = r"""
import json, os, sys, time
mode, layers, nx, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
if mode == "one core":
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
if mode == "two devices, sharded":
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
import gcjax
from gcjax import _rollout
from gcjax.cli import _enable_compilation_cache

_enable_compilation_cache(measuring=True)  # as the parent: only where GCJAX_CACHE=1 or GCJAX_CACHE_DIR asks
lattice = gcjax.hcp(layers, nx, nx)
scene = gcjax.make_scene(lattice, "ss302", law=gcjax.ContactLaw(kind="hertz"),
                         loads=[gcjax.wave_drive(lattice, 2.0, duration=1e-4)])
if mode == "two devices, sharded":  # GSPMD: the state and every particle- or bond-indexed array split in two
    mesh = Mesh(np.array(jax.devices()), ("p",))

    def split(x, static):
        if getattr(x, "ndim", 0) >= 1 and x.shape[0] in (static.n_particles, static.n_bonds) and x.shape[0] % 2 == 0:
            return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, PartitionSpec("p")))
        return x

    integrate, rollout_pass = _rollout._integrate, _rollout._pass

    def split_integrate(static, derivative, state, k1, dt):
        new = integrate(static, derivative, state, k1, dt)
        return new._replace(displacement=split(new.displacement, static), velocity=split(new.velocity, static))

    def split_pass(static, arrays, mat, *rest):
        here = jax.tree_util.tree_map(lambda x: split(x, static), arrays)
        return rollout_pass(static, here, jax.tree_util.tree_map(lambda x: split(x, static), mat), *rest)

    _rollout._integrate, _rollout._pass = split_integrate, split_pass
run = jax.jit(_rollout.make_rollout(scene, steps=steps, dt=gcjax.default_time_step(scene),
                                    observe=gcjax.Observe(peak_speed=False, peak_force=False, flat_force=False)))
materials = scene.particle_material()
jax.block_until_ready(run(materials).displacement)
walls, cpus = [], []
for _ in range(3):
    wall, cpu = time.perf_counter(), time.process_time()
    out = run(materials)
    jax.block_until_ready(out.displacement)
    walls.append(time.perf_counter() - wall)
    cpus.append(time.process_time() - cpu)
k = int(np.argsort(walls)[1])
print(json.dumps(dict(seconds_per_step=walls[k] / steps, cpu_per_wall=cpus[k] / walls[k],
                      particles=lattice.n_particles, devices=jax.local_device_count(),
                      displacement=np.asarray(out.displacement)[::97].ravel().tolist())))
"""
CORE_MODES = ("one core", "both cores, one device", "two devices, sharded")


def cores(quick: bool) -> list[dict]:
    """Both cores for one rollout (issue 11 item 3): the 3D HCP Hertz step (SS302, the wave drive, observers off)
    against N, each case in a fresh process: pinned to one core; free on both with one XLA device (XLA:CPU runs a
    large fusion on its intra-op threads); and on two host devices with the state and every particle- or
    bond-indexed array split between them by GSPMD (``with_sharding_constraint``; the gathers then all-gather
    their operands). Seconds per step (median of 3), CPU time over wall time, speed-up over one core, and the
    sharded run's largest difference from the one-device result (m)."""
    import subprocess
    import sys

    sizes = ((50, 10, 100), (50, 20, 20)) if quick else ((12, 10, 200), (50, 10, 100), (50, 20, 20), (50, 40, 10))
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if "host_platform_device_count" not in f)
    environment = dict(os.environ, GCJAX_PROGRESS="0", XLA_FLAGS=flags)  # one device unless the child asks two
    rows = []
    for layers, nx, steps in sizes:
        measured = {}
        for mode in CORE_MODES:
            done = subprocess.run([sys.executable, "-c", _CORES_CHILD, mode, str(layers), str(nx), str(steps)],
                                  capture_output=True, text=True, env=environment, timeout=1200)
            if done.returncode:
                raise RuntimeError(f"cores: the child process for {mode!r} ({layers} x {nx} x {nx} HCP, {steps} "
                                   f"steps) exited with {done.returncode}:\n{done.stderr[-3000:]}")
            measured[mode] = json.loads(done.stdout.strip().splitlines()[-1])
        one = measured["one core"]["seconds_per_step"]
        reference = np.array(measured["both cores, one device"]["displacement"])
        for mode, row in measured.items():
            difference = float(np.max(np.abs(np.array(row.pop("displacement")) - reference)))
            rows.append(dict(row, mode=mode, steps=steps, speedup_over_one_core=one / row["seconds_per_step"],
                             difference_from_one_device=difference))
    return rows


def side_by_side(quick: bool) -> list[dict]:
    """Two independent runs at once (what :func:`gcjax.simulate_many` does): the drop tower (plastic, its
    observers) at 3 and 4 m/s, compiled beforehand, one after the other on the first device (each on both cores:
    XLA's intra-op threads and the kernel's) against side by side, one per host device, and against one program
    called by two threads at once (as :func:`gcjax.simulate_many` runs a shared program: on the device of the
    worker that compiled it; the 3 m/s run twice). Seconds per step of one run (medians of three alternations),
    the speed-up, CPU time over wall time, and whether the ways give the same records (bit for bit). Needs two
    host devices, which the CLI makes (one per core)."""
    from .studies import droptower

    devices = jax.local_devices()
    if len(devices) < 2:
        return [dict(skipped="one host device: run it through the CLI (gcjax bench), which makes one per core")]
    rows = []
    for cells in (36,) if quick else (20, 36, 44):
        steps = 1000 if quick else 3000
        compiled = {}
        for k, speed in enumerate((3.0, 4.0)):
            scene = droptower._tower_scene(**droptower._inputs("brass260", speed, law=ContactLaw(), cells=cells))
            run = make_rollout(scene, steps=steps, dt=stability_limit(scene) / DEFAULT_SAFETY,
                               observe=droptower.OBSERVE, chunked=True)
            for d in (0, 1):
                materials = jax.device_put(scene.particle_material(), devices[d])
                compiled[k, d] = _compiled(run, materials), materials

        def one_after_the_other():
            return [jax.block_until_ready(compiled[k, 0][0](compiled[k, 0][1])) for k in (0, 1)]

        def side_by_side_():  # each call returns at once (asynchronous dispatch): the two runs overlap
            return jax.block_until_ready([compiled[k, k][0](compiled[k, k][1]) for k in (0, 1)])

        def one_program_two_threads():  # simulate_many's shared programs: one compile, both workers call it
            import concurrent.futures

            with concurrent.futures.ThreadPoolExecutor(2) as pool:
                return list(pool.map(lambda _: jax.block_until_ready(compiled[0, 0][0](compiled[0, 0][1])), (0, 1)))

        ways = {"one_after_the_other": one_after_the_other, "side_by_side": side_by_side_,
                "one_program_two_threads": one_program_two_threads}
        times, cpu, records = {name: [] for name in ways}, {name: [] for name in ways}, {}
        for _ in range(3):
            for name, way in ways.items():
                wall, process = time.perf_counter(), time.process_time()
                records[name] = way()
                times[name].append(time.perf_counter() - wall)
                cpu[name].append((time.process_time() - process) / times[name][-1])
        def equal(x, y):
            return all(np.array_equal(np.asarray(a), np.asarray(b))
                       for a, b in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y)))

        first = records["one_after_the_other"][0]
        row = dict(cells=cells, particles=int(scene.n_particles), steps=steps,
                   same_records=equal(records["one_after_the_other"], records["side_by_side"]),
                   same_records_two_threads=all(equal(first, r) for r in records["one_program_two_threads"]))
        for name in ways:
            row[f"{name}_seconds_per_run_step"] = float(np.median(times[name])) / (2 * steps)
            row[f"{name}_cpu_per_wall"] = float(np.median(cpu[name]))
        row["speedup"] = row["one_after_the_other_seconds_per_run_step"] / row["side_by_side_seconds_per_run_step"]
        row["two_threads_over_side_by_side"] = (row["one_program_two_threads_seconds_per_run_step"]
                                                / row["side_by_side_seconds_per_run_step"])
        rows.append(row)
    return rows


# -------------------------------------------------------------------------------------- wave-front window

def symmetry(quick: bool) -> list[dict]:
    """The seed's wave-speed scene (SS302, plastic, 2 F_p drive) on its whole periodic cell and on its
    smallest one (one sphere per layer, what ``simulate`` and the sweeps run): seconds and fusions per step,
    compile seconds, and the largest difference of the layer speeds over the first steps (of the timed programs:
    until session 33 each was compiled a second time for them)."""
    from ._symmetry import reduce_scene
    from ._wavespeed import WAVE_OBSERVE, wave_scene

    rows = []
    steps = 300 if quick else 2000
    for dim in (2, 3):
        scene, _ = wave_scene(dim, "ss302", layers=20 if quick else 50)
        reduced, _ = reduce_scene(scene)
        dt = stability_limit(scene) / DEFAULT_SAFETY
        speeds, row = [], dict(dim=dim, particles=scene.n_particles, reduced_particles=reduced.n_particles)
        for name, target in (("full", scene), ("reduced", reduced)):
            compiled, mat, compile_seconds, _ = _compiled_rollout(target, steps, WAVE_OBSERVE, dt=dt)
            speeds.append(np.asarray(compiled(mat).layer_speed))  # the timed program's own record
            per_step, passes = _step_time(compiled, mat, steps)
            row.update({f"{name}_seconds_per_step": per_step, f"{name}_fusions_per_step": passes,
                        f"{name}_compile_seconds": compile_seconds})
        row["speedup"] = row["full_seconds_per_step"] / row["reduced_seconds_per_step"]
        row["max_layer_speed_difference"] = float(np.max(np.abs(speeds[0] - speeds[1])) / np.max(np.abs(speeds[0])))
        rows.append(row)
    return rows


def wave_front_window(quick: bool) -> dict:
    """Skip the particles the wave has not reached: a Hertz chain struck on bead 0, run until the wave
    reaches its far end, in ``chunks`` rollouts over growing leading parts of the chain (each handing
    its state to the next) against one rollout of the whole chain. The window of each chunk is the
    last particle moving at the chunk's end (from a framed run of the whole chain) plus a margin; the
    windowed run must reproduce the whole run to round-off (what it skips is exactly at rest; the
    programs for shorter chains may round differently)."""
    n = 1000 if quick else 10000
    chunks, margin = 8, 64
    scene = _hertz_impact_scene(chain(n))
    dt = stability_limit(scene) / DEFAULT_SAFETY
    mat = scene.particle_material()
    probe = jax.jit(make_rollout(scene, steps=1000, dt=dt, observe=Observe(frames_every=1000)))
    moving = np.flatnonzero(np.asarray(probe(mat).frames.velocity)[-1, :, 2])
    speed = moving.max() * 2 * RADIUS / (1000 * dt)  # the front's speed in m/s (leading precursor)
    steps = int(math.ceil(n * 2 * RADIUS / speed / dt / chunks)) * chunks
    lean = Observe(peak_force=False, peak_speed=False)
    whole = jax.jit(make_rollout(scene, steps=steps, dt=dt, observe=Observe(
        peak_force=False, peak_speed=False, frames_every=steps // chunks)))
    start = time.perf_counter()
    full = jax.block_until_ready(whole(mat))
    whole_seconds_with_compile = time.perf_counter() - start
    whole_seconds = _median_time(whole, mat, repeats=2)
    frames = np.asarray(full.frames.velocity)
    windows = [min(n, int(np.flatnonzero(np.any(frames[k] != 0, axis=1)).max()) + 1 + margin)
               for k in range(chunks)]
    u, v = np.zeros((n, 3)), np.asarray(scene.velocity, float).copy()
    seconds = compile_seconds = 0.0
    for k, size in enumerate(windows):
        part = make_scene(chain(size), "ss302", law=scene.law, velocity=v[:size], displacement=u[:size])
        run = jax.jit(make_rollout(part, steps=steps // chunks, dt=dt, observe=lean))
        start = time.perf_counter()
        out = jax.block_until_ready(run(part.particle_material()))
        compile_seconds += time.perf_counter() - start
        seconds += _median_time(run, part.particle_material(), repeats=2)
        u[:size], v[:size] = np.asarray(out.displacement), np.asarray(out.velocity)
    return dict(particles=n, steps=steps, chunks=chunks, margin=margin, windows=windows,
                front_speed=float(speed), whole_seconds=whole_seconds, windowed_seconds=seconds,
                speedup=whole_seconds / seconds,
                speedup_with_compile=whole_seconds_with_compile / compile_seconds,
                identical=bool(np.array_equal(u, np.asarray(full.displacement))
                               and np.array_equal(v, np.asarray(full.velocity))),
                max_relative_difference=float(np.max(np.abs(u - np.asarray(full.displacement)))
                                              / np.max(np.abs(np.asarray(full.displacement)))))


# ------------------------------------------------------------------------------------------ stability

def _ledger_error(energy):
    """max |E(t) - E(0)| / max E of kinetic + elastic + dissipated - work of loads over a run."""
    energy = np.asarray(energy, float)
    total = energy[:, 0] + energy[:, 1] + energy[:, 2] - energy[:, 3]
    return float(np.max(np.abs(total - total[0])) / np.max(np.abs(energy[:, :3])))


def _struck(lattice, speed):
    """(N, 3) initial velocities: the top layer moving at ``speed`` (m/s) along -z, the rest at rest."""
    velocity = np.zeros((lattice.n_particles, 3))
    velocity[lattice.layer == 0, 2] = -speed
    return velocity


def _striker_chain(n, speed, *, law=ContactLaw(), walls=False):
    """An SS440c / Al2017 alternating chain (the strongest contrast) struck at ``speed`` (m/s) on bead 0;
    with ``walls`` closed between two fixed flats, so the energy stays in it for ever."""
    lattice = chain(n)
    flats = [Flat(z=RADIUS, normal=-1, name="top"), base_flat(lattice)] if walls else []
    return make_scene(lattice, ["ss440c", "al2017"], np.arange(n) % 2, law=law, velocity=_struck(lattice, speed),
                      flats=flats)


def stability(quick: bool) -> dict:
    """Empirical RK4 stability limit against the estimate, impact speeds 0.01-200 m/s, and the energy
    drift of runs of 1e6 steps (1e5 with ``quick``; ``seconds``: the run, compiled before). The impact speeds
    share one program, the 1 m/s chain's with its initial speed and dt as arguments (``run(mat, dt, None, speed)``,
    as :func:`gcjax.simulate_many` shares programs; seven compiles until 2026-12-24). Every program is compiled
    first, two at a time (:func:`_compiled_ahead`)."""
    ledger = Observe(energy=True, peak_force=False, peak_speed=False, flat_force=False)
    # dt = estimate x 2^(k/4), 1/32 to 32, 4000 steps each in one vmapped program: the largest dt whose
    # run neither stops nor changes its energy by half (stable) or by 1e-3 (accurate), and the runs past
    # the stable limit that did not stop (a wrong answer given without an error)
    factors = 2.0 ** (np.arange(-40, 41, 2) / 8.0)
    limit_scenes = [(label, scene, stability_limit(scene))
                    for label, scene in (("1D plastic chain, 5 m/s", _striker_chain(20, 5.0)),
                                         ("3D Hertz HCP, 1 m/s", _hertz_impact_scene(hcp(6, 3, 4))))]
    speed_chain = functools.partial(_striker_chain, 40 if quick else 200)
    speed_runs = [(speed, stability_limit(speed_chain(speed)) / DEFAULT_SAFETY)  # each speed's default dt
                  for speed in (0.01, 0.1, 1.0, 10.0, 30.0, 100.0, 200.0)]
    steps = 100_000 if quick else 1_000_000
    drift_cases = [(label, law, integrator, dtype, _striker_chain(100, 1.0, law=law, walls=True))
                   for label, law, integrator, dtype in (("Hertz", ContactLaw(kind="hertz"), "rk4", jnp.float64),
                                                         ("Hertz", ContactLaw(kind="hertz"), "rk4", jnp.float32),
                                                         ("Hertz", ContactLaw(kind="hertz"), "verlet", jnp.float64),
                                                         ("plastic", ContactLaw(), "rk4", jnp.float64))]
    builders = [functools.partial(_compiled, jax.vmap(make_rollout(scene, steps=4000, dt=estimate, observe=ledger),
                                                      in_axes=(None, 0)),
                                  scene.particle_material(), jnp.asarray(factors * estimate))
                for _, scene, estimate in limit_scenes]
    struck = speed_chain(1.0)
    builders.append(functools.partial(_compiled, make_rollout(struck, steps=4000, dt=speed_runs[0][1], observe=ledger),
                                      struck.particle_material(), speed_runs[0][1], None, 1.0))
    builders += [functools.partial(_compiled_rollout, scene, steps, ledger, dtype=dtype, integrator=integrator)
                 for _, _, integrator, dtype, scene in drift_cases]
    programs = iter(_compiled_ahead(builders))
    limits = {}
    for label, scene, estimate in limit_scenes:
        batch = next(programs)(scene.particle_material(), jnp.asarray(factors * estimate))
        stopped = np.asarray(batch.error[:, 1]) != 0
        errors = np.array([_ledger_error(batch.energy[k]) for k in range(len(factors))])

        def largest(good):
            first_bad = int(np.argmin(good)) if not good.all() else len(good)
            return float(factors[first_bad - 1]) if first_bad else None

        stable = largest(~stopped & (errors < 0.5))
        limits[label] = dict(estimated_limit=estimate, stable_over_estimate=stable,
                             accurate_over_estimate=largest(~stopped & (errors < 1e-3)),
                             default_over_stable=1.0 / DEFAULT_SAFETY / stable,
                             unstable_without_stop=[float(f) for f, st, e in zip(factors, stopped, errors)
                                                    if stable and f > stable and not st],
                             factors=factors.tolist(), stopped=stopped.tolist(), ledger_errors=errors.tolist())
    speeds, struck_run = [], next(programs)
    for speed, dt in speed_runs:
        obs = struck_run(struck.particle_material(), dt, None, speed)
        step, code, index = (int(x) for x in np.asarray(obs.error))
        speeds.append(dict(speed=speed, stopped=bool(code), step=step, reason=ERROR_CODES.get(code),
                           ledger_error=_ledger_error(np.asarray(obs.energy)[: step if code else None]),
                           peak_overlap_ratio=float(obs.peak_overlap_ratio)))
    drift = []
    for label, _, integrator, dtype, _ in drift_cases:
        compiled, mat, _, _ = next(programs)
        start = time.perf_counter()
        energy = np.asarray(compiled(mat).energy, float)
        total = energy[:, 0] + energy[:, 1] + energy[:, 2] - energy[:, 3]
        drift.append(dict(law=label, integrator=integrator, dtype=jnp.dtype(dtype).name, steps=steps,
                          seconds=time.perf_counter() - start,
                          final_drift=float((total[-1] - total[0]) / total[0]), max_drift=_ledger_error(energy),
                          dissipated_fraction=float(energy[-1, 2] / total[0])))
    return dict(limits=limits, impact_speeds=speeds, energy_drift=drift)


# --------------------------------------------------------------------------------------------- peers

def _numpy_hertz_chain(n, steps, dt, k_hertz, mass, speed):
    """A plain NumPy RK4 Hertz chain (the naive baseline): positions along z, a striker on bead 0."""
    u = np.zeros(n)
    v = np.zeros(n)
    v[0] = -speed

    def accel(u):
        delta = np.maximum(u[1:] - u[:-1], 0.0)  # overlap of bead k (above) and k+1 (below)
        force = k_hertz * delta * np.sqrt(delta)
        a = np.zeros(n)
        a[:-1] += force / mass
        a[1:] -= force / mass
        return a

    for _ in range(steps):
        k1v, k1u = accel(u), v
        k2v, k2u = accel(u + 0.5 * dt * k1u), v + 0.5 * dt * k1v
        k3v, k3u = accel(u + 0.5 * dt * k2u), v + 0.5 * dt * k2v
        k4v, k4u = accel(u + dt * k3u), v + dt * k3v
        u = u + dt / 6 * (k1u + 2 * k2u + 2 * k3u + k4u)
        v = v + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return u, v


def _load_lammps():
    """The lammps module, or None. The PyPI wheel links MPICH's libmpi.so.12 (from the ``mpich`` wheel,
    installed in ``sys.prefix/lib``): it is preloaded so LD_LIBRARY_PATH need not be set."""
    import ctypes
    import sys

    for folder in (Path(sys.prefix) / "lib", *map(Path, os.environ.get("LD_LIBRARY_PATH", "").split(":"))):
        library = folder / "libmpi.so.12"
        if library.exists():
            ctypes.CDLL(str(library), mode=ctypes.RTLD_GLOBAL)
            break
    try:
        from lammps import lammps
        lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"]).close()
    except (ImportError, OSError):
        return None
    return lammps


def _lammps_hertz(lammps, scene, dt, steps):
    """``scene`` (one material, Hertz, initial velocities, no flats or loads) in LAMMPS: pair_style
    granular with hertz/material, no damping, no tangential force, fix nve/sphere (velocity Verlet).
    Returns the final displacement and velocity (N, 3) and the seconds of the timed run."""
    lat, mat = scene.lattice, scene.materials[0]
    radius = float(lat.radius[0])
    reference = lat.positions.copy()
    lo, hi = reference.min(axis=0) - 4 * radius, reference.max(axis=0) + 4 * radius
    for axis in range(3):
        if lat.periodic[axis]:
            lo[axis], hi[axis] = 0.0, lat.box[axis]
            reference[:, axis] %= lat.box[axis]
    lmp = lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
    lmp.commands_list([
        "units si", "atom_style sphere", "atom_modify map array", "comm_modify vel yes",
        "boundary " + " ".join("p" if p else "f" for p in lat.periodic),
        "region cell block {} {} {} {} {} {} units box".format(*np.ravel(np.stack([lo, hi], axis=1))),
        "create_box 1 cell"])
    n = lat.n_particles
    lmp.create_atoms(n, list(range(1, n + 1)), [1] * n, reference.ravel().tolist(),
                     np.asarray(scene.velocity, float).ravel().tolist())
    lmp.commands_list([
        f"set type 1 diameter {2 * radius!r}", f"set type 1 density {float(mat.density)!r}",
        "pair_style granular",
        f"pair_coeff * * hertz/material {float(mat.youngs_modulus)!r} 0.0 {float(mat.poisson_ratio)!r} "
        "tangential linear_nohistory 0.0 0.0",
        f"neighbor {0.2 * radius!r} bin", "neigh_modify delay 0 every 1 check yes",
        "fix integrate all nve/sphere", f"timestep {dt!r}", "run 0"])
    start = time.perf_counter()
    lmp.command(f"run {steps} pre no post no")
    seconds = time.perf_counter() - start
    order = np.argsort(lmp.numpy.extract_atom("id")[:n])
    x = np.array(lmp.numpy.extract_atom("x")[:n][order])
    v = np.array(lmp.numpy.extract_atom("v")[:n][order])
    lmp.close()
    displacement = x - reference
    for axis in range(3):
        if lat.periodic[axis]:
            box = lat.box[axis]
            displacement[:, axis] = (displacement[:, axis] + 0.5 * box) % box - 0.5 * box
    return displacement, v, seconds


def _hertz_impact_scene(lattice, speed=1.0):
    """SS302 spheres, Hertz law, the top layer moving at ``speed`` (m/s) along -z: no flats or loads."""
    return make_scene(lattice, "ss302", law=ContactLaw(kind="hertz"), velocity=_struck(lattice, speed))


def _lammps_comparison(lammps, label, scene, steps):
    """gcjax (RK4 and velocity Verlet) against LAMMPS (velocity Verlet) on one Hertz scene: run times at
    the default dt, the agreement of the Verlet runs, and the error of each against gcjax RK4 at dt / 8;
    LAMMPS at dt / 2 and dt / 4 gives its error order, hence its run time at gcjax RK4's error."""
    dt = stability_limit(scene) / 20
    lean = Observe(peak_force=False, peak_speed=False)

    def ours(integrator, fraction=1):
        run = jax.jit(make_rollout(scene, steps=steps * fraction, dt=dt / fraction, observe=lean,
                                   integrator=integrator))
        mat = scene.particle_material()
        return np.asarray(run(mat).velocity), _median_time(run, mat, repeats=3)

    reference, _ = ours("rk4", 8)
    scale = np.max(np.abs(reference))
    rk4, rk4_seconds = ours("rk4")
    verlet, verlet_seconds = ours("verlet")
    lammps_runs = []
    for fraction in (1, 2, 4):
        runs = [_lammps_hertz(lammps, scene, dt / fraction, steps * fraction) for _ in range(3 if fraction == 1 else 1)]
        velocity = runs[0][1]
        lammps_runs.append(dict(dt=dt / fraction, seconds=float(np.median([r[2] for r in runs])),
                                error=float(np.max(np.abs(velocity - reference)) / scale)))
        if fraction == 1:
            agreement = float(np.max(np.abs(velocity - verlet)) / scale)
    rk4_error = float(np.max(np.abs(rk4 - reference)) / scale)
    dts = np.array([r["dt"] for r in lammps_runs])
    errors = np.array([r["error"] for r in lammps_runs])
    order = float(np.polyfit(np.log(dts), np.log(errors), 1)[0])
    # LAMMPS dt reaching gcjax RK4's error, and its run time there (time proportional to 1/dt)
    dt_equal = dt * (rk4_error / lammps_runs[0]["error"]) ** (1.0 / order)
    lammps_equal_seconds = lammps_runs[0]["seconds"] * dt / dt_equal
    return dict(scene=label, particles=scene.lattice.n_particles, bonds=len(scene.bonds[0]), steps=steps, dt=dt,
                gcjax_rk4_seconds=rk4_seconds, gcjax_verlet_seconds=verlet_seconds,
                lammps_seconds=lammps_runs[0]["seconds"], lammps_runs=lammps_runs,
                verlet_agreement_with_lammps=agreement, gcjax_rk4_error=rk4_error,
                gcjax_verlet_error=float(np.max(np.abs(verlet - reference)) / scale),
                lammps_error=lammps_runs[0]["error"], lammps_order=order,
                lammps_seconds_at_gcjax_rk4_error=lammps_equal_seconds,
                speedup_over_lammps_at_equal_error=lammps_equal_seconds / rk4_seconds,
                speedup_over_lammps_same_dt=lammps_runs[0]["seconds"] / rk4_seconds)


def peers(quick: bool) -> dict:
    """A plain NumPy RK4 Hertz chain, and (with the lammps module) LAMMPS on a Hertz chain and a Hertz
    3D HCP crystal. LAMMPS runs on one core (one MPI rank); gcjax uses what XLA takes of the machine."""
    n, steps = (1000, 500) if quick else (1000, 2000)
    scene = _hertz_impact_scene(chain(n))
    dt = stability_limit(scene) / 20
    run = jax.jit(make_rollout(scene, steps=steps, dt=dt, observe=Observe(peak_force=False, peak_speed=False)))
    mat = material("ss302")
    p = contact_parameters(mat, mat, RADIUS, RADIUS)
    mass = float(sphere_mass(float(mat.density), RADIUS))
    numpy_run = functools.partial(_numpy_hertz_chain, n, steps, dt, float(p.hertz_coefficient), mass, 1.0)
    # timed in turn, alike (until 2026-12-24 NumPy's was one call, its first: 175 against 87-91 us a step for the
    # calls after it in one process, and gcjax's a median of three after one untimed call)
    gcjax_seconds, numpy_seconds = _interleaved_times([(run, (scene.particle_material(),)), (numpy_run, ())])
    _, v = numpy_run()
    ours = np.asarray(run(scene.particle_material()).velocity)[:, 2]
    out = dict(hertz_chain_particles=n, steps=steps, gcjax_seconds=gcjax_seconds, numpy_seconds=numpy_seconds,
               speedup_over_numpy=numpy_seconds / gcjax_seconds,
               max_velocity_difference=float(np.max(np.abs(ours - v))))
    lammps = _load_lammps()
    if lammps is None:
        out["lammps"] = "LAMMPS not installed (pip install -e '.[bench]'); no comparison made"
        return out
    crystal = hcp(25, 5, 4) if quick else hcp(100, 5, 4)
    out["lammps"] = [_lammps_comparison(lammps, "Hertz chain", scene, steps),
                     _lammps_comparison(lammps, "Hertz 3D HCP", _hertz_impact_scene(crystal), steps)]
    return out


# ------------------------------------------------------------------------------------------- driver

def kernel_variant(source, *, flags=(), quick: bool = False, rounds: int = 9,
                   prefix: str = "gcjaxvariant") -> list[dict]:
    """A changed copy of the compiled bond kernel's source (``gcjax/_bonds.cc``) against the kernel, in one process:
    each scene compiled for both (:func:`gcjax._kernel.load_variant`), both programs timed in turn
    (:func:`_interleaved_times`), and their final states compared. Scenes: the 1000-bead chain (Hertz, observers
    off; plastic, default observers), the 100-sphere scenes of :func:`_small_scenes` and the 960-sphere periodic
    HCP crystal (Hertz and plastic, observers off); ``quick``: the 100-sphere hexagonal and HCP crystals alone.
    Rows: seconds per step of each, their ratio (variant / kernel) and the largest difference of the final
    displacements and velocities relative to their largest magnitude (0: the same bits); ``prefix``: the variant's
    handler names (:func:`gcjax._kernel.load_variant`). Why in one process: alternating processes gave this VM's
    20 % swings between processes (2026-12-25, one change, the 100-sphere HCP Hertz step: 14.4-19.8 us for the
    kernel against 11.8-18.4 for the variant over four pairs); in one process, the machine otherwise idle, two builds
    of the same vector code read 0.979-1.024 on the scenes run on one thread, 0.751-1.008 on the 960-sphere crystal,
    whose passes split over two threads (README, the compiled bond kernel, session 42)."""
    import re

    from . import _kernel

    _kernel.load_variant(source, flags=tuple(flags), prefix=prefix)
    off = Observe(peak_speed=False, peak_force=False, flat_force=False)
    scenes = [(label, case, scene, observe, 2000) for label, case, scene, observe in _small_scenes(off)
              if not quick or label.startswith(("100-sphere hexagonal", "100-sphere HCP"))]
    if not quick:
        for case, law, observe in (("hertz, observers off", ContactLaw(kind="hertz"), off),
                                   ("plastic, default observers", ContactLaw(), Observe())):
            scenes.insert(0, ("1000-bead chain", case, _struck_chain(1000, law),
                              observe, 1000))
        crystal = hcp(12, 10, 8)
        scenes += [("960-sphere HCP", f"{name}, observers off", _drive_scene(crystal, law=law, name="ss302"), off, 200)
                   for name, law in (("hertz", ContactLaw(kind="hertz")), ("plastic", ContactLaw()))]
    rows, calls = [], []
    for label, case, scene, observe, steps in scenes:
        pair = []
        for context in (contextlib.nullcontext(), _kernel.variant(prefix)):
            with context:
                compiled, material_, _, path = _compiled_rollout(scene, steps, observe)
            pair.append(compiled)
            calls.append((compiled, (material_,)))
        handlers = [set(re.findall(r'custom_call_target="([a-z]+)_', p.as_text())) for p in pair]
        if handlers != [{"gcjax"}, {prefix}]:
            raise RuntimeError(f"kernel variant: the {label} ({case}) programs call the handlers of {handlers[0]} and "
                               f"{handlers[1]}, not of gcjax and {prefix} alone ({path}); is the kernel on for it?")
        finals = [np.concatenate([np.ravel(x) for x in (o.displacement, o.velocity)])
                  for o in (p(material_) for p in pair)]
        scale = float(np.max(np.abs(finals[0]))) or 1.0
        rows.append(dict(scene=label, case=f"{case}, {path}", steps=steps,
                         max_relative_difference=float(np.max(np.abs(finals[1] - finals[0]))) / scale))
    times = _interleaved_times(calls, rounds=rounds)
    for row, kernel_s, variant_s in zip(rows, times[::2], times[1::2]):
        steps = row.pop("steps")
        row.update(kernel_seconds_per_step=kernel_s / steps, variant_seconds_per_step=variant_s / steps,
                   ratio=variant_s / kernel_s)
    return rows


SECTIONS = {"work_precision": work_precision, "throughput": throughput, "gradients": gradients,
            "batching": batching, "step_cost": step_cost, "progress_cost": progress_cost,
            "specialisation": specialisation, "symmetry": symmetry, "neighbour_list": neighbour_list,
            "friction": friction, "cores": cores, "side_by_side": side_by_side,
            "wave_front_window": wave_front_window, "stability": stability, "peers": peers}


def run_bench(out_dir="results/bench", *, quick: bool = False, sections=None, progress=print) -> dict:
    """Run the benchmark ``sections`` (default: all of :data:`SECTIONS`), write ``bench.json`` (merged
    into an existing one, so a section can be re-run alone) and the figures."""
    from . import _plot

    sections = list(SECTIONS) if sections is None else list(sections)
    unknown = [name for name in sections if name not in SECTIONS]
    if unknown:
        raise ValueError(f"bench section: got {unknown[0]!r}; use one of {', '.join(SECTIONS)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "bench.json"
    report = json.loads(path.read_text()) if path.exists() and len(sections) < len(SECTIONS) else {}
    report.update(machine=dict(platform=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(),
                               jax=jax.__version__, device=str(jax.devices()[0])), quick=quick)
    start = time.perf_counter()
    seconds = report.setdefault("section_wall_time_s", {})
    for name in sections:
        progress(f"[{time.perf_counter() - start:6.1f} s] {name}")
        began = time.perf_counter()
        try:
            report[name] = SECTIONS[name](quick)
        except Exception as error:
            raise RuntimeError(f"bench section {name!r} failed after {time.perf_counter() - began:.0f} s "
                               f"({type(error).__name__}); the sections before it are saved in {path}") from error
        seconds[name] = time.perf_counter() - began
        _save_report(report, path)  # after each section: one that fails later loses nothing measured
    if len(sections) == len(SECTIONS):
        report["wall_time_s"] = time.perf_counter() - start
        _save_report(report, path)
    _plot.plot_bench(report, out)
    return report


def _save_report(report, path):
    """Write ``report`` to ``path`` with its summaries of the work-precision and throughput rows."""
    if "work_precision" in report:
        report["work_precision_summary"] = _order_and_targets(report["work_precision"])
    if "throughput" in report:
        report["cost_exponents"] = _cost_exponents(report["throughput"])
    path.write_text(json.dumps(report, indent=1, default=float))
