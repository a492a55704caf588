"""Specialised paths equal the general one; stability stress tests; Verlet order; sharding over devices."""

import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gcjax
from gcjax import ContactLaw, Observe, chain, hcp, make_scene, simulate

R = 3.175e-3


def loaded(lattice, **options):
    top = np.flatnonzero(lattice.layer == 0)
    return make_scene(lattice, "ss302", loads=[gcjax.Load(top, np.array([0, 0, -800.0]), 30e-6)], **options)


def final(scene, observe=Observe(), **options):
    return simulate(scene, steps=600, dt=gcjax.default_time_step(scene), observe=observe, **options).observables


def test_observers_off_do_not_change_the_dynamics():
    scene = loaded(hcp(5, 3, 4))
    full = final(scene, Observe(energy=True, layer_speed=True, frames_every=100, arrival_fraction=0.005))
    lean = final(scene, Observe(peak_force=False, peak_speed=False, flat_force=False))
    np.testing.assert_array_equal(full.displacement, lean.displacement)
    np.testing.assert_array_equal(full.velocity, lean.velocity)


def test_no_flats_equals_a_flat_that_never_touches():
    lattice = hcp(5, 3, 4)
    far = gcjax.Flat(z=float(lattice.positions[:, 2].min()) - 1.0, normal=1)  # 1 m below: no contact candidate
    near_but_idle = gcjax.impactor(lattice, mass=1.0, speed=0.0)  # touches, never pushes (force 0 at 0 overlap)
    base = final(loaded(lattice))
    for flat in (far, near_but_idle):
        other = final(loaded(lattice, flats=[flat]))
        np.testing.assert_allclose(other.displacement, base.displacement, rtol=0, atol=1e-15)


def test_rate_path_with_zero_constant_equals_rate_free_path():
    lattice = chain(8)
    custom = gcjax.custom_material(youngs_modulus=200e9, density=7860.0, yield_stress=600e6, rate_constant=0.0)
    top = np.array([0])
    scenes = [make_scene(lattice, custom, law=law, loads=[gcjax.Load(top, np.array([0, 0, -600.0]), 30e-6)])
              for law in (ContactLaw(), ContactLaw(rate_dependent=True))]
    a, b = (final(s) for s in scenes)
    np.testing.assert_allclose(b.displacement, a.displacement, rtol=1e-13, atol=1e-18)


def test_small_strain_equals_exact_on_a_chain():
    a = final(loaded(chain(10)))
    b = final(loaded(chain(10), small_strain=True))
    np.testing.assert_allclose(b.displacement, a.displacement, rtol=1e-12, atol=1e-18)


def test_verlet_is_second_order():
    n = 6
    p = gcjax.contact_parameters(gcjax.material("ss302"), gcjax.material("ss302"), R, R)
    force = float(p.hertz_coefficient) * (2e-7) ** 1.5
    loads = [gcjax.Load(np.array([0]), np.array([0.0, 0.0, -force]), 1.0),
             gcjax.Load(np.array([n - 1]), np.array([0.0, 0.0, force]), 1.0)]
    u0 = np.zeros((n, 3))
    u0[:, 2] = 2e-7 * (np.arange(n) - (n - 1) / 2)
    v0 = np.zeros((n, 3))
    v0[:, 2] = 0.002 * np.sin(np.arange(n))
    scene = make_scene(chain(n), "ss302", law=ContactLaw(kind="hertz"), velocity=v0, displacement=u0, loads=loads)
    reference = simulate(scene, steps=400 * 64, dt=2e-6 / 64).observables.displacement
    errors = [float(np.max(np.abs(simulate(scene, steps=400 * k, dt=2e-6 / k, integrator="verlet")
                                  .observables.displacement - reference))) for k in (1, 2, 4)]
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(1.8 < q < 2.2 for q in orders), orders


@pytest.mark.parametrize("speed", [0.01, 1.0, 30.0, 200.0])
def test_impact_speeds_stay_stable_or_stop_clearly(speed):
    """A striker on an SS440c/Al2017 chain (strongest material contrast) from 0.01 to 200 m/s: the run
    conserves energy to 1e-4, or stops with a clear error naming the contact."""
    lattice = chain(12)
    velocity = np.zeros((12, 3))
    velocity[0, 2] = -speed
    scene = make_scene(lattice, ["ss440c", "al2017"], np.arange(12) % 2, velocity=velocity)
    try:
        result = simulate(scene, duration=8e-5, observe=Observe(energy=True))
    except gcjax.SimulationError as error:
        assert speed >= 30 and error.code == 2 and "bond" in str(error)
        return
    e = np.asarray(result.observables.energy)
    total = e[:, 0] + e[:, 1] + e[:, 2]
    assert np.max(np.abs(total - total[0])) / total[0] < 1e-4
    assert float(result.observables.peak_overlap_ratio) < 1.0


def test_radius_contrast_and_float32_run():
    lattice = chain(6)
    radii = np.where(np.arange(6) % 2, R, 0.5 * R)
    z = -np.concatenate([[0], np.cumsum(radii[:-1] + radii[1:])])
    lattice = gcjax.Lattice("chain", np.stack([0 * z, 0 * z, z], 1), radii, np.arange(6), (False,) * 3, np.zeros(3),
                            2 * R, 1, 1.0, 0)
    velocity = np.zeros((6, 3))
    velocity[0, 2] = -2.0
    scene = make_scene(lattice, "ss302", velocity=velocity)
    runs = [simulate(scene, duration=1e-4, dtype=d, observe=Observe(energy=True)) for d in (jnp.float64, jnp.float32)]
    e64, e32 = (np.asarray(r.observables.energy) for r in runs)
    assert np.max(np.abs(e32 - e64)) / np.max(e64) < 1e-4


def test_time_steps_up_to_and_past_the_limit():
    """Below the estimated limit the run is stable; far past it the run stops with a clear error."""
    velocity = np.zeros((10, 3))
    velocity[0, 2] = -5.0
    scene = make_scene(chain(10), "ss440c", velocity=velocity)
    limit = gcjax.stability_limit(scene)
    ok = simulate(scene, duration=1e-4, dt=limit, observe=Observe(energy=True))
    assert np.all(np.isfinite(np.asarray(ok.observables.energy)))
    with pytest.raises(gcjax.SimulationError):
        simulate(scene, duration=1e-3, dt=10 * limit, check_time_step=False)


@pytest.mark.slow  # two processes, each compiling the rollout
def test_batch_over_two_processes_equals_one_process():
    """run_batch across two processes on this machine (jax.distributed on localhost, CPU collectives by gloo,
    one device each): every process gets the whole batch's result, equal to its own single-device run to
    round-off."""
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    code = f"""
import sys
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address="127.0.0.1:{port}", num_processes=2, process_id=int(sys.argv[1]))
import jax.numpy as jnp, numpy as np, gcjax
assert jax.process_count() == 2 and len(jax.devices()) == 2 and len(jax.local_devices()) == 1
lattice = gcjax.hexagonal(6, 3)
top = np.flatnonzero(lattice.layer == 0)
scene = gcjax.make_scene(lattice, "ss302", loads=[gcjax.Load(top, np.array([0, 0, -500.0]), 20e-6)])
run = gcjax.make_rollout(scene, steps=300, dt=gcjax.default_time_step(scene))
base = scene.particle_material()
ys = jnp.array([400e6, 600e6, 800e6])
batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (3,) + x.shape), base)
batch = gcjax.Material(batch.youngs_modulus, batch.poisson_ratio, batch.density, ys[:, None] * jnp.ones(base.yield_stress.shape), batch.rate_constant)
spread = gcjax.run_batch(run, batch)  # 3 members on 2 devices: padded to 4, the padding dropped
single = jax.jit(jax.vmap(run))(batch)
assert np.asarray(spread.displacement).shape == np.asarray(single.displacement).shape
scale = float(np.max(np.abs(np.asarray(single.displacement))))
np.testing.assert_allclose(np.asarray(spread.displacement), np.asarray(single.displacement), rtol=1e-12, atol=1e-12 * scale)
np.testing.assert_allclose(np.asarray(spread.peak_force), np.asarray(single.peak_force), rtol=1e-12)
print("ok", jax.process_index())
"""
    environment = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    workers = [subprocess.Popen([sys.executable, "-c", code, str(k)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=environment) for k in range(2)]
    outputs = [w.communicate(timeout=600) for w in workers]
    for k, (w, (out, err)) in enumerate(zip(workers, outputs)):
        assert w.returncode == 0, err[-3000:]
        assert f"ok {k}" in out


def test_repeated_run_batch_calls_compile_once():
    """run_batch on one rollout makes its program once (gcjax._simulate._batch_program): a second call with another
    batch of the same shape compiles nothing, and each gives the vmapped runs' result."""
    velocity = np.zeros((8, 3))
    velocity[0, 2] = -0.5
    scene = gcjax.make_scene(gcjax.chain(8), "ss440c", velocity=velocity)
    run = gcjax.make_rollout(scene, steps=50, dt=gcjax.default_time_step(scene))
    base = scene.particle_material()
    for scale in (1.0, 1.3):
        batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, scale * x]), base)
        together = gcjax.run_batch(run, batch)
        np.testing.assert_allclose(np.asarray(together.velocity), np.asarray(jax.jit(jax.vmap(run))(batch).velocity),
                                   rtol=1e-12, atol=1e-18)
    assert gcjax._simulate._batch_program(run, tuple(jax.devices()))[1]._cache_size() == 1


def test_sharded_batch_equals_single_device():
    """A batch sharded over two host devices gives the single-device result (to round-off): on the compiled bond
    kernel each device's members one after another (shard_map of lax.map), on the pure-JAX bond table
    (kernel=False) vmapped; each equal to the vmapped batch on one device to round-off."""
    code = """
import os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax, jax.numpy as jnp, numpy as np, gcjax
assert len(jax.devices()) == 2
lattice = gcjax.hexagonal(6, 3)
top = np.flatnonzero(lattice.layer == 0)
scene = gcjax.make_scene(lattice, "ss302", loads=[gcjax.Load(top, np.array([0, 0, -500.0]), 20e-6)])
run = gcjax.make_rollout(scene, steps=300, dt=gcjax.default_time_step(scene))
base = scene.particle_material()
ys = jnp.array([400e6, 600e6, 800e6, 1000e6])
batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (4,) + x.shape), base)
batch = gcjax.Material(batch.youngs_modulus, batch.poisson_ratio, batch.density, ys[:, None] * jnp.ones(base.yield_stress.shape), batch.rate_constant)
assert run.path == "compiled bond kernel, compiled step" and gcjax._simulate._loops_over_members(run)
sharded = gcjax.run_batch(run, batch)
assert len(sharded.displacement.sharding.device_set) == 2
single = jax.jit(jax.vmap(run))(jax.device_put(batch, jax.devices()[0]))
general = gcjax.make_rollout(scene, steps=300, dt=gcjax.default_time_step(scene), kernel=False)
assert not gcjax._simulate._loops_over_members(general)
vmapped = gcjax.run_batch(general, batch)
assert len(vmapped.displacement.sharding.device_set) == 2
# the same to round-off: the two compiled programs may order sums differently (lateral components of a
# plane wave are exactly zero in theory and ~1e-18 m in both)
scale = float(np.max(np.abs(np.asarray(single.displacement))))
np.testing.assert_allclose(np.asarray(sharded.displacement), np.asarray(single.displacement), rtol=1e-12, atol=1e-12 * scale)
np.testing.assert_allclose(np.asarray(vmapped.displacement), np.asarray(single.displacement), rtol=1e-12, atol=1e-12 * scale)
# a batch of 3 on 2 devices is padded with a copy of its last member, and the padding dropped
odd = gcjax.run_batch(run, jax.tree_util.tree_map(lambda x: x[:3], batch))
assert odd.displacement.shape[0] == 3
np.testing.assert_allclose(np.asarray(odd.displacement), np.asarray(single.displacement)[:3], rtol=1e-12, atol=1e-12 * scale)
# use_host_cores after the first computation changes nothing
assert gcjax.use_host_cores(4) == 2
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "ok" in out.stdout


def test_simulate_many_starts_no_run_once_cancelled():
    """``cancel`` set: no run starts (none compiles) and the call says how many were left out."""
    import threading

    velocity = np.zeros((6, 3))
    velocity[0, 2] = -0.1
    scene = gcjax.make_scene(gcjax.chain(6), "ss440c", velocity=velocity)
    cancel = threading.Event()
    cancel.set()
    with pytest.raises(RuntimeError, match="cancelled; 2 of 2 runs were not run"):
        gcjax.simulate_many([scene, scene], duration=1e-5, cancel=cancel)


def test_simulate_many_on_two_devices_equals_simulate_bit_for_bit():
    """simulate_many runs scenes side by side, one per host device, each compiling while the other runs: every
    record of every run equals simulate's bit for bit (the same program), with per-scene options and the smallest
    periodic cell; both devices ran; a run that stops raises simulate's error and a bad argument its ValueError."""
    code = """
import os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax, numpy as np, gcjax
assert len(jax.devices()) == 2
hexagonal = gcjax.hexagonal(6, 4, periodic=(False, False, False))
flats = [gcjax.base_flat(hexagonal), gcjax.impactor(hexagonal, mass=0.05, speed=2.0)]
struck = gcjax.make_scene(hexagonal, ["ss440c", "al2017"], np.arange(hexagonal.n_particles) % 2, flats=flats)
wave = gcjax.hexagonal(8, 3)  # layer-uniform and periodic: the smallest periodic cell runs
driven = gcjax.make_scene(wave, "ss302", loads=[gcjax.wave_drive(wave, 50.0)])
observe = gcjax.Observe(energy=True, frames_every=50)
own = dict(duration=2e-5, dt=2e-8)
many = gcjax.simulate_many([struck, (driven, own)], duration=3e-5, observe=observe)
for (scene, options), result in zip([(struck, {}), (driven, own)], many):
    alone = gcjax.simulate(scene, **dict(dict(duration=3e-5, observe=observe), **options))
    assert (result.dt, result.steps) == (alone.dt, alone.steps) and (result.reduction is None) == (alone.reduction is None)
    pairs = zip(jax.tree_util.tree_leaves(result.observables), jax.tree_util.tree_leaves(alone.observables))
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in pairs)
    assert result.wall_time > 0
assert many[1].reduction is not None and (many[1].dt, many[1].steps) == (2e-8, 1000)
ran_on = {d for r in many for x in jax.tree_util.tree_leaves(r.observables) if isinstance(x, jax.Array)
          for d in x.devices()}  # the smallest cell's records are expanded on the host
assert ran_on == set(jax.devices())
plans = [gcjax._simulate._planned_job(scene, **dict(dict(duration=3e-5, observe=observe), **options))
         for scene, options in [(struck, {}), (driven, own)]]
assert plans[0].work > plans[1].work  # so the struck scene ran first, on the first device, as every time
assert {d for x in jax.tree_util.tree_leaves(many[0].observables) if isinstance(x, jax.Array)
        for d in x.devices()} == {jax.devices()[0]}
fast = np.zeros((12, 3))
fast[0, 2] = -300.0  # beyond the law's range: the run stops at a bond
stops = gcjax.make_scene(gcjax.chain(12), ["ss440c", "al2017"], np.arange(12) % 2, velocity=fast)
try:
    gcjax.simulate(stops, duration=8e-5)
except gcjax.SimulationError as error:
    expected = (error.step, error.code, error.index, str(error))
try:
    gcjax.simulate_many([stops], duration=8e-5)
except gcjax.SimulationError as error:
    assert (error.step, error.code, error.index, str(error)) == expected and error.code == 2
else:
    raise AssertionError("no error")
try:
    gcjax.simulate_many([struck, stops], duration=-1.0)
except ValueError as error:
    assert "duration: got -1.0" in str(error)
else:
    raise AssertionError("no error")
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "ok" in out.stdout


def test_runs_of_one_structure_share_a_program_and_equal_simulate():
    """simulate_many compiles one program for runs that differ only in materials, impact speed (an
    exact factor), dt and duration (each run's dt, speed factor and step count are arguments; the blocks after
    a run's own steps are skipped; compiled once, for the device of the first worker that needs it, and run by
    both): 4 runs make 2 programs on two workers here; every record equals
    simulate's to round-off (1e-12 of its largest value: the program is fused differently; measured 2e-14)
    with simulate's shapes, steps and dt; the run of another law compiles as simulate's, bit for bit."""
    code = """
import os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax, numpy as np, gcjax
from gcjax import _simulate
lattice = gcjax.hexagonal(6, 4, periodic=(False, False, False))
def struck(layout, speed, kind="plastic"):
    flats = [gcjax.base_flat(lattice), gcjax.impactor(lattice, mass=0.05, speed=speed)]
    return gcjax.make_scene(lattice, ["ss440c", "al2017"], layout, flats=flats, law=gcjax.ContactLaw(kind=kind))
half = np.arange(lattice.n_particles) % 2
runs = [(struck(half, 2.0), dict(duration=3e-5)), (struck(1 - half, 3.0), dict(duration=4e-5)),
        (struck(half, 3.0), dict(duration=2e-5)), (struck(half, 2.0, "hertz"), dict(duration=3e-5))]
observe = gcjax.Observe(energy=True, frames_every=50)
made, compiles = [], []
original = _simulate.make_rollout
_simulate.make_rollout = lambda *a, **k: made.append(1) or original(*a, **k)
jax.monitoring.register_event_duration_secs_listener(
    lambda event, seconds, **kw: compiles.append(kw.get("fun_name")) if event.endswith("backend_compile_duration")
    and kw.get("fun_name") in ("jit(run)", "jit(<lambda>)") else None)
many = gcjax.simulate_many(runs, observe=observe)
_simulate.make_rollout = original
assert len(made) == 2 and sorted(compiles) == ["jit(<lambda>)", "jit(run)"], (made, compiles)
# the three plastic runs: one program, compiled once and run by both workers; the Hertz run its own
plans = [_simulate._planned_job(scene, observe=observe, **options) for scene, options in runs]
queues = _simulate._shared_out([p.work for p in plans], 2, groups=[0, 0, 0, 3], compile_cost=_simulate.COMPILE_WORK)
assert all(any(k in q for k in (0, 1, 2)) for q in queues), queues  # both workers ran plastic runs
# (a uniform layout would run on its smallest periodic cell: another structure, a program of its own)
for (scene, options), result in zip(runs, many):
    alone = gcjax.simulate(scene, observe=observe, progress=False, **options)
    assert (result.dt, result.steps) == (alone.dt, alone.steps)
    for a, b in zip(jax.tree_util.tree_leaves(result.observables), jax.tree_util.tree_leaves(alone.observables)):
        a, b = np.asarray(a, float), np.asarray(b, float)
        assert a.shape == b.shape
        if scene.law.kind == "hertz":
            assert np.array_equal(a, b)
        else:
            assert np.max(np.abs(a - b)) <= 1e-12 * max(np.max(np.abs(b)), 1e-300), np.max(np.abs(a - b))
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "ok" in out.stdout


def test_runs_share_a_program_only_where_it_gives_their_own_run():
    """_speed_scale: the factor on the first run's initial velocities, only where it gives the other's exactly
    in the run's dtype and nothing else but materials differs; a traced step count needs frames."""
    from gcjax._simulate import _planned_job, _speed_scale

    lattice = gcjax.hexagonal(5, 3, periodic=(False, False, False))

    def plan(speed=2.0, mass=0.05, materials="ss302", observe=Observe(frames_every=50), **options):
        flats = [gcjax.base_flat(lattice), gcjax.impactor(lattice, mass=mass, speed=speed)]
        return _planned_job(make_scene(lattice, materials, flats=flats), duration=1e-5, observe=observe,
                            **options)

    base = plan()
    assert _speed_scale(base, plan(3.0, materials="al2017")) == 1.5
    assert _speed_scale(base, plan()) == 1.0
    inexact = next(v for v in np.linspace(0.1, 3.0, 300) if 3.0 * (v / 3.0) != v)
    assert _speed_scale(plan(3.0), plan(inexact)) is None  # no factor gives it exactly: its own program
    assert _speed_scale(base, plan(mass=0.06)) is None  # another impactor
    assert _speed_scale(base, plan(observe=Observe())) is None  # other options
    assert _speed_scale(plan(observe=Observe()), plan(observe=Observe())) is None  # no frames to skip
    assert _speed_scale(base, plan(dtype=jnp.float32)) is None
    scene = make_scene(lattice, "ss302")
    run = gcjax.make_rollout(scene, steps=100, dt=1e-8)
    with pytest.raises(ValueError, match="steps: a run's own step count"):
        run(scene.particle_material(), steps=50)


def test_runs_are_shared_out_among_devices_largest_first_to_the_least_loaded():
    """simulate_many's schedule (longest processing time first), fixed before any run so that a repeated call
    compiles each run for the same device (the compilation cache's key holds it)."""
    from gcjax._simulate import _shared_out

    assert _shared_out([3, 9, 4, 4, 2, 8], 2) == [[1, 3, 4], [5, 2, 0]]  # loads 15 and 15
    assert _shared_out([1, 1, 1], 1) == [[0, 1, 2]]
    assert _shared_out([5], 3) == [[0], [], []]
    costs = np.random.default_rng(0).integers(1, 100, 40).tolist()
    queues = _shared_out(costs, 3)
    assert sorted(sum(queues, [])) == list(range(40))
    loads = [sum(costs[k] for k in q) for q in queues]
    assert max(loads) - min(loads) <= max(costs)  # no queue more than one run longer than another
    # runs of one program (groups) compile once a device: a queue that holds the program is cheaper
    assert _shared_out([10, 9, 2], 2, groups=[0, 1, 0], compile_cost=5) == [[0, 2], [1]]  # ends 17 and 14
    assert _shared_out([10, 9, 2], 2, groups=[0, 1, 2], compile_cost=5) == [[0], [1, 2]]  # 15 and 21, as without


def test_a_shared_program_compiles_on_the_queue_planned_to_reach_it_first():
    """_shared_homes: each shared program's home is the queue whose first run of it starts first in the
    schedule (earlier runs' costs summed; the first queue of equals), so the same call compiles it for the same
    device every time and no queue waits for a program its home queue was planned to reach later."""
    from gcjax._simulate import _shared_homes

    shared = object()  # a run's program (only None or not matters)
    programs = [None, None, shared, shared]
    assert _shared_homes([[0, 2], [1, 3]], [5, 10, 3, 3], [0, 1, 2, 2], programs) == {2: 0}  # planned at 5 and 10
    assert _shared_homes([[0, 2], [1, 3]], [10, 5, 3, 3], [0, 1, 2, 2], programs) == {2: 1}
    assert _shared_homes([[0, 2], [1, 3]], [5, 5, 3, 3], [0, 1, 2, 2], programs) == {2: 0}  # equals: the first
    assert _shared_homes([[2, 0], [1, 3]], [5, 5, 3, 3], [0, 1, 2, 2], programs) == {2: 0}  # at 0 against 5
    assert _shared_homes([[0], [1]], [5, 5], [0, 1], [None, None]) == {}  # no shared program


def test_a_shared_program_compiles_once_when_a_device_is_given_twice():
    """``devices`` naming one device twice: two workers on it, and the runs that share a program compile it once
    (its home queue's worker, not every worker on that device), each run with its own impact speed."""
    lattice = gcjax.hexagonal(5, 3, periodic=(False, False, False))
    runs = [make_scene(lattice, "ss302", flats=[gcjax.base_flat(lattice), gcjax.impactor(lattice, mass=0.05,
                                                                                           speed=speed)])
            for speed in (2.0, 3.0)]
    import jax

    compiles = []

    def count(event, seconds, **kw):
        if event.endswith("backend_compile_duration") and kw.get("fun_name") == "jit(<lambda>)":
            compiles.append(1)

    jax.monitoring.register_event_duration_secs_listener(count)
    device = jax.devices()[0]
    try:
        many = gcjax.simulate_many(runs, devices=[device, device], duration=1e-5, observe=Observe(frames_every=50))
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert len(compiles) == 1, compiles
    assert many[0].steps == many[1].steps > 0
    assert float(many[1].observables.flat_velocity[1]) != float(many[0].observables.flat_velocity[1])


def test_workers_waiting_for_a_shared_program_stop_when_its_compiling_worker_stops():
    """A worker that waits for a shared program whose home worker stops before compiling it (an error in an
    earlier run there) stops too: the call raises that error instead of waiting for ever."""
    code = """
import os, time
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax, numpy as np, gcjax
from gcjax import _simulate
lattice = gcjax.hexagonal(6, 4, periodic=(False, False, False))
def struck(speed, kind="plastic", target=lattice):
    flats = [gcjax.base_flat(target), gcjax.impactor(target, mass=0.05, speed=speed)]
    return gcjax.make_scene(target, "ss440c", flats=flats, law=gcjax.ContactLaw(kind=kind))
runs = [struck(2.0, "hertz", gcjax.hexagonal(4, 3, periodic=(False, False, False))),  # fails, slowly, on queue 0
        struck(2.0), struck(3.0)]  # two that share a program, compiled on queue 0 (its home), run on 0 and 1
_simulate._shared_out = lambda *args, **kwargs: [[0, 1], [2]]
_simulate._shared_homes = lambda *args: {1: 0}  # queue 1 waits for queue 0's compile from the start
original = _simulate._compiled_job
def failing(plan, **kwargs):
    if plan.scene is runs[0]:
        time.sleep(1.0)  # queue 1 is waiting by then (it waits from its start)
        raise RuntimeError("boom")
    return original(plan, **kwargs)
_simulate._compiled_job = failing
try:
    gcjax.simulate_many(runs, duration=2e-5, observe=gcjax.Observe(frames_every=50))
except RuntimeError as error:
    assert str(error) == "boom", error
else:
    raise AssertionError("no error")
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)  # or it waits
    assert out.returncode == 0, out.stderr[-3000:]
    assert "ok" in out.stdout


def test_plastic_chain_converges_with_a_drive_ending_inside_a_step():
    """A plastic chain driven for 100 us (not a whole number of steps), final state against a
    reference at dt = limit / 160: within 2e-5 at the default dt (measured 2.9e-6) and converging
    (error ratio > 4 from limit / 10 to limit / 40; measured 7.8). With loads over whole steps and the
    history sampled at step ends this was 1.8e-3 at the default dt, and first order."""
    steel = gcjax.material("ss440c")
    force = 2.0 * float(gcjax.contact_parameters(steel, steel, R, R).force_p)
    lattice = chain(16)
    scene = make_scene(lattice, steel, loads=[gcjax.wave_drive(lattice, force)])
    limit = gcjax.stability_limit(scene)
    coarse_steps = int(16 * lattice.layer_spacing / 900.0 / (limit / 10)) + 20  # every run ends at the same time

    def state(safety):
        dt = limit / safety
        return np.asarray(simulate(scene, steps=coarse_steps * safety // 10, dt=dt,
                                   observe=Observe(peak_force=False, peak_speed=False)).observables.displacement)

    reference = state(160)

    def error(safety):
        return np.max(np.abs(state(safety) - reference)) / np.max(np.abs(reference))

    coarse, default, fine = error(10), error(20), error(40)
    assert default < 2e-5
    assert coarse / fine > 4.0


def test_unstable_run_that_never_overlaps_too_far_stops_on_the_energy_bound():
    """Far past the limit (check_time_step=False) a 3D crystal blows up with its spheres flying apart, so
    no overlap leaves the law's range: the kinetic-energy bound (1.1 x the energy given) stops it."""
    lattice = hcp(6, 3, 4)
    velocity = np.zeros((lattice.n_particles, 3))
    velocity[lattice.layer == 0, 2] = -1.0
    scene = make_scene(lattice, "ss302", law=ContactLaw(kind="hertz"), velocity=velocity)
    with pytest.raises(gcjax.SimulationError, match="kinetic energy above") as info:
        simulate(scene, steps=4000, dt=8 * gcjax.stability_limit(scene), check_time_step=False)
    assert info.value.code == 4 and 0 <= info.value.index < lattice.n_particles


def test_spheres_ahead_of_the_wave_stay_exactly_at_rest():
    """Touching spheres built from rounded coordinates have gaps of ~1e-16 m; they are snapped to 0, so the
    chain ahead of the wave does not move at all (the window of the bench relies on it)."""
    velocity = np.zeros((400, 3))
    velocity[0, 2] = -1.0
    scene = make_scene(chain(400), "ss302", law=ContactLaw(kind="hertz"), velocity=velocity)
    v = np.asarray(simulate(scene, steps=100).observables.velocity)
    assert np.any(v[:10] != 0) and np.all(v[40:] == 0)


@pytest.mark.parametrize("name", ["ss440c", "al2017", "brass260"])
def test_force_at_a_peak_equals_the_law_there(name):
    """The peak-force observer's shortcut (_force_at_peak: F_max where the peak set the history, else the
    unloading curve) equals contact_force at the peak with the history grown to it, for peaks above and
    below delta_y and delta_p, unloading, reloading and not touching."""
    from gcjax._contact import unloading_curve, update_history
    from gcjax._rollout import _force_at_peak

    m = gcjax.material(name)
    p = gcjax.contact_parameters(m, m, 3.175e-3, 3.175e-3)
    dy, dp = float(p.delta_y), float(p.delta_p)
    rng = np.random.default_rng(5)
    old = jnp.asarray(np.concatenate([np.zeros(50), rng.uniform(0, 3 * dp, 450)]))
    peak = jnp.asarray(np.concatenate([rng.uniform(-0.5 * dy, 4 * dp, 400), np.asarray(old[-100:])]))
    history = update_history(old, jnp.zeros_like(old), gcjax.loading_force(old, p), p)
    grown = update_history(peak, *history, p)
    curve = unloading_curve(*grown, p)
    expected = gcjax.contact_force(peak, *grown, p, curve=curve)
    got = _force_at_peak(peak, *grown, curve)
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-15, atol=0)
    assert np.any(np.asarray(peak) < 0) and np.any(np.asarray(peak) > dp) and np.any(np.asarray(peak) < old)


@pytest.mark.parametrize("energy", [False, True])
def test_a_rollout_starts_from_the_closed_form_curves_of_the_empty_history(energy):
    """_virgin_curves (every contact below first yield: the Hertz curve (k_H, 0), no plastic work) equals the
    general _curves of the empty history exactly, values and derivatives with respect to the materials, for
    bonds and sphere-flat contacts of two materials (energy observer on: the plastic work too)."""
    import jax

    from gcjax._bench import base_flat
    from gcjax._rollout import _curves, _empty_history, _parameters, _prepare, _virgin_curves

    lattice = hcp(3, 3, 4)
    scene = make_scene(lattice, ["ss302", "al2017"], np.arange(lattice.n_particles) % 2, flats=[base_flat(lattice)])
    static, arrays = _prepare(scene, 10, 1e-8, Observe(energy=energy), jnp.float64, "auto")
    history = _empty_history(static, jnp.float64)
    assert static.n_bonds and static.n_walls

    def curves(weight, closed_form):
        params = _parameters(static, arrays, scene.particle_material(jnp.stack([1 - weight, weight], axis=1)))
        return (_virgin_curves if closed_form else _curves)(static, params, history)

    weight = jnp.full(lattice.n_particles, 0.3)
    general, closed = curves(weight, False), curves(weight, True)
    assert jax.tree_util.tree_structure(general) == jax.tree_util.tree_structure(closed)
    for a, b in zip(jax.tree_util.tree_leaves(general), jax.tree_util.tree_leaves(closed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.asarray(closed[0][0]) > 0) and (closed[2] is not None) == energy
    tangent = jnp.linspace(-1.0, 1.0, lattice.n_particles)
    for a, b in zip(jax.tree_util.tree_leaves(jax.jvp(lambda w: curves(w, False), (weight,), (tangent,))[1]),
                    jax.tree_util.tree_leaves(jax.jvp(lambda w: curves(w, True), (weight,), (tangent,))[1])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_energy_given_of_a_scene_that_starts_apart_is_its_kinetic_energy():
    """static.starts_apart (no contact overlaps at the start: zero initial displacement, every gap >= 0) makes
    the energy guard's budget the kinetic energy alone: equal to _initial_energy (the history grown to the
    initial overlaps, their loading work) exactly, value and JVP, for a two-material crystal on a base, moving,
    with the energy observer; a chain squeezed by an initial displacement keeps the general path, whose budget
    there exceeds the kinetic energy."""
    import jax

    from gcjax._bench import base_flat
    from gcjax._rollout import _State, _energy_given, _initial_energy, _kinetic_energy, _parameters, _prepare

    def budget(scene, weight, general):
        static, arrays = _prepare(scene, 10, 1e-8, Observe(energy=True), jnp.float64, "auto")
        mat = scene.particle_material(jnp.stack([1 - weight, weight], axis=1))
        params = _parameters(static, arrays, mat)
        state0 = _State(arrays["displacement"], arrays["velocity"], jnp.zeros(static.n_flats), arrays["flat_velocity"])
        energy = (_initial_energy if general else _energy_given)(static, arrays, params, state0)
        return static.starts_apart, energy, _kinetic_energy(arrays, params[2], state0)[1]

    lattice = hcp(3, 3, 4)
    velocity = np.zeros((lattice.n_particles, 3))
    velocity[:, 2] = -np.linspace(0.0, 2.0, lattice.n_particles)
    apart = make_scene(lattice, ["ss302", "al2017"], np.arange(lattice.n_particles) % 2, flats=[base_flat(lattice)],
                       velocity=velocity)
    weight, tangent = jnp.full(lattice.n_particles, 0.3), jnp.linspace(-1.0, 1.0, lattice.n_particles)
    assert budget(apart, weight, False)[0]
    shortcut = jax.jvp(lambda w: budget(apart, w, False)[1], (weight,), (tangent,))
    general = jax.jvp(lambda w: budget(apart, w, True)[1], (weight,), (tangent,))
    assert float(shortcut[0]) == float(general[0]) and float(shortcut[1]) == float(general[1])
    assert float(shortcut[0]) > 0 and float(shortcut[1]) != 0

    squeeze = np.zeros((6, 3))
    squeeze[:, 2] = 2e-7 * (np.arange(6) - 2.5)
    squeezed = make_scene(chain(6), ["ss302", "al2017"], np.arange(6) % 2, displacement=squeeze)
    starts_apart, energy, kinetic = budget(squeezed, jnp.full(6, 0.3), False)
    assert not starts_apart and float(energy) > float(kinetic) == 0.0


def test_planning_on_the_host_equals_the_compiled_originals_bit_for_bit():
    """The planning shortcuts of a scene (ahead of any run) give exactly what they replace: contact parameters
    once per pair of particle kinds (:func:`_pair_parameters`) equal the compiled :func:`contact_parameters`
    of every pair's gathered materials (:func:`_kind_parameters` of all pairs); the compiled, padded pair displacements equal jax-md's ``map_bond`` op by op;
    the numpy neighbour table equals :func:`slot_table`'s."""
    import jax
    from jax_md import space

    from gcjax._lattice import _bond_vectors
    from gcjax._neighbours import slot_table
    from gcjax._rollout import _kind_parameters, _neighbour_table, _pair_parameters

    lattice = gcjax.hexagonal(7, 5, periodic=(True, False, False))
    layout = np.random.default_rng(3).integers(0, 3, lattice.n_particles)
    scene = make_scene(lattice, ["ss440c", "al2017", "brass260"], layout)
    i, j, _ = scene.bonds
    mat, radius = scene.particle_material(), np.asarray(lattice.radius)
    expected = _kind_parameters(mat, i, j, radius, scene.law.constants)  # every pair: the previous path
    got = _pair_parameters(mat, i, j, radius, scene.law.constants)
    for a, b in zip(got, expected):
        assert np.array_equal(a, np.broadcast_to(np.asarray(b), a.shape))
    rng = np.random.default_rng(4)
    side = np.array([0.03, 0.02, 0.05])
    ends, starts = rng.uniform(0, 0.03, (37, 3)), rng.uniform(0, 0.03, (37, 3))
    eager = space.map_bond(space.periodic(jax.numpy.asarray(side))[0])(ends, starts)
    assert np.array_equal(_bond_vectors(side, ends, starts), np.asarray(eager))
    width = int(np.bincount(np.concatenate([i, j]), minlength=lattice.n_particles).max())
    table, signs, crowded = slot_table(jnp.asarray(i, jnp.int32), jnp.asarray(j, jnp.int32),
                                       jnp.ones(len(i), bool), lattice.n_particles, width, jnp.float64)
    mine = _neighbour_table(lattice.n_particles, i, j)
    assert np.array_equal(mine[0], table) and np.array_equal(mine[1], signs) and not bool(crowded)
