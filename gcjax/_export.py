"""Frames for OVITO and ParaView: extended XYZ through ``ase``, VTK (VTU + a PVD time series) through ``meshio``.

Each stored frame (``Observe(frames_every=k)``) becomes one configuration with per-sphere fields:
position (reference + displacement), displacement, velocity (m/s), contact_force (N, the sum of the
contact-force magnitudes on the sphere at that frame), peak_force (N, the largest contact force the sphere
felt during the whole run, when recorded), material (index into the scene's material list), radius and layer
(0 = impacted layer). The time of each frame is ``step * dt`` (s).

Units: VTU files are SI (m, m/s, N; float64, binary). Extended XYZ is text with 8 decimals (ase's fixed
``%16.8f``), so there lengths are scaled to keep their precision: position and radius in mm (10 pm
resolution; OVITO draws spheres of that radius), displacement as ``displacement_um`` in µm; velocity m/s,
forces N; each frame's comment line states them (``units``) with the time (s) and step.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["frame_fields", "write_frames", "FRAME_FORMATS"]

FRAME_FORMATS = ("extxyz", "vtk")


def frame_fields(result) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """Frame times (F,) in s and, per frame, a dict of per-sphere arrays (the fields named in the module
    docstring) of a :class:`gcjax.SimulationResult` run with ``Observe(frames_every=k)``."""
    frames = result.observables.frames
    if frames is None:
        raise ValueError("frames: this result stored no frames; run it with Observe(frames_every=k), k >= 1 "
                         "(in a scene file: [observe] frames_every = k)")
    scene = result.scene
    lat = scene.lattice
    layout = np.asarray(scene.layout)
    material = (layout.argmax(axis=1) if layout.ndim == 2 else layout).astype(np.int32)
    peak = result.observables.peak_force
    static = dict(radius=np.asarray(lat.radius, float), layer=np.asarray(lat.layer, np.int32), material=material)
    if peak is not None:
        static["peak_force"] = np.asarray(peak, float)
    steps = np.asarray(frames.step)
    displacement, velocity = np.asarray(frames.displacement, float), np.asarray(frames.velocity, float)
    force = np.asarray(frames.contact_force, float)
    fields = [dict(position=lat.positions + displacement[k], displacement=displacement[k], velocity=velocity[k],
                   contact_force=force[k], **static) for k in range(len(steps))]
    return steps * result.dt, fields


def _material_names(scene) -> str:
    return ",".join(m.name for m in scene.materials)


def _write_extxyz(result, times, fields, path: Path) -> list[Path]:
    import ase
    import ase.io

    lat = result.scene.lattice
    cell = np.diag(np.where(lat.periodic, lat.box, 0.0))
    configurations = []
    for k, (time, f) in enumerate(zip(times, fields)):
        atoms = ase.Atoms(symbols=["X"] * lat.n_particles, positions=f["position"] * 1e3, cell=cell * 1e3,
                          pbc=lat.periodic)
        scaled = dict(f, radius=f["radius"] * 1e3, displacement_um=f["displacement"] * 1e6)
        for name, values in scaled.items():
            if name not in ("position", "displacement"):
                atoms.new_array(name, values)
        atoms.info.update(time=float(time), step=int(round(time / result.dt)),
                          units="position, radius: mm; displacement_um: um; velocity: m/s; forces: N; time: s",
                          materials=_material_names(result.scene))
        configurations.append(atoms)
    ase.io.write(path, configurations, format="extxyz")
    return [path]


def _write_vtk(result, times, fields, path: Path) -> list[Path]:
    import meshio

    stem = path.with_suffix("")
    written = []
    for k, f in enumerate(fields):
        points = f["position"]
        cells = [("vertex", np.arange(len(points)).reshape(-1, 1))]
        point_data = {name: values for name, values in f.items() if name != "position"}
        frame_path = stem.parent / f"{stem.name}_{k:05d}.vtu"
        meshio.write(frame_path, meshio.Mesh(points, cells, point_data=point_data))
        written.append(frame_path)
    # ParaView's time series: a PVD collection naming each frame's file and time (s)
    entries = "\n".join(f'    <DataSet timestep="{float(time)!r}" part="0" file="{p.name}"/>'
                        for time, p in zip(times, written))
    collection = stem.with_suffix(".pvd")
    collection.write_text('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n  <Collection>\n'
                          f"{entries}\n  </Collection>\n</VTKFile>\n")
    return [collection, *written]


def write_frames(result, path, *, format: str = "extxyz") -> list[Path]:
    """Write the stored frames of ``result`` for OVITO or ParaView; returns the files written.

    ``format="extxyz"``: one multi-frame extended-XYZ file at ``path`` (``ase.io.write``; open it in OVITO,
    or read it back with ``ase.io.read(path, ":")``), per-sphere fields as columns (lengths in mm and µm, see
    the module docstring), time (s) and step in each frame's comment line. ``format="vtk"``: one VTU file per frame (``meshio``), named ``<path stem>_00000.vtu``
    ..., and ``<path stem>.pvd``, the collection ParaView opens as a time series."""
    if format not in FRAME_FORMATS:
        raise ValueError(f"format: got {format!r}; use one of {', '.join(FRAME_FORMATS)}")
    times, fields = frame_fields(result)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = _write_extxyz if format == "extxyz" else _write_vtk
    return writer(result, times, fields, path)
