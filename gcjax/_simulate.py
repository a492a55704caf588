"""Running scenes: :func:`simulate` (one scene, its errors raised as :class:`gcjax.SimulationError` with the step,
the code and the particle or bond), :func:`simulate_many` (scenes spread over the host devices, each compiled once and
programs shared between scenes that differ only in their materials, speeds, dt or length) and :func:`run_batch` (one
rollout vmapped over a batch, sharded over the devices), on :func:`gcjax.make_rollout`'s compiled rollouts."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _kernel, _progress
from ._materials import Material
from ._progress import progress_enabled, rollout_progress
from ._rollout import (DEFAULT_SAFETY, ERROR_CODES, Observables, Observe, SimulationError, SimulationResult,
                       make_rollout, stability_limit)
from ._scene import Scene
from ._symmetry import expand_observables, reduce_scene
from ._validity import warn_validity

__all__ = ["simulate", "simulate_many", "run_batch", "use_host_cores"]


def simulate(scene: Scene, *, duration: float | None = None, steps: int | None = None, dt: float | None = None,
             observe: Observe = Observe(), dtype=jnp.float64, checkpoint: str = "auto",
             check_time_step: bool = True, integrator: str = "rk4", symmetry: bool = True,
             progress: bool | None = None, kernel: bool | None = None) -> SimulationResult:
    """Run ``scene`` for ``duration`` seconds (or ``steps`` steps) with RK4, compiled; raise
    :class:`SimulationError` (with the partial result) if the run went non-finite or out of range.

    A periodic scene that is uniform across each layer (materials, initial state, loads, flats without
    footprints: the wave-speed protocol) runs on its smallest periodic cell, one particle per layer
    (:func:`gcjax._symmetry.reduce_scene`), and its records are expanded to the full scene
    (``result.reduction`` says so, ``result.simulated_particles`` how many ran); ``symmetry=False``
    runs the full cell.

    A scene beyond the contact law's range of validity (:mod:`gcjax._validity`: impact speeds or loads
    whose estimated overlap exceeds 0.1 r*) warns (:class:`gcjax.ValidityWarning`) before compiling.
    ``progress`` shows a bar on stderr once the compiled run has lasted 2 s; by default (None) for runs of
    at least ``gcjax._progress.MIN_WORK`` particle-steps unless :func:`gcjax.set_progress` or
    ``GCJAX_PROGRESS=0`` turned bars off. ``kernel``: the compiled bond kernel, as in :func:`make_rollout`
    (``GCJAX_KERNEL=0`` turns it off everywhere). :func:`simulate_many` runs several scenes at once."""
    job = _compiled_job(_planned_job(scene, duration=duration, steps=steps, dt=dt, observe=observe, dtype=dtype,
                                     checkpoint=checkpoint, check_time_step=check_time_step, integrator=integrator,
                                     symmetry=symmetry, progress=progress, kernel=kernel, warn_at=4))
    with rollout_progress(job.steps, desc=f"{scene.n_particles} spheres"):
        observables = jax.block_until_ready(job.compiled(job.materials))
    return _finished(job, observables)


def simulate_many(scenes, *, devices=None, cancel=None, **options) -> list[SimulationResult]:
    """:func:`simulate` of each of ``scenes`` with the keyword ``options`` (an item of ``scenes`` may be a pair
    (scene, dict of options for it alone, over the shared ones)), one run on each of
    ``devices`` at a time (default: the local devices; :func:`use_host_cores`, which the CLI calls, makes one per
    core): a thread per device compiles its next scene and runs it there, so runs overlap each other and the
    compiles. On this 2-core machine two drop-tower runs (2592 spheres) side by side, one per host device, take
    1.5x less time than one after the other on both cores (``gcjax bench --only side_by_side``). Runs with frames
    that differ only in their materials, dt, duration and an exact factor on every initial velocity (the drop
    tower's materials and impact speeds) share one program, compiled once for the longest of them on the device
    whose queue is planned to reach it first, where the other workers run it too (:func:`_shared_programs`,
    :func:`_shared_homes`, :func:`_shared_job`: their own dt, factor and step count are its arguments, the blocks
    after a run's steps skipped): the paper's 13 drop-tower runs compile 7 programs instead of 13 (9, one a
    device, until session 34). Results in the order of ``scenes``, each the same as :func:`simulate`'s: bit for
    bit where a run has a program of its own (the same program), to round-off where it shares one (differently
    fused; 2e-14 of the largest value, tested to 1e-12), without progress bars. Every run is checked before any
    compiles (a bad argument raises its ``ValueError`` at once) and shared out among the devices beforehand
    (:func:`_shared_out`), so that the same call compiles each run for the same device again and finds it in
    JAX's persistent compilation cache (whose key holds the device). A run that stops (:class:`SimulationError`) is
    raised once the runs already started have finished, and none starts after it (where several, the first in the
    order of ``scenes``). ``cancel`` (a :class:`threading.Event`): once it is set no further run starts (those
    running finish) and, if a run was left out, the call raises a ``RuntimeError``; an exception in the calling
    thread while it waits (a ``KeyboardInterrupt``) sets it too, so that the call ends with the runs already
    started instead of running the rest."""
    import threading

    devices = jax.local_devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("devices: got an empty list; give at least one device (default: jax.local_devices())")
    options = dict(options, progress=False)
    jobs = [item if isinstance(item, tuple) else (item, {}) for item in scenes]  # (scene, its own options)
    plans = []
    for scene, own in jobs:  # the ValidityWarning points at the caller (the runs' threads have none)
        plans.append(_planned_job(scene, **dict(options, **own), warn_at=4))
    _kernel.available()  # build and register the kernel once, before the threads trace
    results, errors, lock = [None] * len(plans), {}, threading.Lock()
    stop = threading.Event() if cancel is None else cancel
    programs = _shared_programs(plans)

    groups = [k if program is None else program.group for k, program in enumerate(programs)]
    costs = [plan.work for plan in plans]
    queues = _shared_out(costs, len(devices), groups=groups, compile_cost=COMPILE_WORK)
    # each shared program compiled once, on the device whose queue reaches it first in the schedule (the same
    # device every time, for the persistent compilation cache); the other queues wait for it and run it there
    shared = {group: (home, concurrent.futures.Future())
              for group, home in _shared_homes(queues, costs, groups, programs).items()}

    def worker(index, device, queue):
        try:
            for k in queue:
                with lock:
                    if errors or stop.is_set():
                        return
                try:
                    job = _compiled_job(plans[k], device=device) if programs[k] is None else \
                        _shared_job(plans[k], programs[k], devices, index, *shared[programs[k].group])
                    observables = jax.block_until_ready(job.compiled(job.materials, *job.arguments))
                    results[k] = _finished(job, _trimmed(observables, job) if job.arguments else observables)
                except _NotCompiled:  # its compiling worker stopped (an error or cancel): this one stops too
                    return
                except Exception as error:  # a stop, or an argument make_rollout refuses: no run starts after it
                    with lock:
                        errors[k] = error
        finally:  # the programs this worker was to compile and did not: those waiting for them stop
            for home, future in shared.values():
                if home == index and not future.done():
                    future.set_exception(_NotCompiled())
    with concurrent.futures.ThreadPoolExecutor(len(devices)) as pool:
        try:
            for done in [pool.submit(worker, index, device, queue)
                         for index, (device, queue) in enumerate(zip(devices, queues)) if queue]:
                done.result()
        except BaseException:
            stop.set()  # the workers end after their current runs
            raise
    if errors:
        raise errors[min(errors)]
    if any(result is None for result in results):
        raise RuntimeError(f"simulate_many: cancelled; {sum(r is None for r in results)} of {len(results)} runs "
                           "were not run (cancel was set)")
    return results


def _shared_out(costs, n_devices: int, *, groups=None, compile_cost=0) -> list[list[int]]:
    """Indices of ``costs`` shared out among ``n_devices`` queues: the largest first, each to the queue where
    it would end first (the first of equals): its cost so far plus this one's, plus ``compile_cost`` unless
    the queue already holds a run of the same ``groups`` entry (default: every run its own; runs that share a
    program compile it once, and a queue that did not compile it waits for it), so that the last runs to finish
    are short ones (longest processing time first, within 4/3 of the best split). Deterministic: the same costs
    give the same queues."""
    groups = range(len(costs)) if groups is None else groups
    queues, loads, held = [[] for _ in range(n_devices)], [0] * n_devices, [set() for _ in range(n_devices)]
    for k in sorted(range(len(costs)), key=lambda k: -costs[k]):  # a stable sort: equal costs keep their order
        ends = [load + costs[k] + (0 if groups[k] in have else compile_cost) for load, have in zip(loads, held)]
        best = ends.index(min(ends))
        queues[best].append(k)
        loads[best] = ends[best]
        held[best].add(groups[k])
    return queues


COMPILE_WORK = 12_000_000  # particle-steps that one compile costs, for _shared_out: the drop tower's ~2.5 s
# against its 3D plastic step's ~4.7e6 particle-steps/s on one host device (2026-12-20)


class _Program(NamedTuple):
    """The program that several :func:`simulate_many` runs share (its group, first run and step count) and what
    one of them gives it."""

    group: int  # index of the group's first run
    base: _Plan  # the run whose scene the program is made from
    steps: int  # the longest run's steps, rounded up to the block
    speed_scale: float  # this run's initial velocities over the base's
    run_steps: int  # this run's steps, rounded up to the block


def _shared_programs(plans) -> list:
    """For each plan, the :class:`_Program` it shares with others (the same structure, :func:`_speed_scale`),
    or None where it is the only run of its structure (it compiles as :func:`simulate` would)."""
    found = []  # (group, base plan, members)
    for k, plan in enumerate(plans):
        for group, base, members in found:
            scale = _speed_scale(base, plan)
            if scale is not None:
                members.append((k, scale))
                break
        else:
            found.append((k, plan, [(k, 1.0)]))
    programs = [None] * len(plans)
    for group, base, members in found:
        if len(members) > 1:
            block = int(base.rollout_options["observe"].frames_every)
            own = {k: -(-plans[k].steps // block) * block for k, _ in members}
            for k, scale in members:
                programs[k] = _Program(group, base, max(own.values()), scale, own[k])
    return programs


def _speed_scale(base: _Plan, plan: _Plan) -> float | None:
    """The factor on ``base``'s initial velocities (particles' and moving flats') with which ``plan`` runs
    ``base``'s program, its materials, dt and step count given as arguments (:func:`make_rollout`'s ``run``),
    or None where it needs a program of its own: other rollout options, no frames (the step count skips
    blocks of frames), a cell that differs in anything but its materials and initial velocities, or
    velocities that the factor does not give exactly in the run's dtype."""
    options = base.rollout_options
    if plan.rollout_options != options or not options["observe"].frames_every:
        return None
    a, b = base.target, plan.target
    moving = ("materials", "layout", "velocity", "flats")
    still = lambda flat: dataclasses.replace(flat, velocity=0.0, lateral_velocity=(0.0, 0.0))  # noqa: E731
    if not (all(_identical(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
                if f.name not in moving)
            and _identical([still(flat) for flat in a.flats], [still(flat) for flat in b.flats])):
        return None
    dtype = np.dtype(options["dtype"])
    va, vb = (np.asarray(_initial_velocities(scene), dtype) for scene in (a, b))
    if not np.any(va):
        return None if np.any(vb) else 1.0
    k = int(np.argmax(np.abs(va)))
    scale = float(vb[k]) / float(va[k])
    exact = scale != 0.0 and math.isfinite(scale) and np.array_equal(va * np.asarray(scale, dtype), vb)
    return scale if exact else None


def _initial_velocities(scene: Scene) -> np.ndarray:
    """Every initial velocity that ``speed_scale`` scales: the particles', the moving flats' (normal and lateral)."""
    particles = np.zeros(3 * scene.n_particles) if scene.velocity is None else np.ravel(scene.velocity)
    flats = [[flat.velocity, *flat.lateral_velocity] if flat.moving else [0.0, 0.0, 0.0] for flat in scene.flats]
    return np.concatenate([particles, np.ravel(np.asarray(flats, float))])


def _identical(a, b) -> bool:
    """Deep equality of scene parts: dataclasses field by field, sequences item by item, arrays by value."""
    if a is b:
        return True
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(_identical(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_identical, a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
                and a.dtype == b.dtype and bool(np.array_equal(a, b)))
    return type(a) is type(b) and bool(a == b)


def _shared_job(plan: _Plan, program: _Program, devices, index: int, home: int, future) -> "_Job":
    """A run of a shared ``program`` by the worker of ``devices[index]``: the run's own materials, dt, velocity
    factor and step count are the program's arguments. The program is compiled once, by the worker of its
    ``home`` queue, for that queue's device (``future``: the program, once compiled), which the other workers wait
    for and run it on too: XLA:CPU runs two calls of
    one program at once as fast as two programs on two host devices (the drop tower's 2592-sphere plastic run,
    both threads at once: 0.21 s either way, 0.15 s alone; 800 spheres 0.16-0.17 s, 0.12-0.13 s alone;
    2026-12-24), and the paper's drop tower then compiles 7 programs instead of 9 (each 3-5 s of a core)."""
    started = time.perf_counter()
    if index == home and not future.done():  # only the home worker sets it: compiled at its first run of it
        try:
            future.set_result(_shared_function(program).lower(*_placed(
                program.base.target.particle_material(), program.base.dt, 1.0, program.steps,
                device=devices[home])).compile())
        except BaseException as error:  # the workers waiting for it take the same error
            future.set_exception(error)
            raise
    compiled = future.result()
    materials, *arguments = _placed(plan.target.particle_material(), plan.dt, program.speed_scale,
                                    program.run_steps, device=devices[home])
    return _Job(plan, compiled, materials, program.run_steps, started, tuple(arguments))


class _NotCompiled(Exception):
    """A shared program's compiling worker stopped before compiling it (an error elsewhere, or ``cancel``)."""


def _shared_homes(queues, costs, groups, programs) -> dict:
    """``group -> queue index`` for the groups of runs that share a program: the queue whose first run of the
    group starts first in the schedule (its earlier runs' ``costs`` summed; the first queue of equals).
    Deterministic, and free of waits in a circle: a queue waits for a program only where its home queue was
    planned to reach it no later."""
    homes, starts = {}, {}
    for q, queue in enumerate(queues):
        planned = 0
        for k in queue:
            if programs[k] is not None and (groups[k] not in starts or planned < starts[groups[k]]):
                homes[groups[k]], starts[groups[k]] = q, planned
            planned += costs[k]
    return homes


def _shared_function(program: _Program):
    """The jitted rollout of a shared ``program``: ``(materials, dt, speed_scale, steps) -> Observables``."""
    run = make_rollout(program.base.target, steps=program.steps, dt=program.base.dt, **program.base.rollout_options)
    return jax.jit(lambda materials, dt, speed_scale, steps: run(materials, dt=dt, speed_scale=speed_scale,
                                                                 steps=steps))


def _placed(materials, dt, speed_scale, steps, *, device):
    """A shared program's arguments on ``device`` (None: the default device)."""
    values = (materials, np.float64(dt), np.float64(speed_scale), np.int32(steps))
    return jax.device_put(values, device) if device is not None else values


def _trimmed(observables: Observables, job: "_Job") -> Observables:
    """A shared program's records cut to the job's own steps (the later blocks were skipped: zeros)."""
    def first(x, n):  # on the host (a slice of a device array compiled a program per shape: 30 in gcjax paper)
        return jax.device_put(np.asarray(x)[:n], x.sharding)

    cut = lambda series: None if series is None else first(series, job.steps)  # noqa: E731
    frames = observables.frames
    if frames is not None:
        every = int(job.plan.rollout_options["observe"].frames_every)
        frames = jax.tree_util.tree_map(lambda x: first(x, job.steps // every), frames)
    return observables._replace(flat_force=cut(observables.flat_force), energy=cut(observables.energy),
                                layer_speed=cut(observables.layer_speed), frames=frames)


class _Plan(NamedTuple):
    """A checked :func:`simulate` run before it compiles: its scene, dt, step count and the cell that runs."""

    scene: Scene
    target: Scene  # what runs: the scene, or its smallest periodic cell
    reduction: object  # a gcjax._symmetry.Reduction, or None where the scene itself runs
    dt: float
    steps: int
    rollout_options: dict  # make_rollout's keyword options (observe, dtype, checkpoint, ...)

    @property
    def work(self) -> int:
        """Particle-steps: what a run costs, near enough to share runs out among devices."""
        return self.target.n_particles * self.steps


class _Job(NamedTuple):
    """A compiled :func:`simulate` run before it runs: what :func:`_finished` needs to make its result."""

    plan: _Plan
    compiled: object
    materials: Material  # the compiled run's argument, on its device
    steps: int  # the plan's steps rounded up to the rollout's block
    started: float  # time.perf_counter() at the start of the compilation
    arguments: tuple = ()  # a shared program's further arguments: dt, speed scale, steps (_shared_job)


def _planned_job(scene: Scene, *, duration=None, steps=None, dt=None, observe=Observe(), dtype=jnp.float64,
                 checkpoint="auto", check_time_step=True, integrator="rk4", symmetry=True, progress=None,
                 kernel=None, warn_at: int | None = None) -> _Plan:
    """Check :func:`simulate`'s arguments, choose dt, the step count and the cell; the
    :class:`ValidityWarning` points ``warn_at`` frames up (None: no warning, the caller gave it)."""
    if (duration is None) == (steps is None):
        raise ValueError("simulate: give exactly one of duration (s) or steps")
    limit = stability_limit(scene)
    if dt is None and not math.isfinite(limit):
        raise ValueError("dt: this scene has no contacts, so no default time step exists; give dt (s)")
    if dt is None:
        dt = limit / DEFAULT_SAFETY
    elif not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: got {dt!r}; it must be a positive time step in s")
    elif check_time_step and dt > limit:
        raise ValueError(f"dt: {dt:.4g} s is above the estimated RK4 stability limit {limit:.4g} s of this scene; "
                         f"use dt <= {limit:.4g} s or leave dt unset (default {limit / DEFAULT_SAFETY:.4g} s)")
    if duration is not None:
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"duration: got {duration!r}; it must be positive (s)")
        steps = int(math.ceil(duration / dt - 1e-9))
    if warn_at is not None:
        warn_validity(scene, stacklevel=warn_at)
    reduced, reduction = reduce_scene(scene) if symmetry else (None, None)
    target = scene if reduced is None else reduced
    long_run = steps * target.n_particles >= _progress.MIN_WORK  # chunked: a stop returns early
    if progress is None:
        progress = progress_enabled() and long_run
    return _Plan(scene, target, reduction if reduced is not None else None, float(dt), int(steps),
                 dict(observe=observe, dtype=dtype, checkpoint=checkpoint, integrator=integrator, progress=progress,
                      chunked=progress or long_run, kernel=kernel))


def _compiled_job(plan: _Plan, *, device=None) -> _Job:
    """Compile a planned run (for ``device``; None: the default device)."""
    started = time.perf_counter()
    run = make_rollout(plan.target, steps=plan.steps, dt=plan.dt, **plan.rollout_options)
    materials = plan.target.particle_material()
    if device is not None:
        materials = jax.device_put(materials, device)
    compiled = jax.jit(run).lower(materials).compile()
    return _Job(plan, compiled, materials, run.steps, started)


def _finished(job: _Job, observables: Observables) -> SimulationResult:
    """The :class:`SimulationResult` of a job's run, or its :class:`SimulationError` where it stopped."""
    scene, dt, reduction = job.plan.scene, job.plan.dt, job.plan.reduction
    if reduction is not None:
        observables = expand_observables(observables, reduction)
    result = SimulationResult(observables, dt, job.steps, scene, reduction,
                              wall_time=time.perf_counter() - job.started)
    step, code, index = (int(x) for x in np.asarray(observables.error))
    if code:
        observables = _hold_after(observables, step)
        result = dataclasses.replace(result, observables=observables)
        raise SimulationError(
            f"simulation stopped at step {step} (t = {step * dt:.6g} s): {ERROR_CODES[code]}"
            f"{_where(scene, observables, code, index)}; {_fix(code, dt, index)}",
            step=step, code=code, index=index, result=result)
    return result


def _where(scene, observables, code, index) -> str:
    """Where a stop happened, for its message: the bond's particles, or the particle."""
    if code == 5:
        return ""
    if code != 2:
        return f" at particle {index}"
    pairs = scene.bonds[:2] if observables.contact_pairs is None else np.asarray(observables.contact_pairs)
    return f" at bond {index} (particles {pairs[0][index]}-{pairs[1][index]})"


def _fix(code, dt, index) -> str:
    if code == 5:
        return (f"give the scene a larger neighbour list, e.g. NeighbourList(capacity={2 * index}) (now {index} "
                "pairs; [contacts] capacity in a scene file), or a smaller skin where one sphere gathered more "
                "contacts than its table holds (6 more than any sphere had within reach at the start)")
    if code in (2, 3):
        return (f"lower the impact energy (the contact law holds to 0.5 r*, calibrated to 0.1 r*; `gcjax speeds` "
                f"measures the stop speed per material); a smaller dt (now {dt:.4g} s) helps only an unstable run")
    return f"reduce dt (now {dt:.4g} s) or the impact energy"


def _hold_after(observables: Observables, step: int) -> Observables:
    """Per-step series of a run that stopped at ``step`` held at their value there (the state froze)."""
    def hold(series):
        if series is None:
            return None
        series = np.array(series)
        series[step + 1:] = series[step]
        return series

    return observables._replace(flat_force=hold(observables.flat_force), energy=hold(observables.energy),
                                layer_speed=hold(observables.layer_speed))


def _loops_over_members(run) -> bool:
    """Whether a device runs its members of a batch one after another (``lax.map``) rather than vmapped: where
    ``run`` is a rollout on the compiled bond kernel, whose calls under ``vmap`` run once per member with the rest
    of the step vectorised around them. Measured (2026-12-24, one process, the bench's batching scene: a
    100-sphere hexagonal crystal, plastic, 500 steps; ms per simulation at batch 1 / 4 / 16): vmap 14.7 / 21.0 /
    18.0, ``lax.map`` 12.1 / 11.9 / 11.5, the results bit for bit the same; sharded over two host devices, a batch
    of 8: vmap 64.5 ms per simulation, ``shard_map`` of ``lax.map`` 6.0 (960-sphere HCP, 200 steps: 96.3 against
    19.5). The structured paths' chains keep ``vmap``, which vectorises their kernels' JAX references
    (``gcjax sweep``)."""
    return getattr(run, "path", "").startswith("compiled bond kernel")


def run_batch(run, batch, *extra, devices=None):
    """``run`` over a batch (leading axis of every leaf of ``batch`` and ``extra``), sharded over ``devices``
    (default: ``jax.devices()``, every device of every process) along the batch axis with ``jax.sharding``:
    ``jax.vmap(run)``, or where the rollout runs the compiled bond kernel each device's members one after another
    (``jax.shard_map`` of ``lax.map``; :func:`_loops_over_members`). A batch that does not split evenly is padded
    with copies of its last member, whose results are dropped. Results equal the single-device ones (to round-off:
    the programs may order sums differently).

    Several processes (hosts, or processes on one machine): each runs the same program, calls
    ``jax.distributed.initialize(...)`` before any computation (on CPUs after
    ``jax.config.update("jax_cpu_collectives_implementation", "gloo")``) and passes the same whole batch;
    each device computes its members, and every process gets the whole result back (as host arrays)."""
    from jax.sharding import NamedSharding, PartitionSpec

    devices = jax.devices() if devices is None else list(devices)
    size = jax.tree_util.tree_leaves(batch)[0].shape[0]
    padded = -(-size // len(devices)) * len(devices)

    def pad(x):
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[-1:], padded - size, axis=0)]) if padded > size else x

    mesh, program = _batch_program(run, tuple(devices))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    placed = jax.tree_util.tree_map(  # each process fills the shards of its own devices
        lambda x: jax.make_array_from_callback(x.shape, sharding, lambda index: x[index]),
        jax.tree_util.tree_map(pad, (batch, *extra)))
    result = program(*placed)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        result = multihost_utils.process_allgather(result, tiled=True)
    return jax.tree_util.tree_map(lambda x: x[:size], result) if padded > size else result


@functools.lru_cache(maxsize=8)
def _batch_program(run, devices: tuple):
    """(mesh, jitted program) of :func:`run_batch` for ``run`` over ``devices``, made once a pair: a loop of
    ``run_batch`` calls on one rollout compiles once (until session 40 each call jitted a new wrapper, compiling
    again; the last 8 pairs are kept)."""
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.asarray(devices), ("batch",))
    if _loops_over_members(run):
        batched = jax.shard_map(lambda *members: jax.lax.map(lambda one: run(*one), members), mesh=mesh,
                                in_specs=PartitionSpec("batch"), out_specs=PartitionSpec("batch"),
                                check_vma=False)  # each device's members alone: no collectives to check
    else:
        batched = jax.vmap(run)
    return mesh, jax.jit(batched)


def use_host_cores(count: int | None = None) -> int:
    """Make XLA's CPU backend expose ``count`` host devices (default: the number of cores, at most 8), so
    that :func:`run_batch` spreads a batch over the cores; a single rollout still runs on one. Works only
    before JAX's first computation (later it changes nothing); returns the number of local devices the
    process will have. The CLI calls it at start; ``GCJAX_HOST_DEVICES=1`` keeps one device."""
    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # a jax without it: assume the backend is up (nothing is changed)
        def backends_are_initialized():
            return True

    if count is None:
        count = int(os.environ.get("GCJAX_HOST_DEVICES", 0)) or min(os.cpu_count() or 1, 8)
    flags = os.environ.get("XLA_FLAGS", "")
    if backends_are_initialized() or "xla_force_host_platform_device_count" in flags or count <= 1:
        return jax.local_device_count()
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={int(count)}".strip()
    return jax.local_device_count()
