"""What users do after a run: frames for OVITO / ParaView, labelled results, movies, progress, clean stops."""

import json
import warnings
import xml.etree.ElementTree as ElementTree

import jax
import numpy as np
import pytest

import gcjax
from gcjax.cli import main


@pytest.fixture(scope="module")
def run_with_frames():
    """A 2D crystal (two materials) on a base, struck by a flat: 40 spheres, 6 frames, peak forces on
    (Hertz contacts: what is exported does not depend on the law, and Hertz compiles fastest)."""
    lattice = gcjax.hexagonal(8, 5, periodic=False)
    layout = (lattice.layer >= 4).astype(int)
    scene = gcjax.make_scene(lattice, ["ss440c", "al2017"], layout, law=gcjax.ContactLaw(kind="hertz"),
                             flats=[gcjax.base_flat(lattice), gcjax.impactor(lattice, mass=0.05, speed=1.0)])
    steps = 600
    return gcjax.simulate(scene, steps=steps, observe=gcjax.Observe(frames_every=steps // 6, energy=True),
                          progress=False)


def _expected(result, k):
    frames = result.observables.frames
    lat = result.scene.lattice
    return dict(position=lat.positions + np.asarray(frames.displacement[k]),
                velocity=np.asarray(frames.velocity[k]), contact_force=np.asarray(frames.contact_force[k]),
                peak_force=np.asarray(result.observables.peak_force), radius=lat.radius, layer=lat.layer,
                material=(lat.layer >= 4).astype(int))


def test_extxyz_frames_read_back_with_ase(run_with_frames, tmp_path):
    import ase.io

    result = run_with_frames
    (path,) = gcjax.write_frames(result, tmp_path / "frames.extxyz", format="extxyz")
    configurations = ase.io.read(path, ":")
    frames = result.observables.frames
    lat_um = result.scene.lattice.positions * 1e6
    assert len(configurations) == len(frames.step) == 6
    for k, atoms in enumerate(configurations):
        expected = _expected(result, k)
        assert len(atoms) == result.scene.n_particles
        # ase writes 8 decimals: positions (mm) to 5e-9 mm, displacements (um) to 5e-9 um, N and m/s to 5e-9
        np.testing.assert_allclose(atoms.positions, expected["position"] * 1e3, rtol=0, atol=5.1e-9)
        np.testing.assert_allclose(atoms.arrays["displacement_um"], expected["position"] * 1e6 - lat_um,
                                   rtol=0, atol=5.1e-9)
        np.testing.assert_allclose(atoms.arrays["radius"], expected["radius"] * 1e3, rtol=0, atol=5.1e-9)
        for name in ("velocity", "contact_force", "peak_force", "layer", "material"):
            np.testing.assert_allclose(atoms.arrays[name], expected[name], rtol=0, atol=5.1e-9, err_msg=name)
        assert atoms.info["time"] == pytest.approx(int(frames.step[k]) * result.dt, rel=1e-12)
        assert atoms.info["materials"] == "ss440c,al2017"
    assert np.max(configurations[-1].arrays["contact_force"]) > 0  # the impact has reached the crystal


def test_vtk_frames_read_back_with_meshio(run_with_frames, tmp_path):
    import meshio

    result = run_with_frames
    collection, *files = gcjax.write_frames(result, tmp_path / "frames.pvd", format="vtk")
    entries = ElementTree.parse(collection).getroot().find("Collection").findall("DataSet")
    assert [e.get("file") for e in entries] == [f.name for f in files]
    steps = np.asarray(result.observables.frames.step)
    np.testing.assert_allclose([float(e.get("timestep")) for e in entries], steps * result.dt, rtol=1e-15)
    for k, path in enumerate(files):
        mesh = meshio.read(path)
        expected = _expected(result, k)
        np.testing.assert_allclose(mesh.points, expected["position"], rtol=0, atol=1e-15)
        assert mesh.cells[0].type == "vertex" and len(mesh.cells[0].data) == result.scene.n_particles
        for name in ("velocity", "contact_force", "peak_force", "radius", "layer", "material"):
            np.testing.assert_allclose(mesh.point_data[name], expected[name], rtol=1e-12, err_msg=name)


def test_ovito_reads_the_extxyz_frames(run_with_frames, tmp_path):
    ovito_io = pytest.importorskip("ovito.io", reason="OVITO's Python module is the optional extra 'ovito'")
    result = run_with_frames
    (path,) = gcjax.write_frames(result, tmp_path / "frames.extxyz")
    pipeline = ovito_io.import_file(str(path))
    assert pipeline.source.num_frames == 6
    data = pipeline.compute(5)
    np.testing.assert_allclose(np.asarray(data.particles.positions), _expected(result, 5)["position"] * 1e3,
                               atol=5.1e-9)
    np.testing.assert_allclose(np.asarray(data.particles["contact_force"]), _expected(result, 5)["contact_force"],
                               atol=5.1e-9)


def test_frames_need_stored_frames():
    lattice = gcjax.chain(4)
    result = gcjax.simulate(gcjax.make_scene(lattice, "ss302", velocity=np.array([[0, 0, -1.0]] + [[0, 0, 0]] * 3)),
                            steps=10, progress=False)
    with pytest.raises(ValueError, match="frames_every"):
        gcjax.write_frames(result, "unused.extxyz")


def test_labelled_dataset_round_trip(run_with_frames, tmp_path):
    result = run_with_frames
    path = gcjax.save_result(result, tmp_path / "results.nc")
    data = gcjax.load_result(path)
    obs = result.observables
    assert dict(data.sizes) == dict(time=result.steps, particle=40, layer=8, flat=2, component=3, frame=6)
    assert list(data["flat"].values) == ["base", "impactor"]
    np.testing.assert_array_equal(data["flat_force"].values, np.asarray(obs.flat_force))
    np.testing.assert_array_equal(data["kinetic_energy"].values, np.asarray(obs.energy)[:, 0])
    np.testing.assert_array_equal(data["frame_displacement"].values, np.asarray(obs.frames.displacement))
    np.testing.assert_array_equal(data["peak_force"].values, np.asarray(obs.peak_force))
    np.testing.assert_allclose(data["time"].values, result.times, rtol=1e-15)
    assert data["flat_force"].attrs["units"] == "N" and data["time"].attrs["units"] == "s"
    assert data["displacement"].dims == ("particle", "component")
    assert data.attrs["law"] == "hertz" and data.attrs["dt"] == result.dt and data.attrs["stopped"] == ""
    assert [m["name"] for m in json.loads(data.attrs["materials"])] == ["ss440c", "al2017"]
    # the force on the base over time, selected by label
    assert float(data["flat_force"].sel(flat="base").max()) == pytest.approx(float(np.max(obs.flat_force[:, 0])))


def test_movie_has_a_frame_per_stored_frame(run_with_frames, tmp_path):
    from PIL import Image

    from gcjax._plot import animate_frames

    path = animate_frames(run_with_frames, tmp_path / "movie.gif", title="impact")
    with Image.open(path) as movie:
        assert movie.n_frames == 6
        first, last = np.asarray(movie.convert("RGB")), None
        movie.seek(5)
        last = np.asarray(movie.convert("RGB"))
    assert np.abs(first.astype(int) - last.astype(int)).sum() > 0  # the colours change as the wave travels


STOPS = """
[lattice]
kind = "chain"
layers = 4
[[velocities]]
particles = [0]
velocity = [0.0, 0.0, -3000.0]
[run]
duration = 2e-6
dt = 1e-9
"""


def test_a_run_that_stops_gives_one_line_exit_2_and_keeps_its_results(tmp_path, capsys):
    scene = tmp_path / "stops.toml"
    scene.write_text(STOPS)
    out = tmp_path / "out"
    code = main(["run", str(scene), "--out", str(out), "--frames", "extxyz", "--quiet"])
    stdout, stderr = capsys.readouterr()
    assert code == 2
    errors = [line for line in stderr.splitlines() if line.startswith("gcjax: error")]
    assert len(errors) == 1 and "Traceback" not in stderr
    line = errors[0]
    for part in ("step", "t = ", "overlap beyond the contact law's range", "particles 0-1", "lower the impact energy",
                 str(out)):
        assert part in line, part
    assert "gcjax: warning: initial speed 3000 m/s" in stderr  # warned before running
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped"]["code"] == 2 and summary["stopped"]["index"] == 0
    assert 0 < summary["stopped"]["step"] < summary["steps"]
    data = gcjax.load_result(out)
    assert json.loads(data.attrs["stopped"])["step"] == summary["stopped"]["step"]
    assert (out / "frames.extxyz").exists() and (out / "peak_force.png").exists()


@pytest.mark.parametrize("wall", [False, True])
def test_validity_limits_are_the_speeds_reaching_the_small_strain_overlap(wall):
    """The head-on collision (or bounce on a flat) at the limit speed reaches delta = 0.1 r* (pair units)."""
    ss302 = gcjax.material("ss302")
    radius = 3.175e-3
    limits = gcjax.validity_limits(ss302, radius, gcjax.ContactLaw())
    speed = limits["flat_speed" if wall else "pair_speed"]
    collision = gcjax.collide(ss302, ss302, velocity=speed, radius1=radius, wall=wall)
    r_star = float(gcjax.contact_parameters(ss302, ss302, radius, radius).effective_radius)
    overlap = float(collision.max_overlap) * (2.0 if wall else 1.0)
    assert overlap == pytest.approx(0.1 * r_star, rel=2e-4)


def test_scenes_beyond_the_range_warn_and_others_do_not(monkeypatch):
    """simulate and simulate_many warn (at the caller's line) before compiling a scene beyond the law's range."""
    def compiled(*args, **kwargs):  # the warning comes first: stop simulate where it would compile
        raise RuntimeError("compiling")

    monkeypatch.setattr(gcjax._simulate, "make_rollout", compiled)
    lattice = gcjax.hexagonal(4, 3)
    fast = gcjax.make_scene(lattice, "ss302", flats=[gcjax.impactor(lattice, mass=0.1, speed=50.0)])
    slow = gcjax.make_scene(lattice, "ss302", flats=[gcjax.impactor(lattice, mass=0.1, speed=5.0)])
    for run in (gcjax.simulate, lambda scene, **options: gcjax.simulate_many([scene], **options)):
        with pytest.warns(gcjax.ValidityWarning, match="flat 'impactor' speed 50 m/s is above") as caught:
            with pytest.raises(RuntimeError, match="compiling"):
                run(fast, steps=2)
        assert caught[0].filename == __file__  # the warning points at the caller's line
    with warnings.catch_warnings():
        warnings.simplefilter("error", gcjax.ValidityWarning)
        with pytest.raises(RuntimeError, match="compiling"):
            gcjax.simulate(slow, steps=2)
    fp = float(gcjax.contact_parameters(gcjax.material("ss302"), gcjax.material("ss302"), 3.175e-3,
                                        3.175e-3).force_p)
    heavy = gcjax.make_scene(lattice, "ss302", loads=[gcjax.wave_drive(lattice, 1e4 * fp)])
    assert any("load #1" in p for p in gcjax.validity_problems(heavy))
    assert gcjax.validity_problems(gcjax.make_scene(lattice, "ss302", loads=[gcjax.wave_drive(lattice, 2 * fp)])) == []


@pytest.mark.parametrize("steps,frames_every", [(400, 0), (403, 0), (400, 2)],
                         ids=["chunks", "a-test-per-step", "short-blocks"])
def test_progress_reports_reach_the_bar_and_do_not_change_results(steps, frames_every):
    from gcjax import _progress

    lattice = gcjax.chain(20)
    scene = gcjax.make_scene(lattice, "ss302", law=gcjax.ContactLaw(kind="hertz"),
                             loads=[gcjax.Load(np.array([0]), np.array([0, 0, -50.0]), 1e-5)])
    observe = gcjax.Observe(frames_every=frames_every, energy=True)
    run = gcjax.make_rollout(scene, steps=steps, dt=2e-8, observe=observe, progress=True)
    quiet = gcjax.make_rollout(scene, steps=steps, dt=2e-8, observe=observe, progress=False)
    materials = scene.particle_material()
    with _progress.rollout_progress(run.steps) as bar:
        loud = jax.block_until_ready(jax.jit(run)(materials))
        jax.effects_barrier()
        assert bar.n == 400  # every 4 steps (1 %; 403 = 13 x 31 has no divisor near it), the last at step 400
    silent = jax.jit(quiet)(materials)
    for a, b in zip(jax.tree_util.tree_leaves(loud), jax.tree_util.tree_leaves(silent)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_cli_progress_goes_to_stderr_and_quiet_silences_it(capsys, monkeypatch):
    from gcjax import _progress

    monkeypatch.setattr(_progress, "DELAY", 0.0)  # show every bar at once, even of this small run
    monkeypatch.setattr(_progress, "MIN_WORK", 0)
    argv = ["wavespeed", "--dim", "1", "--material", "ss302", "--layers", "8", "--json"]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["speed"] > 0  # stdout is the one JSON object
    assert "step/s" in err  # the rollout's bar, on stderr
    assert main(argv + ["--quiet"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["speed"] > 0 and err == ""


def test_a_stopped_run_skips_its_remaining_chunks_and_keeps_the_same_records():
    """With progress on (the chunked loop) the chunks after a stop are not computed; the error and every
    record equal those of the plain loop, whose frozen state gives the values held after the stop."""
    velocity = np.zeros((4, 3))
    velocity[0, 2] = -3000.0
    scene = gcjax.make_scene(gcjax.chain(4), "ss302", law=gcjax.ContactLaw(kind="hertz"), velocity=velocity)
    errors = {}
    for progress in (False, True):
        with pytest.warns(gcjax.ValidityWarning), pytest.raises(gcjax.SimulationError) as info:
            gcjax.simulate(scene, steps=4000, dt=1e-9, observe=gcjax.Observe(energy=True), progress=progress)
        errors[progress] = info.value
    plain, chunked = errors[False], errors[True]
    assert (plain.step, plain.code, plain.index) == (chunked.step, chunked.code, chunked.index)
    assert plain.step < 4000 - 80  # it stopped chunks before the end
    raw = jax.jit(gcjax.make_rollout(scene, steps=4000, dt=1e-9, observe=gcjax.Observe(energy=True)))(
        scene.particle_material())  # the plain loop's own records after the stop: the frozen state's
    np.testing.assert_array_equal(np.asarray(raw.energy), np.asarray(plain.result.observables.energy))
    skipping = jax.jit(gcjax.make_rollout(scene, steps=4000, dt=1e-9, observe=gcjax.Observe(energy=True),
                                          chunked=True))(scene.particle_material())  # no reports
    np.testing.assert_array_equal(np.asarray(skipping.error), np.asarray(raw.error))
    computed = slice(0, plain.step + 1)
    np.testing.assert_array_equal(np.asarray(skipping.energy)[computed], np.asarray(raw.energy)[computed])
    assert np.all(np.asarray(skipping.energy)[-40:] == 0)  # the last chunk was skipped, not computed
    for name in ("flat_force", "energy", "peak_force", "displacement", "velocity"):
        np.testing.assert_array_equal(np.asarray(getattr(plain.result.observables, name)),
                                      np.asarray(getattr(chunked.result.observables, name)), err_msg=name)


def test_a_stopped_run_with_frames_skips_its_remaining_blocks():
    velocity = np.zeros((4, 3))
    velocity[0, 2] = -3000.0
    scene = gcjax.make_scene(gcjax.chain(4), "ss302", law=gcjax.ContactLaw(kind="hertz"), velocity=velocity)
    observe = gcjax.Observe(energy=True, frames_every=10)
    runs = [jax.jit(gcjax.make_rollout(scene, steps=4000, dt=1e-9, observe=observe, chunked=chunked))(
        scene.particle_material()) for chunked in (False, True)]
    plain, skipping = runs
    step = int(plain.error[0])
    np.testing.assert_array_equal(np.asarray(skipping.error), np.asarray(plain.error))
    np.testing.assert_array_equal(np.asarray(skipping.energy)[:step + 1], np.asarray(plain.energy)[:step + 1])
    np.testing.assert_array_equal(np.asarray(skipping.frames.displacement), np.asarray(plain.frames.displacement))
    assert np.all(np.asarray(skipping.energy)[-10:] == 0)  # the last block was skipped
