"""The jit-compiled RK4 rollout of a scene in ``lax.scan``, with on-the-fly observers.

Design (DESIGN.md): particles are integrated in displacement form u = x - X0 against fixed reference
positions, over a static bond list whose reference vectors d0 include the periodic image shift. The
overlap of bond (i, j) is written without cancellation::

    delta = -(|d0| - R_i - R_j) - (2 d0 . du + du . du) / (|d0| + |d0 + du|),   du = u_j - u_i

A scene with a :class:`gcjax.NeighbourList` takes its bonds instead from a jax-md neighbour list rebuilt
inside the loop (:mod:`gcjax._neighbours`): the same overlap, over the listed pairs, whose history moves
with the identity of each pair.

Within one RK4 step every stage uses the plastic history from the start of the step; at the start
of each step the history takes the largest overlap of the step just taken, located on the cubic
Hermite interpolant of (delta, d delta/dt) at its two ends (delta_max <- max(delta_max, peak)):
sampling the overlap at step ends would miss a peak inside a step by O(dt^2). Per-particle peak
forces are taken at the same in-step peaks. Errors
are values inside the loop: the first non-finite state, overlap beyond the law's range or kinetic
energy above 1.1 x what the scene was given (initial kinetic energy, the loading work of initial
overlaps and the work of the loads: only an unstable integration exceeds it) freezes the state and is
carried out as (step, code, index), raised at the boundary as :class:`SimulationError`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from ._contact import (ContactLaw, ContactParameters, _curve_and_dissipation, _pow15, _pow25, _stored_on_curve,
                       _unless_all, contact_force, contact_parameters, unloading_curve, update_history)
from ._friction import ROTATIONAL_INERTIA, returned_slip, tangential_stiffness
from ._integrate import hermite_peak, rk4_step
from ._materials import Material, gather_material, sphere_mass
from ._neighbours import carried, make_search
from . import _kernel
from ._progress import REPORTS, report_step
from ._scene import TOUCHING, Scene, flat_contacts

__all__ = ["Observe", "Observables", "Frames", "SimulationResult", "SimulationError", "make_rollout",
           "stability_limit", "default_time_step", "RK4_STABILITY", "DEFAULT_SAFETY", "MAX_OVERLAP_RATIO"]

RK4_STABILITY = 2.0 * math.sqrt(2.0)  # classic RK4 is stable on the imaginary axis for |omega dt| <= 2 sqrt 2
DEFAULT_SAFETY = 20.0  # default dt = stability limit / 20
CHECKPOINTS = ("none", "step", "sqrt")  # reverse-mode memory schemes of make_rollout (and "auto", the default)
MAX_OVERLAP_RATIO = 0.5  # a pair overlap beyond 0.5 r* is outside the contact law's range: the run stops
KINETIC_BOUND = 1.1  # kinetic energy above 1.1 x the energy given (10 % margin) only an unstable run reaches

ERROR_CODES = {1: "non-finite state", 2: "overlap beyond the contact law's range (delta > 0.5 r*)",
               3: "sphere-flat overlap beyond the contact law's range (2 delta_w > 0.5 r*)",
               4: "kinetic energy above 1.1 x the energy the scene was given (the integration is unstable)",
               5: "more contact pairs within reach than the neighbour list holds (its capacity, or its contacts per "
                  "sphere)"}


@dataclasses.dataclass(frozen=True)
class Observe:
    """What to record on the fly (static: what is off is compiled out).

    Attributes:
      arrival_fraction: record per-particle arrival times, the first time the speed along the drive axis
        reaches this fraction of the particle's own peak (the seed uses 0.005), linearly interpolated.
        This costs a second pass: pass 1 finds the peaks, pass 2 the crossings (same compiled loop).
      peak_speed / peak_force: per-particle maxima over the run (speed along the drive axis, m/s; largest
        contact force on the particle, N).
      flat_force: the compressive contact force on each flat at every step, N.
      energy: kinetic, stored elastic and plastically dissipated energy and the work done by loads, J,
        at every step (their balance closes: kinetic + elastic + dissipated - work = constant).
      frames_every: store displacement, velocity and summed contact force of every particle every k steps.
      layer_speed: the mean speed along the drive axis of each layer at every step, m/s (T, n_layers): a
        bounded record from which layer arrival times follow in one pass (used by the wave-speed protocol).
      flat_contacts: what each sphere transmits to each flat, without storing frames: the peak force (N, at
        the in-step peak overlap) and the impulse (N s, the step-start forces times dt: the trapezoid rule for a
        pulse that starts and ends at zero force; 1.6e-5 of m v (1 + e) for a Hertz bounce at the default dt)
        of every sphere-flat contact, in the order of :func:`gcjax.flat_contacts` (particle, flat).
    """

    arrival_fraction: float | None = None
    peak_speed: bool = True
    peak_force: bool = True
    flat_force: bool = True
    energy: bool = False
    frames_every: int = 0
    layer_speed: bool = False
    flat_contacts: bool = False

    def __post_init__(self):
        if isinstance(self.frames_every, bool) or int(self.frames_every) != self.frames_every \
                or self.frames_every < 0:
            raise ValueError(f"frames_every: got {self.frames_every!r}; use an integer number of steps >= 1, "
                             "or 0 for no frames")
        fraction = self.arrival_fraction
        if fraction is not None and not (math.isfinite(fraction) and 0 < fraction < 1):
            raise ValueError(f"arrival_fraction: got {fraction!r}; use a fraction of the peak speed in (0, 1), "
                             "e.g. the seed's 0.005")


class Frames(NamedTuple):
    step: jnp.ndarray  # (F,) step index of each frame
    displacement: jnp.ndarray  # (F, N, 3) m
    velocity: jnp.ndarray  # (F, N, 3) m/s
    contact_force: jnp.ndarray  # (F, N) sum of the contact-force magnitudes on each particle, N


class Observables(NamedTuple):
    peak_speed: jnp.ndarray | None  # (N,)
    arrival_time: jnp.ndarray | None  # (N,) s, NaN where never reached
    peak_force: jnp.ndarray | None  # (N,)
    flat_force: jnp.ndarray | None  # (T, n_flats)
    energy: jnp.ndarray | None  # (T, 4): kinetic, elastic, dissipated, work of loads
    layer_speed: jnp.ndarray | None  # (T, n_layers) mean speed along the drive axis, m/s
    flat_contact_peak_force: jnp.ndarray | None  # (W,) N, each sphere-flat contact (order of flat_contacts)
    flat_contact_impulse: jnp.ndarray | None  # (W,) N s
    frames: Frames | None
    displacement: jnp.ndarray  # (N, 3) final
    velocity: jnp.ndarray  # (N, 3) final
    flat_displacement: jnp.ndarray  # (n_flats,) final
    flat_velocity: jnp.ndarray  # (n_flats,) final
    history: tuple  # final (delta_max, force_max) of bonds and of sphere-flat contacts (pair units)
    peak_overlap_ratio: jnp.ndarray  # max over time and contacts of delta / (0.5 r*): >= 1 stops the run
    error: jnp.ndarray  # (3,) int: step (-1 if none), code, index
    contact_pairs: jnp.ndarray | None = None  # neighbour list: (2, C) final pairs of the history's slots, -1 empty
    rebuilds: jnp.ndarray | None = None  # neighbour list: how many times it was rebuilt after the start
    spin: jnp.ndarray | None = None  # friction: (N, 3) final angular velocities, rad/s
    flat_lateral_velocity: jnp.ndarray | None = None  # friction: (n_flats, 2) final sideways velocities, m/s


class SimulationError(RuntimeError):
    """A rollout stopped early; ``result`` holds everything computed up to ``step``."""

    def __init__(self, message, *, step, code, index, result):
        super().__init__(message)
        self.step, self.code, self.index, self.result = step, code, index, result


@dataclasses.dataclass(frozen=True)
class SimulationResult:
    observables: Observables
    dt: float
    steps: int
    scene: Scene
    reduction: object = None  # a gcjax._symmetry.Reduction where the smallest periodic cell was simulated
    wall_time: float = math.nan  # s from the start of the compile to the results (simulate_many: this run's)

    @property
    def simulated_particles(self) -> int:
        """Particles the rollout integrated: the scene's, or one per layer on the smallest periodic cell."""
        return self.scene.n_particles if self.reduction is None else len(self.reduction.representative)

    @property
    def times(self) -> np.ndarray:
        """Times t_n = n dt (s) of the per-step records."""
        return np.arange(self.steps) * self.dt


class _State(NamedTuple):
    displacement: jnp.ndarray
    velocity: jnp.ndarray
    flat_displacement: jnp.ndarray
    flat_velocity: jnp.ndarray
    # with friction (gcjax._friction; None, so compiled out, without): angular velocities (N, 3) rad/s, the
    # tangential slips of the bonds (B, 3) and of the sphere-flat contacts (W, 3, pair units) m, the work
    # the spheres have done on the tangential springs, J, and the flats' sideways velocities (n_flats, 2) m/s
    spin: jnp.ndarray | None = None
    bond_slip: jnp.ndarray | None = None
    wall_slip: jnp.ndarray | None = None
    friction_work: jnp.ndarray | None = None
    flat_lateral_velocity: jnp.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class _Static:
    law: ContactLaw
    observe: Observe
    steps: int
    block: int
    checkpoint: str  # "none" | "step" | "sqrt" (make_rollout resolves "auto")
    n_particles: int
    n_bonds: int
    n_walls: int
    n_flats: int
    n_loads: int
    n_layers: int
    rate_dependent: bool
    small_strain: bool
    integrator: str = "rk4"
    topology: str = "table"  # how bonds reach particles: "table" (gathers, any bonds; a neighbour list's table
    # is rebuilt with it) or "chain" (slices)
    bonds_per_link: int = 0  # chain topology: the bonds joining each particle k to k + 1
    axial: str = ""  # motion along z only (_axial_kind): "" off, "collinear" or "oblique" bonds
    bond_copies: int = 1  # axial path: the identical bonds of the scene each simulated bond stands for
    axial_sign: float = 0.0  # collinear axial path: the sign of every bond's d0_z
    progress: bool = False  # report the step reached to gcjax._progress about every 1 % of the run
    chunked: bool = False  # steps in chunks of ~1 %, those after a stop skipped (on whenever progress is)
    neighbours: object = None  # a gcjax._neighbours.NeighbourSearch where contacts form during the run
    friction: object = None  # the scene's gcjax.Friction: tangential forces and rotations; None: frictionless
    starts_apart: bool = False  # no contact overlaps at the start (_starts_apart): the energy given is kinetic
    kernel: bool = False  # bond forces and bond history from the compiled kernel (gcjax._kernel)
    law_kernel: bool = False  # structured paths: the exact law and history, or the smoothed law's reverse pass, in C++
    step_kernel: bool = False  # the whole RK4 step in one kernel call: a collinear chain's or the bond table's


def _neighbour_table(n, i, j):
    """(N, Z) bond indices (padded with B) and signs (+1 for j, -1 for i, 0 pad): gathers, not scatters
    (the table of :func:`gcjax._neighbours.slot_table`, which a neighbour list rebuilds, with Z the largest
    count; the same, tested)."""
    owner = np.concatenate([i, j]).astype(np.int64)
    width = max(int(np.bincount(owner, minlength=n).max(initial=0)), 1)
    slot = np.tile(np.arange(len(i), dtype=np.int32), 2)
    sign = np.repeat([-1.0, 1.0], len(i))
    order = np.argsort(owner, kind="stable")  # on the host: slot_table compiled for every bond count (0.3 s)
    owner, slot, sign = owner[order], slot[order], sign[order]
    rank = np.arange(len(owner)) - np.searchsorted(owner, owner, side="left")
    table, signs = np.full((n, width), len(i), np.int32), np.zeros((n, width))
    table[owner, rank], signs[owner, rank] = slot, sign
    return table, signs


def _topology(n, i, j, *, structured: bool = True) -> tuple[str, int]:
    """The cheapest exact way from bond values to particles, and the bonds per link: ``("chain", c)``
    where bonds c k ... c k + c - 1 all join particles k and k + 1 (every 1D chain gcjax builds, c = 1,
    and the one-particle-per-layer cell of a layer-uniform crystal, c = n_c), so bond differences and
    per-particle sums are shifted slices and no gather; else ``("table", 0)``, the (N, Z) gather table
    that serves any bond list."""
    links = n - 1
    if structured and links >= 1 and len(i) and len(i) % links == 0:
        copies = len(i) // links
        link = np.repeat(np.arange(links), copies)
        if np.array_equal(i, link) and np.array_equal(j, link + 1):
            return "chain", copies
    return "table", 0


def _axial_kind(scene: Scene, d0, topology, copies, load_force) -> str:
    """How a chain-topology scene can run with one component per particle, along z: ``"collinear"`` where
    every bond lies along z (a 1D chain), ``"oblique"`` where the ``copies`` bonds of each link share d0_z
    and |d0| and their lateral parts sum to zero (the smallest periodic cell of a layer-uniform crystal: their
    lateral forces cancel for every axial motion), else ``""`` (the 3D path). Initial displacements and
    velocities and the loads must have no x or y component: then x and y stay exactly at rest (forces are
    along the bonds, flats push along z), and only the z component is integrated."""
    if topology != "chain" or not len(d0):
        return ""
    for field in (scene.displacement, scene.velocity, load_force.reshape(-1, 3)):
        if field is not None and np.any(np.asarray(field)[..., :2]):
            return ""
    links = np.asarray(d0, float).reshape(-1, copies, 3)
    length = np.linalg.norm(links, axis=-1)
    tolerance = 1e-12 * length.max()
    same = np.ptp(length, axis=1).max() <= tolerance and np.ptp(links[..., 2], axis=1).max() <= tolerance
    if not same or np.abs(links[..., :2].sum(axis=1)).max() > tolerance:
        return ""
    lateral = np.abs(links[..., :2]).max()
    signs = np.sign(links[:, 0, 2])
    return "collinear" if lateral == 0 and copies == 1 and np.all(signs == signs[0]) else "oblique"


def _axial_arrays(arrays, copies, f):
    """The arrays of the axial path: one bond per link (the first of its copies), z components only."""
    pick = slice(None, None, copies)
    d0 = np.asarray(arrays["d0"])[pick]
    picked = {name: _on_device(np.asarray(arrays[name])[pick]) for name in ("bond_i", "bond_j", "d0_norm", "gap0")}
    z = {name: _on_device(np.asarray(arrays[name])[..., 2:3]) for name in ("velocity", "displacement", "load_force",
                                                                          "axis")}
    return dict(arrays, **picked, **z, d0=f(d0[:, 2:3]), d0_lateral2=f(np.sum(d0[:, :2] ** 2, 1)))


def _z(static):
    """Index of the z component of the state (the flats' axis): 0 on the axial path, else 2."""
    return 0 if static.axial else 2


def _bond_difference(static, arrays, x):
    """x[j] - x[i] for every bond, (B, ...)."""
    if static.topology == "chain":
        step = x[1:] - x[:-1]
        return step if static.bonds_per_link == 1 else jnp.repeat(step, static.bonds_per_link, axis=0)
    return x[arrays["bond_j"]] - x[arrays["bond_i"]]


def _bond_ends(static, arrays, x):
    """(x[i], x[j]) for every bond, each (B, ...)."""
    if static.topology == "chain":
        ends = x[:-1], x[1:]
        return ends if static.bonds_per_link == 1 else tuple(jnp.repeat(e, static.bonds_per_link, axis=0)
                                                               for e in ends)
    return x[arrays["bond_i"]], x[arrays["bond_j"]]


def _per_link(static, values, reduce):
    """Bond values (B, ...) combined over the bonds of each link (n - 1, ...) of a chain topology."""
    if static.bonds_per_link == 1:
        return values
    return reduce(values.reshape((-1, static.bonds_per_link) + values.shape[1:]), axis=1)


def _bond_sum(static, arrays, values, *, signed: bool):
    """Per-particle sum over its bonds of ``values`` (B, ...), with sign +1 at j and -1 at i if ``signed``."""
    if static.topology == "chain":
        values = _per_link(static, values, jnp.sum)
        if static.bond_copies > 1:
            values = values * static.bond_copies
        pad = jnp.zeros((1,) + values.shape[1:], values.dtype)
        head, tail = jnp.concatenate([pad, values]), jnp.concatenate([values, pad])
        return head - tail if signed else head + tail
    padded = jnp.concatenate([values, jnp.zeros((1,) + values.shape[1:], values.dtype)])[arrays["table"]]
    if signed:
        return jnp.sum(arrays["signs"].reshape(arrays["signs"].shape + (1,) * (values.ndim - 1)) * padded, axis=1)
    return jnp.sum(padded, axis=1)


def _bond_max(static, arrays, values):
    """Per-particle maximum over its bonds of non-negative ``values`` (B,), 0 for a particle without bonds."""
    pad = jnp.zeros(1, values.dtype)
    if static.topology == "chain":
        values = _per_link(static, values, jnp.max)
        return jnp.maximum(jnp.concatenate([pad, values]), jnp.concatenate([values, pad]))
    return jnp.max(jnp.concatenate([values, pad])[arrays["table"]], axis=1)


def _snap_touching(gap, scale):
    """Gaps within 1e-9 of ``scale`` (m) are round-off of spheres built touching: exactly 0, so that a
    crystal at rest stays exactly at rest (no forces of 1e-16 m overlaps ahead of a wave)."""
    return np.where(np.abs(gap) <= 1e-9 * scale, 0.0, gap)


def _on_device(values, dtype=None) -> jax.Array:
    """Host ``values`` (an array or list; ``dtype``: converted on the host, exactly for integers) as a JAX array
    on the default device: ``jax.device_put`` compiles nothing, while ``jnp.asarray`` of an integer or boolean
    NumPy array (jax 0.10) compiles a program per shape, and of a list or to another dtype a conversion (~10 ms
    each, 0.1-0.2 s under load: ~50 of them in ``gcjax paper``, 2026-12-24)."""
    return jax.device_put(np.asarray(values, dtype))


def _prepare(scene: Scene, steps, dt, observe, dtype, checkpoint, structured=True):
    lat = scene.lattice
    i, j, d0 = scene.bonds
    wall_particle, wall_flat, wall_gap = flat_contacts(scene)
    table, signs = _neighbour_table(lat.n_particles, i, j)
    f = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
    n_flats = len(scene.flats)
    loads = scene.loads
    load_force = np.zeros((len(loads), lat.n_particles, 3))
    for k, load in enumerate(loads):
        load_force[k, np.asarray(load.particles)] = np.asarray(load.force, float)
    arrays = dict(
        radius=f(lat.radius), bond_i=_on_device(i), bond_j=_on_device(j), d0=f(d0),
        d0_norm=f(np.linalg.norm(d0, axis=1)),
        gap0=f(_snap_touching(np.linalg.norm(d0, axis=1) - lat.radius[i] - lat.radius[j],
                              lat.radius[i] + lat.radius[j])),
        table=_on_device(table), signs=f(signs),
        wall_particle=_on_device(wall_particle), wall_flat=_on_device(wall_flat),
        wall_gap=f(_snap_touching(wall_gap, lat.radius[wall_particle])),
        wall_normal=f(np.array([scene.flats[k].normal for k in wall_flat], float)),
        flat_inverse_mass=f(np.array([0.0 if not fl.moving else 1.0 / fl.mass for fl in scene.flats])),
        flat_mass=f(np.array([fl.mass if fl.moving else 0.0 for fl in scene.flats])),
        flat_velocity=f(np.array([fl.velocity if fl.moving else 0.0 for fl in scene.flats])),
        velocity=f(np.zeros((lat.n_particles, 3)) if scene.velocity is None else scene.velocity),
        displacement=f(np.zeros((lat.n_particles, 3)) if scene.displacement is None else scene.displacement),
        load_force=f(load_force),
        load_start=_on_device([ld.start for ld in loads], np.float64),
        load_stop=_on_device([ld.start + ld.duration for ld in loads], np.float64),
        layer=_on_device(lat.layer, np.int32),
        layer_count=_on_device(np.bincount(lat.layer, minlength=lat.n_layers), dtype),  # counts: exact
        axis=f(np.asarray(scene.drive_axis, float) / np.linalg.norm(scene.drive_axis)),
        dt=f(dt),
    )
    if scene.friction is not None:
        arrays.update(friction=f(scene.friction.coefficient), flat_friction=f(scene.friction.flat),
                      flat_lateral_velocity=f(np.array([fl.lateral_velocity for fl in scene.flats], float)
                                              .reshape(n_flats, 2)))
    if checkpoint not in ("auto",) + CHECKPOINTS:
        raise ValueError(f"checkpoint: got {checkpoint!r}; use 'auto' (the default) or one of "
                         f"{', '.join(map(repr, CHECKPOINTS))}")
    if observe.frames_every:
        block = int(observe.frames_every)
    elif checkpoint == "sqrt":
        block = max(1, int(math.ceil(math.sqrt(steps))))
    else:
        block = steps
    search = None
    if scene.neighbour_list is not None:
        search = make_search(scene, scene.neighbour_list, constants=scene.law.constants)
        topology, bonds_per_link, structured = "table", 0, False
    else:
        topology, bonds_per_link = _topology(lat.n_particles, i, j, structured=structured)
    axial = _axial_kind(scene, d0, topology, bonds_per_link, load_force) \
        if structured and scene.friction is None else ""
    copies, sign = 1, 0.0
    if axial:
        copies, bonds_per_link = bonds_per_link, 1
        arrays = _axial_arrays(arrays, copies, f)
        sign = float(np.sign(d0[0, 2])) if axial == "collinear" else 0.0
    n_bonds = len(i) // copies if search is None else search.capacity
    static = _Static(scene.law, observe, steps, block, checkpoint, lat.n_particles, n_bonds,
                     len(wall_particle), n_flats, len(loads), lat.n_layers, scene.law.rate_dependent,
                     scene.small_strain, topology=topology, bonds_per_link=bonds_per_link, axial=axial,
                     bond_copies=copies, axial_sign=sign, neighbours=search, friction=scene.friction,
                     starts_apart=_starts_apart(scene, arrays))
    return static, arrays


def _parameters(static: _Static, arrays, mat: Material):
    """Bond and sphere-flat parameters gathered from per-particle materials (differentiable); with a
    neighbour list the bonds' come with its contacts (:func:`_with_contacts`)."""
    radius = arrays["radius"]
    i, j = arrays["bond_i"], arrays["bond_j"]
    constants = static.law.constants
    bond = None if static.neighbours is not None else contact_parameters(
        gather_material(mat, i), gather_material(mat, j), radius[i], radius[j], constants=constants)
    p = arrays["wall_particle"]
    wall_mat = gather_material(mat, p)
    wall = contact_parameters(wall_mat, wall_mat, radius[p], radius[p], constants=constants)
    mass = sphere_mass(jnp.asarray(mat.density), radius)
    return bond, wall, mass


def _kinematics(static: _Static, arrays, state: _State):
    """Bond overlaps (B,), unit normals i -> j (B, 3), approach speeds; sphere-flat overlaps (W,)."""
    delta, normal = _bond_kinematics(static, arrays, state.displacement)
    rate = wall_rate = None
    if static.rate_dependent:
        rate, wall_rate = _overlap_rates(static, arrays, state, normal)
    return delta, normal, rate, _wall_overlaps(static, arrays, state), wall_rate


def _bond_kinematics(static: _Static, arrays, u):
    """Bond overlaps (B,) and unit normals i -> j (B, 3) at displacements ``u``."""
    d0 = arrays["d0"]
    du = _bond_difference(static, arrays, u)
    if static.small_strain:
        normal = d0 / arrays["d0_norm"][:, None]
        return -arrays["gap0"] - jnp.sum(normal * du, axis=-1), normal
    if static.axial == "collinear":  # d0 and du along z: |d| = sign d_z, the stretch is sign du_z
        return -arrays["gap0"] - static.axial_sign * du[:, 0], static.axial_sign
    d = d0 + du
    dist = jnp.sqrt(jnp.sum(d * d, axis=-1) + (arrays["d0_lateral2"] if static.axial else 0.0))
    stretch = (2.0 * jnp.sum(d0 * du, axis=-1) + jnp.sum(du * du, axis=-1)) / (arrays["d0_norm"] + dist)
    return -arrays["gap0"] - stretch, d / dist[:, None]


def _wall_overlaps(static, arrays, state):
    """Sphere-flat overlaps (W,), m."""
    p, k, s = arrays["wall_particle"], arrays["wall_flat"], arrays["wall_normal"]
    return -arrays["wall_gap"] - s * (state.displacement[p, _z(static)] - state.flat_displacement[k])


def _overlap_rates(static, arrays, state: _State, normal):
    """d delta/dt of the bonds (B,) and of the sphere-flat overlaps (W,), m/s."""
    return _bond_rates(static, arrays, state.velocity, normal), _wall_rates(static, arrays, state)


def _bond_rates(static, arrays, velocity, normal):
    """d delta/dt of the bonds (B,), m/s: -(v_j - v_i).n."""
    return -jnp.sum(_bond_difference(static, arrays, velocity) * normal, axis=-1)


def _wall_rates(static, arrays, state: _State):
    """d delta/dt of the sphere-flat overlaps (W,), m/s."""
    p, k, s = arrays["wall_particle"], arrays["wall_flat"], arrays["wall_normal"]
    return -s * (state.velocity[p, _z(static)] - state.flat_velocity[k])


def _step_peaks(kin, rates, previous, n, dt, *, kinds=(0, 2)):
    """Largest bond and pair-unit sphere-flat overlap within the step that ended at t_n, and the rate
    d delta/dt there, from the Hermite cubic of (delta, rate) at t_{n-1} and t_n (the sample at n = 0).
    ``kinds``: 0 the bonds, 2 the sphere-flat contacts (None in the peaks for a kind left out)."""
    now = _step_samples(kin, rates)
    peaks = [None] * 4
    for k in kinds:
        peak, slope = _hermite_step_peak(previous[k], previous[k + 1], now[k], now[k + 1], n, dt)
        peaks[k:k + 2] = peak, slope
    return tuple(peaks), now


def _step_samples(kin, rates):
    """The (overlap, rate) samples at t_n that the in-step peaks interpolate: the bonds', and the sphere-flat
    contacts' in pair units (2 delta_w)."""
    return kin[0], rates[0], 2.0 * kin[3], 2.0 * rates[1]


def _hermite_step_peak(delta0, rate0, delta1, rate1, n, dt):
    """One kind's in-step peak and its rate (:func:`_step_peaks`)."""
    peak, slope = hermite_peak(delta0, rate0, delta1, rate1, dt)
    return jnp.where(n > 0, peak, delta1), jnp.where(n > 0, slope, rate1)


def _curves(static, params, history, *, dissipation=None):
    """Unloading curves (k_un, delta_r) of the bonds and sphere-flat contacts for the current history (once
    per step) and, with ``dissipation`` (default: when the energy is observed), each contact's plastic work
    as a third entry (``(bond, wall)``; None without): it changes only with the curves."""
    if not static.law.has_history:
        return None, None, None
    dissipation = static.observe.energy if dissipation is None else dissipation
    bond_curve, bond_work = _contact_curves(static, params[0], history[0], history[1], dissipation)
    wall_curve, wall_work = _contact_curves(static, params[1], history[2], history[3], dissipation)
    return bond_curve, wall_curve, (bond_work, wall_work) if dissipation else None


def _virgin_curves(static, params, history):
    """:func:`_curves` of the empty ``history`` (every contact below first yield), in closed form: each unloading
    curve is Hertz itself, (k_H, 0), and no contact has done plastic work (PHYSICS.md section 3); equal to
    :func:`_curves` there, values and derivatives, without tracing the law (the start of every rollout)."""
    if not static.law.has_history:
        return None, None, None

    def kind(p, delta_max):
        zero = jnp.zeros_like(delta_max)
        return (jnp.broadcast_to(p.hertz_coefficient, delta_max.shape).astype(delta_max.dtype), zero), zero

    (bond_curve, bond_work), (wall_curve, wall_work) = kind(params[0], history[0]), kind(params[1], history[2])
    return bond_curve, wall_curve, (bond_work, wall_work) if static.observe.energy else None


def _contact_curves(static, params, delta_max, force_max, dissipation):
    """(k_un, delta_r) of one kind of contact, and its plastic work if ``dissipation`` (else None)."""
    guard = static.law.energy_guard
    if not dissipation:
        return unloading_curve(delta_max, force_max, params, energy_guard=guard), None
    *curve, work = _curve_and_dissipation(delta_max, force_max, params, energy_guard=guard)
    return tuple(curve), work


def _external_force(static, arrays, n, dtype):
    """(N, 3) applied force of step n, or None without loads: each load's force times the fraction of
    the step [t_n, t_n + dt) that lies in [start, stop). The force is constant within a step and its
    impulse is exact, so a load switched on or off inside a step costs a second-order error only
    (second order globally; loads starting and stopping on step boundaries keep RK4's full order)."""
    if not static.n_loads:
        return None
    dt = arrays["dt"]
    t0 = n * dt
    inside = jnp.minimum(t0 + dt, arrays["load_stop"]) - jnp.maximum(t0, arrays["load_start"])
    fraction = jnp.clip(inside / dt, 0.0, 1.0)
    return jnp.tensordot(fraction.astype(dtype), arrays["load_force"], axes=1)


def _bond_friction(static, arrays, params, state, kin, bond_force):
    """Tangential forces of the bonds (gcjax._friction): per-particle force and torque (N, 3), the slip rates
    (B, 3), the returned slips (B, 3) and the power the spheres spend on the springs (W)."""
    bond = params[0]
    delta, normal = kin[0], kin[1]
    lever_i, lever_j = _bond_ends(static, arrays, arrays["radius"][:, None] * state.spin)
    relative = _bond_difference(static, arrays, state.velocity) - jnp.cross(lever_i + lever_j, normal)
    approach = -jnp.sum(relative * normal, axis=-1)  # d delta/dt (the spins add nothing along n)
    rate = relative + approach[:, None] * normal
    slip = returned_slip(state.bond_slip, normal, delta, bond_force, bond.shear_modulus, bond.effective_radius,
                         arrays["friction"], slip_rate=rate, approach_rate=approach, dt=arrays["dt"])
    tangential = -tangential_stiffness(delta, bond.shear_modulus, bond.effective_radius)[:, None] * slip
    moment = -jnp.cross(normal, tangential)  # the torque on either sphere per unit lever arm
    force = _bond_sum(static, arrays, tangential, signed=True)
    torque = arrays["radius"][:, None] * _bond_sum(static, arrays, moment, signed=False)
    if static.friction.torque_arm == "lammps":  # LAMMPS's lever arm R - delta/2 in the torque
        torque = torque - _bond_sum(static, arrays, 0.5 * delta[:, None] * moment, signed=False)
    return force, torque, rate, slip, -jnp.sum(tangential * rate)


def _wall_friction(static, arrays, params, state, kin, wall_force):
    """Tangential forces of the sphere-flat contacts, in pair units (gcjax._friction): force and torque on
    each contact's sphere (W, 3), the pair-unit slip rates and returned slips (W, 3), the power (W)."""
    wall = params[1]
    p, s = arrays["wall_particle"], arrays["wall_normal"]
    delta = 2.0 * kin[3]
    arm = -s * arrays["radius"][p]  # the lever arm along z from the centre to the contact point
    spin, velocity = state.spin[p], state.velocity[p]
    flat = state.flat_lateral_velocity[arrays["wall_flat"]]
    zero = jnp.zeros_like(arm)
    rate = jnp.stack([velocity[:, 0] + spin[:, 1] * arm - flat[:, 0], velocity[:, 1] - spin[:, 0] * arm - flat[:, 1],
                      zero], axis=-1)
    up = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], rate.dtype), rate.shape)
    approach = -2.0 * s * (velocity[:, 2] - state.flat_velocity[arrays["wall_flat"]])  # pair units
    slip = returned_slip(state.wall_slip, up, delta, wall_force, wall.shear_modulus, wall.effective_radius,
                         arrays["flat_friction"], slip_rate=2.0 * rate, approach_rate=approach, dt=arrays["dt"])
    tangential = -tangential_stiffness(delta, wall.shear_modulus, wall.effective_radius)[:, None] * slip
    torque = jnp.stack([-arm * tangential[:, 1], arm * tangential[:, 0], zero], axis=-1)
    return tangential, torque, 2.0 * rate, slip, -jnp.sum(tangential * rate)


def _bond_forces(static, arrays, bond, history, kin, curves):
    """The bond forces (B,) and their per-particle sums (N, 3) (z only on the axial path)."""
    delta, normal, rate = kin[:3]
    if static.law_kernel:
        bond_force = _kernel_law(static.law, structured=True)(delta, bond, history[0], curves[0])
    else:
        bond_force = contact_force(delta, history[0], history[1], bond, static.law, approach_speed=rate,
                                   curve=curves[0])
    if not static.n_bonds:
        return bond_force, jnp.zeros((static.n_particles, 1 if static.axial else 3), delta.dtype)
    # materialise the bond forces: fused into the (B, 3) product, XLA would evaluate the law once per
    # component (measured 2.5x slower for a 21k-bond crystal)
    bond_force = jax.lax.optimization_barrier(bond_force)
    return bond_force, _bond_sum(static, arrays, bond_force[:, None] * normal, signed=True)


def _forces(static, arrays, params, state, history, external, kin, curves, bonds=None):
    """Accelerations (the state derivative) and the contact forces of bonds and sphere-flat contacts; with
    friction also the angular accelerations, the slip rates and the returned slips (forces[4]). ``bonds``:
    the bond forces and their per-particle sums where computed already (the compiled kernel)."""
    bond, wall, mass = params
    law = static.law
    _, _, _, wall_delta, wall_rate = kin
    if bonds is None:
        bonds = _bond_forces(static, arrays, bond, history, kin, curves)
    bond_force, force = bonds
    flat_force = jnp.zeros(static.n_flats, force.dtype)
    wall_force = jnp.zeros(0, force.dtype)
    if static.n_walls:
        if _wall_law_in_kernel(static):
            wall_force = _kernel_law(law, structured=not static.kernel)(2.0 * wall_delta, wall, history[2], curves[1])
        else:
            wall_rate2 = None if wall_rate is None else 2.0 * wall_rate
            wall_force = contact_force(2.0 * wall_delta, history[2], history[3], wall, law,
                                       approach_speed=wall_rate2, curve=curves[1])
        s = arrays["wall_normal"]
        force = force.at[arrays["wall_particle"], _z(static)].add(s * wall_force)
        flat_force = jax.ops.segment_sum(wall_force, arrays["wall_flat"], num_segments=static.n_flats)
        flat_push = jax.ops.segment_sum(-s * wall_force, arrays["wall_flat"], num_segments=static.n_flats)
    if external is not None:
        force = force + external
    friction = None
    if static.friction is not None:
        friction, torque, power = _friction_forces(static, arrays, params, state, kin, bond_force, wall_force)
        force = force + friction[0]
    acceleration = force / mass[:, None]
    flat_acceleration = (flat_push * arrays["flat_inverse_mass"] if static.n_walls
                         else jnp.zeros(static.n_flats, force.dtype))
    derivative = _State(state.velocity, acceleration, state.flat_velocity, flat_acceleration)
    if static.friction is not None:
        inertia = ROTATIONAL_INERTIA * mass * arrays["radius"] ** 2
        drag = jnp.zeros((static.n_flats, 2), force.dtype)
        if static.n_walls:  # the reaction of the spheres' tangential forces on the flats
            drag = -jax.ops.segment_sum(friction[5], arrays["wall_flat"], num_segments=static.n_flats)
        derivative = derivative._replace(spin=torque / inertia[:, None], bond_slip=friction[1],
                                         wall_slip=friction[2], friction_work=power,
                                         flat_lateral_velocity=drag * arrays["flat_inverse_mass"][:, None])
        friction = friction[3:5]
    return derivative, (bond_force, wall_force, flat_force, force, friction)


def _friction_forces(static, arrays, params, state, kin, bond_force, wall_force):
    """The tangential forces of every contact: ((force (N, 3), bond and wall slip rates, returned bond and wall
    slips, the sphere-flat forces in x-y (W, 2)), torque (N, 3), power spent on the springs)."""
    zeros = jnp.zeros_like(state.velocity)
    force, torque, bond_rate, bond_slip, power = zeros, zeros, state.bond_slip, state.bond_slip, 0.0
    if static.n_bonds:
        force, torque, bond_rate, bond_slip, power = _bond_friction(static, arrays, params, state, kin, bond_force)
    wall_rate = wall_slip = state.wall_slip
    wall_tangential = jnp.zeros((0, 2), zeros.dtype)
    if static.n_walls:
        wall_tangential, wall_torque, wall_rate, wall_slip, wall_power = _wall_friction(static, arrays, params, state,
                                                                                        kin, wall_force)
        p = arrays["wall_particle"]
        force, torque, power = force.at[p].add(wall_tangential), torque.at[p].add(wall_torque), power + wall_power
    return (force, bond_rate, wall_rate, bond_slip, wall_slip, wall_tangential[:, :2]), torque, power


def _kinetic_energy(arrays, mass, state, *, poisoned=False):
    """Kinetic energy of each particle (N,, its rotation included) and of everything, moving flats included, J.
    ``poisoned``: the total is also NaN where any displacement is non-finite (each particle's term plus
    0 x its displacements, exactly +-0 where finite: the guard's finiteness check in the same pass)."""
    particle = 0.5 * mass * jnp.sum(state.velocity ** 2, axis=-1)
    flats = jnp.sum(arrays["flat_mass"] * state.flat_velocity ** 2)
    if state.spin is not None:
        particle = particle + 0.5 * ROTATIONAL_INERTIA * mass * arrays["radius"] ** 2 * jnp.sum(state.spin ** 2, -1)
        flats = flats + jnp.sum(arrays["flat_mass"] * jnp.sum(state.flat_lateral_velocity ** 2, axis=-1))
    summand = particle + 0.0 * jnp.sum(state.displacement, axis=-1) if poisoned else particle
    return particle, jnp.sum(summand) + 0.5 * flats


def _grown_history(static, params, history, overlaps, rates):
    """The history after the bonds and sphere-flat contacts reached ``overlaps`` = (bond, pair-unit wall)
    overlaps at approach speeds ``rates`` (used only by the rate-dependent law)."""
    bond, wall, _ = params
    law = static.law
    return (*update_history(overlaps[0], history[0], history[1], bond, law, approach_speed=rates[0]),
            *update_history(overlaps[1], history[2], history[3], wall, law, approach_speed=rates[1]))


def _energies(static, arrays, params, state, curves, kin, work):
    """Kinetic, elastic, dissipated energy and the work of the loads, J (``curves``: :func:`_curves` of the
    history, with the dissipation)."""
    bond, wall, mass = params
    delta, wall_delta = kin[0], kin[3]
    kinetic = _kinetic_energy(arrays, mass, state)[1]
    copies = static.bond_copies  # each simulated bond stands for this many of the scene's
    if static.law.kind == "hertz":
        elastic = copies * jnp.sum(0.4 * bond.hertz_coefficient * _pow25(delta))
        elastic = elastic + jnp.sum(0.2 * wall.hertz_coefficient * _pow25(2.0 * wall_delta))
        dissipated = jnp.zeros((), elastic.dtype)
    else:
        elastic = copies * jnp.sum(_stored_on_curve(delta, *curves[0]))
        elastic = elastic + 0.5 * jnp.sum(_stored_on_curve(2.0 * wall_delta, *curves[1]))
        dissipated = copies * jnp.sum(curves[2][0]) + 0.5 * jnp.sum(curves[2][1])
    if static.friction is not None:  # the springs hold 1/2 k_t |xi|^2 (half that for a sphere-flat contact,
        # pair units); the rest of the work done on them was dissipated by sliding (or k_t changing with delta)
        spring = 0.5 * jnp.sum(tangential_stiffness(delta, bond.shear_modulus, bond.effective_radius)
                               * jnp.sum(state.bond_slip ** 2, axis=-1))
        wall_stiffness = tangential_stiffness(2.0 * wall_delta, wall.shear_modulus, wall.effective_radius)
        spring = spring + 0.25 * jnp.sum(wall_stiffness * jnp.sum(state.wall_slip ** 2, axis=-1))
        elastic, dissipated = elastic + spring, dissipated + state.friction_work - spring
    return jnp.stack([kinetic, elastic, dissipated, work])


class _StepView(NamedTuple):
    """What the observers and guards see of step n (all at the start of the step, t_n = n dt)."""

    n: jnp.ndarray
    state: _State
    history: tuple
    kin: tuple  # _kinematics: bond and sphere-flat overlaps, normals, rates
    peaks: tuple | None  # _step_peaks: in-step peak overlaps of bonds and sphere-flat contacts, their rates
    curves: tuple  # unloading curves of the history
    forces: tuple  # (bond_force, wall_force, flat_force, particle force)
    speed: jnp.ndarray  # (N,) speed along the drive axis
    work: jnp.ndarray  # work done by the loads up to t_n, J
    arrays: dict  # the bond arrays of this step (:func:`_with_contacts`)
    params: tuple  # (bond, sphere-flat, mass) parameters of this step
    contacts: object  # the neighbour list's contacts, or None


class _Observer(NamedTuple):
    """An on-the-fly record, optax-style: ``init(n_particles, dtype) -> carry``; ``update(carry, view) ->
    (carry, output)``
    with ``output`` a per-step record (stacked over the steps) or None; ``result(carry)`` the final value."""

    init: object
    update: object
    result: object = lambda carry: carry


def _peak_speed_observer():
    return _Observer(lambda n, dtype: jnp.full(n, -jnp.inf, dtype),
                     lambda peak, view: (jnp.maximum(peak, view.speed), None))


def _arrival_observer(thresholds, dt):
    """First time the drive-axis speed reaches ``thresholds`` (N,), linearly interpolated in the step."""

    def update(carry, view):
        arrival, previous_speed = carry
        speed, n = view.speed, view.n
        crossed = jnp.isnan(arrival) & (speed >= thresholds)
        rise = speed - previous_speed
        # a rise below sqrt(tiny) (a precursor of ~1e-200 m/s) crosses at the step itself: dividing
        # by it would overflow the derivative
        resolved = crossed & (rise > jnp.sqrt(jnp.finfo(speed.dtype).tiny))
        fraction = jnp.where(resolved, (speed - thresholds) / jnp.where(resolved, rise, 1.0), 0.0)
        t_cross = jnp.maximum((n - jnp.clip(fraction, 0.0, 1.0)) * dt, 0.0)
        return (jnp.where(crossed, t_cross, arrival), speed), None

    return _Observer(lambda n, dtype: (jnp.full(n, jnp.nan, dtype), jnp.zeros(n, dtype)), update,
                     lambda carry: carry[0])


def _force_at_peak(peak, delta_max, force_max, curve):
    """The exact law's force at an in-step peak overlap once the history has grown to it: F_max where the
    peak set the history (peak = delta_max), else the unloading curve there; no loading branch, so no
    logarithm (equal to :func:`contact_force`, tested). Not for the smoothed or rate-dependent law."""
    k_un, delta_r = curve
    return jnp.where(peak >= delta_max, force_max, jnp.where(peak > 0, k_un * _pow15(peak - delta_r), 0.0))


def _peak_contact_forces(static, view):
    """Forces of the bonds and of the sphere-flat contacts at their in-step peak overlaps (the force is
    monotone in delta for a fixed history)."""
    bond, wall, _ = view.params
    peaks, history, curves = view.peaks, view.history, view.curves
    law = static.law
    if law.has_history and not law.smoothing and not law.rate_dependent:
        return (_force_at_peak(peaks[0], history[0], history[1], curves[0]),
                _force_at_peak(peaks[2], history[2], history[3], curves[1]))
    rate, wall_rate = (peaks[1], peaks[3]) if static.rate_dependent else (None, None)
    return (contact_force(peaks[0], history[0], history[1], bond, static.law, approach_speed=rate, curve=curves[0]),
            contact_force(peaks[2], history[2], history[3], wall, static.law, approach_speed=wall_rate,
                          curve=curves[1]))


def _peak_force_observer(static, arrays):
    """Largest contact force on each particle, at the in-step peak overlaps. The maximum over time and over a
    particle's contacts commute, so with static bonds each bond and sphere-flat contact keeps its own running
    maximum (elementwise, fused with the peak forces) and the per-particle maximum over the slot table is taken
    once at the end (a gather of the (N, Z) table each step was 50 us of an 835 us drop-tower step); a neighbour
    list's contacts change slots at a rebuild, so there the per-particle maximum is taken every step."""

    def per_particle(bond_peak, wall_peak, arrays):
        peak = _bond_max(static, arrays, bond_peak)
        return peak.at[arrays["wall_particle"]].max(wall_peak) if static.n_walls else peak

    if static.neighbours is not None:
        return _Observer(lambda n, dtype: jnp.zeros(n, dtype), lambda peak, view: (
            jnp.maximum(peak, per_particle(*_peak_contact_forces(static, view), view.arrays)), None))

    def update(peaks, view):
        return tuple(jnp.maximum(a, b) for a, b in zip(peaks, _peak_contact_forces(static, view))), None

    return _Observer(lambda n, dtype: (jnp.zeros(static.n_bonds, dtype), jnp.zeros(static.n_walls, dtype)), update,
                     lambda peaks: per_particle(*peaks, arrays))


def _flat_contact_observer(static, arrays):
    """Peak force (at the in-step peak overlaps) and impulse of every sphere-flat contact."""

    def update(carry, view):
        peak, impulse = carry
        wall_peak = _peak_contact_forces(static, view)[1]
        return (jnp.maximum(peak, wall_peak), impulse + view.forces[1] * arrays["dt"]), None

    return _Observer(lambda n, dtype: (jnp.zeros(static.n_walls, dtype), jnp.zeros(static.n_walls, dtype)), update)


def _series_observer(record):
    """A per-step record ``record(view)`` and no carry."""
    return _Observer(lambda n, dtype: (), lambda carry, view: (carry, record(view)), lambda carry: None)


def _observers(static, arrays, thresholds) -> dict:
    """The observers a rollout compiles: only those :class:`Observe` asks for (and the peak speeds the
    arrival pass needs)."""
    obs = static.observe
    observers = {}
    if obs.peak_speed or thresholds is not None:
        observers["peak_speed"] = _peak_speed_observer()
    if thresholds is not None:
        observers["arrival_time"] = _arrival_observer(thresholds, arrays["dt"])
    if obs.peak_force:
        observers["peak_force"] = _peak_force_observer(static, arrays)
    if obs.flat_force and static.n_flats:
        observers["flat_force"] = _series_observer(lambda view: view.forces[2])
    if obs.flat_contacts:
        observers["flat_contacts"] = _flat_contact_observer(static, arrays)
    if obs.layer_speed:
        observers["layer_speed"] = _series_observer(
            lambda view: jax.ops.segment_sum(view.speed, arrays["layer"], num_segments=static.n_layers)
            / arrays["layer_count"])
    if obs.energy:
        observers["energy"] = _series_observer(
            lambda view: _energies(static, view.arrays, view.params, view.state, view.curves, view.kin, view.work))
    return observers


class _Guard(NamedTuple):
    error: jnp.ndarray  # (3,) int: step (-1 if none), code, index
    overlap: jnp.ndarray  # max over time and contacts of delta / (0.5 r*)
    work: jnp.ndarray  # work done by the loads, J


def _energy_given(static, arrays, params, state0):
    """Energy the scene is given at the start, J: kinetic and the loading work of initial overlaps
    (:func:`_initial_energy`); where every contact starts apart (``static.starts_apart``) that work is 0 and the
    kinetic energy is the whole of it, exactly, without tracing the law."""
    if static.starts_apart:
        return _kinetic_energy(arrays, params[2], state0)[1]
    return _initial_energy(static, arrays, params, state0)


def _starts_apart(scene: Scene, arrays) -> bool:
    """Whether no bond and no sphere-flat contact overlaps at the start: at zero initial displacement the
    overlaps are -gap0 and -wall_gap exactly (:func:`_kinematics`); False with an initial displacement or a
    neighbour list (its contacts are found in the run)."""
    if scene.neighbour_list is not None or np.any(np.asarray(arrays["displacement"]) != 0):
        return False
    return bool(np.all(np.asarray(arrays["gap0"]) >= 0) and np.all(np.asarray(arrays["wall_gap"]) >= 0))


def _initial_energy(static, arrays, params, state0):
    """Kinetic energy and the loading work of the initial overlaps (the history grown to them), J."""
    history0 = _empty_history(static, state0.displacement.dtype)
    kin0 = _kinematics(static, arrays, state0)
    if static.law.has_history:
        history0 = _grown_history(static, params, history0, (kin0[0], 2.0 * kin0[3]),
                                  (kin0[2], None if kin0[4] is None else 2.0 * kin0[4]))
    curves0 = _curves(static, params, history0, dissipation=True)
    return jnp.sum(_energies(static, arrays, params, state0, curves0, kin0, jnp.zeros((), kin0[0].dtype))[:3])


def _offender_candidates(arrays, mass, ratios, new_state):
    """(the bond of the largest of ``ratios``, the first particle whose displacement or velocity is not finite, the
    particle of most kinetic energy in ``new_state``) as int32 (3,), each jnp.argmax's; what the compiled steps'
    kernels return in the same call where they stop the run (``_bonds.cc`` ``write_candidates``), so that their
    step needs no ``lax.cond``."""
    finite = jnp.all(jnp.isfinite(new_state.displacement) & jnp.isfinite(new_state.velocity), axis=-1)
    bond = jnp.argmax(ratios) if ratios.size else 0
    return jnp.stack([bond, jnp.argmax(~finite), jnp.argmax(_kinetic_energy(arrays, mass, new_state)[0])]
                     ).astype(jnp.int32)


def _offender(static, arrays, mass, limits, kin, new_state, code, candidates=None):
    """The particle (codes 1, 3, 4) or the scene's bond (code 2) that set error ``code``, from
    :func:`_offender_candidates` (``candidates``: given by a kernel, else evaluated here, only on the step that
    stops a run: a ``lax.cond`` in the guard, so the search costs the other steps nothing)."""
    if candidates is None:
        candidates = _offender_candidates(arrays, mass, kin[0] / limits[0] if static.n_bonds else kin[0], new_state)
    bond = candidates[0] * static.bond_copies if static.n_bonds else 0
    wall = arrays["wall_particle"][jnp.argmax(2.0 * kin[3] / limits[1])] if static.n_walls else 0
    # nested wheres, jnp.select's choice (its argmax over the stacked conditions is a reduction of its own: one pass
    # more a step where the kernel gave the candidates)
    index = jnp.where(code == 5, static.n_bonds, candidates[2])
    for value, at in ((wall, 3), (bond, 2), (candidates[1], 1)):
        index = jnp.where(code == at, value, index)
    return index.astype(jnp.int32)


def _overlap_limits(params):
    """The largest overlaps in the law's range, m: :data:`MAX_OVERLAP_RATIO` r* of the bonds and the sphere-flat
    contacts (pair units)."""
    bond, wall, _ = params
    return MAX_OVERLAP_RATIO * bond.effective_radius, MAX_OVERLAP_RATIO * wall.effective_radius


def _guard_update(static, energy0):
    """The run's guards: the first non-finite state, overlap beyond the law's range, kinetic energy
    above 1.1 x (energy given + work of the loads) or a neighbour list that overflowed sets (step, code,
    index) and freezes the state. Each step
    costs a few reductions to scalars (the largest overlap ratios, the kinetic energy, made non-finite where
    any displacement is), fewer where a kernel ``measured`` (bond ratio, kinetic energy, offender candidates, the
    loads' work after the step; each None where it did not) in its own passes: the bond kernel the ratio, the compiled
    steps all four, having frozen their new state themselves (:func:`_guarded_step`: the same decision, in place);
    the offending particle or bond is searched for only on the step that stops the run (from the step's state: its
    overlaps recomputed there where a kernel measured them), in a ``lax.cond``, unless a compiled step gave the
    candidates (:func:`_offender_candidates`). XLA:CPU runs a loop body of at most 8 thunks on the calling thread and
    a longer one through its thread pool: with the cond, the work's sum, the freeze and the copies of the kernel's
    (u, v) the 100-sphere crystals' steps were 15 thunks, the 1000-bead chain's 11; now 8 and 6 (observers off,
    ``gcjax bench``: step cost)."""

    def update(guard: _Guard, view: _StepView, external, new_state: _State, measured=None):
        state, kin, n, arrays = view.state, view.kin, view.n, view.arrays
        mass = view.params[2]
        limits = _overlap_limits(view.params)
        overflow = False if view.contacts is None else view.contacts.overflow
        bond_ratio, kinetic, candidates, work = (None,) * 4 if measured is None else measured
        if work is None:  # else a compiled step's (which froze its new state itself where it stops the run)
            work = guard.work
            if external is not None:
                work = work + jnp.sum(external * (new_state.displacement - state.displacement))
        error = guard.error
        if bond_ratio is None:
            bond_ratio = _kernel.overlap_ratio(kin[0], limits[0])
        if kinetic is None:  # NaN or inf where any velocity or displacement is (one pass over the particles)
            kinetic = _kinetic_energy(arrays, mass, new_state, poisoned=True)[1]
        wall_ratio = _kernel.overlap_ratio(2.0 * kin[3], limits[1])
        overlap = jnp.where(error[1] == 0, jnp.maximum(guard.overlap, jnp.maximum(bond_ratio, wall_ratio)),
                            guard.overlap)
        bad_state = ~jnp.isfinite(kinetic + jnp.sum(new_state.flat_displacement))
        code = jnp.where(overflow, 5, jnp.where(bad_state, 1, jnp.where(bond_ratio > 1.0, 2,
                                                                         jnp.where(wall_ratio > 1.0, 3, 4))))
        fresh = (error[1] == 0) & _stops(overflow, bad_state, bond_ratio, wall_ratio, kinetic, energy0, work)

        def offender():
            overlaps = kin if measured is None else _kinematics(static, arrays, state)
            return _offender(static, arrays, mass, limits, overlaps, new_state, code)

        if candidates is not None and not static.n_walls:
            index = _offender(static, arrays, mass, limits, kin, new_state, code, candidates)
        else:
            index = jax.lax.cond(fresh, offender, lambda: jnp.zeros((), jnp.int32))
        error = jnp.where(fresh, jnp.stack([n + 1, code, index]).astype(jnp.int32), error)
        if candidates is None:  # else a compiled step, which froze its new state itself (_guarded_step)
            stopped = error[1] != 0
            new_state = jax.tree_util.tree_map(lambda a, b: jnp.where(stopped, a, b), state, new_state)
        return _Guard(error, overlap, work), new_state

    return update


def _stops(overflow, bad_state, bond_ratio, wall_ratio, kinetic, energy0, work):
    """Whether a step's measures stop the run (the guard's codes 5, 1, 2, 3 and 4): the neighbour list overflowed, the
    state is not finite, an overlap ratio exceeds 1, or the kinetic energy exceeds KINETIC_BOUND x (the energy given
    ``energy0`` + the loads' ``work``); the compiled steps' kernels take the same decision (``_bonds.cc`` ``stops``)."""
    return (overflow | bad_state | (bond_ratio > 1.0) | (wall_ratio > 1.0)
            | (kinetic > KINETIC_BOUND * (energy0 + work)))


def _integrate(static, derivative, state: _State, k1: _State, dt) -> _State:
    """One step of classic RK4 (the seed's), or of velocity Verlet (kick-drift-kick: the start-of-step
    forces are k1, one more evaluation)."""
    if static.integrator == "rk4":
        return rk4_step(derivative, state, dt, k1=k1)[0]
    half = state.velocity + 0.5 * dt * k1.velocity
    flat_half = state.flat_velocity + 0.5 * dt * k1.flat_velocity
    drifted = _State(state.displacement + dt * half, half, state.flat_displacement + dt * flat_half, flat_half)
    end = derivative(drifted)
    return drifted._replace(velocity=half + 0.5 * dt * end.velocity,
                            flat_velocity=flat_half + 0.5 * dt * end.flat_velocity)


def _empty_history(static, dtype):
    zeros_b, zeros_w = jnp.zeros(static.n_bonds, dtype), jnp.zeros(static.n_walls, dtype)
    return (zeros_b, zeros_b, zeros_w, zeros_w)


def _updated_curves(static, params, before, after, curves):
    """The unloading curves of the history ``after``: ``curves`` (those of ``before``) unless a contact's
    history grew beyond first yield in this step; a history that grows below it keeps the Hertz curve."""
    if not static.law.has_history:
        return curves
    bond, wall, _ = params
    yielded = _grew_past_yield(after[0], before[0], bond) | _grew_past_yield(after[2], before[2], wall)
    return _unless_all(~yielded, lambda: curves, lambda: _curves(static, params, after))


def _grew_past_yield(new_max, old_max, params):
    """Whether any contact's history grew in this step to beyond first yield (its curve changes)."""
    return jnp.any((new_max > old_max) & (new_max > params.delta_y))


def _kernel_history(static):
    """The compiled kernel's bond in-step peaks and history (gcjax._kernel.grown_history; its reverse pass the
    kernel's own), its reference :func:`_hermite_step_peak` and :func:`_grown_bond_history`."""
    law = static.law
    dissipation = static.observe.energy

    def reference(now, last, started, dt, bond, delta_max, force_max, curve, dissipated):
        peak = _hermite_step_peak(*last, *now, started, dt)[0]
        return (peak, *_grown_bond_history(static, bond, peak, delta_max, force_max, curve, dissipated, dissipation),
                tuple(now))

    return _kernel.grown_history(energy_guard=law.energy_guard, dissipation=dissipation, reference=reference,
                                 batched_reference=static.law_kernel, smoothing=law.smoothing)


def _grown_bond_history(static, bond, peak, delta_max, force_max, curve, dissipated, dissipation):
    """The bonds' history grown to ``peak``, each bond's curve (and plastic work) recomputed where its history
    grew beyond first yield, the carried ones elsewhere: the kernel's reference (equal to
    :func:`_grown_history` and :func:`_updated_curves`, which recompute every curve when any bond yields)."""
    new_max, new_force = update_history(peak, delta_max, force_max, bond, static.law)
    changed = (new_max > delta_max) & (new_max > bond.delta_y)

    def recomputed():
        fresh, work = _contact_curves(static, bond, new_max, new_force, dissipation)
        pick = lambda new, old: jnp.where(changed, new, old)  # noqa: E731
        return tuple(pick(a, b) for a, b in zip(fresh, curve)), None if work is None else pick(work, dissipated)

    # the curves' logarithms only on steps where some bond's history grew beyond first yield (the backward pass
    # re-evaluates this reference at every step)
    carried = (tuple(curve), dissipated if dissipation else None)
    return (new_max, new_force, *_unless_all(~changed, lambda: carried, recomputed))


def _kernel_grown(static, grow, params, history, curves, kin, rates, previous, n, dt, bonds_grown=None):
    """The in-step peaks, history and curves of a step from the kernel ``grow``: the bonds' (or ``bonds_grown``, what
    ``grow`` returns for them, where the step's call grew them: :func:`_table_history_step`), and the sphere-flat
    contacts' where :func:`_wall_law_in_kernel` (else from the JAX path, their curves recomputed when one yields):
    (peaks, previous, history, curves)."""
    bond, wall, _ = params
    works = curves[2] if curves[2] is not None else (None, None)
    started = (n > 0).astype(jnp.int32)
    dissipation = curves[2] is not None
    if _wall_law_in_kernel(static):
        now = _step_samples(kin, rates)
        wall_peak, wall_max, wall_force, wall_curve, wall_work, wall_now = grow(
            now[2:], previous[2:], started, dt, wall, history[2], history[3], curves[1], works[1])
        peaks, now = (None, None, wall_peak, None), (*now[:2], *wall_now)
    else:
        peaks, now = _step_peaks(kin, rates, previous, n, dt, kinds=(2,))
        wall_max, wall_force = update_history(peaks[2], history[2], history[3], wall, static.law)
        wall_curve, wall_work = _unless_all(~_grew_past_yield(wall_max, history[2], wall),
                                            lambda: (curves[1], works[1]),
                                            lambda: _contact_curves(static, wall, wall_max, wall_force, dissipation))
    if bonds_grown is None:
        bonds_grown = grow(now[:2], previous[:2], started, dt, bond, history[0], history[1], curves[0], works[0])
    bond_peak, delta_max, force_max, bond_curve, bond_work, bond_now = bonds_grown
    return ((bond_peak, None, *peaks[2:]), (*bond_now, *now[2:]), (delta_max, force_max, wall_max, wall_force),
            (bond_curve, wall_curve, (bond_work, wall_work) if dissipation else None))


def _wall_law_in_kernel(static) -> bool:
    """Whether the sphere-flat contacts' plastic law and history run on the kernel's law and history passes (in pair
    units, W elements; their overlaps and force sums stay in JAX): the exact or smoothed law on the bond table's
    kernel path, the smoothed law's reverse pass on the structured paths (:func:`_kernel_law`). On the JAX path the
    smoothed law's reverse derivative is ~225 separate passes a step however few the contacts (2026-12-18, a
    240-sphere crystal on a base; 215 for a chain's base contact, 2026-12-22) and its history ~50 more; a drop
    tower's 1315 contacts cost the exact law a ``lax.cond`` and a dozen (W,) passes a stage."""
    return bool(static.n_walls and static.law.has_history and (static.kernel or (static.law_kernel
                                                                                  and static.law.smoothing)))


def _contact_history(static, arrays, params, state, history, curves, previous, n, grow=None, measure=None):
    """Kinematics at t_n, the in-step peaks of the step just taken, the history grown to them and its
    unloading curves (``curves``: those of ``history``): (kin, peaks, history, previous, curves). ``grow``
    and ``measure``: the compiled kernel's bond history (:func:`_kernel_history`) and bond kinematics
    (:func:`gcjax._kernel.bond_kinematics`; no normals in ``kin`` then), or None."""
    if measure is None:
        kin = _kinematics(static, arrays, state)
        rates = (kin[2], kin[4]) if static.rate_dependent else None
    else:
        delta, bond_rate = measure(state.displacement, state.velocity)
        kin = (delta, None, None, _wall_overlaps(static, arrays, state), None)
        rates = (bond_rate, _wall_rates(static, arrays, state))
    if grow is not None:  # the bonds' peaks and history in the kernel
        rates = _overlap_rates(static, arrays, state, kin[1]) if rates is None else rates
        peaks, previous, history, curves = _kernel_grown(static, grow, params, history, curves, kin, rates,
                                                         previous, n, arrays["dt"])
        return kin, peaks, history, previous, curves
    peaks = None
    if previous is not None:  # in-step peaks are tracked (history or peak-force observer)
        rates = _overlap_rates(static, arrays, state, kin[1]) if rates is None else rates
        peaks, previous = _step_peaks(kin, rates, previous, n, arrays["dt"])
    if static.law.has_history:
        peak_rates = (peaks[1], peaks[3]) if static.rate_dependent else (None, None)
        grown = _grown_history(static, params, history, (peaks[0], peaks[2]), peak_rates)
        history, curves = grown, _updated_curves(static, params, history, grown, curves)
    return kin, peaks, history, previous, curves


def _with_contacts(arrays, params, contacts):
    """The bond arrays and parameters of a step: the scene's static bonds, or the neighbour list's contacts."""
    if contacts is None:
        return arrays, params
    here = dict(arrays, bond_i=contacts.bond_i, bond_j=contacts.bond_j, d0=contacts.d0, d0_norm=contacts.d0_norm,
                gap0=contacts.gap0, table=contacts.table, signs=contacts.signs)
    return here, (contacts.params, *params[1:])


def _refresh_contacts(static, arrays, params, mat, state, contacts, history, curves, previous):
    """The neighbour list rebuilt where a particle moved (or may move within this step) more than half the
    skin since the last build (a ``lax.cond``: the other steps pay two reductions), each contact's history,
    in-step peak record and friction slip moved to its pair's new slot; a new pair starts with no history and
    its current overlap as the record."""
    search = static.neighbours

    def rebuild():
        fresh, slots = search.rebuilt(contacts, state.displacement, mat)
        here, fresh_params = _with_contacts(arrays, params, fresh)
        grown = (carried(history[0], slots, 0.0), carried(history[1], slots, 0.0), *history[2:])
        moved = state if state.bond_slip is None else state._replace(bond_slip=carried(state.bond_slip, slots, 0.0))
        record = previous
        if previous is not None:
            kin = _kinematics(static, here, state)
            rate = kin[2] if static.rate_dependent else _overlap_rates(static, here, state, kin[1])[0]
            record = (carried(previous[0], slots, kin[0]), carried(previous[1], slots, rate), *previous[2:])
        return (moved, fresh, grown, _curves(static, fresh_params, grown) if static.law.has_history else curves,
                record)

    return jax.lax.cond(search.moved(contacts, state.displacement, state.velocity, arrays["dt"]), rebuild,
                        lambda: (state, contacts, history, curves, previous))


def _kernel_forces(static, arrays):
    """The compiled kernel's bond forces, their sums and the overlaps ``f(u, bond, delta_max, curve)``
    (gcjax._kernel): the exact law and Hertz in C++, the smoothed law in JAX between the kinematics and push
    passes; differentiated by the kernel's reverse pass and :func:`gcjax._contact.contact_force` elementwise."""
    law = static.law

    def contact_law(delta, bond, delta_max, curve):
        return contact_force(delta, delta_max, None, bond, law, curve=curve)

    return _kernel.bond_forces("smoothed" if law.smoothing else law.kind, arrays, contact_law, smoothing=law.smoothing)


@functools.cache
def _kernel_law(law: ContactLaw, *, structured: bool):
    """The compiled kernel's plastic law ``f(delta, bond, delta_max, curve)``, one function per law and path,
    shared by every force evaluation of the step: the exact law (gcjax._kernel.plastic_law, differentiated through
    :func:`gcjax._contact.contact_force`; the structured paths' bonds, the bond table's sphere-flat contacts), or the
    smoothed law (gcjax._kernel.smoothed_law), on the bond table's sphere-flat contacts in C++ with its reverse pass,
    on the structured paths (bonds and sphere-flat contacts) :func:`gcjax._contact.contact_force` with the reverse
    pass in C++: XLA ran the reverse derivative as ~430 passes a step on a 100-bead chain on a base (501 fusions
    in the backward loop body; 245 now). Measured on the gradient bench's chain (under a load, 5000 steps,
    ``"step"``, 2026-12-22, README "Gradients"): 100 beads 132-136 -> 98-103 us a step (the pure-JAX slices
    against this in one process), 1000 beads 533 -> 404-406; the compile 14-16 -> 12-14 s; the forward unchanged.
    On the bond table's crystal (240 spheres) the JAX forward for the sphere-flat contacts measured the same as the
    C++ one, so the bond table keeps its C++ law there (and its results bit for bit)."""
    def reference(delta, bond, delta_max, curve):
        return contact_force(delta, delta_max, None, bond, law, curve=curve)

    if law.smoothing:
        return _kernel.smoothed_law(law.smoothing, reference if structured else None)
    return _kernel.plastic_law(reference)


def _kernel_choice(scene, static, kernel):
    """(bond kernel, law kernel): whether the step takes its bond forces and bond history from the compiled
    kernel. On the bond table the kernel runs the whole bond pass; on the structured (slice) paths, whose slices
    stay in JAX, it runs the exact plastic law and the bond history (no whole-array ``lax.cond``: the logarithm
    only for the bonds loading beyond first yield), or the smoothed law's reverse pass (:func:`_kernel_law`) and
    its bond history. (A collinear chain without flats or friction runs its whole step in the kernel instead:
    :func:`_fused_chain`, decided in :func:`make_rollout`.) ``kernel`` None (where it applies and builds), True
    (required: a ValueError gives the reasons it does not apply) or False."""
    law = scene.law
    structured = static.topology != "table" or bool(static.axial)
    reasons = [why for bad, why in (
        (static.neighbours is not None, "contacts come from a neighbour list"),
        (static.friction is not None, "the scene has friction"),
        (static.small_strain and not structured, "small-strain kinematics"),
        (law.rate_dependent, "the rate-dependent law"),
        (static.integrator != "rk4" and not structured, "the velocity-Verlet integrator"),
        (structured and law.kind == "hertz", "the Hertz law on the structured (slice) path, which JAX fuses (the "
         "kernel runs only a collinear chain's whole step, without flats or friction)"),
        (not static.n_bonds, "no bonds")) if bad]
    if kernel is False:
        return False, False
    if not reasons and not _kernel.available():
        reasons = [f"the kernel is not available: {_kernel.status()}"]
    if kernel and reasons:
        raise ValueError(f"kernel: True, but the compiled bond kernel does not apply: {'; '.join(reasons)}; "
                         "use kernel=None (where it applies) or False")
    return not reasons and not structured, not reasons and structured


def _path_name(static: _Static) -> str:
    """How the step reaches the bonds (``run.path``): "compiled bond kernel", "axial slices" (a chain along z,
    one component a particle), "shifted slices" (a chain topology in 3D) or "bond table" (gathers); the
    slices with ", compiled plastic law" where the kernel evaluates the exact law and the history, ", compiled law
    reverse pass" where it differentiates the smoothed law, ", compiled step" where it runs the whole RK4 step."""
    if static.kernel:
        return "compiled bond kernel" + (", compiled step" if static.step_kernel else "")
    if not static.axial and static.topology != "chain":
        return "bond table"
    law = ", compiled step" if static.step_kernel else "" if not static.law_kernel else \
        ", compiled law reverse pass" if static.law.smoothing else ", compiled plastic law"
    return ("axial slices" if static.axial else "shifted slices") + law


def _resolved_checkpoint(checkpoint: str, static: _Static) -> str:
    """``"auto"``: ``"none"`` where the compiled kernel runs the bond passes with the law in C++ (its calls keep
    only their arguments for the backward pass), else ``"step"`` (the JAX path, and the kernel with the smoothed
    law in JAX, whose intermediates "none" would keep). Gradient / forward of a 240-sphere 3D plastic crystal
    on a base, 1000 steps, medians of three in one process (2026-12-18, the kernel's own reverse passes):
    exact law 7.1x with "none" (192 MiB of temporaries), 8.2x with "step" (76 MiB), 7.2x with "sqrt";
    smoothed law 8.2x with "none" (1.27 GB), 6.8x with "step" (77 MiB), 9.0x with "sqrt". (The JAX path,
    2026-12-17: smoothed 6.7x with "none", 3.4 GB, 4.1x with "step".)"""
    if checkpoint != "auto":
        return checkpoint
    return "none" if _law_in_kernel(static) else "step"


def _law_in_kernel(static: _Static) -> bool:
    """Whether the compiled kernel evaluates the bond law in C++ (the bond table's exact law or Hertz)."""
    return static.kernel and not static.law.smoothing


def _checkpoints_each_step(static: _Static) -> bool:
    """Whether reverse mode recomputes each step from its state: ``"step"``, and ``"sqrt"`` unless the kernel
    evaluates the law (inside each recomputed block; a block's backward then stores states, not every
    intermediate: 2.5 s against 3.0 s and 9 MiB against 115 MiB for the 1000-step crystal above on the JAX
    path; on the kernel, whose calls already store only their arguments, 1.68 s against 1.53 s, so not there)."""
    return static.checkpoint == "step" or (static.checkpoint == "sqrt" and not _law_in_kernel(static))


KERNEL_FORCES = "gcjax_kernel_forces"  # what a step recomputed in reverse mode keeps: the kernel's force passes


def _kept_in_reverse(values) -> list:
    """The compiled kernel's bond forces, per-particle sums (and overlaps, the guard's overlap ratio), named
    :data:`KERNEL_FORCES` so that a step checkpointed with ``"step"`` keeps them: its recomputation in the backward pass
    then runs no force pass (their reverse pass needs only their arguments, the step's state). Measured (240-sphere 3D
    crystal, smoothed law, base, T = 500, five alternating processes, session 23): the gradient 0.216-0.223 s against
    0.238-0.268 s recomputing them (gradient / forward ~3.7 against ~4.2; with two host devices, three alternations,
    0.232-0.271 against 0.263-0.279 s), bit-identical, 50.6 against 39.6 MiB of temporaries. With ``"sqrt"`` (each step
    recomputed inside its blocks) the same to round-off: 9.4e-17 relative on the design tests' smoothed problem."""
    return [checkpoint_name(x, KERNEL_FORCES) for x in values]


def _fused_chain(static: _Static) -> bool:
    """Whether the step's RK4 runs as one kernel call (:func:`gcjax._kernel.chain_rk4_step`): a collinear chain
    on the axial path with bonds and loads alone (no flats, no friction), Hertz or the exact plastic law, RK4.
    Measured (2026-12-22, one process, alternating, medians of seven): Hertz 1000 beads 19.8 -> 15.0 us a step
    (observers off), 29.2 -> 24.3 (default observers), 100 beads 4.0 -> 3.4 and 4.5 -> 4.1; the exact law against
    the slices with its compiled law 28.4 -> 28.4 (1000 beads, default observers), 7.6 -> 6.3 (100 beads). The
    guard's two measures in the call (2026-12-24, three pairs of processes, old and new code alternating, each
    against the bare stencil in its process): 1000 beads, Hertz, observers off 0.88-0.90 -> 0.77-0.80 of the
    stencil (15 -> 8 fusions a step), the plastic law with default observers 1.66-1.69 -> 1.60-1.62 (20 -> 14).
    The exact law's step grows the history in its call (:func:`_chain_history_step`, 2026-12-25, one process, nine
    rounds, default observers): 1000 beads 15.63 -> 11.85 us, 100 beads 4.28 -> 3.29 (14 -> 11 thunks a step)."""
    return (static.axial == "collinear" and not static.law.smoothing and static.integrator == "rk4"
            and not static.n_flats and static.friction is None and static.neighbours is None
            and not static.rate_dependent and static.n_bonds > 0)


def _fused_step(static: _Static, arrays):
    """The step's RK4 as one kernel call, ``f(u, v, bond, delta_max, curve, load, mass, dt, limit) -> ((bond forces,
    force sums) at the step's start, (u, v) after it, the guard's measures)``; its reference (and derivatives) what
    the step runs without it: :func:`_bond_kinematics` and :func:`_bond_forces` on the shifted slices (the history
    fixed over the step), :func:`_forces`'s a = (F + load) / m and :func:`gcjax._integrate.rk4_step`, and the
    measures of :func:`_guard_update`: the largest bond overlap ratio at the step's start (bonds' ``limit``), the
    new state's kinetic energy (made non-finite where any displacement is)."""
    def reference(u, v, bond, delta_max, curve, load, mass, dt, limit, energy0, work, error):
        def forces(kinematics):
            return _bond_forces(static, arrays, bond, (delta_max, None), (*kinematics, None), (curve,))

        def acceleration(force):
            return (force if load is None else force + load) / mass[:, None]

        start = _bond_kinematics(static, arrays, u)  # the first stage's overlaps, and the guard's
        first = forces(start)
        new = rk4_step(lambda s: (s[1], acceleration(forces(_bond_kinematics(static, arrays, s[0]))[1])), (u, v), dt,
                       k1=(v, acceleration(first[1])))[0]
        return first, *_guarded_step(arrays, mass, start[0], limit, (u, v), new, load, energy0, work, error)

    return _kernel.chain_rk4_step(static.law.kind, arrays["gap0"], static.axial_sign, reference,
                                  kinetic_bound=KINETIC_BOUND)


def _guarded_step(arrays, mass, delta, limit, state, new, load, energy0, work, error, *, ratio=None):
    """The new (u, v) and the guard's measures of a step run in one kernel call, as its reference computes them, from
    the overlaps ``delta`` at the step's start (``state``: its (u, v)) and the new (u, v) ``new``: the largest overlap
    ratio (``ratio``, where given), the kinetic energy of ``new`` (non-finite where any displacement is), the
    offender's candidates (:func:`_offender_candidates`) and the loads' work after it (``work`` without ``load``);
    the new state frozen (``state``) where the guard (:func:`_stops`, from ``energy0``, the loads' ``work`` so far
    and its ``error``) stops the run here or had stopped it."""
    no_flats = jnp.zeros(0, new[0].dtype)
    moved = _State(*new, no_flats, no_flats)
    ratio = _kernel.overlap_ratio(delta, limit) if ratio is None else ratio
    kinetic = _kinetic_energy(arrays, mass, moved, poisoned=True)[1]
    work = work if load is None else work + jnp.sum(load * (new[0] - state[0]))
    stopped = (error[1] != 0) | _stops(False, ~jnp.isfinite(kinetic), ratio, 0.0, kinetic, energy0, work)
    frozen = tuple(jnp.where(stopped, a, b) for a, b in zip(state, new))
    return frozen, (ratio, kinetic, _offender_candidates(arrays, mass, delta / limit, moved), work)


TABLE_STEP_BONDS = 2048  # the most bonds of a scene whose RK4 step the kernel runs in one call (_fused_table)
# whether the compiled steps (the bond table's and a chain's) also grow the exact plastic law's bond history
# (_table_history_step, _chain_history_step); False: the kinematics, history and step calls in turn (the reference the
# tests and the bench compare them with)
HISTORY_STEP = True


def _fused_table(static: _Static) -> bool:
    """Whether the step's RK4 runs as one kernel call on the bond table (:func:`gcjax._kernel.table_rk4_step`): the
    compiled bond kernel's scenes without flats, friction or a neighbour list, Hertz or the exact plastic law, RK4,
    with at most :data:`TABLE_STEP_BONDS` bonds (the kernel's bond pass on one thread). Measured (2026-12-24, one
    process, the call and the bond pass a stage alternating, each its least of nine rounds; `gcjax bench`'s
    step-cost section times both): 100-sphere crystals, 22 -> 12 passes a step with observers off, 27 -> 17 with the
    default ones: hexagonal Hertz 9.57 -> 8.26 us, plastic 15.64 -> 14.20, HCP Hertz 14.41 -> 13.61, plastic
    23.35 -> 21.70; 288 spheres (1728 bonds) 0.99x, 384 (2304) 1.01x; 960 spheres (5760 bonds, the pass on two
    threads) 1.02-1.13x slower, as session 28 found it: so not there."""
    return (static.kernel and not static.law.smoothing and static.integrator == "rk4" and not static.n_flats
            and static.friction is None and static.neighbours is None and not static.rate_dependent
            and static.n_bonds <= TABLE_STEP_BONDS)


def _table_step(static: _Static, arrays, kernel_forces):
    """The bond table's RK4 step as one kernel call, ``f(u, v, bond, delta_max, curve, load, mass, dt, limit) ->
    ((bond forces, force sums, overlaps) at the step's start, (u, v) after it, the guard's measures)``; its reference
    (and derivatives) what the step runs without it: the bond pass ``kernel_forces`` (:func:`_kernel_forces`) at
    each stage, :func:`_forces`'s a = (F + load) / m, :func:`gcjax._integrate.rk4_step` and the measures of
    :func:`_guard_update`, as :func:`_fused_step`'s."""
    def reference(u, v, bond, delta_max, curve, load, mass, dt, limit, energy0, work, error):
        def acceleration(force):
            return (force if load is None else force + load) / mass[:, None]

        bond_force, force, delta, ratio = _kept_in_reverse(kernel_forces(u, bond, delta_max, curve, limit))
        new = rk4_step(lambda s: (s[1], acceleration(_kept_in_reverse(kernel_forces(s[0], bond, delta_max, curve,
                                                                                    None)[:2])[1])),
                       (u, v), dt, k1=(v, acceleration(force)))[0]
        return (bond_force, force, delta), *_guarded_step(arrays, mass, delta, limit, (u, v), new, load, energy0, work,
                                                          error, ratio=ratio)

    return _kernel.table_rk4_step(static.law.kind, arrays, reference, kinetic_bound=KINETIC_BOUND)


def _table_history_step(static: _Static, table_step, measure, grow, arrays):
    """The bond table's plastic RK4 step that grows the bonds' history in its first stage, one kernel call
    (:func:`gcjax._kernel.table_history_rk4_step`), ``f(u, v, bond, last, started, delta_max, force_max, curve,
    dissipated, load, mass, dt, limit, energy0, work, error) -> (table_step's results, grow's)``; its reference (and
    derivatives) the three calls it replaces: the kinematics ``measure``, the history ``grow``
    (:func:`_kernel_history`) and the table step ``table_step`` (:func:`_table_step`) on the grown history, whose
    records and gradients it gives bit for bit (tests/test_kernel.py). Measured against them (2026-12-25, one process,
    each its least of nine rounds, default observers): hexagonal 10 x 10 13.19 -> 11.29 us a step, HCP 5 x 5 x 4
    20.96 -> 18.01, HCP 12 x 6 x 4 58.1 -> 50.1; 14 -> 12 thunks a step."""
    def reference(u, v, bond, last, started, delta_max, force_max, curve, dissipated, load, mass, dt, limit, energy0,
                  work, error):
        grown = grow(measure(u, v), last, started, dt, bond, delta_max, force_max, curve, dissipated)
        return (*table_step(u, v, bond, grown[1], grown[3], load, mass, dt, limit, energy0, work, error), grown)

    return _kernel.table_history_rk4_step(arrays, reference, kinetic_bound=KINETIC_BOUND,
                                          energy_guard=static.law.energy_guard, dissipation=static.observe.energy)


def _chain_history_step(static: _Static, chain_step, grow, arrays):
    """A collinear chain's plastic RK4 step that grows the bonds' history in its first stage, one kernel call
    (:func:`gcjax._kernel.chain_history_rk4_step`), ``f(u, v, bond, last, started, delta_max, force_max, curve,
    dissipated, load, mass, dt, limit, energy0, work, error) -> ((chain_step's first-stage forces, the overlaps),
    chain_step's other results, grow's)``, as :func:`_table_history_step`; its reference (and derivatives) what it
    replaces: the axial path's kinematics (:func:`_bond_kinematics`, :func:`_bond_rates`), the history ``grow``
    (:func:`_kernel_history`) and the chain step ``chain_step`` (:func:`_fused_step`) on the grown history."""
    def reference(u, v, bond, last, started, delta_max, force_max, curve, dissipated, load, mass, dt, limit, energy0,
                  work, error):
        delta, normal = _bond_kinematics(static, arrays, u)
        grown = grow((delta, _bond_rates(static, arrays, v, normal)), last, started, dt, bond, delta_max, force_max,
                     curve, dissipated)
        first, moved, measured = chain_step(u, v, bond, grown[1], grown[3], load, mass, dt, limit, energy0, work,
                                            error)
        return (*first, delta), moved, measured, grown

    return _kernel.chain_history_rk4_step(arrays["gap0"], static.axial_sign, reference, kinetic_bound=KINETIC_BOUND,
                                          energy_guard=static.law.energy_guard, dissipation=static.observe.energy)


def _tracks_peaks(static: _Static) -> bool:
    """Whether the step tracks the in-step peaks (their (overlap, rate) samples carried from step to step): for the
    plastic history, the peak-force observer or the sphere-flat contacts' records."""
    return static.law.has_history or static.observe.peak_force or static.observe.flat_contacts


class _StepStart(NamedTuple):
    """A step's contacts at its start and what a kernel computed of its first stage (None where it did not)."""

    kin: tuple  # _kinematics (or the kernel's overlaps: the rest None)
    peaks: tuple | None  # the in-step peaks of the step just taken (_step_peaks), where tracked
    history: tuple  # the plastic history grown to them
    previous: tuple | None  # the in-step peaks' record (the step's start samples)
    curves: tuple  # the unloading curves of ``history``
    bonds: tuple | None  # the first stage's bond forces and per-particle sums, from a kernel
    measured: tuple | None  # the guard's measures, from a kernel (ratio; kinetic energy, candidates, work or None)
    moved: tuple | None  # the step's new (u, v), where one kernel call ran the whole step


class _Contacts(NamedTuple):
    """The bond forces of a step, one of four ways (:func:`_contacts`): ``start(state, history, curves, previous, n,
    arrays, params, external, checks) -> _StepStart``; ``derivative(arrays, params, history, curves, external)`` the
    RK4 stages' state derivative ``s -> ds/dt`` with the history fixed over the step."""

    start: object
    derivative: object


def _contacts(static: _Static, arrays, energy0) -> _Contacts:
    """How the step reaches its bonds, chosen once: (1) the exact plastic law's table or chain step, kinematics,
    history and RK4 in one kernel call (:func:`_table_history_step`, :func:`_chain_history_step`); (2) with no
    history or in-step peaks, the kernel's first bond pass (or table step), whose overlaps are the step's; (3) the
    kinematics, peaks and history (:func:`_contact_history`, in JAX or the kernel's passes), then the first stage's
    forces from the kernel's bond pass or table step, or the chain's one-call step (:func:`_fused_step`), or (4)
    nothing more: :func:`_forces` computes them (the JAX path)."""
    dt = arrays["dt"]
    tracked = _tracks_peaks(static)
    kernel_forces = _kernel_forces(static, arrays) if static.kernel else None
    # the history kernel grows the history of either plastic law, with a reverse pass of its own
    grow = _kernel_history(static) if ((static.kernel or static.law_kernel) and static.law.has_history) else None
    # the kernel's kinematics pass (the arithmetic of _bond_kinematics and _bond_rates); without a history or
    # in-step peaks (Hertz, lean observers) the first stage's bond pass gives the step's overlaps: no such pass
    measure = _kernel.bond_kinematics(arrays, with_rate=tracked) if static.kernel and tracked else None
    fused = _fused_step(static, arrays) if static.step_kernel and not static.kernel else None
    table_step = _table_step(static, arrays, kernel_forces) if static.step_kernel and static.kernel else None
    # the exact plastic law's table and chain steps grow the bonds' history in their first stage (no walls: they
    # have no flats)
    history_step = None
    if HISTORY_STEP and grow is not None:
        if table_step is not None and measure is not None:
            history_step = _table_history_step(static, table_step, measure, grow, arrays)
        elif fused is not None:
            history_step = _chain_history_step(static, fused, grow, arrays)

    def bond_law(history, curves):
        return (history[0], curves[0]) if static.law.has_history else (None, None)

    def first_stage(state, params, law, external, checks):
        """The kernel's first bond pass: the bond forces and sums and the overlaps at the step's start, the guard's
        measures and, where one call runs the whole step (:func:`_fused_table`), the new (u, v), else None."""
        bond, limit = params[0], _overlap_limits(params)[0]
        if table_step is not None:
            first, moved, measured = table_step(state.displacement, state.velocity, bond, *law, external, params[2],
                                                dt, limit, energy0, checks.work, checks.error)
            *bonds, delta = _kept_in_reverse(first)
            return bonds, delta, measured, moved
        *bonds, delta, ratio = _kept_in_reverse(kernel_forces(state.displacement, bond, *law, limit))
        return bonds, delta, (ratio, None, None, None), None

    def grown_in_the_step(state, history, curves, previous, n, here, params, external, checks):  # (1)
        works = curves[2] if curves[2] is not None else (None, None)
        first, moved, measured, grown = history_step(
            state.displacement, state.velocity, params[0], previous[:2], (n > 0).astype(jnp.int32), history[0],
            history[1], curves[0], works[0], external, params[2], dt, _overlap_limits(params)[0], energy0,
            checks.work, checks.error)
        *bonds, delta = _kept_in_reverse(first)
        kin = (delta, None, None, _wall_overlaps(static, here, state), None)
        peaks, previous, history, curves = _kernel_grown(static, grow, params, history, curves, kin,
                                                         (None, _wall_rates(static, here, state)), previous, n, dt,
                                                         bonds_grown=grown)
        return _StepStart(kin, peaks, history, previous, curves, bonds, measured, moved)

    def overlaps_of_the_first_stage(state, history, curves, previous, n, here, params, external, checks):  # (2)
        bonds, delta, measured, moved = first_stage(state, params, (None, None), external, checks)
        kin = (delta, None, None, _wall_overlaps(static, here, state), None)
        return _StepStart(kin, None, history, previous, curves, bonds, measured, moved)

    def history_then_forces(state, history, curves, previous, n, here, params, external, checks):  # (3), (4)
        kin, peaks, history, previous, curves = _contact_history(static, here, params, state, history, curves,
                                                                 previous, n, grow, measure)
        law, bonds, measured, moved = bond_law(history, curves), None, None, None
        if kernel_forces is not None:
            bonds, _, measured, moved = first_stage(state, params, law, external, checks)
        elif fused is not None:  # the whole step in one kernel call: its first stage's forces feed the observers
            bonds, moved, measured = fused(state.displacement, state.velocity, params[0], *law, external, params[2],
                                           dt, _overlap_limits(params)[0], energy0, checks.work, checks.error)
        return _StepStart(kin, peaks, history, previous, curves, bonds, measured, moved)

    def derivative(here, params, history, curves, external):
        def of(s):
            if kernel_forces is None:
                return _forces(static, here, params, s, history, external, _kinematics(static, here, s), curves)[0]
            kin = (None, None, None, _wall_overlaps(static, here, s), None)
            bonds = _kept_in_reverse(kernel_forces(s.displacement, params[0], *bond_law(history, curves), None)[:2])
            return _forces(static, here, params, s, history, external, kin, curves, bonds=bonds)[0]
        return of

    start = grown_in_the_step if history_step is not None else \
        overlaps_of_the_first_stage if kernel_forces is not None and measure is None else history_then_forces
    return _Contacts(start, derivative)


def _pass(static: _Static, arrays, mat: Material, thresholds, end=None):
    """One rollout over ``static.steps`` steps of ``arrays["dt"]`` (``end``, traced: the blocks from step ``end``
    on skipped, their outputs 0); ``thresholds`` (N,) for arrival crossings or None. Each step reads as:
    the neighbour list, the contacts and first-stage forces (:func:`_contacts`), the forces, observers, integrator
    and guard."""
    base_params = _parameters(static, arrays, mat)
    obs = static.observe
    dtype = arrays["d0"].dtype
    dt = arrays["dt"]
    history0 = _empty_history(static, dtype)
    state0 = _State(arrays["displacement"], arrays["velocity"], jnp.zeros(static.n_flats, dtype),
                    arrays["flat_velocity"])
    if static.friction is not None:
        state0 = state0._replace(spin=jnp.zeros_like(state0.velocity), bond_slip=jnp.zeros((static.n_bonds, 3), dtype),
                                 wall_slip=jnp.zeros((static.n_walls, 3), dtype), friction_work=jnp.zeros((), dtype),
                                 flat_lateral_velocity=arrays["flat_lateral_velocity"])
    contacts0 = None if static.neighbours is None else static.neighbours.initial(state0.displacement, mat, dtype)
    arrays0, params0 = _with_contacts(arrays, base_params, contacts0)
    observers = _observers(static, arrays, thresholds)
    records0 = {name: o.init(static.n_particles, dtype) for name, o in observers.items()}
    energy0 = _energy_given(static, arrays0, params0, state0)
    guard = _guard_update(static, energy0)
    guard0 = _Guard(jnp.array([-1, 0, -1], dtype=jnp.int32), jnp.zeros((), dtype), jnp.zeros((), dtype))
    previous0 = history0 if _tracks_peaks(static) else None
    bond_contacts = _contacts(static, arrays, energy0)

    def step(carry, n):
        state, contacts, history, curves, previous, records, checks = carry
        if contacts is not None:
            state, contacts, history, curves, previous = _refresh_contacts(static, arrays, base_params, mat, state,
                                                                           contacts, history, curves, previous)
        here, params = _with_contacts(arrays, base_params, contacts)
        external = _external_force(static, here, n, dtype)
        start = bond_contacts.start(state, history, curves, previous, n, here, params, external, checks)
        history, previous, curves = start.history, start.previous, start.curves
        k1, forces = _forces(static, here, params, state, history, external, start.kin, curves, bonds=start.bonds)
        if static.friction is not None:  # the slips returned to the tangent planes and Coulomb limits (k1 is theirs)
            state = state._replace(bond_slip=forces[4][0], wall_slip=forces[4][1])
        view = _StepView(n, state, history, start.kin, start.peaks, curves, forces,
                         jnp.sum(state.velocity * arrays["axis"], axis=-1), checks.work, here, params, contacts)
        updates = {name: observers[name].update(records[name], view) for name in observers}
        records = {name: carry_ for name, (carry_, _) in updates.items()}
        outputs = {name: out for name, (_, out) in updates.items() if out is not None}
        stepped = state._replace(displacement=start.moved[0], velocity=start.moved[1]) if start.moved is not None \
            else _integrate(static, bond_contacts.derivative(here, params, history, curves, external), state, k1, dt)
        checks, new_state = guard(checks, view, external, stepped, start.measured)
        return (new_state, contacts, history, curves, previous, records, checks), outputs

    def block(carry, first):
        body = jax.checkpoint(step, policy=jax.checkpoint_policies.save_only_these_names(KERNEL_FORCES)) \
            if _checkpoints_each_step(static) else step
        carry, outputs = _scan_steps(static, body, carry, first, static.block,
                                     stopped=lambda c: c[6].error[0] >= 0)
        frame = None
        if obs.frames_every:
            here, params = _with_contacts(arrays, base_params, carry[1])
            frame = _frame(static, here, params, carry[0], carry[2], first + static.block)
        return carry, (outputs, frame)

    if end is not None:
        block = _until(block, end)
    if static.checkpoint == "sqrt":
        block = jax.checkpoint(block)
    n_blocks = static.steps // static.block
    starts = jnp.arange(n_blocks, dtype=jnp.int32) * static.block
    carry0 = (state0, contacts0, history0, _virgin_curves(static, params0, history0), previous0, records0, guard0)
    carry, (outputs, frames) = jax.lax.scan(block, carry0, starts)
    state, contacts, history, _, _, records, checks = carry
    state, history, frames = _scene_components(static, state, history, frames)
    series = {k: v.reshape((static.steps,) + v.shape[2:]) for k, v in outputs.items()}
    final = {name: observers[name].result(records[name]) for name in observers}
    return Observables(
        peak_speed=final.get("peak_speed"), arrival_time=final.get("arrival_time"),
        peak_force=final.get("peak_force"), flat_force=series.get("flat_force"), energy=series.get("energy"),
        layer_speed=series.get("layer_speed"), frames=frames,
        flat_contact_peak_force=final["flat_contacts"][0] if "flat_contacts" in final else None,
        flat_contact_impulse=final["flat_contacts"][1] if "flat_contacts" in final else None,
        displacement=state.displacement, velocity=state.velocity,
        flat_displacement=state.flat_displacement, flat_velocity=state.flat_velocity,
        history=history, peak_overlap_ratio=checks.overlap, error=checks.error,
        contact_pairs=None if contacts is None else _listed_pairs(contacts),
        rebuilds=None if contacts is None else contacts.rebuilds, spin=state.spin,
        flat_lateral_velocity=state.flat_lateral_velocity)


def _until(block, end):
    """``block(carry, first)`` for the blocks that start before step ``end`` (traced); a later one leaves the
    carry as it is and its outputs 0 (one ``lax.cond`` a block)."""
    def skipped(carry, first):
        shapes = jax.eval_shape(block, carry, first)[1]
        return carry, jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

    return lambda carry, first: jax.lax.cond(first < end, block, skipped, carry, first)


def _listed_pairs(contacts):
    """(2, C) particle pairs of the neighbour list's slots, -1 in an empty slot."""
    n = contacts.reference.shape[0]
    empty = contacts.key >= n * n
    return jnp.where(empty, -1, jnp.stack([contacts.bond_i, contacts.bond_j]))


def _scene_components(static, state: _State, history, frames):
    """The axial path's state (N, 1), bond history (one per link) and frames back in the scene's shapes:
    (N, 3) with x = y = 0, every bond of the scene (each copy has its link's history)."""
    if not static.axial:
        return state, history, frames

    def full(x):
        return jnp.concatenate([jnp.zeros(x.shape[:-1] + (2,), x.dtype), x], axis=-1)

    state = state._replace(displacement=full(state.displacement), velocity=full(state.velocity))
    if static.bond_copies > 1:
        history = (jnp.repeat(history[0], static.bond_copies), jnp.repeat(history[1], static.bond_copies),
                   *history[2:])
    if frames is not None:
        frames = frames._replace(displacement=full(frames.displacement), velocity=full(frames.velocity))
    return state, history, frames


def _report_interval(length: int) -> tuple[int, bool]:
    """(steps between progress reports, whether they divide ``length``): the divisor of ``length`` nearest
    to 1 % of it among those giving 50-200 reports, else 1 % (then a ``lax.cond`` per step decides)."""
    target = max(1, length // REPORTS)
    divisors = [d for d in range(max(1, length // 200), max(1, length // 50) + 1) if length % d == 0]
    if divisors:
        return min(divisors, key=lambda d: abs(d - target)), True
    return target, False


def _scan_steps(static, body, carry, first, length, *, stopped):
    """``lax.scan`` of the step ``body`` over steps first ... first + length - 1, with progress on
    reporting the step reached to the open bar (gcjax._progress) about every 1 % of the run: after the
    blocks that cross a multiple of 1 % where blocks (frames) are shorter; else, where a divisor of
    ``length`` allows, as an outer scan over chunks, each followed by a ``jax.debug.callback`` (no
    per-step work: within noise of progress off, ``gcjax bench --only progress_cost``), else by a
    ``lax.cond`` in each step. The same steps in the same order on every path (bit-identical, tested),
    and one copy of the step in the program (a remainder scan would compile the step twice).

    Chunked (``static.chunked``, on with progress), a chunk or short block that starts after the run has
    ``stopped`` (an error: the state is frozen) is skipped, its per-step outputs left 0, so that a run
    that fails early returns early; :func:`simulate` holds every series at its value at the stop."""
    def steps(c, start, count, step=body):
        return jax.lax.scan(step, c, start + jnp.arange(count, dtype=jnp.int32))

    def unless_stopped(c, start, count):
        shapes = jax.eval_shape(lambda c: steps(c, start, count)[1], c)
        return jax.lax.cond(stopped(c), lambda c: (c, jax.tree_util.tree_map(
            lambda x: jnp.zeros(x.shape, x.dtype), shapes)), lambda c: steps(c, start, count), c)

    if not (static.progress or static.chunked):
        return steps(carry, first, length)
    percent = max(1, static.steps // REPORTS)
    if length <= percent:  # short blocks (frames)
        carry, outputs = unless_stopped(carry, first, length)
        end = first + length
        if static.progress:
            jax.lax.cond(end // percent > first // percent, lambda: jax.debug.callback(report_step, end),
                         lambda: None)
        return carry, outputs
    every, divides = _report_interval(length)
    if not divides:
        if not static.progress:
            return steps(carry, first, length)  # no chunks fit: nothing is skipped

        def reporting(c, n):
            c, out = body(c, n)
            jax.lax.cond((n + 1) % every == 0, lambda: jax.debug.callback(report_step, n + 1), lambda: None)
            return c, out

        return steps(carry, first, length, reporting)

    def chunk(c, start):
        c, out = unless_stopped(c, start, every)
        if static.progress:
            jax.debug.callback(report_step, start + every)
        return c, out

    carry, outputs = jax.lax.scan(chunk, carry, first + every * jnp.arange(length // every, dtype=jnp.int32))
    return carry, jax.tree_util.tree_map(lambda x: x.reshape((length,) + x.shape[2:]), outputs)


def _frame(static, arrays, params, state, history, n) -> Frames:
    """A stored frame at step n: displacement, velocity and the summed contact-force magnitude per particle."""
    kin = _kinematics(static, arrays, state)
    external = _external_force(static, arrays, n, state.displacement.dtype)
    _, (bond_force, *_rest) = _forces(static, arrays, params, state, history, external, kin,
                                      _curves(static, params, history))
    return Frames(n, state.displacement, state.velocity, _bond_sum(static, arrays, bond_force, signed=False))


def make_rollout(scene: Scene, *, steps: int, dt: float, observe: Observe = Observe(), dtype=jnp.float64,
                 checkpoint: str = "auto", integrator: str = "rk4", structured: bool = True,
                 progress: bool = False, chunked: bool | None = None, kernel: bool | None = None):
    """A pure function ``run(particle_material, dt=None, load_scale=None, speed_scale=None, steps=None) ->
    Observables`` of the per-particle materials (a :class:`Material` with (N,) fields) and optionally the time
    step, a factor on every load, a factor on every initial velocity, of particles and moving flats, and the
    number of steps to run (traced scalars, so each member of a sweep can have its own dt, drive and impact
    speed, and runs of one structure share a program: :func:`simulate_many`), for ``jax.jit``, ``jax.vmap``
    (sweeps of the same structure compile once) and ``jax.grad``. ``steps`` is rounded up to a multiple of the
    block (``observe.frames_every``, or ceil(sqrt(steps)) with ``checkpoint="sqrt"``); the run's own ``steps``,
    a multiple of ``observe.frames_every`` (> 0) and at most ``run.steps``, skips the blocks from there on:
    their per-step series and frames are 0, the final state and records those at that step. ``integrator``
    is classic RK4 (default, the seed's) or velocity Verlet (2nd order, for work-precision comparisons;
    it updates velocities with the start- and end-of-step forces).

    ``checkpoint`` sets what reverse mode keeps (forward runs are unaffected): ``"none"`` every
    intermediate of every step (memory ~ T x the step's temporaries); ``"step"`` only each step's
    state (and on the compiled kernel its force passes' results, :func:`_kept_in_reverse`), the step recomputed
    in the backward pass (memory ~ T x state, faster on CPU on the JAX path: less memory traffic); ``"sqrt"``
    the state every ceil(sqrt(T)) steps, each block recomputed (memory ~ sqrt(T), for long runs); ``"auto"``
    (default) ``"none"`` where the compiled bond kernel runs the law in C++, else ``"step"``
    (:func:`_resolved_checkpoint`; ``run.checkpoint`` says which). ``gcjax bench`` measures the three.
    ``run.path`` names how the step reaches the bonds (:func:`_path_name`).

    ``structured`` lets the step use the crystal's own indexing where it applies: a 1D chain (bond b joins
    particles b and b + 1) takes its bond differences and per-particle force sums as shifted slices
    instead of gathers; where moreover nothing moves sideways (:func:`_axial_kind`: a chain driven along
    z, or the one-particle-per-layer cell of a layer-uniform crystal, whose n_c bonds per link then count
    as one) only the z component is integrated (a collinear chain's overlap is then -gap0 - sign du_z,
    no square root): 63 against 313 us per step on the bond table for a 1000-bead Hertz chain, observers
    off (``gcjax bench --only step_cost``, 2026-12-17). ``False`` forces the general bond-table path, the reference the
    fast paths are tested equal to.

    ``progress`` reports the step reached every 1 % of the steps to the bar of
    :func:`gcjax._progress.rollout_progress` (``jax.debug.callback``; forward runs only); in its chunked
    loop the chunks after a stop are skipped, their per-step series left 0 (:func:`simulate` holds them at
    the stopping step). ``chunked`` (default: as ``progress``) runs that loop without the reports.

    ``kernel``: on the bond-table path the RK4 stages take their bond forces, and each step its bond history
    (the sphere-flat contacts' plastic law and history too), from the compiled C++ kernel
    (:mod:`gcjax._kernel`: one pass over the bonds, with its own reverse pass; equal to the pure-JAX table to
    round-off, gradients too; no forward mode) where it applies — the Hertz, exact
    plastic or smoothed law (the bonds' smoothed law in JAX between the kernel's passes) without
    friction, rate dependence or a neighbour list — and builds (None, the default); True requires it, False
    keeps pure JAX.
    On the structured paths the kernel evaluates the exact plastic law and the bond history only (the slices
    stay in JAX): 29.5 against 56.4 us per step for the 1000-bead plastic chain with default observers
    (2026-12-18, medians of three in one process); under ``vmap`` there the batch runs the pure-JAX law. With the
    smoothed law it runs the law's reverse pass (its forward stays in JAX) and the history with its reverse pass,
    bonds and sphere-flat contacts: the chain gradient 0.74-0.82 of the pure-JAX one's time with the law's reverse
    pass (2026-12-22, :func:`_kernel_law`), and 0.6-0.75 of that with the history too (2026-12-23). A
    collinear chain without flats or friction (Hertz or the exact law) runs each whole RK4 step as one kernel call
    (:func:`_fused_chain`; derivatives and ``vmap`` through the slices), and so does a bond-table scene on the kernel
    without flats or friction of at most :data:`TABLE_STEP_BONDS` bonds (:func:`_fused_table`; derivatives through
    the bond pass a stage, a ``vmap`` batch once per member; ``run.path`` "compiled bond kernel, compiled step").

    A scene with a :class:`gcjax.NeighbourList` runs on the bond-table path with the list rebuilt in the loop
    (``structured`` does not apply); its Observables add ``contact_pairs`` (the final pairs of the history's
    slots) and ``rebuilds``; every checkpoint scheme differentiates through the rebuilds."""
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps: got {steps}; at least one step is needed")
    if integrator not in ("rk4", "verlet"):
        raise ValueError(f"integrator: got {integrator!r}; use 'rk4' (the seed's) or 'verlet' (velocity Verlet)")
    if integrator == "verlet" and scene.friction is not None:
        raise ValueError("integrator: 'verlet' does not integrate the friction's slips and rotations; use 'rk4' "
                         "with friction")
    static, arrays = _prepare(scene, steps, dt, observe, dtype, checkpoint, structured)
    steps = -(-steps // static.block) * static.block
    static = dataclasses.replace(static, steps=steps, integrator=integrator, progress=progress,
                                 chunked=progress if chunked is None else chunked)
    step_kernel = kernel is not False and _fused_chain(static) and _kernel.available()
    # a collinear chain whose whole step the kernel runs has the kernel it requires
    bond_kernel, law_kernel = _kernel_choice(scene, static, None if step_kernel else kernel)
    static = dataclasses.replace(static, kernel=bond_kernel, law_kernel=law_kernel, step_kernel=step_kernel)
    static = dataclasses.replace(static, step_kernel=step_kernel or _fused_table(static))
    static = dataclasses.replace(static, checkpoint=_resolved_checkpoint(checkpoint, static))
    fraction = observe.arrival_fraction

    def run(particle_material: Material, dt=None, load_scale=None, speed_scale=None, steps=None) -> Observables:
        if steps is not None and not observe.frames_every:
            raise ValueError("steps: a run's own step count skips whole blocks of frames; give "
                             "observe.frames_every > 0 (the run is one block without frames)")
        end = None if steps is None else jnp.asarray(steps, jnp.int32)
        mat = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), particle_material)
        here = arrays if dt is None else dict(arrays, dt=jnp.asarray(dt, dtype))
        if load_scale is not None:
            here = dict(here, load_force=here["load_force"] * jnp.asarray(load_scale, dtype))
        if speed_scale is not None:
            scale = jnp.asarray(speed_scale, dtype)
            here = dict(here, velocity=here["velocity"] * scale, flat_velocity=here["flat_velocity"] * scale)
            if "flat_lateral_velocity" in here:
                here["flat_lateral_velocity"] = here["flat_lateral_velocity"] * scale
        if fraction is None:
            return _pass(static, here, mat, None, end)

        def one(thresholds, _):
            result = _pass(static, here, mat, thresholds, end)
            peak = result.peak_speed
            return jnp.where(peak > 0, fraction * peak, jnp.inf), result

        inf = jnp.full(static.n_particles, jnp.inf, dtype)
        _, both = jax.lax.scan(one, inf, None, length=2)
        return jax.tree_util.tree_map(lambda x: x[1], both)

    run.steps = steps
    run.checkpoint = static.checkpoint
    run.path = _path_name(static)
    return run


def _force_scale(scene: Scene, params: ContactParameters, masses, struck) -> float:
    """A characteristic contact force (N) of the scene: loads, impactors and initial velocities. An impactor's
    mass is shared by the ``struck`` spheres that touch it at the start (per flat; at least one): n contacts in
    parallel each take the impact of m / n (the linear estimate F_1 / sqrt(n), Hertz's F_1 / n^0.6)."""
    stiffness = float(np.max(params.stiffness))
    hertz = float(np.max(params.hertz_coefficient))
    estimates = [float(np.max(params.force_p)) if scene.law.kind == "plastic" else 0.0]
    for load in scene.loads:
        estimates.append(float(np.linalg.norm(load.force)))

    def impact(mass, speed):  # linear (K) and Hertz estimates of the peak force of an impact, N
        hertz_delta = (5.0 * mass * speed ** 2 / (4.0 * hertz)) ** 0.4
        linear = speed * math.sqrt(stiffness * mass) if scene.law.kind == "plastic" else 0.0
        return max(linear, hertz * hertz_delta ** 1.5)

    for flat, n in zip(scene.flats, struck):
        if flat.moving and flat.velocity:
            estimates.append(2.0 * impact(flat.mass / max(int(n), 1), abs(flat.velocity)))
    if scene.velocity is not None and np.any(scene.velocity):
        estimates.append(impact(float(np.max(masses)), 2.0 * float(np.max(np.abs(scene.velocity)))))
    return max(max(estimates), 1e-3)


def _pair_parameters(mat: Material, owners, partners, radius, constants) -> ContactParameters:
    """Contact parameters (numpy, one entry per pair) of the pairs (owners, partners) of particles with
    per-particle properties ``mat`` and ``radius``, evaluated once per distinct pair of particle kinds
    (material and radius), the kinds and pairs padded to a power of two (at least 8): one compiled
    :func:`_kind_parameters` serves almost every scene (compiled per number of bonds, it took 2.2 of the drop
    tower's 4.1 s of planning in ``gcjax paper``; the same values, tested)."""
    fields = [np.broadcast_to(np.asarray(getattr(mat, f.name), np.float64), radius.shape)
              for f in dataclasses.fields(Material) if f.name != "name"]
    kinds, kind = np.unique(np.column_stack(fields + [radius]), axis=0, return_inverse=True)
    pairs, pair = np.unique(np.column_stack([kind.reshape(-1)[owners], kind.reshape(-1)[partners]]), axis=0,
                            return_inverse=True)
    kinds, pairs = _padded(kinds), _padded(pairs)
    properties = Material(*kinds[:, :-1].T)
    params = _kind_parameters(properties, pairs[:, 0], pairs[:, 1], kinds[:, -1], constants)
    return ContactParameters(*(np.asarray(x)[pair.reshape(-1)] for x in params))


def _padded(rows):
    """``rows`` with its first row repeated up to a power of two of at least 8 rows (a few compiled shapes)."""
    size = max(8, 1 << (len(rows) - 1).bit_length())
    return np.concatenate([rows, np.repeat(rows[:1], size - len(rows), axis=0)])


@functools.partial(jax.jit, static_argnums=4)
def _kind_parameters(mat: Material, owners, partners, radius, constants):
    """Contact parameters of the pairs (owners, partners) of particle kinds, compiled once per shape (op by
    op, the ~50 operations of :func:`contact_parameters` would each compile on first use)."""
    return contact_parameters(gather_material(mat, owners), gather_material(mat, partners), radius[owners],
                              radius[partners], constants=constants)


def stability_limit(scene: Scene, *, force_scale: float | None = None) -> float:
    """Estimated RK4 stability limit dt_max = 2 sqrt(2) / omega_max, s.

    omega_max^2 is bounded (block Gershgorin) by max_p sum_b k_b (1/m_p + 1/sqrt(m_p m_q)) with k_b the
    stiffest tangent of bond b at the scene's force scale F_c: the elastic unloading stiffness 2 E* a,
    a^2 = (2 F_c + F_y) / (2 pi 1.6 sigma_y) (plastic; at least the linear K) or the Hertz contact radius
    a = (3 F_c r* / (4 E*))^(1/3); a sphere-flat contact counts twice (F_wall(d) = F_pair(2 d)).
    F_c is the largest of F_p, the loads, and impact estimates of the flats (a moving flat's mass shared by the n
    spheres touching it at the start: each of n contacts in parallel takes the impact of m / n; until 2026-12-24
    the whole mass on one contact, a 1.56x (plastic) and 1.34x (Hertz) shorter dt for the drop tower's tip on 19
    spheres, whose reported numbers moved by at most 7e-6 relative at 4x and 8x that dt) and initial velocities.
    With friction each k_b gains the tangential stiffness 8 G* a = (4 G*/E*) 2 E* a acting on the contact
    point, whose mobility with the rotation is 1/m + R^2/I = 3.5/m: k_b (1 + 3.5 x 4 G*/E*).
    """
    lat = scene.lattice
    mat = scene.particle_material()
    i, j, _ = scene.bonds
    radius = lat.radius
    masses = np.asarray(sphere_mass(np.asarray(mat.density), radius))
    wall_particle, wall_flat, _ = flat_contacts(scene, margin=TOUCHING)  # those a neighbour list adds start apart
    owners = np.concatenate([i, wall_particle])
    partners = np.concatenate([j, wall_particle])
    if owners.size == 0:
        return math.inf  # no contact can ever act: any dt is stable
    params = _pair_parameters(mat, owners, partners, radius, scene.law.constants)
    struck = np.bincount(wall_flat, minlength=len(scene.flats))
    scale = _force_scale(scene, params, masses, struck) if force_scale is None else force_scale
    e_star, r_star = np.asarray(params.effective_modulus), np.asarray(params.effective_radius)
    if scene.law.kind == "plastic":
        p_y = 1.6 * np.asarray(params.yield_stress)
        a = np.sqrt((2.0 * scale + np.asarray(params.force_y)) / (2.0 * np.pi * p_y))
        k = np.maximum(2.0 * e_star * a, np.asarray(params.stiffness))
    else:
        k = 2.0 * e_star * (3.0 * scale * r_star / (4.0 * e_star)) ** (1.0 / 3.0)
    if scene.friction is not None:
        k = k * (1.0 + 3.5 * 4.0 * np.asarray(params.shear_modulus) / e_star)
    k = k * np.where(np.arange(len(owners)) < len(i), 1.0, 2.0)
    is_wall = np.arange(len(owners)) >= len(i)
    row = np.zeros(lat.n_particles)
    cross = k / np.sqrt(masses[owners] * masses[partners])
    np.add.at(row, owners, k / masses[owners] + np.where(is_wall, 0.0, cross))
    np.add.at(row, partners[~is_wall], k[~is_wall] / masses[partners[~is_wall]] + cross[~is_wall])
    omega = math.sqrt(max(float(row.max(initial=0.0)), 1e-300))
    return RK4_STABILITY / omega


def default_time_step(scene: Scene, *, safety: float = DEFAULT_SAFETY) -> float:
    """Default dt = :func:`stability_limit` / ``safety`` (20), s."""
    return stability_limit(scene) / safety
