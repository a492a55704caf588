"""The compiled bond kernel: one C++ pass over the bonds for the RK4 stages (issue 11 item 1).

``gcjax/_bonds.cc`` (an XLA FFI custom call) computes the bond overlaps, the contact law (Hertz, or the exact
elastic-plastic law with its history) and the per-particle force sums in one loop, with the arithmetic of
:func:`gcjax._rollout._bond_kinematics` and :mod:`gcjax._contact`. It is built with the C++ compiler at first
use (``$CXX``, else ``g++``; the headers ship with jaxlib) into ``$GCJAX_KERNEL_CACHE`` (default
``~/.cache/gcjax/kernels``), once per source and jax version; ``GCJAX_KERNEL=0`` turns it off. Where it cannot
be built, or JAX does not run on the CPU, the pure-JAX bond table runs instead (:func:`status` says why).

A collinear chain without flats runs its whole RK4 step as one call (:func:`chain_rk4_step`; its derivatives and
``vmap`` take its JAX reference), and so does a bond table without flats up to 2048 bonds (:func:`table_rk4_step`;
with the exact plastic law :func:`table_history_rk4_step`, which also grows the bonds' history).

Reverse mode: the bond and kinematics passes have reverse passes of their own in C++ (the law's derivatives
from its JAX reference, elementwise), and so has the smoothed law alone (also used as the reverse pass of the
structured paths' JAX smoothed law) and the history pass; the exact plastic law alone is differentiated through
its pure-JAX reference. Values and gradients agree with the pure-JAX path
to round-off (``tests/test_kernel.py``).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._contact import SWITCH_FLOOR

__all__ = ["available", "status", "bond_kinematics", "bond_forces", "chain_rk4_step", "table_rk4_step",
           "table_history_rk4_step", "plastic_law", "smoothed_law", "grown_history", "load_variant", "variant"]

SOURCE = Path(__file__).with_name("_bonds.cc")
# IEEE arithmetic as written (no FMA contraction: the same round-off as the JAX reference), without errno or
# trap bookkeeping, which keep the compiler from vectorising square roots and selects
FLAGS = ("-O3", "-std=c++17", "-fPIC", "-fno-math-errno", "-fno-trapping-math", "-ffp-contract=off")
PRECISIONS = ((), ("-DGCJAX_F32",))  # one object each (float64, float32), compiled side by side, linked into one
TARGETS = tuple(f"gcjax_{name}_{dtype}" for name in ("hertz", "plastic", "history", "history_vjp", "kinematics",
                                                    "plastic_law",
                                                    "smoothed_law", "smoothed_law_vjp", "smoothed_push_vjp", "push",
                                                    "push_vjp",
                                                    "kinematics_vjp", "chain_hertz_rk4",
                                                    "chain_plastic_rk4", "table_hertz_rk4",
                                                    "table_plastic_rk4", "table_history_rk4", "chain_history_rk4")
                for dtype in ("f64", "f32"))


def _cache_dir() -> Path:
    return Path(os.environ.get("GCJAX_KERNEL_CACHE") or Path.home() / ".cache" / "gcjax" / "kernels")


AVX512 = ("avx512f", "avx512dq", "avx512vl")  # the AVX-512 subsets the build asks for, each a /proc/cpuinfo flag


def _cpu_flags(cpuinfo: str | None = None) -> tuple[str, ...]:
    """The widest vectors this CPU (``cpuinfo``: the text of /proc/cpuinfo, read where None) has: AVX-512 with 512-bit
    vectors preferred where it has :data:`AVX512` (eight doubles a vector instruction), else ``-mavx2`` where it has
    AVX2 (four; 1.2-1.6x on the bond pass against the baseline), else nothing: the baseline x86-64 / aarch64 build. Each
    lane's arithmetic is IEEE either way (no FMA contraction, no reassociation), so the results are the same bits:
    AVX-512 against AVX2 on this VM's EPYC (2026-12-24, two pairs of processes alternating, every final state's hash
    equal), the 1000-bead chain's compiled step 6.40, 6.53 -> 4.44, 4.57 us (Hertz) and 14.1, 13.5 -> 10.1, 10.4
    (plastic, default observers), the 100-sphere hexagonal and HCP crystals 8.00, 7.85 -> 6.89, 7.23 and 12.9, 13.0 ->
    10.6, 11.2 (Hertz), the 960-sphere HCP 81.8, 79.2 -> 72.3, 70.6 (Hertz) and 123, 115 -> 108, 110 (plastic). The
    flags are part of the library's cache key, so a cache shared by other CPUs holds a build for each."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return ()
    features = set(next((line.split(":", 1)[1].split() for line in cpuinfo.splitlines()
                         if line.startswith("flags") and ":" in line), []))
    if features.issuperset(AVX512):
        return ("-mavx2", *(f"-m{feature}" for feature in AVX512), "-mprefer-vector-width=512")
    return ("-mavx2",) if "avx2" in features else ()


@functools.cache
def _build() -> tuple[bool, str]:
    """(registered, what happened): build the library if its cache entry is missing (with the widest vectors this
    CPU has, else, where the compiler refuses their flags, the next narrower ones), load it, register it."""
    if os.environ.get("GCJAX_KERNEL", "1") == "0":
        return False, "off (GCJAX_KERNEL=0)"
    if jax.default_backend() != "cpu":
        return False, f"JAX runs on {jax.default_backend()!r}; the kernel is a CPU custom call"
    compiler = shutil.which(os.environ.get("CXX", "g++"))
    if compiler is None:
        return False, "no C++ compiler (set CXX, or install g++)"
    include = jax.ffi.include_dir()
    widest, failures, source = _cpu_flags(), [], SOURCE.read_bytes()
    for vectors in dict.fromkeys((widest, widest[:1], ())):  # AVX-512, AVX2, the baseline: the first that builds
        flags = FLAGS + vectors
        library = _library_path(source, flags, compiler, include)
        try:
            if not library.exists():
                library.parent.mkdir(parents=True, exist_ok=True)
                failure = _compile(compiler, flags, include, library)
                if failure:  # a compiler that lacks these vector flags: try the next narrower ones
                    failures.append(failure)
                    continue
            _register(library, "gcjax")
        except OSError as error:  # an unwritable cache (set GCJAX_KERNEL_CACHE), a library that does not load
            return False, f"{type(error).__name__}: {error}"
        _BUILD["flags"], _BUILD["compiler"] = flags, compiler
        fallback = f"; with {' '.join(vectors) or 'the baseline flags'}, as {len(failures)} wider build(s) failed: " \
                   f"{failures[0][-300:]}" if failures else ""
        return True, f"built ({library}){fallback}"
    return False, f"the build failed ({compiler}): {failures[0][-400:]}"


_BUILD = {}  # the flags and compiler of the library that _build registered: a variant's build takes them


def _library_path(source: bytes, flags, compiler, include) -> Path:
    """The cache entry of the library built from ``source`` with ``flags`` by ``compiler`` for this jax."""
    key = hashlib.sha256(b"\0".join([source, " ".join(flags).encode(), compiler.encode(),
                                     jax.__version__.encode(), str(include).encode()])).hexdigest()[:16]
    return _cache_dir() / f"bonds-{key}.so"


def _register(library: Path, prefix: str):
    """Load ``library`` and register its handlers (:data:`TARGETS`, each ``gcjax_...`` in the library) as
    ``prefix_...``."""
    handle = ctypes.cdll.LoadLibrary(str(library))
    for name in TARGETS:
        jax.ffi.register_ffi_target(prefix + name[len("gcjax"):], jax.ffi.pycapsule(getattr(handle, name)),
                                    platform="cpu")


def _compile(compiler, flags, include, library, source: Path = SOURCE) -> str:
    """Build ``library`` from ``source`` (default :data:`SOURCE`): its float64 and float32 handlers as two objects
    compiled at once (12-13 s each here, against 25 s for one object holding both), then linked; the library appears
    atomically (a concurrent process sees the whole of it or nothing). Returns the compiler's errors, or "" on
    success."""
    partial = library.with_name(f"{library.name}.{os.getpid()}.part")
    objects = [partial.with_suffix(f".{k}.o") for k in range(len(PRECISIONS))]
    try:
        compiles = [subprocess.Popen([compiler, *flags, *defines, "-I", str(include), "-c", str(source), "-o", str(o)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                    for defines, o in zip(PRECISIONS, objects)]
        errors = [(c.communicate()[1], c.returncode) for c in compiles]
        failed = [text.strip() or f"exit status {code}" for text, code in errors if code != 0]
        if failed:
            return failed[0]
        linked = subprocess.run([compiler, "-shared", *map(str, objects), "-o", str(partial)],
                                capture_output=True, text=True)
        if linked.returncode != 0:
            return linked.stderr.strip() or f"exit status {linked.returncode} (linking)"
        os.replace(partial, library)
        return ""
    finally:
        for path in (*objects, partial):
            path.unlink(missing_ok=True)


def available() -> bool:
    """Whether the compiled bond kernel can run here (building it at the first call)."""
    return _build()[0]


def status() -> str:
    """Why the kernel is or is not available (its library's path, or the reason it is off)."""
    return _build()[1]


def _require():
    if not available():
        raise RuntimeError(f"the compiled bond kernel is not available: {status()}")


_PREFIX = ["gcjax"]  # the prefix of the handlers that calls traced now run: gcjax's, or a variant's (variant())


def _target(name, dtype):
    return f"{_PREFIX[0]}_{name}_{'f64' if dtype == jnp.float64 else 'f32'}"


def load_variant(source, *, flags=(), prefix: str = "gcjaxvariant") -> Path:
    """Build ``source`` (a changed copy of ``gcjax/_bonds.cc`` with the same handlers) with the kernel's own flags
    and compiler plus ``flags``, into the kernel cache, and register its handlers under ``prefix`` beside gcjax's;
    programs traced inside :func:`variant` run them. For measuring a change to the kernel against the kernel in
    one process (``gcjax bench --kernel-variant``), where this VM's speed changes between processes. Returns the
    library's path; a source that does not build raises a ValueError with the compiler's errors."""
    _require()
    source = Path(source)
    if not source.is_file():
        raise ValueError(f"kernel variant source: {str(source)!r} is not a file; give a changed copy of {SOURCE}")
    if not prefix.isidentifier() or prefix == "gcjax":
        raise ValueError(f"kernel variant prefix: got {prefix!r}; use an identifier other than 'gcjax'")
    flags = (*_BUILD["flags"], *flags)
    include = jax.ffi.include_dir()
    library = _library_path(source.read_bytes(), flags, _BUILD["compiler"], include)
    if not library.exists():
        failure = _compile(_BUILD["compiler"], flags, include, library, source)
        if failure:
            raise ValueError(f"kernel variant source: {str(source)!r} does not build: {failure[-2000:]}")
    _register(library, prefix)
    return library


@contextlib.contextmanager
def variant(prefix: str = "gcjaxvariant"):
    """Within it, kernel calls traced (jit, make_rollout's programs) run the handlers :func:`load_variant`
    registered under ``prefix``."""
    before = _PREFIX[0]
    _PREFIX[0] = prefix
    try:
        yield
    finally:
        _PREFIX[0] = before


# the compiled steps' offender candidates (gcjax._rollout._offender_candidates): bond, first non-finite, hottest
_CANDIDATES = jax.ShapeDtypeStruct((3,), jnp.int32)
# the compiled steps' (u, v) (operands 0 and 1) and loads' work (operand w) written in place as their new (u, v)
# (results k, k + 1) and work after the step (result k + 4): the loop carries them without a copy a step (XLA
# copies an operand first where it is still read after the call); chain (k, w) = (2, 8), table (3, 14)
_STATE_IN_PLACE = {k: {0: k, 1: k + 1, w: k + 4} for k, w in ((2, 8), (3, 14))}


def _load_operand(load, u):
    """A compiled step's load operand: ``load``, or where None an empty array (unread: the state's own buffer there
    would make XLA copy it before the call that writes it in place)."""
    return jnp.zeros((0,) + u.shape[1:], u.dtype) if load is None else load


def _scalars(values, dtype):
    """Each of ``values`` as a () array of ``dtype``."""
    return tuple(jnp.asarray(x, dtype) for x in values)


def _per_bond(values, n_bonds, dtype):
    """Each parameter as a (B,) array of ``dtype`` (a uniform material's are scalars)."""
    return tuple(jnp.broadcast_to(jnp.asarray(x, dtype), (n_bonds,)) for x in values)


def _differentiated_through(reference, call, *, batched_reference=False):
    """``call`` (a kernel) with the reverse-mode derivative of ``reference`` (its pure-JAX equal): the
    backward pass re-evaluates ``reference`` at the saved arguments and pulls the cotangents through it.
    Under ``vmap`` the kernel runs once per member (``vmap_method="sequential"``), or with
    ``batched_reference`` the batch runs ``reference`` vectorised instead (the structured paths' sweeps of
    small chains: 16 s against 44 s for ``gcjax sweep``, 2026-12-18)."""
    if batched_reference:
        call = _batched_as(reference, call)
    return _with_vjp(call, lambda arguments, cotangent: jax.vjp(reference, *arguments)[1](cotangent))


def _batched_as(reference, call):
    """``call`` whose ``vmap`` batch runs ``reference`` (its pure-JAX equal) vectorised instead of the kernel once
    per member (``jax.custom_batching.custom_vmap``)."""
    call = jax.custom_batching.custom_vmap(call)

    @call.def_vmap
    def _rule(axis_size, in_batched, *args):
        axes = jax.tree_util.tree_map(lambda batched: 0 if batched else None, list(in_batched))
        out = jax.vmap(reference, in_axes=tuple(axes), axis_size=axis_size)(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return call


def _with_vjp(call, backward):
    """``call`` with the reverse pass ``backward(arguments, cotangent)``, which gets the call's arguments."""
    function = jax.custom_vjp(call)
    function.defvjp(lambda *args: (call(*args), args), backward)
    return function


def _plastic_law_operands(bond):
    """The plastic law's material operands, first in both plastic kernels' argument lists (the first eight
    fields of ``_bonds.cc``'s ``Plastic`` and ``Law``); the linear branch's scale is pi c1 sigma_y
    (``_plastic_branches``: pi c1 sigma_y (2 r* delta + c2))."""
    return (bond.hertz_coefficient, bond.delta_y, bond.delta_p, bond.alpha, bond.beta,
            jnp.pi * bond.c1 * bond.yield_stress, 2.0 * bond.effective_radius, bond.c2)


def _law_arrays(kind, n_bonds, bond, delta_max, curve, dtype):
    """The per-bond law operands of the force kernel, each (B,), in :mod:`gcjax._bonds`'s order (the smoothed
    law's are the exact law's)."""
    if kind == "hertz":
        return _per_bond((bond.hertz_coefficient,), n_bonds, dtype)
    return _per_bond((*_plastic_law_operands(bond), delta_max, *curve), n_bonds, dtype)


def _bond_geometry(geometry):
    """The scene's bond arrays for a kernel call: (bond_i, bond_j) as int32, d0, d0_norm, gap0."""
    i, j = (jnp.asarray(geometry[k], jnp.int32) for k in ("bond_i", "bond_j"))
    return i, j, geometry["d0"], geometry["d0_norm"], geometry["gap0"]


class _Bonds:
    """A scene's bond arrays and the kernel calls on them: the kinematics, bond and push passes and their
    reverse passes (``_bonds.cc``), each on displacements ``u`` (N, 3) of any float dtype."""

    def __init__(self, geometry):
        self.i, self.j, self.d0, self.d0_norm, self.gap0 = _bond_geometry(geometry)
        self.table, self.signs = jnp.asarray(geometry["table"], jnp.int32), geometry["signs"]
        self.n_bonds = self.i.shape[0]

    def _call(self, name, u, shapes, *operands, extra=(), aliases=None, **attributes):
        out = tuple(jax.ShapeDtypeStruct(shape, u.dtype) for shape in shapes) + extra
        return jax.ffi.ffi_call(_target(name, u.dtype), out, vmap_method="sequential",
                                input_output_aliases=aliases)(*operands, **attributes)

    def table_step(self, name, u, v, load, mass, dt, limit, energy0, work, error, operands, *, extra=(),
                   aliases=None, **attributes):
        """A compiled table step's call (:func:`table_rk4_step`, :func:`table_history_rk4_step`): the state, load,
        masses, dt, bond geometry and slot table, overlap limits and the guard's operands, then ``operands``; its
        results the table step's (first-stage bond forces, sums and overlaps, new u and v, ratio, kinetic energy,
        work after, offender candidates), then ``extra``."""
        n_bonds, shape = self.n_bonds, u.shape
        return self._call(name, u, ((n_bonds,), shape, (n_bonds,), shape, shape, (), (), ()), u, v,
                          _load_operand(load, u), mass.astype(u.dtype), jnp.asarray(dt, u.dtype), *self._pairs(u),
                          self.table, self.signs.astype(u.dtype), *_per_bond((limit,), n_bonds, u.dtype),
                          *_scalars((energy0, work), u.dtype), error, *operands, extra=(_CANDIDATES, *extra),
                          aliases=aliases, **attributes)

    def _pairs(self, u):
        return (self.i, self.j, *(x.astype(u.dtype) for x in (self.d0, self.d0_norm, self.gap0)))

    def _geometry(self, u):
        return (u, *self._pairs(u), self.table, self.signs.astype(u.dtype))

    def smoothed_push_vjp(self, u, law_arrays, bar_force, bar_bond_force, bar_delta, smoothing):
        """(cotangent of u (N, 3), cotangents of the smoothed law's 11 operands ``law_arrays`` (B,) each) of the bond
        pass with the smoothed law of relative blend width ``smoothing``, for the cotangents of its force sums, bond
        forces and overlaps: the law's reverse pass in C++ inside push_vjp's pass."""
        out = self._call("smoothed_push_vjp", u, (u.shape,) + ((self.n_bonds,),) * 11, *self._geometry(u),
                         *law_arrays, bar_force, bar_bond_force, bar_delta, **_smoothing_attributes(smoothing))
        return out[0], out[1:]

    def kinematics(self, u, v, *, with_rate):
        """Overlaps (B,) and, ``with_rate``, overlap rates (B,; else zeros)."""
        return self._call("kinematics", u, ((self.n_bonds,),) * 2, u, v, *self._pairs(u), with_rate=with_rate)

    def kinematics_vjp(self, u, v, bar_delta, bar_rate):
        """The cotangents of u and v (N, 3) for those of the overlaps and (not None) the rates."""
        with_rate = bar_rate is not None
        return self._call("kinematics_vjp", u, (u.shape,) * 2, u, v, *self._pairs(u), self.table,
                          self.signs.astype(u.dtype), bar_delta, bar_delta if bar_rate is None else bar_rate,
                          with_rate=with_rate)

    def forces(self, kind, u, law_operands, limit):
        """(force sums (N, 3), bond forces (B,), overlaps (B,), :func:`overlap_ratio` of the overlaps and ``limit``
        (each bond's overlap limit) or, with ``limit`` None, None) of the C++ law ``kind`` ("hertz" or
        "plastic")."""
        out = self._call(kind, u, (u.shape, (self.n_bonds,), (self.n_bonds,), ()), *self._geometry(u), *law_operands,
                         *_per_bond((self.gap0 if limit is None else limit,), self.n_bonds, u.dtype),
                         with_ratio=limit is not None)
        return (*out[:3], None if limit is None else out[3])

    def push(self, u, bond_force):
        """The force sums (N, 3) of bond forces F (B,) given: the sums of F n."""
        return self._call("push", u, (u.shape,), *self._geometry(u), bond_force)[0]

    def push_vjp(self, u, bond_force, slope, bar_force, bar_bond_force, bar_delta):
        """(cotangent of u (N, 3), total cotangent of the bond forces (B,)) of the bond pass, for the cotangents
        of its force sums, bond forces and overlaps, given the forces F and their slopes dF/d delta (B,)."""
        return self._call("push_vjp", u, (u.shape, (self.n_bonds,)), *self._geometry(u), bond_force, slope,
                          bar_force, bar_bond_force, bar_delta)


def bond_kinematics(geometry: dict, *, with_rate: bool):
    """The bonds' overlaps (B,) and, ``with_rate``, their rates d delta/dt (B,; else None) at displacements
    ``u`` and velocities ``v``, as a function ``f(u, v)`` run by the kernel (one pass, no normals stored); its
    reverse pass is the kernel's too (``kinematics_vjp``)."""
    _require()
    bonds = _Bonds(geometry)

    def call(u, v):
        delta, rate = bonds.kinematics(u, v, with_rate=with_rate)
        return delta, rate if with_rate else None

    def backward(arguments, cotangent):
        return bonds.kinematics_vjp(*arguments, *cotangent)

    return _with_vjp(call, backward)


def overlap_ratio(delta, limit):
    """The largest overlap over its limit, max(0, max_b delta_b / limit_b): NaN where any ratio is (jnp.max's); the
    guard's measure of overlap beyond the law's range (gcjax._rollout._guard_update)."""
    return jnp.max(delta / limit, initial=0.0)


def bond_forces(kind: str, geometry: dict, law, *, smoothing: float = 0.0):
    """The bond forces (B,), their per-particle sums (N, 3), the overlaps (B,) of displacements ``u`` and, given each
    bond's overlap ``limit`` (B,; else None), :func:`overlap_ratio` (the guard's measure, in the same pass; else None)
    as a function ``f(u, bond, delta_max, curve, limit)`` run by the kernel: with ``kind`` "hertz" or "plastic" (the
    exact law) in one pass that evaluates the law in C++ (the ratio exact: a max in any order); with "smoothed" (the
    smoothed law of relative blend width ``smoothing``) the kinematics pass, ``law`` in JAX (which XLA vectorises)
    and the push pass. ``law(delta, bond, delta_max, curve)``: the contact law in JAX (the C++ laws' reference).
    Measured with the ratio in the pass against it in JAX after
    (one process, Hertz, observers off, 2026-12-24): HCP 960 spheres 81.8 against 84.0 us a step, 4800 spheres
    332.9 against 360.4 (26 -> 22 and 28 -> 24 fusions a step), 100-sphere crystals within 1 %. ``geometry``: the
    bond arrays ``bond_i``, ``bond_j``, ``d0``, ``d0_norm``, ``gap0`` and the (N, Z) slot ``table`` and ``signs``
    (constants of the scene).

    Reverse mode: per bond, with g = bar_force_j - bar_force_i, the cotangent of F, bar_F = g.n + bar_bond_force, and
    of the separation, (F/|d|)(g - (g.n) n) - (bar_F F' + bar_delta) n, summed through the slot table by the kernel
    (``push_vjp``); F' = dF/d delta and the parameters' and history's cotangents from ``law``'s JAX reverse derivative
    for the exact laws, elementwise over the bonds; for the smoothed law the kernel's own (``smoothed_push_vjp``: the
    law's reverse pass for bar_F inside the same pass, vectorised). Measured on the 240-sphere crystal's gradient (gcjax
    bench "gradients", 500 steps, ``"step"``, 2026-12-25): in one process against the JAX reverse derivative, both
    programs timed in turn, five rounds, the JAX one 1.07-1.43x (median 1.25x) the time, gradients equal to 1.8e-15;
    jax.profiler: 500 -> 340 thunks and 1200 -> 950 thread-us a step. (Session 24's scalar C++ law reverse pass,
    which g++ did not vectorise, was slower than XLA's.)"""
    if (kind == "smoothed") != (smoothing > 0):
        raise ValueError(f"bond_forces: got kind {kind!r} with smoothing {smoothing!r}; the smoothed law takes "
                         "kind 'smoothed' and its blend width (> 0), 'hertz' and 'plastic' none")
    _require()
    bonds = _Bonds(geometry)

    def call(u, bond, delta_max, curve, limit):
        if kind == "smoothed":
            delta = bonds.kinematics(u, u, with_rate=False)[0]
            bond_force = law(delta, bond, delta_max, curve).astype(u.dtype)
            return bond_force, bonds.push(u, bond_force), delta, None if limit is None else overlap_ratio(delta, limit)
        force, bond_force, delta, ratio = bonds.forces(
            kind, u, _law_arrays(kind, bonds.n_bonds, bond, delta_max, curve, u.dtype), limit)
        return bond_force, force, delta, ratio

    def ratio_cotangent(delta, limit, bar_delta, bar_ratio):
        """(bar_delta with the ratio's cotangent added: 1 / limit at the largest overlap ratio, the limits'), or
        (bar_delta, None) without a ratio."""
        if limit is None:
            return bar_delta, None
        bar_from_ratio, bar_limit = jax.vjp(overlap_ratio, delta, limit)[1](bar_ratio)
        return bar_delta + bar_from_ratio, bar_limit

    def smoothed_backward(arguments, cotangent):
        u, bond, delta_max, curve, limit = arguments
        (bar_bond_force, bar_force, bar_delta), bar_ratio = (x.astype(u.dtype) for x in cotangent[:3]), cotangent[3]
        law_arrays, pull = jax.vjp(lambda *r: _law_arrays("plastic", bonds.n_bonds, *r, u.dtype), bond, delta_max,
                                   curve)
        if limit is not None:  # the ratio's cotangent needs the overlaps first
            bar_delta, bar_limit = ratio_cotangent(bonds.kinematics(u, u, with_rate=False)[0], limit, bar_delta,
                                                   bar_ratio)
        bar_u, bar_law = bonds.smoothed_push_vjp(u, law_arrays, bar_force, bar_bond_force, bar_delta, smoothing)
        return (bar_u, *pull(tuple(bar_law)), None if limit is None else bar_limit)

    def backward(arguments, cotangent):
        u, *others, limit = arguments
        delta = bonds.kinematics(u, u, with_rate=False)[0]
        bond_force, pull = jax.vjp(law, delta, *others)
        # the law is elementwise: its slopes are the cotangent of ones pulled back to delta. Reverse mode, as the
        # reference's: forward mode overflows where an unselected branch's tangent does (a far precursor,
        # delta ~ 1e-302 m: the transition branch's (beta / delta) delta is inf there, times a switch weight of 0)
        slope = pull(jnp.ones_like(bond_force))[0]
        bar_bond_force, bar_force, bar_delta, bar_ratio = cotangent
        bar_delta, bar_limit = ratio_cotangent(delta, limit, bar_delta, bar_ratio)
        bar_u, bar_bond_force = bonds.push_vjp(u, *(x.astype(u.dtype) for x in (bond_force, slope, bar_force,
                                                                                bar_bond_force, bar_delta)))
        return (bar_u, *pull(bar_bond_force.astype(bond_force.dtype))[1:], bar_limit)

    return _with_vjp(call, smoothed_backward if kind == "smoothed" else backward)


def chain_rk4_step(kind: str, gap0, sign: float, reference, *, kinetic_bound: float):
    """One RK4 step of a collinear chain along z (the axial path: one component a particle, bond k joining k and
    k + 1 with d0_z of sign ``sign``; no flats, no friction) in one kernel call, ``f(u, v, bond, delta_max, curve,
    load, mass, dt, limit, energy0, work, error) -> ((bond forces (B,), force sums (N, 1)) at the step's start, (u,
    v) after the step, (largest overlap ratio, kinetic energy, offender candidates, loads' work after the step))``
    (``u``, ``v``, ``load`` (N, 1); ``load`` or None; ``limit`` (B,) each bond's overlap limit; ``energy0``,
    ``work``, ``error`` the guard's energy given, loads' work so far and error (3,) before the step): per stage the
    overlaps -gap0 - sign (u_k+1 - u_k), the C++ law ``kind`` ("hertz" or "plastic", the exact law, its history
    fixed over the step), the sums and a = (F + load) / m, with the stage
    states and increment of :func:`gcjax._integrate.rk4_step`, in its arithmetic; and in the same passes the
    guard's two measures: max(0, delta / limit) over the bonds at the step's start (exact: a max in any order;
    NaN where any ratio is) and the new state's kinetic energy sum(0.5 m v^2 + 0 u) (NaN or inf where any
    displacement or velocity is; summed in eight lanes, an order other than XLA's: equal to round-off); the loads'
    work after the step (``work`` + sum F (u_new - u), eight lanes); and the guard's decision in the guard's
    operations (gcjax._rollout._stops: a kinetic energy not finite, a ratio above 1, a kinetic energy above
    ``kinetic_bound`` (energy0 + the work after the step)): where it stops the run, the offender's candidates
    (gcjax._rollout._offender_candidates, int32 (3,); else zeros, unread) and, where it stops or had stopped it
    (``error``'s code), the state frozen (u, v as they were), written in place (``input_output_aliases``). So the
    guard needs no ``lax.cond``, sum or select (gcjax._rollout._guard_update).
    ``reference``: the same function in JAX (the path's shifted slices and ``rk4_step``). Its
    derivatives are the reference's, whose primal then runs in place of the call (nothing recomputed): for Hertz a
    ``custom_jvp`` (forward and reverse mode), for the plastic law a ``custom_vjp`` (its compiled law has reverse
    mode only); so is a ``vmap`` batch's, vectorised (the kernel once per member was 1.4-2.4x slower: 8 chains of
    1000 beads, 64 of 50, 2026-12-22)."""
    _require()

    def call(u, v, bond, delta_max, curve, load, mass, dt, limit, energy0, work, error):
        law = _law_arrays(kind, u.shape[0] - 1, bond, delta_max, curve, u.dtype)
        out = _chain_step(f"chain_{kind}_rk4", gap0, sign, kinetic_bound, u, v, load, mass, dt, limit, energy0,
                          work, error, law, aliases=_STATE_IN_PLACE[2])
        bond_force, force, u_new, v_new, ratio, kinetic, work_after, candidates = out
        return (bond_force, force), (u_new, v_new), (ratio, kinetic, candidates, work_after)

    batched = _batched_as(reference, call)
    if kind == "hertz":
        function = jax.custom_jvp(batched)
        function.defjvp(lambda primals, tangents: jax.jvp(reference, primals, tangents))
    else:
        function = jax.custom_vjp(batched)
        function.defvjp(lambda *args: jax.vjp(reference, *args), lambda pull, cotangent: pull(cotangent))
    return function


def _chain_step(name, gap0, sign, kinetic_bound, u, v, load, mass, dt, limit, energy0, work, error, operands, *,
                extra=(), aliases, **attributes):
    """A compiled chain step's call (:func:`chain_rk4_step`, :func:`chain_history_rk4_step`): the state, load,
    masses, dt, gap0, overlap limits and the guard's operands, then ``operands``; its results the chain step's
    (first-stage bond forces and sums, new u and v, ratio, kinetic energy, work after, offender candidates), then
    ``extra``."""
    shape, n_bonds = jax.ShapeDtypeStruct(u.shape, u.dtype), u.shape[0] - 1
    scalar = jax.ShapeDtypeStruct((), u.dtype)
    return jax.ffi.ffi_call(
        _target(name, u.dtype),
        (jax.ShapeDtypeStruct((n_bonds,), u.dtype), shape, shape, shape, scalar, scalar, scalar, _CANDIDATES, *extra),
        vmap_method="sequential", input_output_aliases=aliases)(
            u, v, _load_operand(load, u), mass.astype(u.dtype), *_scalars((dt, gap0), u.dtype),
            *_per_bond((limit,), n_bonds, u.dtype), *_scalars((energy0, work), u.dtype), error, *operands,
            with_load=load is not None, sign=np.float64(sign), kinetic_bound=np.float64(kinetic_bound), **attributes)


def _history_operands(bond, last, started, delta_max, force_max, curve, dissipated, n_bonds, dtype):
    """A history step's operands after the step's (:func:`table_history_rk4_step`, :func:`chain_history_rk4_step`):
    the exact law's (on the history before the step), the history law's F_y, sigma_y, E*, stiffness, the last samples,
    ``started`` and F_max and the plastic work (F_y, unread, in its place without it: an array not written in
    place)."""
    history_law = _per_bond((bond.force_y, bond.yield_stress, bond.effective_modulus, bond.stiffness), n_bonds, dtype)
    return (*_law_arrays("plastic", n_bonds, bond, delta_max, curve, dtype), *history_law,
            *_per_bond(last, n_bonds, dtype), jnp.asarray(started, jnp.int32),
            *_per_bond((force_max, history_law[0] if dissipated is None else dissipated), n_bonds, dtype))


def _history_aliases(state_aliases, first, results, dissipation):
    """A history step's ``input_output_aliases``: the state's, and its history written in place as the grown one and
    this step's samples. Operands from ``first`` (the exact law's first): delta_max + 8, k_un + 9, delta_r + 10, the
    last samples + 15, + 16, F_max + 18, the plastic work + 19 (only with ``dissipation``); results from ``results``
    (the in-step peaks): delta_max + 1, F_max + 2, k_un + 3, delta_r + 4, the plastic work + 5, the samples + 6, + 7."""
    history = {first + 8: results + 1, first + 18: results + 2, first + 9: results + 3, first + 10: results + 4,
               first + 15: results + 6, first + 16: results + 7}
    return {**state_aliases, **history, **({first + 19: results + 5} if dissipation else {})}


def _grown(out, dissipation):
    """The history call's eight results (:func:`grown_history`; a history step's last eight) as its six."""
    peak, delta_max, force_max, k_un, delta_r, dissipated, *now = out
    return peak, delta_max, force_max, (k_un, delta_r), dissipated if dissipation else None, tuple(now)


def chain_history_rk4_step(gap0, sign: float, reference, *, kinetic_bound: float, energy_guard: bool,
                           dissipation: bool):
    """The exact plastic law's :func:`chain_rk4_step` that grows the bonds' history in its first stage, in one kernel
    call: ``f(u, v, bond, last, started, delta_max, force_max, curve, dissipated, load, mass, dt, limit, energy0,
    work, error) -> ((bond forces, force sums, overlaps) at the step's start, (u, v), the guard's measures,
    grown_history's six)``, the step's law on the grown history: block by block, between the first stage's overlaps
    and its law, each bond's overlap rate -(v_k+1 - v_k) s, the in-step peak since ``last`` (``started`` 0 at the
    first step) and the history grown to it (``_bonds.cc`` ``ChainHistoryGrowth``), as :func:`table_history_rk4_step`
    does on the bond table; the overlaps returned are the grown history's samples. ``reference``: the same function
    on the axial path's kinematics, :func:`grown_history` and :func:`chain_rk4_step` (custom_vjp; its ``vmap`` batch
    the reference's, vectorised, as :func:`chain_rk4_step`'s)."""
    _require()

    def call(u, v, bond, last, started, delta_max, force_max, curve, dissipated, load, mass, dt, limit, energy0,
             work, error):
        n_bonds, dtype = u.shape[0] - 1, u.dtype
        operands = _history_operands(bond, last, started, delta_max, force_max, curve, dissipated, n_bonds, dtype)
        out = _chain_step("chain_history_rk4", gap0, sign, kinetic_bound, u, v, load, mass, dt, limit, energy0, work,
                          error, operands, extra=(jax.ShapeDtypeStruct((n_bonds,), dtype),) * 8,
                          aliases=_history_aliases(_STATE_IN_PLACE[2], 10, 8, dissipated is not None),
                          guard=bool(energy_guard), with_dissipation=bool(dissipation))
        bond_force, force, u_new, v_new, ratio, kinetic, work_after, candidates = out[:8]
        grown = _grown(out[8:], dissipation)
        return (bond_force, force, grown[5][0]), (u_new, v_new), (ratio, kinetic, candidates, work_after), grown

    function = jax.custom_vjp(_batched_as(reference, call))
    function.defvjp(lambda *args: jax.vjp(reference, *args), lambda pull, cotangent: pull(cotangent))
    return function


def table_rk4_step(kind: str, geometry: dict, reference, *, kinetic_bound: float):
    """One RK4 step of the bond table without flats or friction in one kernel call, ``f(u, v, bond, delta_max, curve,
    load, mass, dt, limit, energy0, work, error) -> ((bond forces (B,), force sums (N, 3), overlaps (B,)) at the
    step's start, (u, v) after the step, (largest overlap ratio, kinetic energy, offender candidates, loads' work
    after the step))`` (``u``, ``v``, ``load`` (N, 3); ``load`` or None; ``limit`` (B,) each bond's overlap limit;
    ``energy0``, ``work``, ``error`` as :func:`chain_rk4_step`'s): per stage the bond pass of :func:`bond_forces`
    (the C++ law ``kind``, "hertz" or "plastic", the exact law with its history fixed over the step), a = (F + load)
    / m and the stage
    states and increment of :func:`gcjax._integrate.rk4_step`, in the arithmetic XLA makes of them (the masses'
    reciprocals, dt / 6 folded into one product: ``_bonds.cc`` ``table::rk4``), which XLA itself reassociates
    differently from one program to the next: equal to round-off; the guard's measures, step and freeze as
    :func:`chain_rk4_step`'s (the kinetic energy summed over the 3N components in eight lanes: equal
    to round-off).
    ``reference``: the same function on :func:`bond_forces`'s calls and ``rk4_step``; the derivatives are its
    (``custom_vjp``, whose primal then runs in place of the call), and a ``vmap`` batch runs the call once per
    member. ``geometry``: the bond arrays and slot table, as :func:`bond_forces`'s."""
    _require()
    bonds = _Bonds(geometry)

    def call(u, v, bond, delta_max, curve, load, mass, dt, limit, energy0, work, error):
        out = bonds.table_step(f"table_{kind}_rk4", u, v, load, mass, dt, limit, energy0, work, error,
                               _law_arrays(kind, bonds.n_bonds, bond, delta_max, curve, u.dtype),
                               aliases=_STATE_IN_PLACE[3], with_load=load is not None,
                               kinetic_bound=np.float64(kinetic_bound))
        ratio, kinetic, work_after, candidates = out[5:]
        return out[:3], out[3:5], (ratio, kinetic, candidates, work_after)

    function = jax.custom_vjp(call)
    function.defvjp(lambda *args: jax.vjp(reference, *args), lambda pull, cotangent: pull(cotangent))
    return function


def table_history_rk4_step(geometry: dict, reference, *, kinetic_bound: float, energy_guard: bool,
                           dissipation: bool):
    """The exact plastic law's :func:`table_rk4_step` that grows the bonds' history in its first stage, in one kernel
    call: ``f(u, v, bond, last, started, delta_max, force_max, curve, dissipated, load, mass, dt, limit, energy0,
    work, error) -> (table_rk4_step's three results, grown_history's six)``, the step's law on the grown history.
    Between the first stage's geometry and its law, chunk by chunk, each bond's overlap rate from the stage's
    normals, the in-step peak since ``last`` (the (overlap, rate) samples of the step before; ``started`` 0 at the
    first step) and the history grown to it (``_bonds.cc`` ``HistoryGrowth``): what :func:`bond_kinematics`,
    :func:`grown_history` and :func:`table_rk4_step` compute in turn, in their arithmetic, without the separate
    kinematics pass, which repeats the first stage's geometry (a second one cost the 100-sphere HCP plastic step
    3.0 us of 19.4, 2026-12-25), nor two of the step's thunks. The history and the state are written in place.
    ``reference``: the same function on those three calls, whose derivatives and ``vmap`` it takes (custom_vjp);
    ``energy_guard``, ``dissipation``: as :func:`grown_history`'s (without ``dissipation``, ``dissipated`` None and
    the plastic work returned None)."""
    _require()
    bonds = _Bonds(geometry)

    def call(u, v, bond, last, started, delta_max, force_max, curve, dissipated, load, mass, dt, limit, energy0,
             work, error):
        n_bonds, dtype = bonds.n_bonds, u.dtype
        operands = _history_operands(bond, last, started, delta_max, force_max, curve, dissipated, n_bonds, dtype)
        out = bonds.table_step("table_history_rk4", u, v, load, mass, dt, limit, energy0, work, error, operands,
                               extra=(jax.ShapeDtypeStruct((n_bonds,), dtype),) * 8,
                               aliases=_history_aliases(_STATE_IN_PLACE[3], 16, 9, dissipated is not None),
                               with_load=load is not None, kinetic_bound=np.float64(kinetic_bound),
                               guard=bool(energy_guard), with_dissipation=bool(dissipation))
        ratio, kinetic, work_after, candidates = out[5:9]
        return out[:3], out[3:5], (ratio, kinetic, candidates, work_after), _grown(out[9:], dissipation)

    function = jax.custom_vjp(call)
    function.defvjp(lambda *args: jax.vjp(reference, *args), lambda pull, cotangent: pull(cotangent))
    return function


def plastic_law(reference):
    """The exact plastic law's bond forces (B,) at given overlaps, ``f(delta, bond, delta_max, curve)``, run by
    the kernel (the elastic branches vectorised, a logarithm only for the bonds loading beyond first yield: no
    ``lax.cond`` over the whole array), differentiated through ``reference`` (the pure-JAX function of the same
    arguments). For the structured paths, whose overlaps and force sums are shifted slices in JAX."""
    _require()

    def call(delta, bond, delta_max, curve):
        n_bonds = delta.shape[0]
        law = _law_arrays("plastic", n_bonds, bond, delta_max, curve, delta.dtype)
        return jax.ffi.ffi_call(_target("plastic_law", delta.dtype), jax.ShapeDtypeStruct((n_bonds,), delta.dtype),
                                vmap_method="sequential")(delta, *law)

    return _differentiated_through(reference, call, batched_reference=True)


def _smoothing_attributes(smoothing):
    """The smoothed law's kernel attributes: half the relative blend width and the switch floor (both float64)."""
    return dict(half_width=np.float64(0.5 * smoothing), floor=np.float64(SWITCH_FLOOR))


def smoothed_law(smoothing: float, reference=None):
    """The smoothed plastic law of relative blend width ``smoothing`` (gcjax._contact.contact_force with
    ``ContactLaw(smoothing=...)``) at given overlaps, ``f(delta, bond, delta_max, curve)``, with its reverse pass, both
    in C++: one pass each over the contacts, for the sphere-flat contacts, few, whose law XLA runs as ~225 separate
    passes a step with its reverse pass. Not for the bonds of the bond table: scalar code with a logarithm per blended
    contact, it takes 45 us for 1320 bonds where XLA's vectorised law takes 19 (2026-12-18). With ``reference`` (the
    pure-JAX law of the same arguments) the forward pass is ``reference``'s, which XLA fuses, and only the reverse
    pass is C++: the structured paths' bonds and sphere-flat contacts, whose reverse derivative XLA runs as ~430
    separate passes a step (1D chain, 2026-12-22). Equal to the JAX law, values and derivatives, to round-off
    (tests/test_kernel.py)."""
    _require()
    attributes = _smoothing_attributes(smoothing)

    def call(delta, *operands):
        return jax.ffi.ffi_call(_target("smoothed_law", delta.dtype), jax.ShapeDtypeStruct(delta.shape, delta.dtype),
                                vmap_method="sequential")(delta, *operands, **attributes)

    def backward(arguments, bar_force):
        delta = arguments[0]
        shape = jax.ShapeDtypeStruct(delta.shape, delta.dtype)
        return tuple(jax.ffi.ffi_call(_target("smoothed_law_vjp", delta.dtype), (shape,) * 12,
                                      vmap_method="sequential")(*arguments, bar_force.astype(delta.dtype),
                                                                **attributes))

    def operands(delta, bond, delta_max, curve):
        return _law_arrays("plastic", delta.shape[0], bond, delta_max, curve, delta.dtype)

    if reference is None:
        kernel = _with_vjp(call, backward)
        return lambda delta, bond, delta_max, curve: kernel(delta, *operands(delta, bond, delta_max, curve))

    def reverse(arguments, bar_force):
        delta, *rest = arguments
        law_arrays, pull = jax.vjp(lambda *r: operands(delta, *r), *rest)
        bar = backward((delta, *law_arrays), bar_force)
        return (bar[0], *pull(bar[1:]))

    hybrid = _with_vjp(reference, reverse)
    return lambda delta, bond, delta_max, curve: hybrid(delta, bond, delta_max, curve)


def grown_history(*, energy_guard: bool, dissipation: bool, reference, batched_reference: bool = False,
                  smoothing: float = 0.0):
    """The bonds' in-step peak overlaps and their history grown to them, ``f(now, last, started, dt, bond,
    delta_max, force_max, curve, dissipated) -> (peak, delta_max, force_max, curve, dissipated, now)``: ``now`` and
    ``last`` the (overlap, rate) pairs (B,) at the step's end and start, the peak the Hermite maximum between them
    (``now``'s overlap where ``started`` is 0, the first step); ``now`` returned is the next step's ``last``, written
    by the kernel over ``last`` (in place: the step's carry then holds it without XLA's copies of both pairs,
    2026-12-24); each bond's unloading curve (and, with
    ``dissipation``, its plastic work; else None) recomputed only where its history grew beyond first yield, by
    the kernel. ``reference``: the pure-JAX function of the same arguments, which also runs a ``vmap`` batch with
    ``batched_reference`` (:func:`_batched_as`). The loading curve: the exact law's (``smoothing`` 0) or the smoothed
    law's of relative blend width ``smoothing``. Its reverse pass is the kernel's own (``history_vjp``: the
    reference's derivative, the Hermite peak's at its fixed s), one pass where XLA ran the reference's reverse
    derivative as ~150 passes a step (the smoothed law's) and its ``lax.cond``s."""
    _require()
    attributes = dict(guard=bool(energy_guard), with_dissipation=bool(dissipation),
                      half_width=np.float64(0.5 * smoothing))

    def law_of(bond, n_bonds, dtype):
        return _per_bond((*_plastic_law_operands(bond), bond.force_y, bond.yield_stress, bond.effective_modulus,
                          bond.stiffness), n_bonds, dtype)

    def operands(now, last, started, dt, delta_max, force_max, curve, dissipated, law):
        dtype = delta_max.dtype
        # without the plastic work its operand is not read: any (B,) array that is not written in place (the history's
        # own delta_max would be copied before the call, that the call may overwrite it)
        return (*now, *last, jnp.asarray(started, jnp.int32), jnp.asarray(dt, dtype), delta_max, force_max, *curve,
                now[0] if dissipated is None else dissipated, *law)

    def call(now, last, started, dt, bond, delta_max, force_max, curve, dissipated):
        n_bonds, dtype = delta_max.shape[0], delta_max.dtype
        shape = jax.ShapeDtypeStruct((n_bonds,), dtype)
        # the history in place (the kernel reads each bond's entries before it writes them): the step's carry
        # needs no copies
        aliases = {2: 6, 3: 7, 6: 1, 7: 2, 8: 3, 9: 4, **({10: 5} if dissipated is not None else {})}
        out = jax.ffi.ffi_call(_target("history", dtype), (shape,) * 8, vmap_method="sequential",
                               input_output_aliases=aliases)(
            *operands(now, last, started, dt, delta_max, force_max, curve, dissipated,
                      law_of(bond, n_bonds, dtype)), **attributes)
        return _grown(out, dissipation)

    def backward(arguments, cotangent):
        now, last, started, dt, bond, delta_max, force_max, curve, dissipated = arguments
        n_bonds, dtype = delta_max.shape[0], delta_max.dtype
        law, pull = jax.vjp(lambda b: law_of(b, n_bonds, dtype), bond)
        bar_peak, bar_max, bar_force, bar_curve, bar_work, bar_now = cotangent
        bars = (bar_peak, bar_max, bar_force, *bar_curve, jnp.zeros_like(delta_max) if bar_work is None else bar_work)
        shape = jax.ShapeDtypeStruct((n_bonds,), dtype)
        out = jax.ffi.ffi_call(_target("history_vjp", dtype), (shape,) * 22, vmap_method="sequential")(
            *operands(now, last, started, dt, delta_max, force_max, curve, dissipated, law),
            *(x.astype(dtype) for x in bars), **attributes)
        bar_dt = jnp.sum(out[4]).astype(jnp.result_type(dt)).reshape(jnp.shape(dt))
        bar_samples = (out[0] + bar_now[0], out[1] + bar_now[1])  # the samples also go on as the next step's last
        return (bar_samples, (out[2], out[3]), None, bar_dt, pull(tuple(out[10:]))[0], out[5], out[6],
                (out[7], out[8]), None if dissipated is None else out[9])

    return _with_vjp(_batched_as(reference, call) if batched_reference else call, backward)
