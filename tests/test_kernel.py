"""The compiled bond kernel (gcjax/_bonds.cc, issue 11 item 1) equals the pure-JAX bond table: every record of
rollouts of 1D, 2D and 3D crystals, periodic and free, with flats, loads and impacts, both laws, float64 and
float32, to round-off; gradients (differentiated through the JAX reference) and vmapped batches too. It must
build here: CI runs on the machine kind the project supports."""

import dataclasses
import functools
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from _records import assert_records_close
from gcjax import _bench, _kernel
from gcjax._contact import _curve_and_dissipation, loading_force, unloading_curve
from gcjax._rollout import (_bond_forces, _bond_kinematics, _bond_rates, _grown_bond_history, _hermite_step_peak,
                            _kernel_choice, _kernel_forces, _kernel_history, _parameters, _prepare)

R = 3.175e-3
STEEL = gcjax.material("ss440c")
FP = float(gcjax.contact_parameters(STEEL, STEEL, R, R).force_p)
PLASTIC, HERTZ, SMOOTHED = gcjax.ContactLaw(), gcjax.ContactLaw(kind="hertz"), gcjax.ContactLaw(smoothing=0.02)
OBSERVE = gcjax.Observe(peak_force=True, peak_speed=True, flat_force=True, energy=True, frames_every=40,
                        arrival_fraction=0.01)


def test_the_kernel_builds_here():
    assert _kernel.available(), _kernel.status()


def test_the_build_takes_the_widest_vectors_the_cpu_has():
    """AVX-512 (512-bit vectors preferred) only where /proc/cpuinfo lists every subset the build asks for, AVX2
    where it lists avx2, else the baseline build."""
    line = "processor\t: 0\nflags\t\t: fpu sse2 {}\n"
    assert _kernel._cpu_flags(line.format("avx2 avx512f avx512dq avx512vl avx512bw")) == (
        "-mavx2", "-mavx512f", "-mavx512dq", "-mavx512vl", "-mprefer-vector-width=512")
    assert _kernel._cpu_flags(line.format("avx2 avx512f avx512dq")) == ("-mavx2",)  # no avx512vl
    assert _kernel._cpu_flags(line.format("avx avx2_not_a_flag")) == ()
    assert _kernel._cpu_flags("model name : no flags line\n") == ()


@pytest.mark.slow  # ~35 s: two builds of the library
@pytest.mark.skipif("-mavx512f" not in _kernel._cpu_flags(), reason="no AVX-512 here")
def test_the_avx512_build_gives_the_avx2_builds_bits(tmp_path):
    """The library built with AVX-512 and with AVX2 alone (each in a process of its own) gives the same bits: the
    final states of the compiled chain step (plastic) and of the bond kernel on a periodic hexagonal crystal (the
    exact law, default observers) and its gradient."""
    code = ("import dataclasses, sys, hashlib, numpy as np, jax, jax.numpy as jnp, gcjax, gcjax._kernel as k\n"
            "if sys.argv[1] == 'avx2': k._cpu_flags = lambda cpuinfo=None: ('-mavx2',)\n"
            "jax.config.update('jax_enable_x64', True)\n"
            "assert k.available(), k.status()\n"
            "h = hashlib.sha1()\n"
            "v = np.zeros((300, 3)); v[0, 2] = -1.5\n"
            "lattice = gcjax.hexagonal(8, 6)\n"
            "scenes = [gcjax.make_scene(gcjax.chain(300), 'ss440c', velocity=v),\n"
            "          gcjax.make_scene(lattice, ['ss440c', 'brass260'], np.arange(48) % 2,\n"
            "                           loads=[gcjax.wave_drive(lattice, 2e3, duration=15e-6)])]\n"
            "for scene in scenes:\n"
            "    run = gcjax.make_rollout(scene, steps=300, dt=gcjax.default_time_step(scene))\n"
            "    m = scene.particle_material()\n"
            "    out = jax.jit(run)(m)\n"
            "    h.update(np.asarray(out.velocity).tobytes() + np.asarray(out.displacement).tobytes())\n"
            "    grad = jax.jit(jax.grad(lambda e: jnp.sum(run(dataclasses.replace(m, youngs_modulus=e))\n"
            "                                              .velocity ** 2)))(jnp.asarray(m.youngs_modulus))\n"
            "    h.update(np.asarray(grad).tobytes())\n"
            "print(run.path, h.hexdigest())\n")
    digests = []
    for vectors in ("avx512", "avx2"):
        env = dict(os.environ, JAX_PLATFORMS="cpu", GCJAX_KERNEL_CACHE=str(tmp_path / vectors), GCJAX_PROGRESS="0")
        done = subprocess.run([sys.executable, "-c", code, vectors], env=env, capture_output=True, text=True,
                              timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
        digests.append(done.stdout.split()[-1])
        assert "compiled bond kernel" in done.stdout
    builds = [sorted(p.name for p in (tmp_path / vectors).glob("*.so")) for vectors in ("avx512", "avx2")]
    assert len(builds[0]) == len(builds[1]) == 1 and builds[0] != builds[1]  # two builds, two sets of flags
    assert digests[0] == digests[1]


@pytest.mark.slow  # ~25 s: a build of the library
@pytest.mark.skipif("-mavx512f" not in _kernel._cpu_flags(), reason="no AVX-512 here")
def test_a_compiler_without_the_avx512_flags_builds_with_avx2(tmp_path):
    """Where the compiler refuses the AVX-512 flags, the kernel is built with AVX2 and its status says why."""
    compiler = tmp_path / "no-avx512-g++"
    compiler.write_text('#!/bin/sh\ncase "$*" in *-mavx512f*) echo "unrecognized: -mavx512f" >&2; exit 1;; esac\n'
                        'exec g++ "$@"\n')
    compiler.chmod(0o755)
    code = ("import gcjax._kernel as k\n"
            "assert k.available(), k.status()\n"
            "print(k.status())\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu", GCJAX_KERNEL_CACHE=str(tmp_path / "cache"), CXX=str(compiler))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "with -mavx2, as 1 wider build(s) failed: unrecognized: -mavx512f" in done.stdout
    assert len(list((tmp_path / "cache").glob("*.so"))) == 1


def _scene(case, law):
    rng = np.random.default_rng(3)
    if case == "chain":  # a chain on the bond table (structured=False): an impactor flat on a base
        lattice = gcjax.chain(12)
        flats = [gcjax.base_flat(lattice), gcjax.impactor(lattice, mass=0.05, speed=2.0)]
        return gcjax.make_scene(lattice, ["ss440c", "al2017"], np.arange(12) % 2, law=law, flats=flats)
    if case == "hex-periodic":  # a drive on a periodic hexagonal crystal with a random two-material layout
        lattice = gcjax.hexagonal(8, 6)
        return gcjax.make_scene(lattice, ["ss440c", "brass260"], rng.integers(0, 2, lattice.n_particles), law=law,
                                flats=[gcjax.base_flat(lattice)],
                                loads=[gcjax.wave_drive(lattice, 2 * FP, duration=15e-6)])
    if case == "hcp-free":  # an impactor flat on a free-sided HCP sample, layered materials
        lattice = gcjax.hcp(3, 5, 6, periodic=False)
        flats = [gcjax.base_flat(lattice), gcjax.impactor(lattice, mass=0.2, speed=3.0)]
        return gcjax.make_scene(lattice, ["ss302", "al2017"], lattice.layer % 2, law=law, flats=flats)
    if case == "fcc-striker":  # an oblique striker layer on a periodic FCC (100) crystal
        lattice = gcjax.fcc(4, 4, 4, face="100")
        velocity = np.zeros((lattice.n_particles, 3))
        velocity[lattice.layer == 0] = (0.4, 0.1, -3.0)
        return gcjax.make_scene(lattice, "ss440c", law=law, velocity=velocity, flats=[gcjax.base_flat(lattice)])
    # "hcp-large": enough bonds and particles that both passes are shared with XLA's thread pool
    lattice = gcjax.hcp(4, 24, 22)
    return gcjax.make_scene(lattice, ["ss302", "brass260"], rng.integers(0, 2, lattice.n_particles), law=law,
                            flats=[gcjax.base_flat(lattice)], loads=[gcjax.wave_drive(lattice, 2 * FP, duration=5e-6)])


def _assert_trees_close(a, b, tolerance, what):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        x, y = np.asarray(x, float), np.asarray(y, float)
        np.testing.assert_allclose(x, y, rtol=0, atol=tolerance * (np.max(np.abs(y), initial=0.0) or 1.0), err_msg=what)


def test_the_bond_pass_refuses_a_law_kind_without_its_blend_width():
    """The smoothed law's bond pass needs its blend width (its reverse pass is the kernel's), the exact laws none."""
    for kind, smoothing in (("smoothed", 0.0), ("plastic", 0.02), ("hertz", 0.02)):
        with pytest.raises(ValueError, match=f"got kind '{kind}' with smoothing {smoothing}"):
            _kernel.bond_forces(kind, {}, None, smoothing=smoothing)


@pytest.mark.parametrize("law,dtype", [(PLASTIC, jnp.float64), (SMOOTHED, jnp.float64), (HERTZ, jnp.float64),
                                       (SMOOTHED, jnp.float32)], ids=["plastic", "smoothed", "hertz", "smoothed-f32"])
def test_kernel_reverse_passes_equal_the_jax_reference(law, dtype):
    """The kernel's bond pass (the law in C++, or the smoothed law in JAX between the kinematics and push passes:
    bond forces, force sums and overlaps) and its kinematics pass, forward and reverse (``push_vjp``, for the smoothed
    law ``smoothed_push_vjp`` with the law's reverse pass in C++; ``kinematics_vjp``), against jax.vjp of the
    pure-JAX bond kinematics and law at random displacements, velocities and histories that reach every branch
    of the law: the cotangents of u, v, every bond parameter and the history. Tolerance relative to each array's
    largest entry: 1e-10 in float64 (different arithmetic for the same derivative), 1e-4 in float32."""
    scene = _scene("hcp-free", law)
    static, arrays = _prepare(scene, 10, 1e-8, gcjax.Observe(), dtype, "none", structured=False)
    bond = _parameters(static, arrays, scene.particle_material())[0]
    rng = np.random.default_rng(7)
    scale = float(jnp.max(bond.delta_p))
    n, b = static.n_particles, static.n_bonds
    u = jnp.asarray(rng.normal(0.0, 0.6 * scale, (n, 3)), dtype)
    v = jnp.asarray(rng.normal(0.0, 1.0, (n, 3)), dtype)
    bond = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), bond)
    delta_max = jnp.asarray(rng.uniform(0.0, 1.5, b), dtype) * bond.delta_p
    curve = unloading_curve(delta_max, loading_force(delta_max, bond), bond) if law.kind == "plastic" else None
    history = (delta_max, curve) if law.kind == "plastic" else (None, None)

    limit = jnp.asarray(rng.uniform(0.3, 1.0, b), dtype) * bond.delta_p  # some overlaps beyond it

    def reference_forces(u, bond, delta_max, curve, limit):
        delta, normal = _bond_kinematics(static, arrays, u)
        return (*_bond_forces(static, arrays, bond, (delta_max, None), (delta, normal, None), (curve, None)), delta,
                _kernel.overlap_ratio(delta, limit))

    def reference_kinematics(u, v):
        delta, normal = _bond_kinematics(static, arrays, u)
        return delta, _bond_rates(static, arrays, v, normal)

    tolerance = 1e-10 if dtype == jnp.float64 else 1e-4
    cotangent = (jnp.asarray(rng.normal(size=b), dtype), jnp.asarray(rng.normal(size=(n, 3)), dtype),
                 jnp.asarray(rng.normal(size=b) * float(jnp.max(bond.stiffness)), dtype),  # forces, sums, overlaps,
                 jnp.asarray(float(jnp.max(bond.stiffness)) * scale, dtype))  # the largest overlap ratio
    results = [jax.vjp(f, u, bond, *history, limit) for f in (_kernel_forces(static, arrays), reference_forces)]
    (kernel, pull), (general, pull_general) = results
    delta = _bond_kinematics(static, arrays, u)[0]
    if law.kind == "plastic":  # every branch: unloading, Hertz, the transition and the linear branch
        assert np.any(np.asarray(delta > bond.delta_p)) and np.any(np.asarray((delta < delta_max) & (delta > 0)))
        assert np.any(np.asarray((delta > bond.delta_y) & (delta < bond.delta_p) & (delta > delta_max)))
    assert np.any(np.asarray(delta < 0)) and float(jnp.max(jnp.abs(general[0]))) > 0
    assert float(general[3]) > 1.0  # some overlap beyond its limit
    if dtype == jnp.float64:  # the kernel's ratio is exactly that of its own overlaps
        assert float(kernel[3]) == float(_kernel.overlap_ratio(kernel[2], limit))
    _assert_trees_close(kernel, general, tolerance, "forward")
    _assert_trees_close(pull(cotangent), pull_general(cotangent), tolerance, "reverse")
    if dtype == jnp.float64:  # a far precursor: bond 0 closed by 1e-302 m (the others of its particle j too)
        tiny = jnp.zeros_like(u).at[int(arrays["bond_j"][0])].set(-1e-302 * arrays["d0"][0] / arrays["d0_norm"][0])
        assert 0 < float(_bond_kinematics(static, arrays, tiny)[0][0]) < 1e-300
        (_, pull), (_, pull_general) = (jax.vjp(f, tiny, bond, *history, limit)
                                        for f in (_kernel_forces(static, arrays), reference_forces))
        reverse = pull(cotangent)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(reverse))
        _assert_trees_close(reverse, pull_general(cotangent), tolerance, "reverse, far precursor")

    measure = _kernel.bond_kinematics(arrays, with_rate=True)
    (kernel, pull), (general, pull_general) = (jax.vjp(f, u, v) for f in (measure, reference_kinematics))
    _assert_trees_close(kernel, general, tolerance, "kinematics")
    rates_cotangent = (jnp.asarray(rng.normal(size=b), dtype), jnp.asarray(rng.normal(size=b), dtype))
    _assert_trees_close(pull(rates_cotangent), pull_general(rates_cotangent), tolerance, "kinematics reverse")



@pytest.mark.parametrize("case,width", [("hex-periodic", 6), ("hcp-free", 12)])
def test_the_unrolled_table_widths_sum_as_the_run_time_loop(case, width):
    """The kernel unrolls the per-particle sums over slot tables 6 wide (hexagonal) and 12 wide (HCP, FCC)
    (_bonds.cc, table_sum); the same table with one more empty slot (bond index B, sign 0) takes the loop over a
    width read at run time. The bond pass (forces, sums, overlaps) and its reverse pass, whose cotangents are sums
    over the same table, equal bit for bit."""
    scene = _scene(case, PLASTIC)
    static, arrays = _prepare(scene, 10, 1e-8, gcjax.Observe(), jnp.float64, "none", structured=False)
    assert arrays["table"].shape[1] == width
    padded = dict(arrays, table=jnp.pad(arrays["table"], ((0, 0), (0, 1)), constant_values=static.n_bonds),
                  signs=jnp.pad(arrays["signs"], ((0, 0), (0, 1))))
    bond = _parameters(static, arrays, scene.particle_material())[0]
    rng = np.random.default_rng(3)
    u = jnp.asarray(rng.normal(0.0, 0.6 * float(jnp.max(bond.delta_p)), (static.n_particles, 3)))
    delta_max = jnp.asarray(rng.uniform(0.0, 1.5, static.n_bonds)) * bond.delta_p
    curve = unloading_curve(delta_max, loading_force(delta_max, bond), bond)
    cotangent = (jnp.asarray(rng.normal(size=static.n_bonds)), jnp.asarray(rng.normal(size=(static.n_particles, 3))),
                 jnp.zeros(static.n_bonds), jnp.zeros(()))
    (unrolled, pull), (general, pull_general) = (jax.vjp(_kernel_forces(static, a), u, bond, delta_max, curve,
                                                         bond.delta_p) for a in (arrays, padded))
    assert float(jnp.max(jnp.abs(general[1]))) > 0
    _assert_trees_close(unrolled, general, 0.0, "forward")  # tolerance 0: the same bits
    _assert_trees_close(pull(cotangent), pull_general(cotangent), 0.0, "reverse")


CASES = [("chain", PLASTIC, jnp.float64), ("hex-periodic", HERTZ, jnp.float64), ("hex-periodic", PLASTIC, jnp.float32),
         ("hex-periodic", SMOOTHED, jnp.float64),
         ("hcp-free", PLASTIC, jnp.float64), ("hcp-free", HERTZ, jnp.float32), ("fcc-striker", PLASTIC, jnp.float64),
         ("hcp-large", PLASTIC, jnp.float64)]
# the rest (11-19 s each): slow (the smoothed hex-periodic case since session 29: the default run neared five
# minutes; the smoothed law on the kernel stays in the default run with the sphere-flat contacts' test)
DEFAULT = {("hcp-free", HERTZ, jnp.float32), ("hcp-large", PLASTIC, jnp.float64)}


@pytest.mark.parametrize("case,law,dtype", [
    pytest.param(c, law, d, id=f"{c}-{'smoothed' if law.smoothing else law.kind}-{jnp.dtype(d).name}",
                 marks=[] if (c, law, d) in DEFAULT else [pytest.mark.slow]) for c, law, d in CASES])
def test_kernel_equals_the_bond_table(case, law, dtype):
    scene = _scene(case, law)
    dt = gcjax.default_time_step(scene)
    steps = 60 if case == "hcp-large" else 400
    runs = [jax.jit(gcjax.make_rollout(scene, steps=steps, dt=dt, observe=OBSERVE, dtype=dtype, structured=False,
                                       kernel=k)) for k in (True, False)]
    kernel, general = (run(scene.particle_material()) for run in runs)
    assert int(kernel.error[1]) == int(general.error[1]) == 0
    if law.kind == "plastic" and dtype == jnp.float64:  # the law's plastic branches were reached
        assert float(jnp.max(general.history[0])) > float(jnp.min(gcjax.contact_parameters(
            gcjax.material("ss302"), gcjax.material("ss302"), R, R).delta_p)) * 0.1
    # float64: the per-particle sums' order and the library's log differ in the last bits; float32: the
    # same round-off, grown over the run (2e-5 as for the structured paths, tests/test_structured.py)
    assert_records_close(kernel, general, 1e-12 if dtype == jnp.float64 else 2e-5)


@pytest.mark.parametrize("case,law", [("hex-periodic", HERTZ),
                                      pytest.param("hex-periodic", SMOOTHED, marks=pytest.mark.slow),  # 52 s
                                      pytest.param("hcp-free", PLASTIC, marks=pytest.mark.slow)])  # 75 s
def test_kernel_gives_the_bond_table_gradient(case, law):
    scene = _scene(case, law)
    dt = gcjax.default_time_step(scene)
    m0 = scene.particle_material()

    def loss(kernel):
        run = gcjax.make_rollout(scene, steps=100, dt=dt, observe=gcjax.Observe(energy=True), kernel=kernel)

        def value(e, rho, y):
            out = run(dataclasses.replace(m0, youngs_modulus=e, density=rho, yield_stress=y))
            return jnp.sum(out.velocity ** 2) + out.energy[-1, 2]
        return value

    args = (jnp.asarray(m0.youngs_modulus), jnp.asarray(m0.density), jnp.asarray(m0.yield_stress))
    kernel, general = (jax.jit(jax.grad(loss(k), argnums=(0, 1, 2)))(*args) for k in (True, False))
    for name, a, b in zip(("youngs_modulus", "density", "yield_stress"), kernel, general):
        assert np.all(np.isfinite(np.asarray(a))), name
        assert name == "yield_stress" and law.kind == "hertz" or float(jnp.max(jnp.abs(b))) > 0, name
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(b))), err_msg=name)


def test_without_history_or_peaks_the_first_bond_pass_gives_the_overlaps():
    """Hertz with lean observers (no history, no in-step peaks): the step takes its overlaps from the first RK4
    stage's bond pass, with no kinematics pass; the records (energies, frames, the guard's largest overlap ratio)
    equal the bond table's (its gradient: the slow test below)."""
    scene = _scene("hex-periodic", HERTZ)
    dt = gcjax.default_time_step(scene)
    lean = gcjax.Observe(peak_force=False, peak_speed=False, energy=True, frames_every=40)
    m0 = scene.particle_material()
    runs = {k: gcjax.make_rollout(scene, steps=200, dt=dt, observe=lean, kernel=k) for k in (True, False)}
    calls = str(jax.make_jaxpr(runs[True])(m0))
    assert "gcjax_hertz" in calls and "gcjax_kinematics" not in calls
    kernel, general = (jax.jit(run)(m0) for run in runs.values())
    assert float(general.peak_overlap_ratio) > 0.01
    assert_records_close(kernel, general, 1e-12)


@pytest.mark.slow  # 10-15 s; the default set has the records above (session 34 split it off for the 5 minutes)
def test_without_history_or_peaks_the_first_bond_pass_gives_the_bond_table_gradient():
    """The gradient through the step of the test above (Hertz, lean observers: the overlaps from the first RK4
    stage's bond pass) equals the bond table's."""
    scene = _scene("hex-periodic", HERTZ)
    dt = gcjax.default_time_step(scene)
    lean = gcjax.Observe(peak_force=False, peak_speed=False, energy=True, frames_every=40)
    m0 = scene.particle_material()
    runs = {k: gcjax.make_rollout(scene, steps=200, dt=dt, observe=lean, kernel=k) for k in (True, False)}

    def loss(run):
        return lambda e: jnp.sum(run(dataclasses.replace(m0, youngs_modulus=e)).velocity ** 2)

    kernel, general = (jax.jit(jax.grad(loss(run)))(jnp.asarray(m0.youngs_modulus)) for run in runs.values())
    assert float(jnp.max(jnp.abs(general))) > 0
    np.testing.assert_allclose(kernel, general, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(general))))


@pytest.mark.parametrize("law,expected", [(PLASTIC, {"gcjax_plastic_law": 5, "gcjax_history": 2}),
                                           (SMOOTHED, {"gcjax_smoothed_law": 5, "gcjax_history": 2})],
                         ids=["exact", "smoothed"])
def test_the_sphere_flat_contacts_take_the_kernel_law(law, expected):
    """On the kernel the sphere-flat contacts' law runs on the kernel's law pass (a call a stage and one for the
    frames' forces), their history on a second history call a step (the smoothed law's, like its law, with its
    reverse pass in C++; the bonds' smoothed law stays in JAX, vectorised). The records equal
    the bond table's (the JAX law throughout): an impactor on a free-sided HCP sample whose tip and base contacts
    load beyond first yield (checked)."""
    scene = _scene("hcp-free", law)
    dt = gcjax.default_time_step(scene)
    m0 = scene.particle_material()
    runs = {k: gcjax.make_rollout(scene, steps=400, dt=dt, observe=OBSERVE, structured=False, kernel=k)
            for k in (True, False)}
    kernel_calls, jax_calls = (str(jax.make_jaxpr(run)(m0)) for run in runs.values())
    for name, count in expected.items():
        assert kernel_calls.count(name) == count and name not in jax_calls, name
    kernel, general = (jax.jit(run)(m0) for run in runs.values())
    wall = _parameters(*_prepare(scene, 400, dt, OBSERVE, jnp.float64, "auto")[:2], m0)[1]
    assert np.sum(np.asarray(general.history[2]) > np.asarray(wall.delta_y)) >= 2  # tip and base contacts yielded
    assert_records_close(kernel, general, 1e-12)


@pytest.mark.parametrize("dtype,tolerance", [(jnp.float64, 1e-10), (jnp.float32, 2e-3)], ids=["f64", "f32"])
def test_the_smoothed_law_kernel_equals_the_jax_law(dtype, tolerance):
    """gcjax._kernel.smoothed_law (C++, its reverse pass too; or only its reverse pass) against
    gcjax._contact.contact_force with smoothing: the
    forces and the cotangents of the overlaps, of every contact parameter and of the history, for overlaps across
    every branch and blend (none, a far precursor, Hertz, the blends at delta_y, delta_p and delta_max, the
    transition and linear branches, unloading; a history below the switch floor), two pairs of materials. Tolerance
    relative to each array's largest entry: 1e-10 in float64, 2e-3 in float32 (measured 4.8e-13 and 5.2e-4, the
    switch points' cotangents: within a blend the two branches, which meet at its centre, differ by little, and that
    difference carries the last-bit differences of glibc's and XLA's logarithms; the forces 1.8e-16 and 9.4e-8)."""
    law = gcjax.ContactLaw(smoothing=0.02)
    pairs = [gcjax.contact_parameters(STEEL, STEEL, R, R),
             gcjax.contact_parameters(STEEL, gcjax.material("al2017"), R, 1.2 * R)]
    delta_y, delta_p = float(pairs[0].delta_y), float(pairs[0].delta_p)
    # within the blends, off their centres: at delta_y and delta_p the branches meet (the law is continuous there), so
    # their difference, and the switch point's cotangent, is round-off at the centre
    inside = np.array([0.992, 0.996, 1.003, 1.007])
    delta = np.concatenate([[-1e-6, 0.0, 1e-300, 1e-20], np.linspace(0.01, 1.5, 40) * delta_y, inside * delta_y,
                            np.linspace(0.8, 1.2, 8) * delta_p, inside * delta_p, np.linspace(1.1, 3.0, 10) * delta_p])
    count = np.arange(delta.size)
    bond = jax.tree_util.tree_map(lambda a, b: jnp.where(count % 2 == 0, a, b), *pairs)
    # no history (the switch at its floor), a history just beyond the overlap (unloading), one below it (loading)
    delta_max = np.where(count % 3 == 0, 0.0, delta * np.where(count % 3 == 1, 1.003, 0.9))
    curve = unloading_curve(jnp.asarray(delta_max), loading_force(jnp.asarray(delta_max), bond, smoothing=0.02), bond)
    arguments = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), (jnp.asarray(delta), bond, delta_max, curve))

    def reference(delta, bond, delta_max, curve):
        return gcjax.contact_force(delta, delta_max, None, bond, law, curve=curve)

    general, pull_general = jax.vjp(jax.jit(reference), *arguments)
    assert float(jnp.max(jnp.abs(general))) > 0
    cotangent = jnp.asarray(np.random.default_rng(1).normal(size=delta.size), dtype)
    expected = pull_general(cotangent)
    assert float(jnp.max(jnp.abs(expected[0]))) > 0 and float(jnp.max(jnp.abs(expected[2]))) > 0
    # both in C++ (the bond table's sphere-flat contacts), and the reference with the C++ reverse pass (the slices')
    for name, kernel in (("kernel", _kernel.smoothed_law(0.02)), ("reverse", _kernel.smoothed_law(0.02, reference))):
        forces, pull = jax.vjp(jax.jit(kernel), *arguments)
        _assert_trees_close(forces, general, tolerance, f"{name} forces")
        _assert_trees_close(pull(cotangent), expected, tolerance, f"{name} reverse")


@pytest.mark.parametrize("law,energy,guard,dtype,tolerance", [  # 8-13 s each: the default run keeps the first
    (SMOOTHED, True, True, jnp.float64, 1e-12), (PLASTIC, True, True, jnp.float64, 1e-12),
    pytest.param(SMOOTHED, False, False, jnp.float64, 1e-12, marks=pytest.mark.slow),
    pytest.param(SMOOTHED, True, True, jnp.float32, 1e-4, marks=pytest.mark.slow)],
                         ids=["smoothed", "exact", "smoothed-plain", "smoothed-f32"])
def test_the_history_kernel_and_its_reverse_pass_equal_the_jax_reference(law, energy, guard, dtype, tolerance):
    """gcjax._kernel.grown_history, the smoothed and the exact law (the in-step Hermite peaks, the history grown to
    them on the loading curve, each yielded bond's unloading curve and plastic work; and its C++ reverse pass)
    against jax.vjp of its pure-JAX reference, at random histories and (overlap, rate) pairs at both ends of the
    step (interior and end peaks; bonds that grow below and beyond first yield, and bonds that do not grow), at the
    first step and later ones: every output, and the cotangents of every input, the step dt and every contact
    parameter. A parameter's cotangent is compared as its relative sensitivity, bar_p * p, against the largest
    one (the switch points': their true derivative is ~0, the loading curve being continuous there, so they are
    round-off of the other terms' size); tolerance 1e-12 (float64; measured 1e-15), 1e-4 (float32)."""
    law = dataclasses.replace(law, energy_guard=guard)
    scene = _scene("hcp-free", law)
    static, arrays = _prepare(scene, 10, 1e-8, gcjax.Observe(energy=energy), dtype, "none", structured=False)
    bond = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), _parameters(static, arrays,
                                                                                  scene.particle_material())[0])
    b, rng, dt = static.n_bonds, np.random.default_rng(5), 2e-8
    delta_p, delta_y = np.asarray(bond.delta_p, float), np.asarray(bond.delta_y, float)
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    delta_max = cast(rng.uniform(0, 2.0, b) * delta_p * (rng.uniform(size=b) < 0.7))
    force_max = loading_force(delta_max, bond, smoothing=law.smoothing)
    k_un, delta_r, work = _curve_and_dissipation(delta_max, force_max, bond, energy_guard=guard)
    last = rng.uniform(-0.2, 2.5, b) * delta_p
    samples = (cast(last + rng.normal(0, 0.3, b) * delta_p), cast(rng.normal(0, 1, b) * delta_p / dt),
               cast(last), cast(rng.normal(0, 1, b) * delta_p / dt))  # (overlap, rate) now, then at the start
    kernel = _kernel_history(static)

    def reference(now, last, started, dt, bond, delta_max, force_max, curve, dissipated):
        peak = _hermite_step_peak(*last, *now, started, dt)[0]
        return (peak, *_grown_bond_history(static, bond, peak, delta_max, force_max, curve, dissipated, energy),
                tuple(now))  # the next step's start samples, which the kernel writes over ``last``

    for started in (0, 1):
        def bound(f):
            return lambda now, last, dt, *rest: f(now, last, jnp.int32(started), dt, *rest)

        inputs = (samples[:2], samples[2:], cast(dt), bond, delta_max, force_max, (k_un, delta_r),
                  work if energy else None)
        (out, pull), (expected, pull_expected) = (jax.vjp(jax.jit(bound(f)), *inputs) for f in (kernel, reference))
        grew = (np.asarray(expected[1]) > np.asarray(delta_max)) & (np.asarray(expected[1]) > delta_y)
        assert np.sum(grew) > b // 4 and np.sum(~grew & (np.asarray(delta_max) > delta_y)) > b // 4
        _assert_trees_close(out, expected, tolerance, f"forward, started {started}")
        cotangent = jax.tree_util.tree_map(lambda x: cast(rng.normal(size=x.shape)), expected)
        bars, bars_expected = pull(cotangent), pull_expected(cotangent)
        _assert_trees_close((*bars[:3], *bars[4:]), (*bars_expected[:3], *bars_expected[4:]), tolerance,
                            f"reverse, started {started}")
        sensitivity = [np.asarray(g, float) * np.asarray(p, float) for g, p in ((bars[3], bond),
                                                                                 (bars_expected[3], bond))
                       for g, p in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(p))]
        n = len(sensitivity) // 2
        largest = max(np.max(np.abs(x)) for x in sensitivity[n:])
        assert largest > 0
        for name, x, y in zip(bond._fields, sensitivity[:n], sensitivity[n:]):
            np.testing.assert_allclose(x, y, rtol=0, atol=tolerance * largest, err_msg=f"{name}, started {started}")


@pytest.mark.slow  # 19 s
def test_kernel_under_vmap_equals_the_bond_table():
    scene = _scene("hcp-free", PLASTIC)
    dt = gcjax.default_time_step(scene)
    m0 = scene.particle_material()
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, 1.3 * x]), m0)
    runs = [jax.jit(jax.vmap(gcjax.make_rollout(scene, steps=200, dt=dt, kernel=k))) for k in (True, False)]
    kernel, general = (run(batch) for run in runs)
    assert_records_close(kernel, general, 1e-12)
    assert float(jnp.max(jnp.abs(kernel.displacement[0] - kernel.displacement[1]))) > 0  # two different runs


def test_the_kernel_is_chosen_where_it_applies_and_refused_with_the_reason():
    def chosen(scene, kernel=None, **kw):
        static = _prepare(scene, 10, 1e-8, gcjax.Observe(), jnp.float64, "none", **kw)[0]
        return _kernel_choice(scene, static, kernel)

    # (the bond pass on the bond table, the plastic law on the slices)
    crystal = gcjax.hcp(3, 4, 4)
    assert chosen(gcjax.make_scene(crystal, "ss302")) == (True, False)
    assert chosen(gcjax.make_scene(crystal, "ss302"), kernel=False) == (False, False)
    assert chosen(gcjax.make_scene(gcjax.chain(8), "ss302")) == (False, True)  # the axial slices
    hertz_chain = gcjax.make_scene(gcjax.chain(8), "ss302", law=gcjax.ContactLaw(kind="hertz"))
    for scene, reason in ((gcjax.make_scene(crystal, "ss302", friction=gcjax.Friction(0.3)), "friction"),
                          (gcjax.make_scene(crystal, "ss302", law=gcjax.ContactLaw(rate_dependent=True)),
                           "rate-dependent"),
                          (gcjax.make_scene(crystal, "ss302", neighbour_list=gcjax.NeighbourList()), "neighbour list"),
                          (hertz_chain, "Hertz law on the structured")):
        assert chosen(scene) == (False, False)
        with pytest.raises(ValueError, match=reason):
            chosen(scene, kernel=True)


@pytest.mark.parametrize("variable,value,reason", [("GCJAX_KERNEL", "0", "GCJAX_KERNEL=0"),
                                                   ("GCJAX_KERNEL_CACHE", "/proc/gcjax-kernels", "Error"),
                                                   ("CXX", "false", "the build failed")])
def test_kernel_off_or_unbuildable_falls_back_to_jax(variable, value, reason, tmp_path):
    code = ("import gcjax, gcjax._kernel as k, pytest\n"
            f"assert not k.available() and {reason!r} in k.status(), k.status()\n"
            "scene = gcjax.make_scene(gcjax.hcp(3, 4, 4), 'ss302')\n"
            "assert gcjax.make_rollout(scene, steps=5, dt=1e-8) is not None\n"
            "with pytest.raises(ValueError, match='not available'):\n"
            "    gcjax.make_rollout(scene, steps=5, dt=1e-8, kernel=True)\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu", GCJAX_KERNEL_CACHE=str(tmp_path))
    env[variable] = value
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert variable == "GCJAX_KERNEL_CACHE" or not any(tmp_path.iterdir())  # a failed build leaves nothing behind


def _checkpoint_scene(law):
    lattice = gcjax.hexagonal(6, 4)
    return gcjax.make_scene(lattice, ["ss440c", "brass260"], np.arange(lattice.n_particles) % 2, law=law,
                            flats=[gcjax.base_flat(lattice)], loads=[gcjax.wave_drive(lattice, 2 * FP, duration=15e-6)])


# the JAX path and the kernel with the smoothed law (in JAX between its passes) and the kernel with the exact law
# (in C++); "auto"'s measured choice on each
CHECKPOINT_PATHS = [(SMOOTHED, False, "step"), (SMOOTHED, True, "step"), (PLASTIC, True, "none")]


def test_checkpoint_auto_is_step_unless_the_kernel_runs_the_law():
    """And ``run.path`` names the path each scene takes: the kernel by default for either law."""
    for law, kernel, auto in CHECKPOINT_PATHS:
        scene = _checkpoint_scene(law)
        for scheme, resolved in (("auto", auto), ("none", "none"), ("step", "step"), ("sqrt", "sqrt")):
            run = gcjax.make_rollout(scene, steps=4, dt=1e-8, checkpoint=scheme, kernel=kernel)
            assert run.checkpoint == resolved
            assert run.path == ("compiled bond kernel" if kernel else "bond table")
        assert gcjax.make_rollout(scene, steps=4, dt=1e-8).checkpoint == "step" if law.smoothing else "none"
        assert gcjax.make_rollout(scene, steps=4, dt=1e-8).path == "compiled bond kernel"
    chain = gcjax.chain(8)
    along_z = gcjax.make_scene(chain, "ss440c", loads=[gcjax.wave_drive(chain, FP)])
    assert gcjax.make_rollout(along_z, steps=4, dt=1e-8).path == "axial slices, compiled step"
    on_a_base = gcjax.make_scene(chain, "ss440c", loads=[gcjax.wave_drive(chain, FP)], flats=[gcjax.base_flat(chain)])
    assert gcjax.make_rollout(on_a_base, steps=4, dt=1e-8).path == "axial slices, compiled plastic law"
    assert gcjax.make_rollout(along_z, steps=4, dt=1e-8, kernel=False).path == "axial slices"
    assert gcjax.make_rollout(along_z, steps=4, dt=1e-8, structured=False, kernel=False).path == "bond table"
    with pytest.raises(ValueError, match="checkpoint: got 'steps'; use 'auto'"):
        gcjax.make_rollout(scene, steps=4, dt=1e-8, checkpoint="steps")


def test_a_step_recomputed_in_reverse_keeps_the_kernels_force_passes():
    """With ``"step"`` the backward pass recomputes each step from its state but keeps the kernel's force passes
    (``_kept_in_reverse``): the gradient's program calls the push pass as often as the forward's (once per RK4
    stage; 8 when the recomputation ran them again) beside its reverse passes. (Lowered, not compiled: the
    gradients of every scheme are compared in the slow test below.)"""
    scene = _checkpoint_scene(SMOOTHED)
    dt = gcjax.default_time_step(scene)
    m0 = scene.particle_material()
    e = jnp.asarray(m0.youngs_modulus)

    def loss(scheme):
        run = gcjax.make_rollout(scene, steps=16, dt=dt, observe=gcjax.Observe(flat_force=True), checkpoint=scheme,
                                 kernel=True)
        return lambda e: jnp.sum(run(dataclasses.replace(m0, youngs_modulus=e)).flat_force ** 2)

    def push_calls(f):
        return jax.jit(f).lower(e).as_text().count("@gcjax_push_f64(")

    assert push_calls(loss("step")) == 4
    assert push_calls(jax.grad(loss("step"))) == 4


@pytest.mark.slow  # 80 s: six gradient compiles
def test_every_checkpoint_scheme_gives_one_gradient_on_both_paths():
    """Whatever each scheme stores (``"sqrt"`` recomputes each step inside its blocks on the JAX path only),
    the gradient is the same to 1e-10 on the JAX path and on the kernel."""
    for law, kernel, _ in CHECKPOINT_PATHS:
        scene = _checkpoint_scene(law)
        dt = gcjax.default_time_step(scene)
        m0 = scene.particle_material()
        gradients = {}
        for scheme in ("none", "step", "sqrt"):
            run = gcjax.make_rollout(scene, steps=64, dt=dt, observe=gcjax.Observe(flat_force=True),
                                     checkpoint=scheme, kernel=kernel)
            loss = lambda e, run=run: jnp.sum(run(dataclasses.replace(m0, youngs_modulus=e)).flat_force ** 2)
            gradients[scheme] = np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(m0.youngs_modulus)))
        reference = gradients["none"]
        assert np.all(np.isfinite(reference)) and np.max(np.abs(reference)) > 0
        for scheme, gradient in gradients.items():
            np.testing.assert_allclose(gradient, reference, rtol=1e-10, atol=1e-12 * np.max(np.abs(reference)),
                                       err_msg=f"{law}, {scheme}")


def _free_crystal(case, law):
    """Bond-table scenes without flats, whose whole RK4 step the kernel runs (gcjax._kernel.table_rk4_step): the
    wave drive on a periodic HCP crystal with a random two-material layout ("hcp-drive"), and an oblique striker
    layer on a free-sided hexagonal crystal ("hex-striker")."""
    if case == "hcp-drive":
        lattice = gcjax.hcp(4, 4, 4)
        layout = np.random.default_rng(5).integers(0, 2, lattice.n_particles)
        return gcjax.make_scene(lattice, ["ss302", "brass260"], layout, law=law,
                                loads=[gcjax.wave_drive(lattice, 2 * FP, duration=15e-6)])
    lattice = gcjax.hexagonal(6, 8, periodic=False)
    velocity = np.zeros((lattice.n_particles, 3))
    velocity[lattice.layer == 0] = (0.3, 0.0, -2.0)
    return gcjax.make_scene(lattice, ["ss440c", "al2017"], lattice.layer % 2, law=law, velocity=velocity)


def _table_step_runs(scene, monkeypatch, **options):
    """The rollouts of ``scene`` on the compiled table step, on the bond pass a stage (the step without it) and on the
    pure-JAX bond table, each ``jax.jit``-ed."""
    fused = gcjax.make_rollout(scene, kernel=True, **options)
    with monkeypatch.context() as patch:
        patch.setattr(gcjax._rollout, "TABLE_STEP_BONDS", 0)
        staged = gcjax.make_rollout(scene, kernel=True, **options)
    general = gcjax.make_rollout(scene, kernel=False, structured=False, **options)
    assert (fused.path, staged.path, general.path) == ("compiled bond kernel, compiled step", "compiled bond kernel",
                                                       "bond table")
    return [jax.jit(run) for run in (fused, staged, general)]


@pytest.mark.parametrize("case,law,dtype", [("hcp-drive", PLASTIC, jnp.float64), ("hex-striker", HERTZ, jnp.float64),
                                            pytest.param("hex-striker", PLASTIC, jnp.float32, marks=pytest.mark.slow),
                                            ("hcp-drive", HERTZ, jnp.float32)],
                         ids=["hcp-plastic-f64", "hex-hertz-f64", "hex-plastic-f32", "hcp-hertz-f32"])
def test_the_compiled_table_step_equals_the_bond_pass_and_the_bond_table(case, law, dtype, monkeypatch):
    """A bond-table scene without flats runs each RK4 step as one kernel call; its records (observers fed the call's
    first stage, the history, the final state) equal the kernel's bond pass a stage and the pure-JAX bond table's to
    1e-12 (float64) or 2e-5 (float32) of each field's largest value (XLA reassociates the RK4 sums' constants
    differently from one program to the next: equal to round-off, not bit for bit)."""
    scene = _free_crystal(case, law)
    runs = _table_step_runs(scene, monkeypatch, steps=300, dt=gcjax.default_time_step(scene), observe=OBSERVE,
                            dtype=dtype)
    fused, staged, general = (run(scene.particle_material()) for run in runs)
    assert [int(r.error[1]) for r in (fused, staged, general)] == [0, 0, 0]
    assert float(jnp.max(jnp.abs(general.velocity[:, 2] - general.velocity[0, 2]))) > 0  # the wave moved them
    if law.has_history and dtype == jnp.float64:  # the plastic branches were reached
        assert float(jnp.max(general.history[0])) > float(gcjax.contact_parameters(
            gcjax.material("ss302"), gcjax.material("brass260"), R, R).delta_y)
    for reference in (staged, general):
        assert_records_close(fused, reference, 1e-12 if dtype == jnp.float64 else 2e-5)


def test_the_compiled_table_step_stops_where_the_bond_pass_stops(monkeypatch):
    """The guards of a run on the compiled table step (fed its first stage and its new state) stop it at the same
    step, with the same code and particle or bond, as the bond pass a stage, holding the same state and peak
    overlap ratio (to 1e-12): an overlap beyond the law's range (a 400 m/s striker), a kinetic energy above the
    bound (dt 1e4 x the stability limit; and with a load, whose work the bound counts: the kernel's candidates are
    those of the step the guard stops at, gcjax._bonds.cc Measures::may_stop) and a non-finite state (a NaN Young's
    modulus)."""
    drive = gcjax.hcp(4, 4, 4)  # driven (no striker), unstable at 20 x the stability limit
    loaded = gcjax.make_scene(drive, "ss302", law=PLASTIC, loads=[gcjax.wave_drive(drive, 2 * FP)])
    for speed, factor, code, scene in ((400.0, 1 / 20, 2, None), (1.0, 1e4, 4, None), (1.0, 1 / 20, 1, None),
                                       (0.0, 20.0, 4, loaded)):
        if scene is None:
            scene = _free_crystal("hex-striker", PLASTIC)
            scene = dataclasses.replace(scene, velocity=np.asarray(scene.velocity) * speed / 2.0)
        mat = scene.particle_material()
        if code == 1:
            mat = dataclasses.replace(mat, youngs_modulus=jnp.asarray(mat.youngs_modulus).at[30].set(jnp.nan))
        fused, staged, _ = _table_step_runs(scene, monkeypatch, steps=300,
                                            dt=gcjax.stability_limit(scene) * factor)
        fast, slow = fused(mat), staged(mat)
        assert np.asarray(fast.error).tolist() == np.asarray(slow.error).tolist()
        assert int(slow.error[1]) == code and int(slow.error[0]) > 0
        np.testing.assert_allclose(float(fast.peak_overlap_ratio), float(slow.peak_overlap_ratio), rtol=1e-12)
        np.testing.assert_allclose(fast.displacement, slow.displacement, rtol=0,
                                   atol=1e-12 * float(jnp.max(jnp.abs(slow.displacement))))


@pytest.mark.parametrize("law", [HERTZ, pytest.param(PLASTIC, marks=pytest.mark.slow)], ids=["hertz", "plastic"])
def test_the_compiled_table_steps_gradient_and_batch_are_the_bond_pass_steps(law, monkeypatch):
    """The compiled table step's reverse pass is its reference's (the bond pass a stage, custom_vjp): the gradient of
    the final speeds in Young's modulus and density equals the step without it to 1e-10 of its largest entry; a
    vmapped batch of two layouts equals the runs one by one to 1e-12."""
    scene = _free_crystal("hcp-drive", law)
    m0 = scene.particle_material()
    fused, staged, _ = _table_step_runs(scene, monkeypatch, steps=120, dt=gcjax.default_time_step(scene),
                                        observe=gcjax.Observe(energy=True))

    def loss(run):
        return lambda e, rho: jnp.sum(run(dataclasses.replace(m0, youngs_modulus=e, density=rho)).velocity ** 2)

    args = (jnp.asarray(m0.youngs_modulus), jnp.asarray(m0.density))
    fast, slow = (jax.jit(jax.grad(loss(run), argnums=(0, 1)))(*args) for run in (fused, staged))
    for a, b in zip(fast, slow):
        assert float(jnp.max(jnp.abs(b))) > 0
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(b))))
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, 1.2 * x]), m0)
    together = jax.jit(jax.vmap(fused))(batch)
    for k in range(2):
        alone = fused(jax.tree_util.tree_map(lambda x: x[k], batch))
        assert_records_close(jax.tree_util.tree_map(lambda x: x[k], together), alone, 1e-12)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32], ids=["f64", "f32"])
def test_the_compiled_table_steps_guard_measures_equal_their_definitions(dtype):
    """The table step's guard measures (gcjax._kernel.table_rk4_step), against NumPy on its own inputs and outputs:
    the largest max(0, delta / limit) over the bonds at the step's start, exactly in float64 (1e-6 relative in
    float32), the new state's kinetic energy sum(0.5 m |v|^2) to 1e-12 (float64) or 1e-5 (float32) relative (summed
    over the 3N components in eight lanes) and a load's work sum F (u_new - u) to 1e-12 (1e-5) of the sum of its
    terms' sizes; NaN where a displacement is. Where the step stops the run (here its energy above the bound 0) the
    offender's candidates (the bond of the largest ratio, the first non-finite particle, the particle of most kinetic
    energy: NumPy's argmax of the state the step reached) and the state frozen; zeros and the state moved below it."""
    lattice = gcjax.hcp(3, 3, 4)
    scene = gcjax.make_scene(lattice, "ss440c", law=HERTZ)
    static, arrays = _prepare(scene, 10, 1e-8, gcjax.Observe(), dtype, "none")
    static = dataclasses.replace(static, kernel=True)
    step = jax.jit(_kernel.table_rk4_step("hertz", arrays, None, kinetic_bound=1.1))
    bond = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), _parameters(static, arrays,
                                                                               scene.particle_material())[0])
    rng = np.random.default_rng(1)
    n, b = lattice.n_particles, int(arrays["bond_i"].shape[0])
    mass = jnp.asarray(rng.uniform(1e-3, 2e-3, n), dtype)
    limit = jnp.asarray(rng.uniform(0.5e-6, 1.5e-6, b), dtype)
    u = jnp.asarray(rng.uniform(-3e-7, 3e-7, (n, 3)), dtype)
    v = jnp.asarray(rng.uniform(-1.0, 1.0, (n, 3)), dtype)
    load = jnp.asarray(rng.uniform(-50.0, 50.0, (n, 3)), dtype)

    def call(u, bound, load=None):
        return step(u, v, bond, None, (), load, mass, jnp.asarray(1e-8, dtype), limit, bound / 1.1, 0.0,
                    jnp.array([-1, 0, -1], jnp.int32))

    (_, _, delta), frozen, (ratio, kinetic, candidates, _) = call(u, 0.0)
    _, (u_new, v_new), (_, moved_kinetic, none, _) = call(u, 1e30)
    assert float(jnp.max(delta)) > 0 and float(ratio) <= 1.0  # some bonds overlap, within their limits
    assert np.asarray(none).tolist() == [0, 0, 0] and not np.array_equal(v_new, v)  # no stop: moved
    np.testing.assert_array_equal(frozen[0], u)
    np.testing.assert_array_equal(frozen[1], v)
    expected = max(0.0, float(np.max(np.asarray(delta, np.float64) / np.asarray(limit, np.float64))))
    np.testing.assert_allclose(float(ratio), expected, rtol=0 if dtype == jnp.float64 else 1e-6)
    energy = float(np.sum(0.5 * np.asarray(mass, np.float64)[:, None] * np.asarray(v_new, np.float64) ** 2))
    np.testing.assert_allclose(float(kinetic), energy, rtol=1e-12 if dtype == jnp.float64 else 1e-5)
    assert float(kinetic) == float(moved_kinetic)
    hottest = np.argmax(np.asarray(0.5 * mass * jnp.sum(v_new ** 2, axis=-1)))
    assert np.asarray(candidates).tolist() == [int(np.argmax(np.asarray(delta / limit))), 0, int(hottest)]
    (loaded_u, _), (_, _, _, work) = call(u, 1e30, load)[1:]
    terms = np.asarray(load, np.float64) * (np.asarray(loaded_u, np.float64) - np.asarray(u, np.float64))
    np.testing.assert_allclose(float(work), terms.sum(), rtol=0,
                               atol=(1e-12 if dtype == jnp.float64 else 1e-5) * np.abs(terms).sum())
    # a NaN displacement: the energy NaN, a stop, the state frozen (the first non-finite particle, the offender here,
    # is checked against the bond pass's in test_the_compiled_table_step_stops_where_the_bond_pass_stops)
    poisoned = call(u.at[4, 1].set(jnp.nan), 1e30)
    assert np.isnan(float(poisoned[2][1]))
    np.testing.assert_array_equal(poisoned[1][1], v)


def test_the_table_step_is_chosen_for_scenes_without_flats_up_to_its_bond_count():
    """The compiled table step where it applies and pays (gcjax._rollout._fused_table): a small crystal without
    flats, Hertz or the exact law; not with a flat, the smoothed law, or more than TABLE_STEP_BONDS bonds (the 960-
    sphere HCP crystal, 5760, whose bond pass a stage measured faster)."""
    def path(lattice, law=PLASTIC, **options):
        scene = gcjax.make_scene(lattice, "ss302", law=law, loads=[gcjax.wave_drive(lattice, FP)], **options)
        return gcjax.make_rollout(scene, steps=8, dt=1e-8).path

    small, large = gcjax.hcp(4, 4, 4), gcjax.hcp(12, 10, 8)
    assert path(small) == path(small, HERTZ) == "compiled bond kernel, compiled step"
    assert path(small, flats=[gcjax.base_flat(small)]) == path(small, SMOOTHED) == "compiled bond kernel"
    assert len(gcjax._lattice.find_bonds(large.positions, large.radius, large.periodic, large.box)[0]) > \
        gcjax._rollout.TABLE_STEP_BONDS
    assert path(large) == "compiled bond kernel"


@pytest.mark.slow  # ~25 s: three gradient compiles
def test_every_checkpoint_scheme_gives_one_gradient_on_the_table_step():
    """"none", "step" and "sqrt" (121 steps, 11 blocks of 11) give one gradient through the compiled table step
    (its custom_vjp inside jax.checkpoint and the named first-stage results), to 1e-12 of its largest entry."""
    scene = _free_crystal("hcp-drive", PLASTIC)
    m0 = scene.particle_material()
    gradients = []
    for scheme in ("none", "step", "sqrt"):
        run = gcjax.make_rollout(scene, steps=121, dt=gcjax.default_time_step(scene), checkpoint=scheme,
                                 observe=gcjax.Observe(energy=True))
        assert run.path == "compiled bond kernel, compiled step" and run.steps == 121
        loss = functools.partial(_final_speeds_squared, run, m0)
        gradients.append(jax.jit(jax.grad(loss))(jnp.asarray(m0.youngs_modulus)))
    assert float(jnp.max(jnp.abs(gradients[0]))) > 0
    for other in gradients[1:]:
        np.testing.assert_allclose(other, gradients[0], rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(gradients[0]))))


def _final_speeds_squared(run, m0, youngs_modulus):
    return jnp.sum(run(dataclasses.replace(m0, youngs_modulus=youngs_modulus)).velocity ** 2)


def test_a_kernel_variant_is_checked_before_it_is_built(tmp_path):
    """load_variant names the field and the fix for a missing source or a prefix that would replace gcjax's
    handlers, before any build, and gives the compiler's errors for a source that does not build; variant() routes
    the calls traced inside it and restores gcjax's on the way out, also when the body raises."""
    with pytest.raises(ValueError, match="kernel variant source: .*not a file"):
        _kernel.load_variant(tmp_path / "missing.cc")
    with pytest.raises(ValueError, match="kernel variant prefix: got 'gcjax'"):
        _kernel.load_variant(_kernel.SOURCE, prefix="gcjax")
    with pytest.raises(ValueError, match="kernel variant prefix: got 'a-b'"):
        _kernel.load_variant(_kernel.SOURCE, prefix="a-b")
    broken = tmp_path / "broken.cc"
    broken.write_text("this is not C++;\n")
    with pytest.raises(ValueError, match="broken.cc' does not build: .*error"):
        _kernel.load_variant(broken)
    with pytest.raises(KeyError):
        with _kernel.variant("mine"):
            assert _kernel._target("history", jnp.float32) == "mine_history_f32"
            raise KeyError("inside")
    assert _kernel._target("history", jnp.float64) == "gcjax_history_f64"


@pytest.mark.slow  # ~40 s: a build of the changed library and eight programs
def test_a_kernel_variant_runs_beside_the_kernel_in_one_process(tmp_path):
    """gcjax bench --kernel-variant: an unchanged copy of the source (the kernel's own library, registered under a
    second prefix) gives the same bits in every scene; a copy whose bond normals take one division, d (1 / |d|),
    instead of d / |d| differs from it by round-off alone (at most 1e-11 of the largest final displacement or
    velocity), in every scene, as every scene's step pushes through that pass; each row times both."""
    from gcjax._bench import kernel_variant

    text = _kernel.SOURCE.read_text()
    same = tmp_path / "same.cc"
    same.write_text(text)
    old = "nx[k] = g.x / g.dist;\n        ny[k] = g.y / g.dist;\n        nz[k] = g.z / g.dist;"
    assert text.count(old) == 1, "the bond pass's normals changed: update this test's variant"
    changed = tmp_path / "one_division.cc"
    changed.write_text(text.replace(old, "const T inverse = T(1) / g.dist;\n        nx[k] = g.x * inverse;\n"
                                         "        ny[k] = g.y * inverse;\n        nz[k] = g.z * inverse;"))
    for source, prefix in ((same, "gcjaxsame"), (changed, "gcjaxdivision")):
        rows = kernel_variant(source, quick=True, rounds=1, prefix=prefix)
        assert len(rows) == 4 and all(row["ratio"] > 0 and math.isfinite(row["ratio"]) for row in rows)
        differences = [row["max_relative_difference"] for row in rows]
        if source is same:
            assert differences == [0.0] * 4
        else:
            assert all(0 < d < 1e-11 for d in differences), differences


def _history_step_runs(scene, monkeypatch, **options):
    """``scene``'s rollouts on the compiled table or chain step that grows the history in its first stage and on the
    three calls it replaces (kinematics, history, step), each ``jax.jit``-ed, with their step's thunks."""
    chain = scene.lattice.dimension == 1
    path, handler = ("axial slices, compiled step", "chain") if chain else ("compiled bond kernel, compiled step",
                                                                           "table")
    runs = []
    for fused in (True, False):
        with monkeypatch.context() as patch:
            patch.setattr(gcjax._rollout, "HISTORY_STEP", fused)
            run = gcjax.make_rollout(scene, kernel=None if chain else True, **options)
            assert run.path == path
            compiled = jax.jit(run).lower(scene.particle_material()).compile()
        assert (f"gcjax_{handler}_history_rk4" in compiled.as_text()) == fused
        runs.append((compiled, _bench._step_thunks(compiled)))
    return runs


def _plastic_chain(case):
    """Collinear chains whose whole plastic RK4 step the kernel runs (gcjax._kernel.chain_history_rk4_step): a
    two-material chain struck at 3 m/s ("chain-striker"), and one under the wave drive ("chain-drive")."""
    lattice = gcjax.chain(80)
    layout = np.random.default_rng(7).integers(0, 2, lattice.n_particles)
    if case == "chain-drive":
        return gcjax.make_scene(lattice, ["ss302", "brass260"], layout, law=PLASTIC,
                                loads=[gcjax.wave_drive(lattice, 2 * FP, duration=15e-6)])
    velocity = np.zeros((lattice.n_particles, 3))
    velocity[0, 2] = -3.0
    return gcjax.make_scene(lattice, ["ss440c", "al2017"], layout, law=PLASTIC, velocity=velocity)


@pytest.mark.parametrize("case,dtype", [("hcp-drive", jnp.float64), ("hex-striker", jnp.float32),
                                        ("chain-striker", jnp.float64), ("chain-drive", jnp.float32)])
def test_the_step_that_grows_the_history_equals_its_three_calls(case, dtype, monkeypatch):
    """The exact plastic law's table and chain steps grow the bonds' history in their first stage (gcjax._kernel.
    table_history_rk4_step, chain_history_rk4_step): every record (the in-step peak forces, the energy ledger with its
    plastic work, the history, the frames, the final state) equals the kinematics, history and step calls in turn
    bit for bit, periodic HCP under the wave drive (float64), a free hexagonal crystal struck obliquely (float32), a
    struck two-material chain (float64) and a driven one (float32), with two thunks a step fewer (three on a chain,
    whose kinematics are XLA's)."""
    scene = _plastic_chain(case) if case.startswith("chain") else _free_crystal(case, PLASTIC)
    (fused, fused_thunks), (three, three_thunks) = _history_step_runs(
        scene, monkeypatch, steps=300, dt=gcjax.default_time_step(scene), observe=OBSERVE, dtype=dtype)
    a, b = fused(scene.particle_material()), three(scene.particle_material())
    assert int(a.error[1]) == 0 and float(jnp.max(b.history[0])) > 0
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert fused_thunks == three_thunks - (3 if case.startswith("chain") else 2)


@pytest.mark.slow  # ~30 s: four gradient compiles
@pytest.mark.parametrize("case", ["hcp-drive", "chain-drive"])
def test_the_step_that_grows_the_history_has_its_three_calls_gradient(case, monkeypatch):
    """The reverse pass of the history-growing table and chain steps is their reference's (the three calls,
    custom_vjp): the gradient of the final speeds in Young's modulus equals theirs bit for bit."""
    chain = case.startswith("chain")
    scene = _plastic_chain(case) if chain else _free_crystal(case, PLASTIC)
    m0 = scene.particle_material()
    gradients = []
    for fused in (True, False):
        with monkeypatch.context() as patch:
            patch.setattr(gcjax._rollout, "HISTORY_STEP", fused)
            run = gcjax.make_rollout(scene, kernel=None if chain else True, steps=120,
                                     dt=gcjax.default_time_step(scene), observe=gcjax.Observe(energy=True))
            loss = functools.partial(_final_speeds_squared, run, m0)
            gradients.append(np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(m0.youngs_modulus))))
    assert np.max(np.abs(gradients[0])) > 0
    np.testing.assert_array_equal(gradients[0], gradients[1])
