"""Labelled results: a simulation's observables as an ``xarray.Dataset`` with dimensions, units and the
scene's parameters, written to NetCDF (``results.nc``) and read back by :func:`load_result`.

Dimensions: ``time`` (every step, s), ``frame`` (stored frames, with their time ``frame_time``),
``particle``, ``layer``, ``flat`` (labelled by the flats' names), ``component`` (x, y, z), ``contact``
(sphere-flat contacts, order of :func:`gcjax.flat_contacts`), ``energy_kind`` is not a dimension: the four
energies are variables of their own. Every variable carries ``units`` and ``long_name`` attributes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["to_dataset", "save_result", "load_result", "RESULT_FILE"]

RESULT_FILE = "results.nc"
_ENERGIES = (("kinetic_energy", "kinetic energy"), ("elastic_energy", "elastic energy stored in contacts"),
             ("dissipated_energy", "energy dissipated by plasticity"), ("work_of_loads", "work done by the loads"))


def _var(dims, values, units, long_name):
    return dims, np.asarray(values), dict(units=units, long_name=long_name)


def _scene_attributes(scene) -> dict:
    lat = scene.lattice
    materials = [dict(name=m.name, youngs_modulus=float(m.youngs_modulus), poisson_ratio=float(m.poisson_ratio),
                      density=float(m.density), yield_stress=float(m.yield_stress)) for m in scene.materials]
    return dict(lattice=lat.kind, particles=lat.n_particles, layers=lat.n_layers, bonds=len(scene.bonds[0]),
                periodic=json.dumps([bool(p) for p in lat.periodic]), law=scene.law.kind,
                materials=json.dumps(materials), flats=json.dumps([f.name for f in scene.flats]),
                loads=len(scene.loads))


def to_dataset(result, *, stopped: dict | None = None):
    """The observables of a :class:`gcjax.SimulationResult` as a labelled ``xarray.Dataset`` (SI units);
    ``stopped`` (the step, time, cause and message of a run that stopped early) is kept as an attribute."""
    import xarray as xr

    obs, scene = result.observables, result.scene
    lat = scene.lattice
    layout = np.asarray(scene.layout)
    coords = dict(time=("time", result.times, dict(units="s", long_name="time of each step, n dt")),
                  particle=np.arange(lat.n_particles), layer=np.arange(lat.n_layers),
                  component=["x", "y", "z"], flat=[f.name for f in scene.flats])
    data = dict(
        reference_position=_var(("particle", "component"), lat.positions, "m", "reference sphere centre"),
        radius=_var(("particle",), lat.radius, "m", "sphere radius"),
        particle_layer=_var(("particle",), lat.layer.astype(np.int32), "1", "layer index (0 = impacted layer)"),
        material=_var(("particle",), layout.argmax(axis=1).astype(np.int32), "1",
                      "index of the dominant material (attribute materials)"),
        displacement=_var(("particle", "component"), obs.displacement, "m", "final displacement"),
        velocity=_var(("particle", "component"), obs.velocity, "m/s", "final velocity"),
        flat_displacement=_var(("flat",), obs.flat_displacement, "m", "final flat displacement along the axis"),
        flat_velocity=_var(("flat",), obs.flat_velocity, "m/s", "final flat velocity along the axis"),
        peak_overlap_ratio=_var((), obs.peak_overlap_ratio, "1", "largest overlap / (0.5 r*) over the run"),
    )
    if obs.spin is not None:
        data["spin"] = _var(("particle", "component"), obs.spin, "rad/s", "final angular velocity (friction)")
    if obs.flat_lateral_velocity is not None:
        coords["lateral"] = ["x", "y"]
        data["flat_lateral_velocity"] = _var(("flat", "lateral"), obs.flat_lateral_velocity, "m/s",
                                             "final sideways flat velocity (friction)")
    if obs.peak_force is not None:
        data["peak_force"] = _var(("particle",), obs.peak_force, "N", "largest contact force on the sphere")
    if obs.peak_speed is not None:
        data["peak_speed"] = _var(("particle",), obs.peak_speed, "m/s", "largest speed along the drive axis")
    if obs.arrival_time is not None:
        data["arrival_time"] = _var(("particle",), obs.arrival_time, "s", "wave arrival time (NaN: never)")
    if obs.flat_force is not None:
        data["flat_force"] = _var(("time", "flat"), obs.flat_force, "N", "force of the spheres on each flat")
    if obs.energy is not None:
        for k, (name, long_name) in enumerate(_ENERGIES):
            data[name] = _var(("time",), np.asarray(obs.energy)[:, k], "J", long_name)
    if obs.layer_speed is not None:
        data["layer_speed"] = _var(("time", "layer"), obs.layer_speed, "m/s", "mean speed of each layer")
    if obs.flat_contact_peak_force is not None:
        from ._scene import flat_contacts

        particle, flat, _ = flat_contacts(scene)
        coords.update(contact_particle=("contact", particle.astype(np.int32)),
                      contact_flat=("contact", flat.astype(np.int32)))
        data["flat_contact_peak_force"] = _var(("contact",), obs.flat_contact_peak_force, "N",
                                               "peak force of each sphere-flat contact")
        data["flat_contact_impulse"] = _var(("contact",), obs.flat_contact_impulse, "N s",
                                            "impulse of each sphere-flat contact")
    if obs.frames is not None:
        frames = obs.frames
        coords["frame_time"] = ("frame", np.asarray(frames.step) * result.dt, dict(units="s"))
        data["frame_displacement"] = _var(("frame", "particle", "component"), frames.displacement, "m",
                                          "displacement at each frame")
        data["frame_velocity"] = _var(("frame", "particle", "component"), frames.velocity, "m/s",
                                      "velocity at each frame")
        data["frame_contact_force"] = _var(("frame", "particle"), frames.contact_force, "N",
                                           "sum of the contact-force magnitudes on the sphere at each frame")
    attrs = dict(_scene_attributes(scene), dt=float(result.dt), steps=int(result.steps),
                 simulated_particles=int(result.simulated_particles), units="SI",
                 stopped=json.dumps(stopped) if stopped else "")
    return xr.Dataset(data, coords=coords, attrs=attrs)


def save_result(result, path, *, stopped: dict | None = None) -> Path:
    """Write :func:`to_dataset` of ``result`` to the NetCDF file ``path`` (NetCDF 3 through scipy)."""
    path = Path(path)
    to_dataset(result, stopped=stopped).to_netcdf(path, engine="scipy")
    return path


def load_result(path):
    """Read a run back as an ``xarray.Dataset``: a ``results.nc`` file, or a run directory (``gcjax run``'s
    output, finished or stopped), whose ``summary.json`` is attached as the attribute ``summary``."""
    import xarray as xr

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"load_result: {str(path)!r} does not exist")
    if path.is_dir():
        if not (path / RESULT_FILE).exists():
            raise FileNotFoundError(f"load_result: {str(path)!r} holds no {RESULT_FILE}: is it the output folder "
                                    "of gcjax run?")
        dataset = xr.load_dataset(path / RESULT_FILE, engine="scipy")
        if (path / "summary.json").exists():
            dataset.attrs["summary"] = (path / "summary.json").read_text()
        return dataset
    return xr.load_dataset(path, engine="scipy")
