"""``gcjax bench``: run time against error, throughput and scaling, gradients, batching, specialised
paths and a plain NumPy peer. Every time is a median of repeated runs after compilation; the report
quotes ratios measured in the same run (this machine's timings are noisy)."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._contact import ContactLaw, contact_parameters
from ._lattice import chain, hcp, hexagonal
from ._materials import material, sphere_mass
from ._rollout import Observe, make_rollout, stability_limit
from ._scene import Load, base_flat, make_scene, wave_drive

__all__ = ["run_bench"]

RADIUS = 3.175e-3


def _median_time(function, *args, repeats: int = 3) -> float:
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
    the stability limit / 320) against wall time, for RK4 and velocity Verlet over a range of dt."""
    layers = 16 if quick else 30
    scenes = {"1D plastic chain": chain(layers), "2D hexagonal": hexagonal(layers, 5), "3D HCP": hcp(layers, 3, 4)}
    fractions = (5, 10, 20, 40, 80) if quick else (5, 10, 20, 40, 80, 160)
    rows = []
    for label, lattice in scenes.items():
        scene = _drive_scene(lattice)
        limit = stability_limit(scene)
        # every run ends at the same time: steps = base * (fraction / 5), the reference 64x the coarsest
        base = int(round((layers * lattice.layer_spacing / 900.0 + 20e-6) / (limit / 5)))
        observe = Observe(peak_force=True, layer_speed=True)

        def run(dt, integrator):
            r = make_rollout(scene, steps=int(round(base * (limit / 5) / dt)), dt=dt, observe=observe,
                             integrator=integrator)
            f = jax.jit(r)
            mat = scene.particle_material()
            seconds = _median_time(f, mat, repeats=2)
            return f(mat), seconds

        from ._analysis import series_arrival_times

        ref, _ = run(limit / 320, "rk4")
        ref_arrival = series_arrival_times(np.asarray(ref.layer_speed), limit / 320)
        ref_peak = np.asarray(ref.peak_force)
        ref_u = np.asarray(ref.displacement)
        for integrator in ("rk4", "verlet"):
            for fraction in fractions:
                dt = limit / fraction
                obs, seconds = run(dt, integrator)
                arrival = series_arrival_times(np.asarray(obs.layer_speed), dt)
                ok = np.isfinite(arrival) & np.isfinite(ref_arrival) & (ref_arrival > 0)
                rows.append(dict(
                    scene=label, integrator=integrator, safety=fraction, dt=dt, seconds=seconds,
                    arrival_error=float(np.max(np.abs(arrival[ok] - ref_arrival[ok])) / np.max(ref_arrival[ok])),
                    peak_force_error=float(np.max(np.abs(np.asarray(obs.peak_force) - ref_peak)) / ref_peak.max()),
                    state_error=float(np.max(np.abs(np.asarray(obs.displacement) - ref_u)) / np.max(np.abs(ref_u)))))
    return rows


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
    """Particle-steps and bond-force evaluations per second against N, float64 and float32."""
    sizes = {
        "1D": [chain(n) for n in ((100, 1000, 10000) if quick else (100, 1000, 10000, 100000))],
        "2D": [hexagonal(r, 10) for r in ((10, 100, 1000) if quick else (10, 100, 1000, 10000))],
        "3D": [hcp(l, 5, 4) for l in ((5, 50, 500) if quick else (5, 50, 500, 5000))],
    }
    rows = []
    for dim, lattices in sizes.items():
        for lattice in lattices:
            scene = _drive_scene(lattice)
            n_bonds = len(scene.bonds[0])
            steps = 200
            for dtype in (jnp.float64, jnp.float32):
                run = jax.jit(make_rollout(scene, steps=steps, dt=stability_limit(scene) / 20,
                                           observe=Observe(peak_force=False, peak_speed=False), dtype=dtype))
                seconds = _median_time(run, scene.particle_material())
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
    """Time and XLA temporary memory of the gradient of a peak-force objective against the forward run."""
    lattice = chain(100)
    scene = make_scene(lattice, ["ss440c", "al2017"], np.zeros(100, int), flats=[base_flat(lattice)],
                       loads=[Load(np.array([0]), np.array([0.0, 0.0, -500.0]), 1.0)], law=ContactLaw(smoothing=0.02))
    dt = stability_limit(scene) / 20
    rows = []
    for steps in ((1000, 10000) if quick else (1000, 10000, 100000)):
        for scheme in ("none", "sqrt"):
            run = make_rollout(scene, steps=steps, dt=dt, observe=Observe(flat_force=True, peak_force=False,
                                                                          peak_speed=False), checkpoint=scheme)

            def loss(weight):
                mat = scene.particle_material(jnp.stack([1 - weight, weight], axis=1))
                return jnp.max(run(mat).flat_force)

            weight = jnp.full(100, 0.3)
            forward, gradient = jax.jit(loss), jax.jit(jax.grad(loss))
            memory = gradient.lower(weight).compile().memory_analysis().temp_size_in_bytes
            memory_forward = forward.lower(weight).compile().memory_analysis().temp_size_in_bytes
            t_forward, t_gradient = _median_time(forward, weight, repeats=2), _median_time(gradient, weight, repeats=2)
            rows.append(dict(steps=steps, scheme=scheme, forward_seconds=t_forward, gradient_seconds=t_gradient,
                             time_ratio=t_gradient / t_forward, gradient_temp_bytes=int(memory),
                             forward_temp_bytes=int(memory_forward)))
    return rows


# ------------------------------------------------------------------------------------------- batching

def batching(quick: bool) -> list[dict]:
    lattice = hexagonal(20, 5)
    scene = _drive_scene(lattice)
    run = make_rollout(scene, steps=500, dt=stability_limit(scene) / 20, observe=Observe(peak_force=False))
    base = scene.particle_material()
    rows = []
    for size in ((1, 4, 16) if quick else (1, 2, 4, 8, 16, 32, 64)):
        batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (size,) + x.shape), base)
        seconds = _median_time(jax.jit(jax.vmap(run)), batch, repeats=2)
        rows.append(dict(batch=size, seconds_per_simulation=seconds / size))
    return rows


# ------------------------------------------------------------------------------------ specialisation

def specialisation(quick: bool) -> dict:
    """Speed-up of each compiled-out feature against the general path on the same 3D crystal."""
    lattice = hcp(20 if quick else 50, 3, 4)
    steps = 400
    variants = {
        "general (plastic, exact geometry, energy ledger, flats)":
            _drive_scene(lattice, **{"flats": [base_flat(lattice)]}),
        "no flats": _drive_scene(lattice),
        "hertz law": _drive_scene(lattice, law=ContactLaw(kind="hertz")),
        "small-strain kinematics": _drive_scene(lattice, small_strain=True),
    }
    rows = {}
    for name, scene in variants.items():
        observe = Observe(energy=True) if name.startswith("general") else Observe(peak_force=False)
        run = jax.jit(make_rollout(scene, steps=steps, dt=stability_limit(scene) / 20, observe=observe))
        rows[name] = _median_time(run, scene.particle_material()) / steps
    lean = jax.jit(make_rollout(variants["no flats"], steps=steps, dt=stability_limit(variants["no flats"]) / 20,
                                observe=Observe(peak_force=False, peak_speed=False, flat_force=False)))
    rows["no flats, observers off"] = _median_time(lean, variants["no flats"].particle_material()) / steps
    general = rows["general (plastic, exact geometry, energy ledger, flats)"]
    return {name: dict(seconds_per_step=t, speedup=general / t) for name, t in rows.items()}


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


def peers(quick: bool) -> dict:
    n, steps = (1000, 500) if quick else (1000, 2000)
    mat = material("ss302")
    velocity = np.zeros((n, 3))
    velocity[0, 2] = -1.0
    scene = make_scene(chain(n), mat, law=ContactLaw(kind="hertz"), velocity=velocity)
    dt = stability_limit(scene) / 20
    run = jax.jit(make_rollout(scene, steps=steps, dt=dt, observe=Observe(peak_force=False, peak_speed=False)))
    gcjax_seconds = _median_time(run, scene.particle_material())
    p = contact_parameters(mat, mat, RADIUS, RADIUS)
    mass = float(sphere_mass(float(mat.density), RADIUS))
    start = time.perf_counter()
    u, v = _numpy_hertz_chain(n, steps, dt, float(p.hertz_coefficient), mass, 1.0)
    numpy_seconds = time.perf_counter() - start
    ours = np.asarray(run(scene.particle_material()).velocity)[:, 2]
    try:
        import lammps  # noqa: F401

        lammps_note = "the lammps module imports, but the LAMMPS comparison is not implemented yet"
    except ImportError:
        lammps_note = "LAMMPS not installed (optional 'bench' extra); no comparison made"
    return dict(hertz_chain_particles=n, steps=steps, gcjax_seconds=gcjax_seconds, numpy_seconds=numpy_seconds,
                speedup_over_numpy=numpy_seconds / gcjax_seconds,
                max_velocity_difference=float(np.max(np.abs(ours - v))), lammps=lammps_note)


# ------------------------------------------------------------------------------------------- driver

def run_bench(out_dir="results/bench", *, quick: bool = False, progress=print) -> dict:
    from . import _plot

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = dict(machine=dict(platform=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(),
                               jax=jax.__version__, device=str(jax.devices()[0])), quick=quick)
    start = time.perf_counter()
    for name, function in (("work_precision", work_precision), ("throughput", throughput),
                           ("gradients", gradients), ("batching", batching), ("specialisation", specialisation),
                           ("peers", peers)):
        progress(f"[{time.perf_counter() - start:6.1f} s] {name}")
        report[name] = function(quick)
    report["work_precision_summary"] = _order_and_targets(report["work_precision"])
    report["cost_exponents"] = _cost_exponents(report["throughput"])
    report["wall_time_s"] = time.perf_counter() - start
    (out / "bench.json").write_text(json.dumps(report, indent=1, default=float))
    _plot.plot_bench(report, out)
    return report
