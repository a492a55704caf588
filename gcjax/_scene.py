"""Scenes: a crystal, its per-particle materials, the contact law, rigid flats, loads and initial
velocities. A Scene is static structure plus host (numpy) arrays; :mod:`gcjax._rollout` compiles it.

Flats are rigid planes normal to z (seed section 2): ``normal = +1`` is a flat below the crystal
(pushing particles up, e.g. the fixed base), ``normal = -1`` a flat above it (e.g. the impactor).
A sphere-flat contact uses F_wall(delta_w) = F_pair(2 delta_w) with the sphere's own material
(PHYSICS.md section 1b). A flat with a footprint polygon touches only the spheres whose centres lie
inside it or on its boundary (in x-y; within ``footprint_tolerance`` sphere radii of an edge, so that a
centre on the boundary counts whatever the round-off), fixed when the scene is built.

A :class:`Striker` is one more sphere, placed touching the crystal from above at a chosen lateral position
and launched at a chosen speed and direction (a localized impact, seed sections 4.3 and 5).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._contact import ContactLaw, check_law_validity, contact_parameters
from ._friction import Friction
from ._lattice import Lattice, find_bonds
from ._materials import Material, material, mix_materials
from ._neighbours import NeighbourList

__all__ = ["Flat", "Load", "Striker", "striker_position", "Scene", "make_scene", "base_flat", "impactor", "hexagon", "central_sphere", "wave_drive", "flat_contacts"]


FOOTPRINT_TOLERANCE = 1e-3  # sphere radii: a centre this close to a footprint's edge is under it


@dataclasses.dataclass(frozen=True)
class Flat:
    """A rigid flat normal to z at height ``z`` (m); ``mass`` in kg (inf: fixed); ``velocity`` along z (m/s)."""

    z: float
    normal: int
    mass: float = math.inf
    velocity: float = 0.0
    footprint: np.ndarray | None = None  # (K, 2) polygon in x-y, m; None: unbounded
    name: str = "flat"
    footprint_tolerance: float = FOOTPRINT_TOLERANCE
    lateral_velocity: tuple[float, float] = (0.0, 0.0)  # (x, y), m/s: a moving flat's sideways motion, which
    # acts through friction only (its footprint's spheres are those under it at the start)

    @property
    def moving(self) -> bool:
        return math.isfinite(self.mass)


@dataclasses.dataclass(frozen=True)
class Load:
    """A constant force ``force`` (N, a 3-vector per particle) on ``particles`` from ``start`` for
    ``duration`` seconds. In a step that it covers only in part, it acts with the force times the part
    covered (constant within the step, exact impulse)."""

    particles: np.ndarray
    force: np.ndarray
    duration: float
    start: float = 0.0


@dataclasses.dataclass(frozen=True)
class Striker:
    """A striker sphere: centre above the crystal at lateral position (``x``, ``y``) (m), lowered until it
    touches the nearest top sphere, moving at ``speed`` (m/s) at ``angle_deg`` to the drive axis (-z), tilted
    towards the lateral direction at ``azimuth_deg`` from +x (0: towards +x). ``material`` is an index into
    the scene's materials or a name among them; ``radius`` (m) defaults to the crystal's. The striker is
    appended as the last particle, in layer 0 (the crystal's layers shift down by one); ``standoff`` (m)
    raises it above the touching position (it arrives from a distance). With static bonds it gets contacts
    with every sphere whose gap to it is at most ``capture`` (R_s + R) at the start, so that an oblique strike
    meets the spheres on its way (it must not travel further than that before it rebounds); a scene with a
    :class:`gcjax.NeighbourList` finds its contacts as they form."""

    x: float
    speed: float
    y: float = 0.0
    angle_deg: float = 0.0
    azimuth_deg: float = 0.0
    radius: float | None = None
    material: int | str = 0
    capture: float = 0.5
    standoff: float = 0.0

    def direction(self) -> np.ndarray:
        """Unit vector of the striker's velocity."""
        angle, azimuth = math.radians(self.angle_deg), math.radians(self.azimuth_deg)
        return np.array([math.sin(angle) * math.cos(azimuth), math.sin(angle) * math.sin(azimuth),
                         -math.cos(angle)])


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    lattice: Lattice
    materials: tuple[Material, ...]  # candidate materials
    layout: np.ndarray  # (N, M) weights over ``materials`` (rows sum to 1)
    law: ContactLaw
    bonds: tuple[np.ndarray, np.ndarray, np.ndarray]  # (i, j, d0)
    flats: tuple[Flat, ...] = ()
    loads: tuple[Load, ...] = ()
    velocity: np.ndarray | None = None  # (N, 3) initial velocities, m/s
    displacement: np.ndarray | None = None  # (N, 3) initial displacements from the lattice sites, m
    drive_axis: tuple[float, float, float] = (0.0, 0.0, -1.0)
    small_strain: bool = False  # linearised kinematics: delta = -gap0 - n0 . du, fixed normals n0
    striker: Striker | None = None  # the striker sphere, if any: the last particle
    neighbour_list: NeighbourList | None = None  # contacts that form during the run; None: the static bonds
    friction: Friction | None = None  # tangential forces and sphere rotations; None: frictionless

    @property
    def n_particles(self) -> int:
        return self.lattice.n_particles

    def particle_material(self, layout=None) -> Material:
        """Per-particle properties (arrays of shape (N,)) for ``layout`` (default: the scene's)."""
        return mix_materials(list(self.materials), self.layout if layout is None else layout)

    def replace(self, **changes) -> "Scene":
        return dataclasses.replace(self, **changes)


def _layout_weights(layout, n_particles, n_materials):
    if layout is None:
        layout = np.zeros(n_particles, dtype=int)
    layout = np.asarray(layout)
    if layout.ndim == 1 and np.issubdtype(layout.dtype, np.integer):
        if layout.shape != (n_particles,):
            raise ValueError(f"layout: got {layout.shape[0]} material indices for {n_particles} particles")
        if layout.min() < 0 or layout.max() >= n_materials:
            raise ValueError(f"layout: material index {layout.max() if layout.max() >= n_materials else layout.min()}"
                             f" is outside 0..{n_materials - 1}")
        return np.eye(n_materials)[layout]
    layout = np.asarray(layout, dtype=float)
    if layout.shape != (n_particles, n_materials):
        raise ValueError(f"layout: weights must have shape ({n_particles}, {n_materials}), got {layout.shape}")
    if np.any(layout < 0) or not np.allclose(layout.sum(axis=1), 1.0):
        raise ValueError("layout: weights must be non-negative and each row must sum to 1")
    return layout


def make_scene(lattice: Lattice, materials="ss302", layout=None, *, law: ContactLaw = ContactLaw(),
               flats=(), loads=(), velocity=None, displacement=None, small_strain: bool = False,
               bond_margin: float = 1e-3, striker: Striker | None = None,
               neighbour_list: NeighbourList | None = None, friction: Friction | None = None) -> Scene:
    """Assemble and validate a scene (before anything is compiled).

    ``materials`` is a name, a Material or a list of them; ``layout`` is None (all the first material),
    an integer array of material indices (N,), or weights (N, M) over the materials for design.
    ``velocity`` and ``displacement`` (N, 3) give the initial state (e.g. a striker, a precompression);
    the bond list is built from the lattice sites. ``small_strain=True`` linearises the contact
    kinematics (overlap from the displacement projected on the reference normal, fixed normals): exact
    for a 1D chain, an O(delta/d) approximation in 2D/3D (see the README), and cheaper.
    ``striker`` adds a :class:`Striker` sphere as particle N; ``layout``, ``velocity`` and ``displacement``
    then describe the N crystal particles (or N + 1 with the striker's row last) and the returned scene's
    lattice has N + 1.
    ``neighbour_list`` (a :class:`NeighbourList`) takes the contacts from a jax-md neighbour list rebuilt
    during the run instead of the static bonds (contacts that form: a striker from a distance, spheres pushed
    into new neighbours); the static bonds stay the default where the crystal decides who touches.
    ``friction`` (a :class:`Friction`) adds Mindlin tangential forces with Coulomb sliding and the spheres'
    rotations (:mod:`gcjax._friction`); by default the spheres are frictionless and do not rotate.
    """
    if friction is not None and not isinstance(friction, Friction):
        raise ValueError(f"friction: got {friction!r}; use gcjax.Friction(coefficient=...) or None (frictionless)")
    if neighbour_list is not None and not isinstance(neighbour_list, NeighbourList):
        raise ValueError(f"neighbour_list: got {neighbour_list!r}; use gcjax.NeighbourList(skin=..., capacity=...) "
                         "or None for the static bonds")
    if lattice.n_particles == 0:
        raise ValueError("scene: the lattice has no particles; use layers >= 1")
    if isinstance(materials, (str, Material)):
        materials = [materials]
    materials = tuple(material(m) for m in materials)
    if not materials:
        raise ValueError("materials: the list is empty; give at least one material")
    rows = lattice.n_particles
    if striker is not None and layout is not None and len(np.asarray(layout)) == rows + 1:
        rows += 1  # the striker's row given with the crystal's
    weights = _layout_weights(layout, rows, len(materials))
    for a, ma in enumerate(materials):
        for mb in materials[a:]:
            if law.kind == "plastic":
                check_law_validity(contact_parameters(ma, mb, lattice.radius.min(), lattice.radius.min(),
                                                      constants=law.constants),
                                   what=f"contact {ma.name}-{mb.name}")
    i, j, d0 = find_bonds(lattice.positions, lattice.radius, lattice.periodic, lattice.box, margin=bond_margin)
    gap = np.linalg.norm(d0, axis=1) - (lattice.radius[i] + lattice.radius[j])
    tol = 1e-9 * (lattice.radius[i] + lattice.radius[j])
    if np.any(gap < -tol):
        k = int(np.argmin(gap))
        raise ValueError(f"scene: particles {i[k]} and {j[k]} overlap by {-gap[k]:.4g} m in the reference "
                         "configuration; move them apart (gcjax starts from touching or separated spheres)")
    lateral = {1: (), 2: (0,), 3: (0, 1)}[lattice.dimension]
    if all(lattice.periodic[a] for a in lateral):  # with free lateral edges the count varies at the edges
        coordination = np.bincount(i, minlength=lattice.n_particles) + np.bincount(j, minlength=lattice.n_particles)
        expected = lattice.expected_coordination()
        if not np.array_equal(coordination, expected):
            k = int(np.argmax(coordination != expected))
            raise ValueError(f"scene: particle {k} has {coordination[k]} contacts, the lattice implies "
                             f"{expected[k]}; check the periodic cell and the radii")
    if striker is not None:
        lattice, weights, (i, j, d0), velocity, displacement = _add_striker(
            striker, lattice, materials, weights, (i, j, d0), velocity, displacement)
    initial = {}
    for name, value in (("velocity", velocity), ("displacement", displacement)):
        if value is not None:
            value = np.asarray(value, dtype=float)
            if value.shape not in ((3,), (lattice.n_particles, 3)):
                raise ValueError(f"{name}: expected shape ({lattice.n_particles}, 3) or (3,), got {value.shape}")
            value = np.broadcast_to(value, (lattice.n_particles, 3)).copy()
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name}: initial values must be finite (SI units)")
        initial[name] = value
    for flat in flats:
        if flat.normal not in (1, -1):
            raise ValueError(f"flat {flat.name!r}: normal must be +1 (below the crystal) or -1 (above)")
        if not (flat.mass > 0) or not math.isfinite(flat.velocity):
            raise ValueError(f"flat {flat.name!r}: mass must be > 0 (inf: fixed) and velocity finite")
        lateral = np.asarray(flat.lateral_velocity, float)
        if lateral.shape != (2,) or not np.all(np.isfinite(lateral)):
            raise ValueError(f"flat {flat.name!r}: lateral_velocity must be two finite numbers (x, y), m/s")
        if np.any(lateral) and not flat.moving:
            raise ValueError(f"flat {flat.name!r}: a fixed flat (mass inf) cannot move sideways; give it a mass or "
                             "lateral_velocity (0, 0)")
        if np.any(lateral) and friction is None:
            raise ValueError(f"flat {flat.name!r}: lateral_velocity {tuple(lateral)} m/s acts only through friction "
                             "(a frictionless flat pushes along z: the same as lateral_velocity (0, 0)); add "
                             "friction=gcjax.Friction(...) or drop it")
    for load in loads:
        if not (math.isfinite(load.duration) and load.duration > 0):
            raise ValueError(f"load: duration must be positive and finite, got {load.duration!r} s")
        if np.any(np.asarray(load.particles) >= lattice.n_particles) or len(load.particles) == 0:
            raise ValueError("load: particle indices must be non-empty and within the scene")
    if friction is not None and small_strain:
        raise ValueError("small_strain: the linearised kinematics keep the normals fixed and have no tangential "
                         "motion; use small_strain=False with friction")
    if neighbour_list is not None and small_strain:
        raise ValueError("small_strain: the linearised kinematics need fixed bonds; use small_strain=False with "
                         "a neighbour list")
    return Scene(lattice, materials, weights, law, (i, j, d0), tuple(flats), tuple(loads), **initial,
                 small_strain=small_strain, striker=striker, neighbour_list=neighbour_list, friction=friction)


def _minimum_image(vectors, lattice):
    periodic = np.asarray(lattice.periodic)
    box = np.where(periodic, lattice.box, 1.0)
    return np.where(periodic, vectors - box * np.round(vectors / box), vectors)


def _striker_material(striker: Striker, materials) -> int:
    names = [m.name for m in materials]
    if isinstance(striker.material, str):
        if striker.material not in names:
            raise ValueError(f"striker material: {striker.material!r} is not among the scene's materials "
                             f"{names}; add it to materials")
        return names.index(striker.material)
    if int(striker.material) != striker.material or not 0 <= striker.material < len(materials):
        raise ValueError(f"striker material: index {striker.material!r} is outside 0..{len(materials) - 1}")
    return int(striker.material)


def _striker_radius(striker: Striker, lattice: Lattice) -> float:
    """The striker's radius, m (default: the crystal's median radius)."""
    return float(np.median(lattice.radius)) if striker.radius is None else float(striker.radius)


def striker_position(striker: Striker, lattice: Lattice) -> np.ndarray:
    """Where the striker's centre starts: above (x, y), touching the highest sphere it would land on, raised
    by its standoff."""
    radius = _striker_radius(striker, lattice)
    lateral = _minimum_image(np.array([striker.x, striker.y, 0.0]) - lattice.positions, lattice)[:, :2]
    reach = radius + lattice.radius
    under = np.sum(lateral ** 2, axis=1) < reach ** 2
    if lattice.kind == "hexagonal":  # 2D: the striker moves in the x-z plane
        under = np.abs(lateral[:, 0]) < reach
        lateral = lateral[:, :1]
    if not np.any(under):
        lo, hi = lattice.positions[:, 0].min(), lattice.positions[:, 0].max()
        raise ValueError(f"striker x: {striker.x!r} m (y {striker.y!r} m) is not above any sphere; the crystal spans "
                         f"x = {lo:.4g} .. {hi:.4g} m")
    height = lattice.positions[under, 2] + np.sqrt(reach[under] ** 2 - np.sum(lateral[under] ** 2, axis=1))
    return np.array([striker.x, striker.y, float(height.max()) + striker.standoff])


def _add_striker(striker, lattice, materials, weights, bonds, velocity, displacement):
    """The scene's parts with the striker appended as particle N (layer 0; the crystal's layers + 1)."""
    n = lattice.n_particles
    for name, value, low, high in (("speed", striker.speed, 0.0, math.inf), ("angle_deg", striker.angle_deg, 0.0, 90.0),
                                   ("capture", striker.capture, 0.0, 2.0), ("standoff", striker.standoff, 0.0, math.inf)):
        if not (math.isfinite(value) and low <= value and (value < high or high == math.inf)):
            raise ValueError(f"striker {name}: got {value!r}; use a value in [{low:g}, {high:g})")
    if striker.radius is not None and not (math.isfinite(striker.radius) and striker.radius > 0):
        raise ValueError(f"striker radius: got {striker.radius!r}; use a positive radius in m (None: the crystal's)")
    if lattice.kind == "hexagonal" and (striker.y != 0 or striker.azimuth_deg % 180 != 0):
        raise ValueError(f"striker: a 2D crystal lies in the x-z plane; use y = 0 and azimuth_deg 0 (towards +x) or "
                         f"180 (towards -x), got y = {striker.y!r}, azimuth_deg = {striker.azimuth_deg!r}")
    index = _striker_material(striker, materials)
    position = striker_position(striker, lattice)
    radius = _striker_radius(striker, lattice)
    grown = dataclasses.replace(lattice, positions=np.vstack([lattice.positions, position]),
                                radius=np.append(lattice.radius, radius), layer=np.append(lattice.layer + 1, 0))
    d0_new = _minimum_image(position - lattice.positions, lattice)
    gap = np.linalg.norm(d0_new, axis=1) - (radius + lattice.radius)
    near = np.flatnonzero(gap <= striker.capture * (radius + lattice.radius))
    i, j, d0 = bonds
    bonds = (np.concatenate([i, near]).astype(i.dtype), np.concatenate([j, np.full(len(near), n)]).astype(j.dtype),
             np.concatenate([d0, d0_new[near]]))
    weights = np.vstack([weights, np.eye(len(materials))[index]]) if len(weights) == n else weights
    start = striker.speed * striker.direction()
    grown_velocity = _with_row(velocity, n, start, "velocity")
    grown_displacement = None if displacement is None else _with_row(displacement, n, np.zeros(3), "displacement")
    return grown, weights, bonds, grown_velocity, grown_displacement


def _with_row(values, n, row, name):
    """Per-particle (n, 3) values of the crystal (or n + 1 with the striker's) with the striker's row."""
    values = np.zeros((n, 3)) if values is None else np.asarray(values, float)
    if values.shape == (3,):
        values = np.broadcast_to(values, (n, 3))
    if values.shape == (n + 1, 3):
        return values
    if values.shape != (n, 3):
        raise ValueError(f"{name}: expected shape ({n}, 3) for the crystal or ({n + 1}, 3) with the striker, "
                         f"got {values.shape}")
    return np.vstack([values, row])


def hexagon(side: float, center=(0.0, 0.0), rotation: float = 0.0) -> np.ndarray:
    """Vertices (6, 2) of a regular hexagon with side ``side`` (m), e.g. the drop-tower tip (12.7 mm).

    ``rotation`` 0 puts a vertex along +x, so the edges run along the close-packed rows of :func:`hcp`
    and :func:`hexagonal` (rows along x): centred on a sphere with a side of k diameters, the vertices
    and the edges pass through sphere centres (seed Fig. 1b: 12.7 mm = 2 diameters, 19 spheres)."""
    angles = rotation + np.arange(6) * np.pi / 3
    return np.asarray(center, float) + side * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def base_flat(lattice: Lattice, *, name: str = "base") -> Flat:
    """A fixed rigid flat (infinite mass) touching the bottom of the lowest layer."""
    bottom = float(np.min(lattice.positions[:, 2] - lattice.radius))
    return Flat(z=bottom, normal=1, name=name)


def impactor(lattice: Lattice, *, mass: float, speed: float, footprint=None,
             footprint_tolerance: float = FOOTPRINT_TOLERANCE, name: str = "impactor", angle_deg: float = 0.0,
             azimuth_deg: float = 0.0) -> Flat:
    """A rigid flat of ``mass`` (kg) touching the top layer and moving at ``speed`` (m/s) towards the crystal,
    ``angle_deg`` from straight down, tilted towards ``azimuth_deg`` (0: +x): speed cos(angle) along -z and
    speed sin(angle) sideways (which acts only with friction, :class:`gcjax.Friction`); with a ``footprint``
    polygon it strikes the spheres whose centres lie inside it or within ``footprint_tolerance`` sphere radii
    of its edges."""
    if not (math.isfinite(footprint_tolerance) and footprint_tolerance >= 0):
        raise ValueError(f"impactor footprint_tolerance: got {footprint_tolerance!r}; it must be >= 0 (sphere radii)")
    if not (math.isfinite(mass) and mass > 0):
        raise ValueError(f"impactor mass: got {mass!r}; it must be positive and finite (kg)")
    if not (math.isfinite(speed) and speed >= 0):
        raise ValueError(f"impactor speed: got {speed!r}; it must be >= 0 (m/s, towards the crystal)")
    if not (math.isfinite(angle_deg) and 0.0 <= angle_deg < 90.0):
        raise ValueError(f"impactor angle_deg: got {angle_deg!r}; use 0 <= angle < 90 degrees from straight down")
    if not math.isfinite(azimuth_deg):
        raise ValueError(f"impactor azimuth_deg: got {azimuth_deg!r}; it must be finite (degrees from +x)")
    theta, phi = math.radians(angle_deg), math.radians(azimuth_deg)
    lateral = (speed * math.sin(theta) * math.cos(phi), speed * math.sin(theta) * math.sin(phi)) if angle_deg else (
        0.0, 0.0)
    top = float(np.max(lattice.positions[:, 2] + lattice.radius))
    return Flat(z=top, normal=-1, mass=mass, velocity=-speed * math.cos(theta),
                footprint=None if footprint is None else np.asarray(footprint, float), name=name,
                footprint_tolerance=footprint_tolerance, lateral_velocity=lateral)


def wave_drive(lattice: Lattice, force_per_contact: float, *, duration: float = 100e-6) -> Load:
    """The seed's wave-speed drive (PHYSICS.md sections 0 item 7 and 6): a constant force along -z on
    every top-layer particle for ``duration`` (s), sized so each layer-1/layer-2 contact carries
    ``force_per_contact`` (the seed uses 2 F_p): force per particle = F n_c cos(theta). In crystals with
    contacts beyond the next layer, F sum_m n_m cos(theta_m) (:attr:`Lattice.load_sharing`): as if every contact
    out of the top layer carried F."""
    top = np.flatnonzero(lattice.layer == 0)
    per_particle = force_per_contact * lattice.load_sharing
    return Load(particles=top, force=np.array([0.0, 0.0, -per_particle]), duration=duration)


def central_sphere(lattice: Lattice) -> int:
    """Index of the top-layer sphere nearest the middle of the sample's x-y extent (where the drop
    tower's tip is centred, seed Fig. 1b)."""
    top = np.flatnonzero(lattice.layer == 0)
    xy = lattice.positions[:, :2]
    middle = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
    return int(top[np.argmin(np.linalg.norm(xy[top] - middle, axis=1))])


def _inside(points, polygon, tolerance):
    """(P,) booleans: points (P, 2) inside the closed polygon (K, 2) (even-odd test) or within
    ``tolerance`` (P,) of one of its edges."""
    x, y = points[:, 0][:, None], points[:, 1][:, None]
    x0, y0 = polygon[:, 0][None, :], polygon[:, 1][None, :]
    x1, y1 = np.roll(polygon[:, 0], -1)[None, :], np.roll(polygon[:, 1], -1)[None, :]
    crosses = (y0 > y) != (y1 > y)
    at = x0 + (y - y0) * (x1 - x0) / np.where(y1 != y0, y1 - y0, 1.0)
    interior = np.sum(crosses & (x < at), axis=1) % 2 == 1
    ex, ey = x1 - x0, y1 - y0
    along = np.clip(((x - x0) * ex + (y - y0) * ey) / (ex * ex + ey * ey), 0.0, 1.0)
    distance = np.hypot(x - x0 - along * ex, y - y0 - along * ey).min(axis=1)
    return interior | (distance <= tolerance)


TOUCHING = 1e-3  # a sphere within this many diameters of a flat touches it at the start


def flat_contacts(scene: Scene, *, margin: float | None = None):
    """Sphere-flat contacts: (particle, flat, gap0) for spheres within ``margin`` 2R of a flat (and under its
    footprint, edges included). By default ``margin`` is :data:`TOUCHING` (the spheres touching it at the
    start), except in a scene with a neighbour list (contacts that form during the run), where a flat without
    a footprint takes every sphere on its side: one pushed through the layers meets it (a footprint flat keeps
    the spheres under its footprint at the start)."""
    lat = scene.lattice
    wide = margin is None and scene.neighbour_list is not None
    margin = TOUCHING if margin is None else margin
    particles, owners, gaps = [], [], []
    for k, flat in enumerate(scene.flats):
        gap = flat.normal * (lat.positions[:, 2] - flat.z) - lat.radius
        near = gap <= (np.inf if wide and flat.footprint is None else margin * 2.0 * lat.radius)
        if flat.footprint is not None:
            near &= _inside(lat.positions[:, :2], flat.footprint, flat.footprint_tolerance * lat.radius)
        if np.any(gap[near] < -1e-9 * lat.radius[near]):
            p = int(np.flatnonzero(near)[np.argmin(gap[near])])
            raise ValueError(f"flat {flat.name!r}: particle {p} overlaps it by {-gap[p]:.4g} m; move the flat")
        index = np.flatnonzero(near)
        particles.append(index)
        owners.append(np.full(len(index), k))
        gaps.append(gap[index])
    if not particles:
        return np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0)
    return (np.concatenate(particles).astype(np.int32), np.concatenate(owners).astype(np.int32),
            np.concatenate(gaps))
