"""Seed sections 2-3 and 4.1, Fig. 2: the drop tower. Two HCP layers of 6.35 mm spheres on a fixed
rigid base, struck by a 2.3 kg rigid flat with a regular-hexagon tip of 12.7 mm sides, at 3 and 4 m/s; the
force on the impactor against time, its peak, the impact duration and the rebound speed.

The tip (seed Fig. 1b) is centred on the top-layer sphere nearest the middle of the sample, its edges along
the close-packed rows: it strikes the 19 spheres whose centres lie inside it or on its boundary (12 lie on
it; ``footprint_tolerance`` decides them, not round-off) and reports the count as ``struck``.

Lateral extent: the seed simulates one quarter of its sample by symmetry and gives no sample size. gcjax
simulates a whole finite sample with free lateral edges, ``cells`` x ``cells`` spheres a layer. The
response of a small sample departs from that of a large one when the lateral waves reflected by its free
edges return to the tip, so :func:`extent_series` grows the sample until the peak force and the rebound
speed change by less than 1 %; the default ``CELLS`` is the size that the next one changes by less than
that (README: the series). Contacts
are the static bonds of the initial packing (DESIGN.md), meaningful while the largest displacement stays
well below a radius; ``max_displacement`` reports it.

``orientation`` (seed section 5, "impacts on different crystal orientations"): ``"hcp"`` (the seed's two
close-packed layers; two FCC (111) layers are the same) or ``"fcc100"``, two square FCC (100) layers of
``cells`` x ``cells`` spheres (spacing 2R, the second shifted by (R, R), sqrt(2) R below), struck by the same
tip on its central sphere; or ``"basal_normal"``, HCP with its basal plane normal to the face (the (11-20)
face: layers R apart, each holding every other close-packed row), three layers (4R thick, against the two
close-packed layers' 3.63R; 0.53 spheres per R^2 of face against 0.58) over about the same face,
round(1.22 ``cells``) basal planes (even) of ``cells`` // 2 spheres a layer.
"""

from __future__ import annotations

import numpy as np

from .._analysis import pulse_duration
from .._contact import ContactLaw
from .._friction import Friction
from .._lattice import fcc, hcp
from .._materials import material
from .._rollout import Observe
from .._simulate import simulate_many
from .._scene import FOOTPRINT_TOLERANCE, base_flat, central_sphere, flat_contacts, hexagon, impactor, make_scene

__all__ = ["drop_tower", "drop_towers", "seed_cases", "extent_series", "extent_cases", "extent_table",
           "orientation_series", "SEED_CASES", "IMPACTOR_MASS", "TIP_SIDE", "CELLS", "EXTENTS", "ORIENTATIONS"]

IMPACTOR_MASS = 2.3  # kg
TIP_SIDE = 12.7e-3  # m
DURATION = 5e-4  # s simulated (the impactor leaves the sample after about 0.28 ms)
CELLS = 36  # spheres a side: the converged extent (brass, 3 m/s, plastic; README "Drop tower")
EXTENTS = (10, 14, 20, 28, 36, 44)  # the sizes extent_series grows through
_SIZE_KEYS = ("cells", "particles", "struck", "peak_force", "duration", "rebound_speed", "separated", "dissipated",
              "max_displacement", "wall_time")  # what extent_series keeps of each size
SUMMARY_KEYS = ("material", "velocity", "law", "orientation", "friction") + _SIZE_KEYS
ORIENTATIONS = ("hcp", "fcc100", "basal_normal")  # close-packed layers (seed), square FCC (100), HCP (11-20)


def _sample(orientation, cells, periodic):
    """The sample of ``orientation``: two layers of ``cells`` x ``cells`` spheres, or (basal_normal) three
    layers over about the same face."""
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation: got {orientation!r}; use one of {', '.join(ORIENTATIONS)}")
    if orientation == "hcp":
        return hcp(2, cells, cells, periodic=periodic)
    if orientation == "basal_normal":
        planes = 2 * round(cells / (2.0 * np.sqrt(2.0 / 3.0)))  # even, over 2R cells: planes are 2R sqrt(2/3) apart
        return hcp(3, planes, cells // 2, periodic=periodic, basal="normal")
    return fcc(2, cells, cells, face="100", periodic=periodic)


def drop_tower(mat, velocity: float, *, law: ContactLaw = ContactLaw(), cells: int = CELLS,
               periodic: bool = False, duration: float = DURATION,
               footprint_tolerance: float = FOOTPRINT_TOLERANCE, orientation: str = "hcp",
               friction: float | None = None) -> dict:
    """Force on the impactor (N) at every step; peak force (N); duration (s) while the force exceeds
    1 % of its peak; rebound speed (m/s, upwards; the impactor's velocity at the end, ``separated`` when
    the force is zero over the last tenth of the run); energy dissipated in the spheres (J); the number of
    spheres under the tip (``struck``); wall time of the run including compilation (s). ``friction``: a
    Coulomb coefficient for every contact, tip and base included (:class:`gcjax.Friction`; None: frictionless)."""
    return drop_towers([dict(mat=mat, velocity=velocity, law=law, cells=cells, periodic=periodic, duration=duration,
                             footprint_tolerance=footprint_tolerance, orientation=orientation, friction=friction)])[0]


def drop_towers(cases, *, cancel=None) -> list[dict]:
    """:func:`drop_tower` of each case (a dict of its arguments), the runs side by side on the host devices
    (:func:`gcjax.simulate_many`; ``wall_time`` is then each run's, overlapping the others; cases that differ only
    in material, impact speed and duration share a compiled program); the same results as one
    :func:`drop_tower` at a time, to round-off. Cases with the same inputs run once and share their result.
    ``cancel``: as :func:`gcjax.simulate_many`'s."""
    inputs = [_inputs(**case) for case in cases]
    unique = [case for k, case in enumerate(inputs) if case not in inputs[:k]]
    scenes = [_tower_scene(**case) for case in unique]  # every case checked before any run
    runs = simulate_many([(scene, dict(duration=case["duration"])) for case, scene in zip(unique, scenes)],
                         observe=OBSERVE, cancel=cancel)
    results = [_tower_result(case, scene, run) for case, scene, run in zip(unique, scenes, runs)]
    return [results[unique.index(case)] for case in inputs]


# what a drop-tower run records: the force on the flats, the energies and frames (the per-particle peak force and
# speed maps, which no result used, off since 2026-12-24: the 2592-sphere step 466 -> 347 us with Hertz, 522 -> 493
# plastic, one process, the cases timed in turn; every other record bit for bit the same)
OBSERVE = Observe(peak_speed=False, peak_force=False, energy=True, frames_every=200)


def _tower_scene(*, material, velocity, law, cells, periodic, duration, footprint_tolerance, orientation,
                 friction):
    """The drop tower's scene: the sample, its base and the impactor's tip on the central sphere."""
    if isinstance(cells, bool) or int(cells) != cells or cells < 6:
        raise ValueError(f"cells: got {cells!r}; the tip covers 19 spheres up to 2 diameters from its centre, "
                         "so the sample needs at least 6 spheres a side (default CELLS = 36, converged)")
    lattice = _sample(orientation, cells, periodic)
    center = lattice.positions[central_sphere(lattice), :2]
    tip = impactor(lattice, mass=IMPACTOR_MASS, speed=velocity, footprint=hexagon(TIP_SIDE, center),
                   footprint_tolerance=footprint_tolerance)
    return make_scene(lattice, material, law=law, flats=[base_flat(lattice), tip],
                      friction=None if friction is None else Friction(friction))


def _tower_result(inputs, scene, result) -> dict:
    """What :func:`drop_tower` reports of a run of ``scene``."""
    lattice = scene.lattice
    force = np.asarray(result.observables.flat_force)[:, 1]
    above = np.flatnonzero(force > 0.01 * force.max())
    energy = np.asarray(result.observables.energy)
    frames = result.observables.frames
    in_contact = np.asarray(frames.step) <= above[-1] + OBSERVE.frames_every
    displacement = np.linalg.norm(np.asarray(frames.displacement)[in_contact], axis=-1).max()
    return dict(material=inputs["material"].name, velocity=inputs["velocity"], law=inputs["law"].kind,
                orientation=inputs["orientation"], friction=inputs["friction"], inputs=inputs, time=result.times,
                force=force,
                peak_force=float(force.max()), duration=pulse_duration(force, result.dt),
                dissipated=float(energy[-1, 2]), rebound_speed=float(result.observables.flat_velocity[1]),
                separated=bool(np.all(force[-max(1, force.size // 10):] == 0.0)),
                particles=lattice.n_particles, cells=inputs["cells"], periodic=inputs["periodic"],
                struck=int(np.sum(flat_contacts(scene)[1] == 1)), dt=result.dt,
                steps=result.steps, wall_time=result.wall_time,
                max_displacement=float(displacement / lattice.radius.max()), lattice=lattice)


def _inputs(mat, velocity, *, law, cells, periodic=False, duration=DURATION, footprint_tolerance=FOOTPRINT_TOLERANCE,
            orientation="hcp", friction=None) -> dict:
    """What a :func:`drop_tower` run depends on (its arguments, with its defaults), recorded in its result as
    ``inputs``: a run with equal inputs is the same run (:func:`extent_series`'s ``known``)."""
    return dict(material=material(mat), velocity=velocity, law=law, cells=cells, periodic=periodic, duration=duration,
                footprint_tolerance=footprint_tolerance, orientation=orientation, friction=friction)


SEED_CASES = [dict(mat=name, velocity=velocity, law=ContactLaw(kind=kind), cells=CELLS)  # seed Fig. 2
              for name in ("brass260", "ss302") for velocity in (3.0, 4.0) for kind in ("plastic", "hertz")]


def seed_cases(*, cells: int = CELLS) -> list[dict]:
    """Seed Fig. 2: Brass 260 and SS302 at 3 and 4 m/s, the plastic law and Hertz (:data:`SEED_CASES`)."""
    return drop_towers([dict(case, cells=cells) for case in SEED_CASES])


def orientation_series(mat="brass260", velocity: float = 3.0, *, law: ContactLaw = ContactLaw(),
                       cells: int = CELLS) -> list[dict]:
    """:func:`drop_tower` for every orientation of :data:`ORIENTATIONS` (the force traces for the figure)."""
    return drop_towers([dict(mat=mat, velocity=velocity, law=law, cells=cells, orientation=name)
                        for name in ORIENTATIONS])


def extent_series(mat="brass260", velocity: float = 3.0, *, law: ContactLaw = ContactLaw(),
                  extents=EXTENTS, tolerance: float = 0.01, orientation: str = "hcp",
                  friction: float | None = None, known=()) -> dict:
    """The drop tower on free-edged samples of growing size ``extents`` (spheres a side): per size the
    peak force, duration, rebound speed, struck spheres, run time and the relative change of the peak
    and of the rebound speed from the previous size; ``converged``: the first size that the next one
    changes by less than ``tolerance`` in both (None if none), with the force traces for the figure.
    ``friction``: as :func:`drop_tower`'s. ``known``: :func:`drop_tower` results already computed; a size
    whose run is among them (the same inputs) is taken from there, not run again (``gcjax paper``: the
    seed cases hold the default series' brass 3 m/s plastic run at ``CELLS``)."""
    cases = extent_cases(mat, velocity, law=law, extents=extents, orientation=orientation, friction=friction)
    runs = [next((k for k in known if k["inputs"] == _inputs(**case)), None) for case in cases]
    missing = [k for k, r in enumerate(runs) if r is None]
    for k, r in zip(missing, drop_towers([cases[k] for k in missing]) if missing else []):
        runs[k] = r
    rows, previous = [], None
    for r in runs:
        row = {k: r[k] for k in _SIZE_KEYS}
        row["time"], row["force"] = r["time"], r["force"]
        if previous is not None:
            row["peak_change"] = abs(r["peak_force"] / previous["peak_force"] - 1.0)
            row["rebound_change"] = abs(r["rebound_speed"] / previous["rebound_speed"] - 1.0)
        rows.append(row)
        previous = row
    return dict(material=material(mat).name, velocity=velocity, law=law.kind, orientation=orientation,
                friction=friction, tolerance=tolerance, rows=rows, converged=_first_converged(rows, tolerance))


def extent_cases(mat="brass260", velocity: float = 3.0, *, law: ContactLaw = ContactLaw(), extents=EXTENTS,
                 orientation: str = "hcp", friction: float | None = None) -> list[dict]:
    """The :func:`drop_tower` arguments of :func:`extent_series`'s sizes."""
    return [dict(mat=mat, velocity=velocity, law=law, cells=cells, orientation=orientation, friction=friction)
            for cells in extents]


def extent_table(series) -> dict:
    """:func:`extent_series` without the force traces (what its JSON files hold)."""
    rows = [{k: v for k, v in row.items() if k not in ("time", "force")} for row in series["rows"]]
    return {**{k: v for k, v in series.items() if k != "rows"}, "rows": rows}


def _first_converged(rows, tolerance):
    """The first size that the next size changes by less than ``tolerance`` in peak force and rebound speed."""
    return next((before["cells"] for before, row in zip(rows, rows[1:])
                 if row["peak_change"] < tolerance and row["rebound_change"] < tolerance), None)
