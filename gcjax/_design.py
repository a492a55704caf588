"""Inverse design: per-particle material layouts as differentiable design variables, objectives of the
observables, and an optax loop with atomic checkpoints.

An objective is a function ``f(observables, mass, dt) -> scalar`` of a rollout's observables, the
per-particle masses (kg) and the time step (s); the factories below build them and ``weighted_sum``
composes them.

Parameterisation. Each free particle p has logits theta_p (one per candidate material); its weights are
w_p = softmax(beta theta_p), with a projection sharpness beta raised during the optimisation (w tends to
one-hot as beta grows). Frozen particles keep the scene's layout. Particle properties are the
weight-averages of the candidates' (:func:`gcjax.mix_materials`), so every per-contact parameter is a
differentiable function of theta.

Budgets (optional, by penalty): ``mass_penalty`` adds weight * (M / M_target - 1)^2 (or only its excess
with ``upper=True``); ``fraction_penalty`` adds weight * sum_m (f_m - f_m,target)^2 with f_m the mean
weight of material m over the free particles.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pickle
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._materials import Material, mix_materials, sphere_mass
from ._progress import progress_bar
from ._scene import Scene, flat_contacts

__all__ = ["Design", "smooth_max", "steering_angle", "side_momentum", "flat_peak_force", "particle_peak_force",
           "transmitted_impulse", "transmitted_angle", "patch_peak_force", "patch_impulse", "base_patch",
           "region_kinetic_energy", "weighted_sum", "mass_penalty", "fraction_penalty", "optimize",
           "OptimizationResult", "OptimizationError"]


@dataclasses.dataclass(frozen=True, eq=False)
class Design:
    """Which particles are designed (``free``, a boolean (N,) mask) over the scene's candidate materials."""

    scene: Scene
    free: np.ndarray

    @property
    def n_free(self) -> int:
        return int(np.count_nonzero(self.free))

    def weights(self, logits, sharpness=1.0):
        """(N, M) weights: softmax(sharpness * logits) on free particles, the scene's layout elsewhere."""
        free_weights = jax.nn.softmax(sharpness * logits, axis=-1)
        base = jnp.asarray(self.scene.layout)
        return base.at[np.flatnonzero(self.free)].set(free_weights)

    def material(self, logits, sharpness=1.0) -> Material:
        return mix_materials(list(self.scene.materials), self.weights(logits, sharpness))

    def initial_logits(self, layout=None, *, strength: float = 0.0, seed: int = 0):
        """Logits favouring ``layout`` (material indices (N,) or None = uniform) by ``strength``, plus a
        small random perturbation that breaks symmetry."""
        n_materials = len(self.scene.materials)
        logits = np.zeros((self.n_free, n_materials))
        if layout is not None:
            logits += strength * np.eye(n_materials)[np.asarray(layout)[self.free]]
        logits += 1e-3 * np.random.default_rng(seed).normal(size=logits.shape)
        return jnp.asarray(logits)

    def hard_layout(self, logits) -> np.ndarray:
        """The projected design: material index per particle (argmax on free particles)."""
        layout = np.asarray(self.scene.layout).argmax(axis=1)
        layout[self.free] = np.asarray(logits).argmax(axis=1)
        return layout

    def logits_of(self, layout, *, strength: float = 50.0):
        """Logits whose projection is ``layout`` (for evaluating hand-made designs)."""
        return jnp.asarray(strength * np.eye(len(self.scene.materials))[np.asarray(layout)[self.free]])

    def particle_mass(self, logits, sharpness=1.0):
        """Per-particle masses, kg."""
        density = self.material(logits, sharpness).density
        return sphere_mass(density, jnp.asarray(self.scene.lattice.radius))

    def mass(self, logits, sharpness=1.0):
        """Total mass of the crystal, kg."""
        return jnp.sum(self.particle_mass(logits, sharpness))


# ----------------------------------------------------------------------------------------- objectives

def smooth_max(values, temperature):
    """tau log sum exp(x / tau) over all entries: max(x) <= smooth_max <= max(x) + tau log(n), so it
    converges to the maximum as tau -> 0 (tau in the units of x)."""
    values = jnp.ravel(values)
    return temperature * jax.nn.logsumexp(values / temperature)


def _window(frames_step, dt, window):
    t = frames_step * dt
    return (t >= window[0]) & (t <= window[1])


def steering_angle(region, window, *, target_deg: float, axis=(0.0, 0.0, -1.0), lateral=(1.0, 0.0, 0.0)):
    """Loss (rad^2) between the momentum-weighted velocity direction of the ``region`` particles over the
    frames in ``window`` (s, s) and ``target_deg`` (to the drive axis, positive towards ``lateral``)."""
    region = np.asarray(region)
    target = math.radians(target_deg)

    def objective(observables, mass, dt):
        frames = observables.frames
        weight = _window(frames.step, dt, window)[:, None, None]
        momentum = jnp.sum(weight * frames.velocity[:, region] * mass[region][None, :, None], axis=(0, 1))
        along, across = momentum @ jnp.asarray(axis), momentum @ jnp.asarray(lateral)
        moving = (along != 0) | (across != 0)  # atan2 has no derivative at (0, 0): no momentum, angle 0
        angle = jnp.arctan2(jnp.where(moving, across, 0.0), jnp.where(moving, along, 1.0))
        return (angle - target) ** 2

    return objective


def side_momentum(region, window, *, lateral=(1.0, 0.0, 0.0)):
    """Minus the lateral momentum (kg m/s, summed over the frames in ``window``) of the ``region`` particles:
    minimising it pushes momentum sideways."""
    region = np.asarray(region)

    def objective(observables, mass, dt):
        frames = observables.frames
        weight = _window(frames.step, dt, window)[:, None]
        lateral_speed = frames.velocity[:, region] @ jnp.asarray(lateral)
        return -jnp.sum(weight * lateral_speed * mass[region][None, :])

    return objective


def flat_peak_force(flat: int, *, temperature: float):
    """Smooth maximum over time of the force on flat ``flat`` (N; ``temperature`` in N)."""
    def objective(observables, mass, dt):
        return smooth_max(observables.flat_force[:, flat], temperature)

    return objective


def particle_peak_force(particles, *, temperature: float):
    """Smooth maximum over the frames and the ``particles`` of their summed contact force (N)."""
    particles = np.asarray(particles)

    def objective(observables, mass, dt):
        return smooth_max(observables.frames.contact_force[:, particles], temperature)

    return objective


def transmitted_impulse(flat: int):
    """Impulse delivered to flat ``flat``, N s (sum of force x dt)."""
    def objective(observables, mass, dt):
        return jnp.sum(observables.flat_force[:, flat]) * dt

    return objective


def region_kinetic_energy(region):
    """The energy reaching a region, J: sum over its spheres of m_i v_i^2 / 2 with v_i the peak speed along the
    drive axis (``Observe(peak_speed=True)``, forward motion only). It bounds from above the forward kinetic
    energy the region holds at any one time, and is differentiable in the layout through the masses and the
    peak speeds. ``region``: a boolean mask or the indices of the particles."""
    region = np.asarray(region)
    region = np.flatnonzero(region) if region.dtype == bool else region.astype(int)
    if region.size == 0:
        raise ValueError("region: no particle selected; the energy reaching a region needs at least one")

    def objective(observables, mass, dt):
        if observables.peak_speed is None:
            raise ValueError("region_kinetic_energy needs Observe(peak_speed=True)")
        speed = jnp.maximum(observables.peak_speed[region], 0.0)
        return 0.5 * jnp.sum(mass[region] * speed ** 2)

    return objective


def _flat_contact_weights(observables, weight):
    if observables.flat_contact_peak_force is None:
        raise ValueError("this objective needs Observe(flat_contacts=True): the per-sphere peak force and impulse "
                         "on each flat")
    if weight == "peak":
        return observables.flat_contact_peak_force
    return observables.flat_contact_impulse


def _check_weight(weight):
    if weight not in ("peak", "impulse"):
        raise ValueError(f"weight: got {weight!r}; use 'peak' (per-sphere peak force) or 'impulse'")


def transmitted_angle(scene: Scene, *, flat: int = 0, weight: str = "peak", impact=None, lateral=(1.0, 0.0)):
    """The steering angle (rad) of what reaches flat ``flat``: atan(offset / depth), with offset the
    ``weight``-weighted centroid of the sphere-flat contacts ('peak': each sphere's peak force on the flat;
    'impulse': its impulse) from the impact point along ``lateral`` (x-y), and depth the distance along z
    from the impact point to the centres of the spheres on the flat. ``impact`` (x, y, z) defaults to the
    striker's starting centre, or the centroid of the top layer. Positive towards ``lateral``. Needs
    ``Observe(flat_contacts=True)``; a differentiable function of the layout (the centroid is a ratio of
    sums of per-contact maxima or integrals)."""
    _check_weight(weight)
    particle, owner, _ = flat_contacts(scene)
    mine = owner == flat
    if not np.any(mine):
        raise ValueError(f"flat {flat}: no sphere touches it; the steering angle needs spheres on the flat")
    positions = scene.lattice.positions
    if impact is None:
        top = scene.lattice.layer == 0
        impact = positions[-1] if scene.striker is not None else positions[top].mean(axis=0)
    impact = np.asarray(impact, float)
    on_flat = positions[particle[mine]]
    direction = np.asarray(lateral, float) / np.linalg.norm(lateral)
    offset = jnp.asarray((on_flat[:, :2] - impact[:2]) @ direction)
    depth = float(abs(impact[2] - on_flat[:, 2].mean()))
    contacts = np.flatnonzero(mine)

    def angle(observables, mass, dt):
        w = _flat_contact_weights(observables, weight)[contacts]
        total = jnp.sum(w)
        # nothing arrived (a total below sqrt(tiny), 1.5e-154 in float64: at most a far precursor): angle 0. A
        # smaller total would give 1/total ~ inf in the derivative, NaN through the rollout (a steer run too
        # short for the wave to reach the base had NaN gradients)
        arrived = total > jnp.sqrt(jnp.finfo(total.dtype).tiny)
        centroid = jnp.where(arrived, jnp.sum(w * offset) / jnp.where(arrived, total, 1.0), 0.0)
        return jnp.arctan(centroid / depth)

    return angle


def base_patch(scene: Scene, *, half_width: float, flat: int = 0, center=None) -> np.ndarray:
    """Boolean mask over :func:`gcjax.flat_contacts` of the contacts with flat ``flat`` whose sphere centres lie
    within ``half_width`` (m, laterally) of ``center`` (x, y; default: under the striker or the top layer's
    centroid): the protected patch of a base."""
    particle, owner, _ = flat_contacts(scene)
    positions = scene.lattice.positions
    if center is None:
        center = positions[-1] if scene.striker is not None else positions[scene.lattice.layer == 0].mean(axis=0)
    distance = np.linalg.norm(positions[particle][:, :2] - np.asarray(center, float)[:2], axis=1)
    patch = (owner == flat) & (distance <= half_width)
    if not np.any(patch):
        raise ValueError(f"base_patch: no sphere on flat {flat} lies within half_width {half_width!r} m of "
                         f"{np.asarray(center)[:2].tolist()}; widen the patch")
    return patch


def patch_peak_force(patch, *, temperature: float):
    """Smooth maximum (N; ``temperature`` in N) over the contacts in ``patch`` (a mask over
    :func:`gcjax.flat_contacts`) of the peak force each sphere delivered to the flat."""
    patch = np.flatnonzero(np.asarray(patch))

    def objective(observables, mass, dt):
        return smooth_max(_flat_contact_weights(observables, "peak")[patch], temperature)

    return objective


def patch_impulse(patch):
    """Impulse (N s) delivered through the contacts in ``patch`` (a mask over :func:`gcjax.flat_contacts`)."""
    patch = np.flatnonzero(np.asarray(patch))

    def objective(observables, mass, dt):
        return jnp.sum(_flat_contact_weights(observables, "impulse")[patch])

    return objective


def weighted_sum(*terms):
    """sum_k w_k f_k for terms (w_k, f_k) of objectives."""
    def objective(observables, mass, dt):
        return sum(w * f(observables, mass, dt) for w, f in terms)

    return objective


def mass_penalty(design: Design, target: float, *, weight: float = 10.0, upper: bool = False):
    """weight (M/M_target - 1)^2 (only where M > M_target with ``upper``): a penalty on the logits."""
    def penalty(logits, sharpness):
        excess = design.mass(logits, sharpness) / target - 1.0
        return weight * (jnp.maximum(excess, 0.0) if upper else excess) ** 2

    return penalty


def fraction_penalty(design: Design, fractions, *, weight: float = 10.0):
    """weight sum_m (f_m - target_m)^2 over the mean weights of the free particles."""
    fractions = jnp.asarray(fractions)

    def penalty(logits, sharpness):
        mean = jnp.mean(jax.nn.softmax(sharpness * logits, axis=-1), axis=0)
        return weight * jnp.sum((mean - fractions) ** 2)

    return penalty


# ------------------------------------------------------------------------------------------ the loop

@dataclasses.dataclass
class OptimizationResult:
    logits: jnp.ndarray
    history: list  # one dict per iteration: iteration, objective, sharpness, seconds
    iterations: int
    wall_time: float


def _save_atomic(path: Path, payload) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as handle:
        pickle.dump(payload, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)  # a crash leaves either the old or the new checkpoint, never half of one


class OptimizationError(RuntimeError):
    """The objective or its gradient went non-finite at ``iteration``; ``result`` holds the history up to
    the last finite iteration and the logits at which it was evaluated. The checkpoint is left as that
    iteration wrote it (its logits are those after its update, the resume point)."""

    def __init__(self, message, *, iteration, result):
        super().__init__(message)
        self.iteration, self.result = iteration, result


def _check_finite(value, grad, iteration, checkpoint, result) -> None:
    """Raise :class:`OptimizationError` before a non-finite objective or gradient reaches the optimiser."""
    value = float(value)
    grad = np.asarray(grad)
    bad = ~np.isfinite(grad)
    if math.isfinite(value) and not bad.any():
        return
    what = f"objective {value!r}" if not math.isfinite(value) else "gradient"
    where = f"; {int(bad.sum())} of {grad.size} gradient entries are non-finite" if bad.any() else ""
    kept = (f"; the checkpoint {str(checkpoint)!r} keeps iteration {iteration - 1}"
            if checkpoint is not None and iteration > 1 else "")
    raise OptimizationError(
        f"optimisation stopped at iteration {iteration}: non-finite {what}{where}{kept}. The loss or its "
        "gradient is not finite at these logits: check the objective (e.g. a division by a zero measure) "
        "and that every run stays in the contact law's range", iteration=iteration, result=result)


def _converged(history, iterations, tolerance, patience) -> bool:
    """The objective changed by less than ``tolerance`` (relative) over the last ``patience`` iterations at
    the final sharpness."""
    if tolerance is None or len(history) < max(iterations, patience + 1):
        return False
    now, before = history[-1]["objective"], history[-1 - patience]["objective"]
    return abs(now - before) <= tolerance * max(abs(now), 1e-300)


def optimize(loss: Callable, logits, *, iterations: int, optimizer=None, sharpness=(1.0, 1.0),
             checkpoint: str | Path | None = None, resume: bool = False, progress=print,
             max_iterations: int | None = None, tolerance: float | None = None, patience: int = 5,
             value_and_grad=None, on_iteration=None) -> OptimizationResult:
    """Minimise ``loss(logits, sharpness)`` with optax; sharpness goes geometrically from ``sharpness[0]``
    to ``sharpness[1]`` over ``iterations``. ``loss`` may return ``(total, per_start)`` for several starts
    stacked along the first axis of ``logits`` (e.g. a vmapped loss summed): each start then follows its own
    gradient (Adam is elementwise), the history keeps every start's objective and ``objective`` is the best.
    With ``tolerance`` the loop goes on at the final sharpness, up to ``max_iterations``, until the objective
    changed by less than ``tolerance`` (relative) over the last ``patience`` iterations.
    ``value_and_grad`` replaces ``jax.jit(jax.value_and_grad(loss))`` (to share one compiled gradient);
    ``on_iteration(logits)`` returns a dict added to each iteration's history entry (e.g. hard objectives).

    After every iteration the logits, optimiser state and history are written atomically to ``checkpoint``;
    with ``resume`` the loop continues from it and loses no completed iteration. A non-finite objective or
    gradient stops the loop at once with :class:`OptimizationError` (the checkpoint keeps the last finite
    iteration)."""
    optimizer = optax.adam(0.1) if optimizer is None else optimizer
    per_start = isinstance(jax.eval_shape(loss, logits, float(sharpness[0])), tuple)
    if value_and_grad is None:
        value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=per_start))
    state, history, start = optimizer.init(logits), [], 0
    checkpoint = None if checkpoint is None else Path(checkpoint)
    if resume and checkpoint is not None and checkpoint.exists():
        with open(checkpoint, "rb") as handle:
            saved = pickle.load(handle)
        logits, state, history = jnp.asarray(saved["logits"]), saved["state"], saved["history"]
        start = len(history)
        progress(f"resumed from {checkpoint} after iteration {start}")
    last = max(iterations, max_iterations or 0) if tolerance is not None else iterations
    began = time.perf_counter()
    last_finite = logits  # the logits of the last iteration whose objective and gradient were finite
    for it in progress_bar(range(start, last), total=last - start, desc="design", unit="iteration"):
        if _converged(history, iterations, tolerance, patience):
            break
        beta = sharpness[0] * (sharpness[1] / sharpness[0]) ** (min(it, iterations - 1) / max(iterations - 1, 1))
        t0 = time.perf_counter()
        value, grad = value_and_grad(logits, beta)
        value, starts = value if per_start else (value, None)
        _check_finite(value, grad, it + 1, checkpoint,
                      OptimizationResult(last_finite, history, it, time.perf_counter() - began))
        last_finite = logits
        updates, state = optimizer.update(grad, state, logits)
        logits = optax.apply_updates(logits, updates)
        entry = dict(iteration=it + 1, objective=float(value if starts is None else jnp.min(starts)),
                     sharpness=float(beta), seconds=time.perf_counter() - t0)
        if starts is not None:
            entry["objectives"] = np.asarray(starts).tolist()
        if on_iteration is not None:
            entry.update(on_iteration(logits))
        history.append(entry)
        progress(f"iteration {it + 1}/{last}: objective {entry['objective']:.6g} (sharpness {beta:.3g}, "
                 f"{entry['seconds']:.1f} s)")
        if checkpoint is not None:
            _save_atomic(checkpoint, dict(logits=np.asarray(logits), state=jax.device_get(state), history=history))
    return OptimizationResult(logits, history, len(history), time.perf_counter() - began)
