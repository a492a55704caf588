"""Scene files (TOML) for ``gcjax run``: parsing and validation into a Scene and run options.

The format is documented in the README ("Scene files"); every unknown key is an error, so a typo
cannot silently change a simulation.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from ._contact import ContactLaw, contact_parameters
from ._lattice import chain, hcp, hexagonal
from ._materials import custom_material, material
from ._rollout import Observe
from ._scene import base_flat, hexagon, impactor, make_scene, wave_drive, Load

__all__ = ["load_scene_file"]

_SECTIONS = {
    "lattice": {"kind", "layers", "width", "nx", "ny", "radius", "periodic"},
    "materials": {"names", "custom", "layers"},
    "law": {"kind", "energy_guard", "rate_dependent", "smoothing", "constants"},
    "flats": {"kind", "mass", "speed", "hexagon_side", "center"},
    "loads": {"layers", "particles", "force", "duration", "start"},
    "drive": {"force_per_contact", "duration"},
    "velocities": {"layers", "particles", "velocity"},
    "run": {"duration", "dt", "dtype"},
    "observe": {"arrival_fraction", "energy", "frames_every", "peak_force", "flat_force"},
}


def _check_keys(where, table, allowed):
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table")
    unknown = set(table) - allowed
    if unknown:
        raise ValueError(f"{where}: unknown key {sorted(unknown)[0]!r}; allowed: {', '.join(sorted(allowed))}")


def _select(lattice, entry, where):
    if "particles" in entry:
        index = np.asarray(entry["particles"], int)
        if index.size == 0 or index.min() < 0 or index.max() >= lattice.n_particles:
            raise ValueError(f"{where}.particles: indices must lie in 0..{lattice.n_particles - 1}")
        return index
    layers = np.asarray(entry.get("layers", [0]), int)
    if layers.size == 0 or layers.min() < 0 or layers.max() >= lattice.n_layers:
        raise ValueError(f"{where}.layers: layer indices must lie in 0..{lattice.n_layers - 1}")
    return np.flatnonzero(np.isin(lattice.layer, layers))


def load_scene_file(path):
    """Parse a scene file; returns (scene, run options dict, observe)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"scene file {str(path)!r} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML ({error})") from None
    unknown = set(data) - set(_SECTIONS)
    if unknown:
        raise ValueError(f"{path}: unknown section [{sorted(unknown)[0]}]; allowed: {', '.join(_SECTIONS)}")
    for name in ("lattice", "materials", "law", "drive", "run", "observe"):
        if name in data:
            _check_keys(f"[{name}]", data[name], _SECTIONS[name])
    for name in ("flats", "loads", "velocities"):
        for k, entry in enumerate(data.get(name, [])):
            _check_keys(f"[[{name}]] #{k + 1}", entry, _SECTIONS[name])

    lat = data.get("lattice", {})
    kind = lat.get("kind", "chain")
    radius = float(lat.get("radius", 3.175e-3))
    layers = int(lat.get("layers", 10))
    periodic = bool(lat.get("periodic", True))
    if kind == "chain":
        lattice = chain(layers, radius=radius)
    elif kind == "hexagonal":
        lattice = hexagonal(layers, int(lat.get("width", 5)), radius=radius, periodic=periodic)
    elif kind == "hcp":
        lattice = hcp(layers, int(lat.get("nx", 3)), int(lat.get("ny", 4)), radius=radius, periodic=periodic)
    else:
        raise ValueError(f"[lattice] kind: got {kind!r}; use 'chain', 'hexagonal' or 'hcp'")

    mats_table = data.get("materials", {})
    mats = [material(name) for name in mats_table.get("names", [] if mats_table.get("custom") else ["ss302"])]
    for k, entry in enumerate(mats_table.get("custom", [])):
        _check_keys(f"[[materials.custom]] #{k + 1}", entry,
                    {"name", "youngs_modulus", "poisson_ratio", "density", "yield_stress", "rate_constant"})
        mats.append(custom_material(**entry))
    layout = None
    if "layers" in mats_table:
        per_layer = np.asarray(mats_table["layers"], int)
        if per_layer.size == 0:
            raise ValueError("[materials] layers: give at least one material index")
        layout = per_layer[lattice.layer % per_layer.size]

    law = ContactLaw(**data.get("law", {}))
    flats = []
    for k, entry in enumerate(data.get("flats", [])):
        flat_kind = entry.get("kind")
        if flat_kind == "base":
            flats.append(base_flat(lattice))
        elif flat_kind == "impactor":
            footprint = None
            if "hexagon_side" in entry:
                center = entry.get("center", list(0.5 * (lattice.positions[:, :2].min(0)
                                                         + lattice.positions[:, :2].max(0))))
                footprint = hexagon(float(entry["hexagon_side"]), center)
            if "mass" not in entry or "speed" not in entry:
                raise ValueError(f"[[flats]] #{k + 1}: an impactor needs mass (kg) and speed (m/s)")
            flats.append(impactor(lattice, mass=float(entry["mass"]), speed=float(entry["speed"]),
                                  footprint=footprint))
        else:
            raise ValueError(f"[[flats]] #{k + 1} kind: got {flat_kind!r}; use 'base' or 'impactor'")

    loads = []
    for k, entry in enumerate(data.get("loads", [])):
        where = f"[[loads]] #{k + 1}"
        if "force" not in entry or "duration" not in entry:
            raise ValueError(f"{where}: needs force (N per particle, a 3-vector) and duration (s)")
        loads.append(Load(particles=_select(lattice, entry, where), force=np.asarray(entry["force"], float),
                          duration=float(entry["duration"]), start=float(entry.get("start", 0.0))))
    if "drive" in data:
        drive = data["drive"]
        per_contact = drive.get("force_per_contact", "2Fp")
        if per_contact == "2Fp":
            top_material = mats[0 if layout is None else int(layout[0])]
            per_contact = 2.0 * float(contact_parameters(top_material, top_material, radius, radius).force_p)
        loads.append(wave_drive(lattice, float(per_contact), duration=float(drive.get("duration", 100e-6))))

    velocity = None
    for k, entry in enumerate(data.get("velocities", [])):
        velocity = np.zeros((lattice.n_particles, 3)) if velocity is None else velocity
        velocity[_select(lattice, entry, f"[[velocities]] #{k + 1}")] = np.asarray(entry["velocity"], float)

    scene = make_scene(lattice, mats, layout, law=law, flats=flats, loads=loads, velocity=velocity)
    run = data.get("run", {})
    if "duration" not in run:
        raise ValueError("[run] duration: missing; give the simulated time in s")
    options = dict(duration=float(run["duration"]), dt=run.get("dt"), dtype=run.get("dtype", "float64"))
    if options["dtype"] not in ("float64", "float32"):
        raise ValueError(f"[run] dtype: got {options['dtype']!r}; use 'float64' or 'float32'")
    if not (math.isfinite(options["duration"]) and options["duration"] > 0):
        raise ValueError(f"[run] duration: got {options['duration']!r}; it must be positive (s)")
    obs = data.get("observe", {})
    observe = Observe(arrival_fraction=obs.get("arrival_fraction"), energy=bool(obs.get("energy", True)),
                      frames_every=int(obs.get("frames_every", 0)), peak_force=bool(obs.get("peak_force", True)),
                      flat_force=bool(obs.get("flat_force", True)))
    return scene, options, observe


def run_scene_file(path, out_dir) -> dict:
    """Run a scene file; write ``summary.json``, ``observables.npz`` and figures into ``out_dir``."""
    import json
    import time

    import jax.numpy as jnp

    from ._analysis import layer_arrival_times, local_wave_speeds, mean_wave_speed, pulse_duration
    from ._plot import plot_crystal, plot_flat_force
    from ._rollout import simulate

    scene, options, observe = load_scene_file(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    result = simulate(scene, duration=options["duration"], dt=options["dt"], observe=observe,
                      dtype=jnp.float32 if options["dtype"] == "float32" else jnp.float64)
    wall = time.perf_counter() - start
    obs = result.observables
    lat = scene.lattice
    summary = dict(scene=dict(file=str(path), lattice=lat.kind, particles=lat.n_particles, layers=lat.n_layers,
                              bonds=len(scene.bonds[0]), materials=[m.name for m in scene.materials],
                              law=scene.law.kind, flats=[f.name for f in scene.flats], loads=len(scene.loads)),
                   steps=result.steps, dt=result.dt, duration=result.steps * result.dt, wall_time=wall,
                   simulated_particles=result.simulated_particles)
    arrays = dict(time=result.times, displacement=np.asarray(obs.displacement), velocity=np.asarray(obs.velocity),
                  positions=lat.positions, layer=lat.layer)
    if obs.peak_force is not None:
        peak = np.asarray(obs.peak_force)
        arrays["peak_force"] = peak
        summary["peak_contact_force"] = float(peak.max())
        summary["peak_force_particle"] = int(peak.argmax())
        summary["peak_force_per_layer"] = [float(peak[lat.layer == k].max()) for k in range(lat.n_layers)]
        plot_crystal(lat, peak, out / "peak_force.png", title=f"{Path(path).stem}: peak contact force")
    if obs.flat_force is not None:
        force = np.asarray(obs.flat_force)
        arrays["flat_force"] = force
        summary["flats"] = {}
        for k, flat in enumerate(scene.flats):
            f = force[:, k]
            summary["flats"][flat.name] = dict(  # contact_duration: the force above 1 % of its peak
                peak_force=float(f.max()), impulse=float(np.sum(f) * result.dt),
                contact_duration=pulse_duration(f, result.dt))
        plot_flat_force(result.times, force, [f.name for f in scene.flats], out / "flat_force.png")
    if obs.energy is not None:
        energy = np.asarray(obs.energy)
        arrays["energy"] = energy
        total = energy[:, 0] + energy[:, 1] + energy[:, 2] - energy[:, 3]
        scale = max(float(np.max(np.abs(energy))), 1e-300)
        summary["energy"] = dict(kinetic=float(energy[-1, 0]), elastic=float(energy[-1, 1]),
                                 dissipated=float(energy[-1, 2]), work_of_loads=float(energy[-1, 3]),
                                 balance_error=float(np.max(np.abs(total - total[0])) / scale))
    if obs.arrival_time is not None:
        arrival = np.asarray(obs.arrival_time)
        arrays["arrival_time"] = arrival
        times = layer_arrival_times(arrival, lat.layer)
        local = local_wave_speeds(times, lat.layer_spacing)
        summary["layer_arrival_times"] = times.tolist()
        summary["local_wave_speeds"] = local.tolist()
        if lat.n_layers >= 7:
            try:
                summary["wave_speed"] = mean_wave_speed(local)
            except ValueError as error:
                summary["wave_speed_error"] = str(error)
    np.savez_compressed(out / "observables.npz", **arrays)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary
