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
from ._lattice import chain, fcc, hcp, hexagonal
from ._materials import custom_material, material
from ._rollout import Observe
from ._friction import Friction
from ._neighbours import NeighbourList
from ._scene import (FOOTPRINT_TOLERANCE, TOUCHING, Load, Striker, base_flat, central_sphere, flat_contacts, hexagon,
                     impactor, make_scene, wave_drive)

__all__ = ["load_scene_file"]

_NUMBER, _INT, _BOOL, _STR, _VECTOR, _INTS, _STRS, _TABLES = ("a number", "an integer", "true or false", "a string",
                                                           "a list of 3 numbers", "a list of integers",
                                                           "a list of strings", "a list of tables")
_SCHEMA = {  # section -> key -> the TOML type its value must have (ranges are checked where the value is used)
    "lattice": {"kind": _STR, "layers": _INT, "width": _INT, "nx": _INT, "ny": _INT, "radius": _NUMBER,
                "periodic": _BOOL, "face": _STR, "rows": _STR, "basal": _STR},
    "materials": {"names": _STRS, "custom": _TABLES, "layers": _INTS},
    "law": {"kind": _STR, "energy_guard": _BOOL, "rate_dependent": _BOOL, "smoothing": _NUMBER, "constants": _STR},
    "flats": {"kind": _STR, "mass": _NUMBER, "speed": _NUMBER, "hexagon_side": _NUMBER, "center": _NUMBER + "s",
              "footprint_tolerance": _NUMBER, "angle_deg": _NUMBER, "azimuth_deg": _NUMBER},
    "loads": {"layers": _INTS, "particles": _INTS, "force": _VECTOR, "duration": _NUMBER, "start": _NUMBER},
    "drive": {"force_per_contact": _NUMBER, "duration": _NUMBER},
    "velocities": {"layers": _INTS, "particles": _INTS, "velocity": _VECTOR},
    "striker": {"x": _NUMBER, "y": _NUMBER, "speed": _NUMBER, "angle_deg": _NUMBER, "azimuth_deg": _NUMBER,
                "radius": _NUMBER, "material": _STR, "capture": _NUMBER, "standoff": _NUMBER},
    "contacts": {"kind": _STR, "skin": _NUMBER, "capacity": _INT},
    "friction": {"coefficient": _NUMBER, "flat_coefficient": _NUMBER},
    "run": {"duration": _NUMBER, "dt": _NUMBER, "dtype": _STR},
    "observe": {"arrival_fraction": _NUMBER, "energy": _BOOL, "frames_every": _INT, "peak_force": _BOOL,
                "flat_force": _BOOL, "flat_contacts": _BOOL},
    "custom": {"name": _STR, "youngs_modulus": _NUMBER, "poisson_ratio": _NUMBER, "density": _NUMBER,
               "yield_stress": _NUMBER, "rate_constant": _NUMBER},
}
_SECTIONS = {name: set(keys) for name, keys in _SCHEMA.items()}


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _has_type(value, kind) -> bool:
    if kind == _NUMBER:
        return _is_number(value)
    if kind == _INT:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == _BOOL:
        return isinstance(value, bool)
    if kind == _STR:
        return isinstance(value, str)
    if not isinstance(value, list):
        return False
    if kind == _VECTOR:
        return len(value) == 3 and all(_is_number(v) for v in value)
    item = {_INTS: _INT, _STRS: _STR, _NUMBER + "s": _NUMBER}.get(kind)
    return all(isinstance(v, dict) for v in value) if kind == _TABLES else all(_has_type(v, item) for v in value)


def _check_keys(where, table, allowed, schema=None):
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table")
    unknown = set(table) - allowed
    if unknown:
        raise ValueError(f"{where}: unknown key {sorted(unknown)[0]!r}; allowed: {', '.join(sorted(allowed))}")
    for key, value in table.items():
        kind = (schema or {}).get(key)
        if kind == _NUMBER and key == "force_per_contact" and value == "2Fp":
            continue
        if kind is not None and not _has_type(value, kind):
            raise ValueError(f"{where} {key}: got {value!r}; it must be {kind}"
                             + (" (finite)" if kind == _NUMBER else ""))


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
    sections = [name for name in _SECTIONS if name != "custom"]
    unknown = set(data) - set(sections)
    if unknown:
        raise ValueError(f"{path}: unknown section [{sorted(unknown)[0]}]; allowed: {', '.join(sections)}")
    for name in ("lattice", "materials", "law", "drive", "run", "observe", "striker", "contacts", "friction"):
        if name in data:
            _check_keys(f"[{name}]", data[name], _SECTIONS[name], _SCHEMA[name])
    for name in ("flats", "loads", "velocities"):
        if not isinstance(data.get(name, []), list):
            raise ValueError(f"[[{name}]]: expected an array of tables (write [[{name}]], not [{name}])")
        for k, entry in enumerate(data.get(name, [])):
            _check_keys(f"[[{name}]] #{k + 1}", entry, _SECTIONS[name], _SCHEMA[name])
    for k, entry in enumerate(data.get("materials", {}).get("custom", [])):
        _check_keys(f"[[materials.custom]] #{k + 1}", entry, _SECTIONS["custom"], _SCHEMA["custom"])

    lat = data.get("lattice", {})
    kind = lat.get("kind", "chain")
    radius = float(lat.get("radius", 3.175e-3))
    layers = int(lat.get("layers", 10))
    periodic = bool(lat.get("periodic", True))
    if kind == "chain":
        lattice = chain(layers, radius=radius)
    elif kind == "hexagonal":
        lattice = hexagonal(layers, int(lat.get("width", 5)), radius=radius, periodic=periodic,
                            rows=lat.get("rows", "parallel"))
    elif kind == "hcp":
        lattice = hcp(layers, int(lat.get("nx", 3)), int(lat.get("ny", 4)), radius=radius, periodic=periodic,
                      basal=lat.get("basal", "parallel"))
    elif kind == "fcc":
        lattice = fcc(layers, int(lat.get("nx", 3)), int(lat.get("ny", 4)), face=lat.get("face", "111"), radius=radius,
                      periodic=periodic)
    else:
        raise ValueError(f"[lattice] kind: got {kind!r}; use 'chain', 'hexagonal', 'hcp' or 'fcc'")
    for key, owner, values in (("face", "fcc", "'111' or '100'"), ("rows", "hexagonal", "'parallel' or 'normal'"),
                               ("basal", "hcp", "'parallel' or 'normal'")):
        if key in lat and kind != owner:
            raise ValueError(f"[lattice] {key}: applies to kind = '{owner}' only ({values})")

    mats_table = data.get("materials", {})
    mats = [material(name) for name in mats_table.get("names", [] if mats_table.get("custom") else ["ss302"])]
    for entry in mats_table.get("custom", []):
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
                center = entry.get("center", list(lattice.positions[central_sphere(lattice), :2]))
                footprint = hexagon(float(entry["hexagon_side"]), center)
            if "mass" not in entry or "speed" not in entry:
                raise ValueError(f"[[flats]] #{k + 1}: an impactor needs mass (kg) and speed (m/s)")
            flats.append(impactor(lattice, mass=float(entry["mass"]), speed=float(entry["speed"]),
                                  footprint=footprint,
                                  footprint_tolerance=float(entry.get("footprint_tolerance", FOOTPRINT_TOLERANCE)),
                                  angle_deg=float(entry.get("angle_deg", 0.0)),
                                  azimuth_deg=float(entry.get("azimuth_deg", 0.0))))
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

    striker = _striker(data["striker"], lattice, mats) if "striker" in data else None
    scene = make_scene(lattice, mats, layout, law=law, flats=flats, loads=loads, velocity=velocity, striker=striker,
                       neighbour_list=_neighbour_list(data.get("contacts", {})), friction=_friction(data))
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
                      flat_force=bool(obs.get("flat_force", True)), flat_contacts=bool(obs.get("flat_contacts", False)))
    return scene, options, observe


def _neighbour_list(entry) -> NeighbourList | None:
    """[contacts]: kind "static" (default: the bonds of the crystal) or "neighbour_list" (contacts that form
    during the run) with its skin (sphere radii) and capacity (pairs)."""
    kind = entry.get("kind", "static")
    if kind not in ("static", "neighbour_list"):
        raise ValueError(f"[contacts] kind: got {kind!r}; use 'static' (the crystal's bonds) or 'neighbour_list' "
                         "(contacts that form during the run)")
    if kind == "static":
        extra = sorted(set(entry) - {"kind"})
        if extra:
            raise ValueError(f"[contacts] {extra[0]}: applies to kind = 'neighbour_list' only")
        return None
    return NeighbourList(**{k: v for k, v in entry.items() if k != "kind"})


def _friction(data) -> Friction | None:
    """[friction]: coefficient (required in the section) and flat_coefficient; no section: frictionless."""
    if "friction" not in data:
        return None
    entry = data["friction"]
    if "coefficient" not in entry:
        raise ValueError("[friction] coefficient: missing; give the Coulomb coefficient between spheres (e.g. 0.1), "
                         "or remove the section for frictionless spheres")
    return Friction(**{k: float(v) for k, v in entry.items()})


def _striker(entry, lattice, materials) -> Striker:
    """[striker]: speed (m/s) required; x (m) defaults to the centre sphere of the top layer."""
    if "speed" not in entry:
        raise ValueError("[striker] speed: missing; give the striker's speed in m/s")
    top = np.flatnonzero(lattice.layer == 0)
    centre = top[np.argsort(lattice.positions[top, 0])[len(top) // 2]]
    options = {k: float(v) for k, v in entry.items() if k != "material"}
    options.setdefault("x", float(lattice.positions[centre, 0]))
    return Striker(**options, material=entry.get("material", materials[0].name))


def _frame_interval(scene, options) -> int:
    """Steps between stored frames for about 100 frames over the run (``--frames`` or ``--movie`` on a
    scene file without ``[observe] frames_every``)."""
    from ._rollout import default_time_step

    dt = options["dt"] or default_time_step(scene)
    return max(1, int(options["duration"] / dt / 100))


def _stopped_mark(error, dt) -> dict:
    from ._rollout import ERROR_CODES

    return dict(step=error.step, time=error.step * dt, code=error.code, cause=ERROR_CODES[error.code],
                index=error.index, message=str(error))


def _summary(path, scene, result, wall, out: Path) -> tuple[dict, dict]:
    """summary.json's content and observables.npz's arrays of a run; draws peak_force.png, flat_force.png."""
    from ._analysis import layer_arrival_times, local_wave_speeds, mean_wave_speed, pulse_duration
    from ._plot import plot_crystal, plot_flat_force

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
        owners = flat_contacts(scene, margin=TOUCHING)[1]
        for k, flat in enumerate(scene.flats):
            f = force[:, k]
            summary["flats"][flat.name] = dict(  # contact_duration: the force above 1 % of its peak
                peak_force=float(f.max()), impulse=float(np.sum(f) * result.dt),
                contact_duration=pulse_duration(f, result.dt), spheres=int(np.sum(owners == k)),
                final_velocity=float(obs.flat_velocity[k]))
        plot_flat_force(result.times, force, [f.name for f in scene.flats], out / "flat_force.png")
    if obs.flat_contact_peak_force is not None:
        _flat_contact_summary(scene, obs, summary, arrays)
    if scene.striker is not None:
        summary["striker"] = dict(particle=lat.n_particles - 1, position=lat.positions[-1].tolist(),
                                  velocity=np.asarray(scene.velocity[-1]).tolist(), radius=float(lat.radius[-1]),
                                  final_velocity=np.asarray(obs.velocity[-1]).tolist())
        if obs.spin is not None:
            summary["striker"]["final_spin"] = np.asarray(obs.spin[-1]).tolist()
    if obs.spin is not None:
        arrays["spin"] = np.asarray(obs.spin)
        summary["friction"] = dict(coefficient=scene.friction.coefficient, flat_coefficient=scene.friction.flat,
                                   largest_spin=float(np.max(np.linalg.norm(np.asarray(obs.spin), axis=-1))))
    if obs.contact_pairs is not None:
        pairs = np.asarray(obs.contact_pairs)
        summary["contacts"] = dict(kind="neighbour_list", skin=scene.neighbour_list.skin, capacity=pairs.shape[1],
                                   rebuilds=int(obs.rebuilds), listed_at_end=int(np.sum(pairs[0] >= 0)))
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
        local = local_wave_speeds(times, lat.layer_spacing, stride=lat.contact_reach)
        summary["layer_arrival_times"] = times.tolist()
        summary["local_wave_speeds"] = local.tolist()
        if lat.n_layers >= 7:
            try:
                summary["wave_speed"] = mean_wave_speed(local, stride=lat.contact_reach)
            except ValueError as error:
                summary["wave_speed_error"] = str(error)
    return summary, arrays


def _flat_contact_summary(scene, obs, summary, arrays) -> None:
    """Per flat: the largest peak force one sphere delivered and which sphere; under a striker, the steering
    angle of the peak-force-weighted centroid on a base (:func:`gcjax.transmitted_angle`)."""
    from ._design import transmitted_angle
    from ._scene import flat_contacts

    particle, owner, _ = flat_contacts(scene)
    peak, impulse = np.asarray(obs.flat_contact_peak_force), np.asarray(obs.flat_contact_impulse)
    arrays.update(flat_contact_particle=particle, flat_contact_flat=owner, flat_contact_peak_force=peak,
                  flat_contact_impulse=impulse)
    for k, flat in enumerate(scene.flats):
        mine = np.flatnonzero(owner == k)
        if not mine.size:
            continue
        entry = summary.setdefault("flats", {}).setdefault(flat.name, {})
        strongest = mine[np.argmax(peak[mine])]
        entry.update(largest_sphere_peak_force=float(peak[strongest]), largest_sphere=int(particle[strongest]))
        if scene.striker is not None and flat.normal == 1:
            entry["steering_angle_deg"] = math.degrees(float(transmitted_angle(scene, flat=k)(obs, None, None)))


def run_scene_file(path, out_dir, *, frames: str | None = None, movie: bool = False) -> dict:
    """Run a scene file; write ``summary.json``, ``observables.npz``, ``results.nc`` (the labelled dataset of
    :func:`gcjax.load_result`) and figures into ``out_dir``; with ``frames`` ("extxyz" or "vtk") the stored
    frames for OVITO / ParaView (:func:`gcjax.write_frames`), with ``movie`` ``movie.gif``.

    A run that stops (:class:`gcjax.SimulationError`) still writes everything it computed, marked
    ``stopped`` (step, time, cause, particle or bond) in summary.json and results.nc, then raises the error
    with the folder named in its message."""
    import dataclasses
    import json
    import time

    import jax.numpy as jnp

    from ._export import FRAME_FORMATS, write_frames
    from ._plot import animate_frames
    from ._results import RESULT_FILE, save_result
    from ._rollout import SimulationError
    from ._simulate import simulate

    if frames is not None and frames not in FRAME_FORMATS:
        raise ValueError(f"--frames: got {frames!r}; use one of {', '.join(FRAME_FORMATS)}")
    scene, options, observe = load_scene_file(path)
    if (frames or movie) and not observe.frames_every:
        observe = dataclasses.replace(observe, frames_every=_frame_interval(scene, options))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    stopped = None
    try:
        result = simulate(scene, duration=options["duration"], dt=options["dt"], observe=observe,
                          dtype=jnp.float32 if options["dtype"] == "float32" else jnp.float64)
    except SimulationError as error:
        result, stopped, failure = error.result, _stopped_mark(error, error.result.dt), error
    summary, arrays = _summary(path, scene, result, time.perf_counter() - start, out)
    if stopped:
        summary["stopped"] = stopped
    np.savez_compressed(out / "observables.npz", **arrays)
    save_result(result, out / RESULT_FILE, stopped=stopped)
    if frames:
        written = write_frames(result, out / ("frames.extxyz" if frames == "extxyz" else "frames.pvd"),
                               format=frames)
        summary["frames"] = [str(p.name) for p in written[:1]] + ([f"{len(written) - 1} .vtu files"]
                                                                 if frames == "vtk" else [])
    if movie:
        animate_frames(result, out / "movie.gif", title=Path(path).stem)
        summary["movie"] = "movie.gif"
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    if stopped:
        raise SimulationError(f"{failure}; what it computed up to then is in {out}/ (summary.json: stopped)",
                              step=failure.step, code=failure.code, index=failure.index, result=result)
    return summary
