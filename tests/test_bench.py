"""The benchmark's own machinery (its timings live in `gcjax bench`, not in tests)."""

import functools

import jax
import numpy as np

import gcjax
from gcjax._bench import _compiled_ahead, _compiled_rollout, _drive_scene, _shared_rollout


def test_programs_compiled_ahead_in_threads_equal_those_compiled_one_at_a_time_in_order():
    """``_compiled_ahead`` (two compiles at once) returns each builder's program in the builders' order, and
    each gives what the same rollout compiled alone gives, bit for bit."""
    observe = gcjax.Observe(peak_force=False, peak_speed=False)
    scenes = [_drive_scene(gcjax.chain(n)) for n in (6, 9)]
    ahead = _compiled_ahead([functools.partial(_compiled_rollout, scene, 40, observe) for scene in scenes])
    for scene, (compiled, mat, _, _) in zip(scenes, ahead):
        alone, mat_alone, _, _ = _compiled_rollout(scene, 40, observe)
        assert compiled(mat).displacement.shape == (scene.n_particles, 3)
        for x, y in zip(jax.tree_util.tree_leaves(compiled(mat)), jax.tree_util.tree_leaves(alone(mat_alone))):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_work_precision_run_on_its_shared_program_equals_its_own_program():
    """The work-precision section runs every dt of a scene and integrator on one program compiled for the finest
    (dt and steps its arguments, a frame every ``block`` steps, the later blocks skipped): each run's records,
    the per-step series cut to its steps, equal those of a program of its own to round-off, 1e-12 of each record's
    largest value (a chain with velocity Verlet on the structured path, a 2D crystal with RK4 on the bond kernel,
    as the 3D one; differently fused: the 2D crystal's lateral round-off, ~1e-22 m against 8e-5 m, moves)."""
    observe = gcjax.Observe(peak_force=True, layer_speed=True)
    block = 12
    for lattice, integrator in ((gcjax.chain(8), "verlet"), (gcjax.hexagonal(6, 3), "rk4")):
        scene = _drive_scene(lattice)
        dt = gcjax.stability_limit(scene) / 10  # run for 2 blocks; the program is compiled for 4 at dt / 2
        shared, mat = _shared_rollout(scene, 4 * block, block, observe, dt=dt / 2, integrator=integrator)
        own, own_mat, _, _ = _compiled_rollout(scene, 2 * block, observe, dt=dt, integrator=integrator)
        a, b = own(own_mat), shared(mat, dt, None, None, 2 * block)
        assert float(np.max(np.abs(np.asarray(a.layer_speed)))) > 0  # the drive has moved the crystal
        for x, y in [(getattr(a, name), getattr(b, name)) for name in ("displacement", "velocity", "peak_force")] \
                + [(a.layer_speed, np.asarray(b.layer_speed)[:2 * block])]:
            x, y = np.asarray(x), np.asarray(y)
            np.testing.assert_allclose(y, x, rtol=0, atol=1e-12 * np.max(np.abs(x)))


def test_the_cores_sections_sharded_rollout_equals_the_one_device_rollout():
    """The cores section's child process, as the bench runs it: on two host devices with the state and the
    particle- and bond-indexed arrays split by GSPMD, its displacements equal the one-device run's to round-off
    (1e-12 of the largest; the README quotes 3e-22 m at 5000 spheres), with the two devices really used."""
    import json
    import os
    import subprocess
    import sys

    from gcjax._bench import _CORES_CHILD

    rows = {}
    for mode in ("both cores, one device", "two devices, sharded"):
        done = subprocess.run([sys.executable, "-c", _CORES_CHILD, mode, "8", "4", "30"], capture_output=True,
                              text=True, env=dict(os.environ, GCJAX_PROGRESS="0"), timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
        rows[mode] = json.loads(done.stdout.strip().splitlines()[-1])
    one, two = (np.array(rows[mode]["displacement"]) for mode in rows)
    assert [rows[mode]["devices"] for mode in rows] == [1, 2]
    assert np.max(np.abs(one)) > 0  # the drive has moved the sampled spheres
    np.testing.assert_allclose(two, one, rtol=0, atol=1e-12 * np.max(np.abs(one)))


def test_a_failing_section_keeps_the_sections_measured_before_it(tmp_path, monkeypatch):
    """``run_bench`` saves ``bench.json`` after every section: when one fails, the error names it and where the
    sections before it are, and those are in the file (a cores-section failure, 2026-12-24, lost 263 s of
    measurements before this)."""
    import json

    import pytest

    from gcjax import _bench

    def fails(quick):
        raise ZeroDivisionError("a section's own error")

    monkeypatch.setattr(_bench, "SECTIONS", {"first": lambda quick: {"value": 1.5}, "second": fails})
    with pytest.raises(RuntimeError, match="bench section 'second' failed") as raised:
        _bench.run_bench(tmp_path, quick=True, progress=lambda line: None)
    assert isinstance(raised.value.__cause__, ZeroDivisionError)
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert saved["first"] == {"value": 1.5} and "second" not in saved
    assert set(saved["section_wall_time_s"]) == {"first"}
