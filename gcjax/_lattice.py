"""Crystal builders (1D chain, 2D hexagonal, 3D HCP) and the static contact (bond) list.

Geometry conventions (SI, metres): the drive axis is z and layers are numbered from the top
(layer 0 at z = 0, layer k at z = -k h). Close-packed rows (2D) and planes (3D) are normal to z, as
in the seed (Fig. 1c) and in the Manjunath scaling (PHYSICS.md section 4):

* chain: spacing h = 2R, one contact to the next layer at theta = 0 (n_c = 1);
* hexagonal (x-z plane): rows of ``width`` spheres, spacing 2R along x, row spacing h = sqrt(3) R,
  odd rows shifted by R; n_c = 2 contacts to the next row at theta = 30 deg;
* HCP: triangular layers in x-y (rows along x, spacing 2R, row pitch sqrt(3) R), ABAB stacking
  with B shifted by (R, R/sqrt(3)); h = 2R sqrt(2/3), n_c = 3 at cos(theta) = sqrt(2/3).
* FCC cut on other planes (the seed's section 5, "different crystal orientations"): face (111), the same
  triangular layers stacked ABCABC (each shifted by (R, R/sqrt(3)) from the one above), h and n_c as HCP's;
  face (100), square layers of side 2R stacked ABAB with B shifted by (R, R), h = sqrt(2) R, n_c = 4 at
  cos(theta) = 1/sqrt(2), 4 contacts in a layer.
* Close-packed rows normal to the face (the seed's section 5 again): the 2D hexagonal crystal turned by 90 deg
  (``hexagonal(..., rows="normal")``: columns of touching spheres along z, sqrt(3) R apart, alternate ones
  shifted by R) and HCP with its basal plane normal to the face (``hcp(..., basal="normal")``: the (11-20)
  face, basal planes normal to x with their close-packed rows along z). Both have layers h = R apart and,
  besides n_c contacts to the next layer at 60 deg (2 in 2D, 4 in HCP), one contact straight down to the
  layer after it (``Lattice.farther_contacts``), so a plane wave through them is not the 1D chain of
  PHYSICS.md section 4 (see :attr:`Lattice.geometry_factor`).

Periodic sides use jax-md ``space.periodic`` (an orthorhombic cell), and the bond list comes from a neighbour
search on the initial configuration (scipy's periodic k-d tree; the same bonds as jax-md's neighbour list). Each
bond stores its reference vector d0 from particle i to j *including the periodic image shift*, so the rollout never
wraps positions.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.util
import math
import sys
import types

import numpy as np

__all__ = ["Lattice", "chain", "hexagonal", "hcp", "fcc", "find_bonds", "FCC_FACES", "ROWS", "BASAL"]

FCC_FACES = ("111", "100")
ROWS = ("parallel", "normal")  # hexagonal: close-packed rows parallel (seed) or normal to the impacted face
BASAL = ("parallel", "normal")  # HCP: basal plane parallel (seed, (0001) face) or normal ((11-20) face)


@dataclasses.dataclass(frozen=True)
class Lattice:
    """Reference geometry of a crystal (numpy arrays, SI units)."""

    kind: str  # "chain" | "hexagonal" | "hcp" | "fcc"
    positions: np.ndarray  # (N, 3) reference centres, m
    radius: np.ndarray  # (N,) m
    layer: np.ndarray  # (N,) layer index from the top (0 = impacted layer)
    periodic: tuple[bool, bool, bool]  # periodic axes (x, y, z)
    box: np.ndarray  # (3,) periodic cell lengths, m (meaningful on periodic axes)
    layer_spacing: float  # h, m
    contacts_to_next_layer: int  # n_c
    cos_theta: float  # cos of the angle of those contacts to the drive axis
    in_layer_contacts: int  # in-layer coordination of a particle away from lateral free edges
    farther_contacts: tuple[tuple[int, int, float], ...] = ()  # (layers apart m >= 2, contacts n_m, cos theta_m)

    @property
    def n_particles(self) -> int:
        return len(self.radius)

    @property
    def dimension(self) -> int:
        """1 (chain), 2 (hexagonal, in the x-z plane) or 3."""
        return {"chain": 1, "hexagonal": 2}.get(self.kind, 3)

    @property
    def n_layers(self) -> int:
        return int(self.layer.max()) + 1

    @property
    def contact_families(self) -> tuple[tuple[int, int, float], ...]:
        """(layers apart m, contacts per particle n_m, cos theta_m) of every contact family reaching down."""
        return ((1, self.contacts_to_next_layer, self.cos_theta),) + tuple(self.farther_contacts)

    @property
    def contact_reach(self) -> int:
        """The most layers a contact spans (1 where contacts reach the next layer only)."""
        return max(m for m, _, _ in self.contact_families)

    @property
    def plane_wave_is_a_chain(self) -> bool:
        """True where every contact out of a layer reaches the next one: a plane wave then reduces exactly to a
        1D chain (PHYSICS.md section 4) and V_nD / V_1D = :attr:`geometry_factor` for any contact law."""
        return not self.farther_contacts

    @property
    def geometry_factor(self) -> float:
        """A = sqrt(n_c) cos^2(theta): V_nD / V_1D (seed Eqs. (1)-(2), PHYSICS.md section 4).

        For crystals with contacts beyond the next layer (:attr:`farther_contacts`) no reduction to a chain
        exists; A is then the linear long-wave ratio of the layered lattice, (h / 2R) sqrt(sum_m n_m m^2
        cos^2 theta_m) (a layer equation m u_k'' = K sum_m n_m cos^2 theta_m (u_{k+m} + u_{k-m} - 2 u_k)), which
        equals sqrt(n_c) cos^2(theta) when h = 2R cos(theta) and only the next layer is touched."""
        if self.plane_wave_is_a_chain:
            return math.sqrt(self.contacts_to_next_layer) * self.cos_theta ** 2
        stiffness = sum(n * m ** 2 * c ** 2 for m, n, c in self.contact_families)
        return self.layer_spacing / (2.0 * float(self.radius.max())) * math.sqrt(stiffness)

    @property
    def load_sharing(self) -> float:
        """sum_m n_m cos(theta_m): the axial force a top-layer particle passes down when each of its contacts
        to the layers below carries a unit normal force (n_c cos theta where only the next layer is touched)."""
        return sum(n * c for _, n, c in self.contact_families)

    def expected_coordination(self) -> np.ndarray:
        """Bonds per particle implied by the lattice with all lateral sides periodic."""
        z = np.full(self.n_particles, self.in_layer_contacts)
        for apart, count, _ in self.contact_families:
            z += count * ((self.layer >= apart).astype(int) + (self.layer <= self.n_layers - 1 - apart).astype(int))
        return z


def _check_count(name, value, minimum):
    if int(value) != value or value < minimum:
        raise ValueError(f"{name}: got {value!r}; it must be an integer >= {minimum}")


def _check_radius(radius):
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius: got {radius!r}; it must be a positive sphere radius in m")


def chain(layers: int, *, radius: float = 3.175e-3) -> Lattice:
    """A vertical 1D chain of ``layers`` touching spheres along z."""
    _check_count("layers", layers, 1)
    _check_radius(radius)
    z = -2.0 * radius * np.arange(layers)
    positions = np.stack([np.zeros(layers), np.zeros(layers), z], axis=1)
    return Lattice("chain", positions, np.full(layers, radius), np.arange(layers), (False, False, False),
                   np.zeros(3), 2.0 * radius, 1, 1.0, 0)


def hexagonal(layers: int, width: int, *, radius: float = 3.175e-3, periodic: bool = True,
              rows: str = "parallel") -> Lattice:
    """A 2D hexagonal crystal in the x-z plane: ``layers`` layers of ``width`` spheres, periodic along x.

    ``rows="parallel"`` (the seed's): close-packed rows along x, 2R apart, layers sqrt(3) R apart, odd ones
    shifted by R. ``rows="normal"``: close-packed columns along z, sqrt(3) R apart; layer k (z = -k R) holds
    every other column (x = sqrt(3) R (2p + k mod 2)), so each sphere touches 2 of the next layer at 60 deg
    and 1 two layers down, and none in its own layer."""
    _check_count("layers", layers, 1)
    _check_count("width", width, 3 if periodic else 1)
    _check_radius(radius)
    if rows not in ROWS:
        raise ValueError(f"rows: got {rows!r}; use 'parallel' (close-packed rows along the face, the seed's) "
                         "or 'normal' (close-packed rows along the drive)")
    if rows == "normal":
        return _hexagonal_columns(layers, width, radius, periodic)
    h = math.sqrt(3.0) * radius
    k, i = np.meshgrid(np.arange(layers), np.arange(width), indexing="ij")
    x = 2.0 * radius * i + radius * (k % 2)
    positions = np.stack([x.ravel(), np.zeros(x.size), (-h * k).ravel()], axis=1)
    box = np.array([2.0 * radius * width, 0.0, 0.0])
    return Lattice("hexagonal", positions, np.full(x.size, radius), k.ravel(), (periodic, False, False), box, h, 2,
                   math.cos(math.pi / 6), 2)


def _hexagonal_columns(layers, width, radius, periodic):
    """:func:`hexagonal` with its close-packed rows along z."""
    pitch = math.sqrt(3.0) * radius
    k, p = np.meshgrid(np.arange(layers), np.arange(width), indexing="ij")
    x = pitch * (2 * p + k % 2)
    positions = np.stack([x.ravel(), np.zeros(x.size), (-radius * k).ravel()], axis=1)
    box = np.array([2.0 * pitch * width, 0.0, 0.0])
    return Lattice("hexagonal", positions, np.full(x.size, radius), k.ravel(), (periodic, False, False), box, radius,
                   2, 0.5, 0, ((2, 1, 1.0),))


def hcp(layers: int, nx: int, ny: int, *, radius: float = 3.175e-3, periodic: bool = True,
        basal: str = "parallel") -> Lattice:
    """A 3D HCP crystal of ``layers`` layers normal to z in a periodic orthorhombic cell.

    ``basal="parallel"`` (the seed's, the (0001) face): close-packed planes of ``nx`` x ``ny`` spheres (rows
    along x, ``ny`` rows along y), cell 2R nx by sqrt(3) R ny (``ny`` even when periodic). ``basal="normal"``
    (the (11-20) face): ``nx`` basal planes normal to x, 2R sqrt(2/3) apart and stacked AB (``nx`` even when
    periodic), each with its close-packed rows along z, sqrt(3) R apart (B planes shifted by R / sqrt(3) along
    y and by R along z); layer k (z = -k R) holds every other row, ``ny`` per plane, so the cell is
    2R sqrt(2/3) nx by 2 sqrt(3) R ny. Each sphere then touches 4 of the next layer at 60 deg, 1 two layers
    down and 2 in its own layer."""
    _check_count("layers", layers, 1)
    _check_radius(radius)
    if basal not in BASAL:
        raise ValueError(f"basal: got {basal!r}; use 'parallel' (the (0001) face, the seed's) or 'normal' "
                         "(the (11-20) face)")
    if basal == "normal":
        return _hcp_basal_normal(layers, nx, ny, radius, periodic)
    _check_count("nx", nx, 3 if periodic else 1)
    _check_count("ny", ny, 4 if periodic else 1)
    if periodic and ny % 2:
        raise ValueError(f"ny: got {ny}; a periodic HCP cell needs an even number of rows")
    pitch, h = math.sqrt(3.0) * radius, 2.0 * radius * math.sqrt(2.0 / 3.0)
    k, j, i = np.meshgrid(np.arange(layers), np.arange(ny), np.arange(nx), indexing="ij")
    b = k % 2  # B layers shifted by (R, R / sqrt(3))
    x = 2.0 * radius * i + radius * (j % 2) + radius * b
    y = pitch * j + radius / math.sqrt(3.0) * b
    positions = np.stack([x.ravel(), y.ravel(), (-h * k).ravel()], axis=1)
    box = np.array([2.0 * radius * nx, pitch * ny, 0.0])
    return Lattice("hcp", positions, np.full(x.size, radius), k.ravel(), (periodic, periodic, False), box, h, 3,
                   math.sqrt(2.0 / 3.0), 6)


def _hcp_basal_normal(layers, nx, ny, radius, periodic):
    """:func:`hcp` with its basal planes normal to x."""
    _check_count("nx", nx, 4 if periodic else 1)
    _check_count("ny", ny, 2 if periodic else 1)
    if periodic and nx % 2:
        raise ValueError(f"nx: got {nx}; a periodic HCP cell with its basal plane normal to the face needs an even "
                         "number of basal planes (AB stacking)")
    pitch, spacing = math.sqrt(3.0) * radius, 2.0 * radius * math.sqrt(2.0 / 3.0)
    k, a, p = np.meshgrid(np.arange(layers), np.arange(nx), np.arange(ny), indexing="ij")
    b = a % 2  # B planes shifted by R / sqrt(3) along y and by one layer (R) along z
    row = 2 * p + (k + b) % 2
    x, y = spacing * a, pitch * row + radius / math.sqrt(3.0) * b
    positions = np.stack([x.ravel(), y.ravel(), (-radius * k).ravel()], axis=1)
    box = np.array([spacing * nx, 2.0 * pitch * ny, 0.0])
    return Lattice("hcp", positions, np.full(x.size, radius), k.ravel(), (periodic, periodic, False), box, radius,
                   4, 0.5, 2, ((2, 1, 1.0),))


def fcc(layers: int, nx: int, ny: int, *, face: str = "111", radius: float = 3.175e-3,
        periodic: bool = True) -> Lattice:
    """A 3D FCC crystal with its ``face`` ("111" or "100") normal to z: ``layers`` planes of ``nx`` x ``ny``
    spheres. (111): triangular layers as :func:`hcp`'s (``ny`` rows, even when periodic) stacked ABC; (100):
    square layers, spacing 2R along x and y, stacked AB with B shifted by (R, R). Periodic orthorhombic cell."""
    if face not in FCC_FACES:
        raise ValueError(f"face: got {face!r}; use '111' (close-packed layers, ABC) or '100' (square layers)")
    _check_count("layers", layers, 1)
    _check_count("nx", nx, 3 if periodic else 1)
    _check_count("ny", ny, (4 if face == "111" else 3) if periodic else 1)
    _check_radius(radius)
    k, j, i = np.meshgrid(np.arange(layers), np.arange(ny), np.arange(nx), indexing="ij")
    if face == "111":
        if periodic and ny % 2:
            raise ValueError(f"ny: got {ny}; a periodic FCC (111) cell needs an even number of rows")
        pitch, h, shift = math.sqrt(3.0) * radius, 2.0 * radius * math.sqrt(2.0 / 3.0), k % 3
        x = 2.0 * radius * i + radius * (j % 2) + radius * shift
        y = pitch * j + radius / math.sqrt(3.0) * shift
        box, contacts, cos_theta, in_layer = np.array([2.0 * radius * nx, pitch * ny, 0.0]), 3, math.sqrt(2 / 3), 6
    else:
        h, shift = math.sqrt(2.0) * radius, k % 2
        x, y = 2.0 * radius * i + radius * shift, 2.0 * radius * j + radius * shift
        box, contacts, cos_theta, in_layer = np.array([2.0 * radius * nx, 2.0 * radius * ny, 0.0]), 4, math.sqrt(0.5), 4
    positions = np.stack([x.ravel(), y.ravel(), (-h * k).ravel()], axis=1)
    return Lattice("fcc", positions, np.full(x.size, radius), k.ravel(), (periodic, periodic, False), box, h,
                   contacts, cos_theta, in_layer)


def _jax_md_geometry():
    """jax-md's ``space`` and ``partition`` modules, loaded without running ``jax_md/__init__.py``.

    The package's ``__init__`` imports all of jax-md (flax, e3nn-jax, rigid bodies: about 7 s here)
    while gcjax needs only periodic geometry and neighbour search; a transient package stub lets Python
    find the two submodules (and their own imports: util, dataclasses). The stub is removed at once, so
    a later ``import jax_md`` runs the real ``__init__`` and reuses the loaded submodules.
    """
    if "jax_md" in sys.modules:
        from jax_md import partition, space

        return space, partition
    spec = importlib.util.find_spec("jax_md")
    if spec is None or spec.submodule_search_locations is None:
        raise ImportError("jax-md is not installed; install gcjax with its dependencies (pip install -e .)")
    stub = types.ModuleType("jax_md")
    stub.__path__ = list(spec.submodule_search_locations)
    stub.__spec__ = spec
    sys.modules["jax_md"] = stub
    try:
        space = importlib.import_module("jax_md.space")
        partition = importlib.import_module("jax_md.partition")
    finally:
        del sys.modules["jax_md"]
    return space, partition


def find_bonds(positions, radius, periodic, box, *, margin: float = 1e-3):
    """Contact candidates: pairs (i < j) whose reference gap
    |d0| - (R_i + R_j) is at most ``margin`` (R_i + R_j). Returns (i, j, d0) with d0 = X_j - X_i
    under the minimum-image convention of the periodic axes (image shift included), as read-only arrays.

    The search is remembered for the last few geometries (a sweep builds one crystal many times)."""
    positions = np.ascontiguousarray(positions, dtype=np.float64)
    radius = np.ascontiguousarray(radius, dtype=np.float64)
    box = np.ascontiguousarray(box, dtype=np.float64)
    return _cached_bonds(positions.tobytes(), radius.tobytes(), tuple(bool(p) for p in periodic), box.tobytes(),
                         float(margin))


@functools.lru_cache(maxsize=8)
def _cached_bonds(positions, radius, periodic, box, margin):
    bonds = _search_bonds(np.frombuffer(positions).reshape(-1, 3), np.frombuffer(radius), periodic,
                          np.frombuffer(box), margin)
    for array in bonds:
        array.flags.writeable = False
    return bonds


def _bond_vectors(side, ends, starts):
    """jax-md's periodic displacement ``ends - starts`` (minimum image in a box of sides ``side``) of each pair,
    compiled once per power of two of the pair count (op by op, its vmap compiled each primitive for each
    lattice's bond count: 0.28 s a lattice)."""
    size = max(8, 1 << (len(ends) - 1).bit_length())
    pad = ((0, size - len(ends)), (0, 0))
    return np.asarray(_compiled_bond_vectors()(side, np.pad(ends, pad), np.pad(starts, pad)))[:len(ends)]


@functools.cache
def _compiled_bond_vectors():
    """The compiled pair displacement of :func:`_bond_vectors` (side traced: one program for every box)."""
    import jax

    space, _ = _jax_md_geometry()
    return jax.jit(lambda side, ends, starts: space.map_bond(space.periodic(side)[0])(ends, starts))


def _search_bonds(positions, radius, periodic, box, margin):
    """The bonds of :func:`find_bonds`: candidate pairs within the cutoff 2 max(R) (1 + margin) from scipy's
    periodic k-d tree (``cKDTree`` with ``boxsize``: milliseconds, where jax-md's eager neighbour allocation
    compiled some 67 small programs for each new particle count, 0.4-2 s), their vectors d0 from jax-md's
    periodic displacement, kept where the gap is at most ``margin`` (R_i + R_j), ordered by (i, j).

    Free axes get a cell too wide to wrap across, so one periodic search serves every case; the candidate set
    is a superset of the kept one, so the bonds (and their order) equal jax-md's neighbour-list search
    (tests/test_lattice.py compares the two)."""
    cutoff, side, shifted = _search_cell(positions, radius, periodic, box, margin)
    i, j = periodic_pairs(shifted, side, cutoff)
    return _close_bonds(i, j, radius, side, shifted, margin)


def periodic_pairs(points, side, cutoff):
    """(i, j), i < j: every pair of ``points`` (N, 3) in [0, side) at most ``cutoff`` apart under the minimum-image
    convention of a periodic box of sides ``side`` (scipy's ``cKDTree`` with ``boxsize``), in no set order."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(points, boxsize=side).query_pairs(cutoff, output_type="ndarray")
    return pairs[:, 0], pairs[:, 1]


def _search_cell(positions, radius, periodic, box, margin):
    """(cutoff, cell sides, positions moved into the cell) of a bond search; free axes get a cell 4 cutoffs
    wider than the crystal, the positions 2 cutoffs in from its sides, so no pair is found across them."""
    cutoff = 2.0 * radius.max() * (1.0 + margin) * (1.0 + 1e-9)
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    side = np.where(periodic, box, hi - lo + 4.0 * cutoff)
    for axis in range(3):
        if periodic[axis] and box[axis] <= 2.0 * cutoff:
            raise ValueError(f"periodic cell: side {axis} is {box[axis]:.4g} m, at most twice the contact "
                             f"cutoff {cutoff:.4g} m; use more particles across the periodic width")
    # positions - lo >= 0, where np.mod is exact: every coordinate lies in [0, side), as the k-d tree needs
    shifted = np.where(periodic, np.mod(positions - lo, side), positions - lo + 2.0 * cutoff)
    return cutoff, side, shifted


def _close_bonds(i, j, radius, side, shifted, margin):
    """Candidate pairs (i < j) kept where the gap |d0| - (R_i + R_j) <= margin (R_i + R_j), ordered by (i, j)."""
    d0 = _bond_vectors(side, shifted[j], shifted[i])
    gap = np.linalg.norm(d0, axis=1) - (radius[i] + radius[j])
    close = gap <= margin * (radius[i] + radius[j])
    i, j, d0 = i[close], j[close], d0[close]
    order = np.lexsort((j, i))
    return i[order].astype(np.int32), j[order].astype(np.int32), d0[order]
