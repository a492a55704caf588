"""Design: parameterisation, objectives, gradients through the rollout against finite differences,
checkpointing schemes, and the optax loop with atomic checkpoints and resume."""

import json
import pickle
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import gcjax
from gcjax import ContactLaw, Observe, base_flat, contact_parameters, hexagonal, make_scene, material, wave_drive
from gcjax._design import (Design, flat_peak_force, fraction_penalty, mass_penalty, optimize, smooth_max,
                           steering_angle, weighted_sum)
from gcjax.cli import main
from gcjax.studies.design import Problem


def small_problem(law):
    lattice = hexagonal(6, 3)
    steel = material("ss440c")
    force = 2 * float(contact_parameters(steel, steel, 3.175e-3, 3.175e-3).force_p)
    scene = make_scene(lattice, ["ss440c", "al2017"], np.zeros(lattice.n_particles, int), law=law,
                       flats=[base_flat(lattice)], loads=[wave_drive(lattice, force, duration=20e-6)])
    design = Design(scene, lattice.layer >= 1)
    dt = gcjax.default_time_step(scene)
    objective = weighted_sum((1.0, flat_peak_force(0, temperature=100.0)),
                             (1e3, steering_angle(lattice.layer >= 1, (5e-6, 35e-6), target_deg=30.0)))
    return Problem(design, objective, int(40e-6 / dt), dt, Observe(flat_force=True, frames_every=10), {})


@pytest.mark.parametrize("law,tolerance", [
    # ~45 s of compiles: in the slow run (Hertz rollout gradients are also compared with central differences
    # in test_gradients.py's default run)
    pytest.param(ContactLaw(kind="hertz"), 1e-8, marks=pytest.mark.slow),   # measured 5e-11
    # smoothed law: 1.2e-7 at h = 1e-5 (3e-10 at h = 3e-6): the history maximum is piecewise smooth (the
    # step holding a contact's in-step peak changes), and one such switch lies ~5e-6 from theta
    (ContactLaw(smoothing=0.05), 1e-6),
    # the exact plastic law (measured 8e-7 here) is compared with central differences in test_gradients.py
], ids=["hertz", "plastic-smoothed"])
def test_gradient_matches_central_differences(law, tolerance):
    problem = small_problem(law)
    design = problem.design
    theta = design.initial_logits(None) + 0.3 * jax.random.normal(jax.random.PRNGKey(1), (design.n_free, 2))
    direction = jax.random.normal(jax.random.PRNGKey(2), theta.shape)
    loss = jax.jit(problem.loss(law, checkpoint="none"))
    gradient = jax.jit(jax.grad(problem.loss(law, checkpoint="sqrt")))(theta, 2.0)  # the design default
    if law.kind == "hertz":  # the three reverse-mode memory schemes give the same gradient (one law suffices)
        for scheme in ("none", "step"):
            other = jax.jit(jax.grad(problem.loss(law, checkpoint=scheme)))(theta, 2.0)
            np.testing.assert_allclose(other, gradient, rtol=1e-10, atol=1e-12 * float(jnp.max(jnp.abs(gradient))))
    h = 1e-5
    fd = (float(loss(theta + h * direction, 2.0)) - float(loss(theta - h * direction, 2.0))) / (2 * h)
    ad = float(jnp.sum(gradient * direction))
    assert abs(fd / ad - 1) < tolerance


def test_smooth_max_converges_to_max():
    x = jnp.asarray(np.random.default_rng(0).normal(size=1000) * 50 + 300)
    for tau in (10.0, 1.0, 0.1, 0.01):
        gap = float(smooth_max(x, tau) - jnp.max(x))
        assert 0 <= gap <= tau * np.log(x.size) + 1e-9
    assert float(smooth_max(x, 1e-3)) == pytest.approx(float(jnp.max(x)), abs=1e-2)


def test_design_weights_frozen_and_projection():
    problem = small_problem(ContactLaw())
    design = problem.design
    logits = design.initial_logits(None) + (jnp.linspace(-1, 1, design.n_free) + 0.37)[:, None] * jnp.array([1.0, -1.0])
    w = design.weights(logits, 2000.0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    np.testing.assert_array_equal(w[~design.free], design.scene.layout[~design.free])
    hard = design.hard_layout(logits)
    np.testing.assert_allclose(w[design.free], np.eye(2)[hard[design.free]], atol=1e-6)
    np.testing.assert_array_equal(design.hard_layout(design.logits_of(hard)), hard)
    mass_all_steel = float(design.mass(design.logits_of(np.zeros(len(hard), int))))
    assert float(mass_penalty(design, mass_all_steel)(design.logits_of(np.zeros(len(hard), int)), 1.0)) < 1e-20
    assert float(mass_penalty(design, mass_all_steel, upper=True)(logits, 1.0)) == 0.0  # lighter than the cap
    assert float(fraction_penalty(design, [0.5, 0.5])(jnp.zeros_like(logits), 1.0)) < 1e-20


def test_optimize_resume_loses_nothing(tmp_path):
    target = jnp.array([[1.0, -2.0], [0.5, 3.0]])

    def loss(logits, sharpness):
        return jnp.sum((sharpness * logits - target) ** 2)

    start = jnp.zeros((2, 2))
    full = optimize(loss, start, iterations=6, optimizer=optax.adam(0.1), sharpness=(1.0, 2.0),
                    progress=lambda _: None)
    path = tmp_path / "checkpoint.pkl"

    class Interrupted(Exception):
        pass

    def interrupt_after_three(line):
        if line.startswith("iteration 4/"):
            raise Interrupted  # the process dies during iteration 4's report, before its checkpoint

    with pytest.raises(Interrupted):
        optimize(loss, start, iterations=6, optimizer=optax.adam(0.1), sharpness=(1.0, 2.0), checkpoint=path,
                 progress=interrupt_after_three)
    assert path.exists() and not path.with_suffix(".pkl.tmp").exists()
    resumed = optimize(loss, start, iterations=6, optimizer=optax.adam(0.1), sharpness=(1.0, 2.0), checkpoint=path,
                       resume=True, progress=lambda _: None)
    assert [h["iteration"] for h in resumed.history] == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(resumed.logits, full.logits, rtol=1e-12)
    assert resumed.history[-1]["objective"] < resumed.history[0]["objective"]


def test_optimize_resume_of_several_starts_loses_nothing(tmp_path):
    """A multi-start loss ((total, per start)) with a convergence stop and per-iteration records: interrupted
    and resumed, it ends where the uninterrupted run ends, every start's history kept."""
    target = jnp.array([[1.0, -2.0], [0.5, 3.0]])

    def loss(logits, sharpness):
        per_start = jnp.sum((sharpness * logits - target) ** 2, axis=(1, 2))
        return jnp.sum(per_start), per_start

    start = jnp.stack([jnp.zeros((2, 2)), jnp.ones((2, 2))])
    options = dict(iterations=4, max_iterations=9, tolerance=1e-9, optimizer=optax.adam(0.1), sharpness=(1.0, 2.0),
                   on_iteration=lambda logits: dict(norm=float(jnp.sum(logits ** 2))))
    full = optimize(loss, start, progress=lambda _: None, **options)
    path = tmp_path / "checkpoint.pkl"

    def interrupt(line):
        if line.startswith("iteration 6/"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        optimize(loss, start, checkpoint=path, progress=interrupt, **options)
    resumed = optimize(loss, start, checkpoint=path, resume=True, progress=lambda _: None, **options)
    assert [h["iteration"] for h in resumed.history] == list(range(1, 10))
    np.testing.assert_allclose(resumed.logits, full.logits, rtol=1e-12)
    for a, b in zip(resumed.history, full.history):
        np.testing.assert_allclose(a["objectives"], b["objectives"], rtol=1e-12)
        assert a["norm"] == pytest.approx(b["norm"], rel=1e-12)


def test_optimize_several_starts_and_stop_at_convergence():
    """A loss returning (total, per start): every start follows its own gradient, the history keeps each start's
    objective and the best; with a tolerance the loop stops once the best changed by < 1e-6 over 5 iterations."""
    target = jnp.array([[1.0], [-3.0], [0.25]])

    def loss(logits, sharpness):
        values = jnp.sum((logits - target) ** 2, axis=1) + jnp.arange(1.0, 4.0)
        return jnp.sum(values), values

    def on_iteration(logits):
        return {"largest_logit": float(jnp.max(jnp.abs(logits)))}

    result = optimize(loss, jnp.zeros((3, 1)), iterations=5, max_iterations=2000, tolerance=1e-6,
                      optimizer=optax.adam(0.05), progress=lambda _: None, on_iteration=on_iteration)
    history = result.history
    assert all(h["objective"] == min(h["objectives"]) and "largest_logit" in h for h in history)
    assert 5 < len(history) < 2000
    assert abs(history[-1]["objective"] - history[-6]["objective"]) <= 1e-6 * history[-1]["objective"]
    assert float(result.logits[0, 0]) == pytest.approx(1.0, abs=2e-2)  # the best start reached its minimum
    assert history[-1]["objective"] == pytest.approx(1.0, abs=1e-3)  # start 0 is the best (offset 1)
    assert all(h < s for h, s in zip(history[-1]["objectives"], history[0]["objectives"]))  # every start moved


@pytest.mark.slow  # the whole study end to end through the CLI: ~45 s of compiles
def test_design_command_small_study(tmp_path, capsys, monkeypatch):
    study = tmp_path / "config.toml"
    study.write_text("[study]\nkind='graded_chain'\niterations=2\nlearning_rate=0.3\n"
                     "[parameters]\nbeads=6\nduration=2e-4\ntemperature=20.0\n")
    assert main(["design", str(study), "--out", str(tmp_path / "out"), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert sorted(data) == sorted(["objective_initial", "objective_final", "objective_baseline",
                                   "hard_objective_final", "hard_objective_baseline", "iterations", "wall_time"])
    assert data["iterations"] == 2 and np.isfinite(data["hard_objective_final"])
    assert (tmp_path / "out" / "design.png").exists() and (tmp_path / "out" / "checkpoint.pkl").exists()
    # --resume reaches optimize(resume=True, the checkpoint of the output folder); what resuming does is
    # tested in test_optimize_resume_loses_nothing (a real second run here would compile everything again)

    class Reached(Exception):
        pass

    def optimize_stub(*args, resume, checkpoint, **kwargs):
        raise Reached((resume, checkpoint))

    monkeypatch.setattr(gcjax.studies.design, "optimize", optimize_stub)
    with pytest.raises(Reached) as reached:
        main(["design", str(study), "--out", str(tmp_path / "out"), "--resume", "--json"])
    assert reached.value.args[0] == (True, tmp_path / "out" / "checkpoint.pkl")


def test_optimize_stops_at_a_non_finite_objective_and_keeps_the_last_finite_checkpoint(tmp_path):
    def loss(logits, sharpness):  # finite for the first iterations, then log of a negative number: NaN
        return jnp.sum(logits ** 2) + jnp.log(1.0 - jnp.sum(logits))

    path = tmp_path / "checkpoint.pkl"
    start = jnp.zeros((2, 2))
    with pytest.raises(gcjax.OptimizationError, match=r"iteration (\d+): non-finite") as info:
        optimize(loss, start, iterations=50, optimizer=optax.sgd(0.3), checkpoint=path, progress=lambda _: None)
    error = info.value
    assert error.iteration > 1
    saved = pickle.loads(path.read_bytes())
    assert len(saved["history"]) == error.iteration - 1 == len(error.result.history)
    assert all(np.isfinite(h["objective"]) for h in saved["history"])
    # the error carries the logits at which the objective was last finite; the checkpoint the resume point
    assert np.isfinite(float(loss(error.result.logits, 1.0)))
    assert not np.isfinite(float(loss(jnp.asarray(saved["logits"]), 1.0)))


def test_optimize_stops_at_a_non_finite_gradient():
    def loss(logits, sharpness):  # finite value, infinite derivative of sqrt at 0
        return jnp.sum(jnp.sqrt(jnp.abs(logits)))

    with pytest.raises(gcjax.OptimizationError, match="iteration 1: non-finite gradient; 4 of 4"):
        optimize(loss, jnp.zeros((2, 2)), iterations=3, progress=lambda _: None)


def test_design_command_exits_2_on_a_non_finite_objective(tmp_path, capsys, monkeypatch):
    import gcjax.studies.design as studies

    # the study's loss replaced by a cheap one that is NaN (the study's own losses are tested finite below)
    monkeypatch.setattr(studies.Problem, "loss", lambda self, law, **kwargs:
                        lambda logits, sharpness: jnp.sum(logits * sharpness) * jnp.nan)
    study = tmp_path / "config.toml"
    study.write_text("[study]\nkind='graded_chain'\niterations=2\n[parameters]\nbeads=4\nduration=5e-5\n")
    assert main(["design", str(study), "--out", str(tmp_path / "out"), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "iteration 1: non-finite objective" in captured.err
    assert "Traceback" not in captured.err and not (tmp_path / "out" / "result.json").exists()


def test_graded_chain_robustness_variants_change_one_thing_each():
    from gcjax.studies.design import graded_chain_problem

    problem = graded_chain_problem(beads=4, duration=1e-4, striker_speed=0.1, objective="peak")
    variants = problem.variants()
    assert set(variants) == {"speed x0.8", "speed x1.2", "dt / 2"}
    assert variants["dt / 2"].dt == pytest.approx(problem.dt / 2, rel=1e-15)
    assert variants["dt / 2"].steps == pytest.approx(2 * problem.steps, abs=1)
    for name, factor in (("speed x0.8", 0.8), ("speed x1.2", 1.2)):
        assert variants[name].design.scene.velocity[0, 2] == pytest.approx(-0.1 * factor, rel=1e-15)
        assert variants[name].dt == problem.dt and variants[name].steps == problem.steps


@pytest.mark.parametrize("kind,parameters", [
    ("stripe_guide", dict(layers=14, width=6, duration=4e-5, window=(1e-5, 4e-5), frames=8)),
    # ~35 s of compiles each: in the slow run (CI runs both)
    pytest.param("protect", dict(layers=8, width=4, duration=4e-5), marks=pytest.mark.slow),
    pytest.param("graded_chain", dict(beads=10, duration=1e-4), marks=pytest.mark.slow),
    pytest.param("steer", dict(rows=4, width=7, duration=3e-5), marks=pytest.mark.slow),
    pytest.param("shield", dict(rows=5, width=7, duration=3e-5), marks=pytest.mark.slow),
    pytest.param("plate", dict(layers=3, nx=5, ny=4, duration=2e-5), marks=pytest.mark.slow),
])
def test_every_design_study_has_a_finite_loss_and_gradient_at_its_initial_logits(kind, parameters):
    from gcjax.studies.design import STUDY_KINDS

    problem = STUDY_KINDS[kind](**parameters)
    design = problem.design
    logits = design.initial_logits(problem.initial, strength=1.0)  # as run_study starts
    value, gradient = jax.jit(jax.value_and_grad(problem.loss(design.scene.law)))(logits, 1.0)
    assert np.isfinite(float(value))
    assert np.all(np.isfinite(np.asarray(gradient))) and float(jnp.max(jnp.abs(gradient))) > 0


@pytest.mark.slow  # ~2 min of compiles: the multi-start gradient, three evaluator batches, five variants
def test_impact_study_end_to_end(tmp_path, capsys):
    """design/steer's pipeline at reduced size through the CLI: the named metrics of every layout, the polish
    never worse than the best start's projection, CMA-ES and random search with the gradient's wall time, the
    robustness re-runs (the nominal case equals the reported optimum exactly)."""
    pytest.importorskip("evosax")
    study = tmp_path / "config.toml"
    study.write_text("[study]\nkind='steer'\niterations=3\nlearning_rate=0.5\nsharpness=[1.0, 4.0]\nstarts=2\n"
                     "polish_rounds=2\npopulation=4\ngradient_free=true\nrobustness=true\n"
                     "[parameters]\nrows=5\nwidth=7\nduration=5e-5\n")
    out = tmp_path / "out"
    assert main(["design", str(study), "--out", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    metrics = data["metrics"]
    assert {"optimised", "uniform SS440c", "30 deg stripes"} <= set(metrics)
    assert metrics["optimised"]["steering_angle_deg"] == pytest.approx(-data["hard_objective_final"], rel=1e-12)
    assert all(0.0 < row["mass"] < 0.2 for row in metrics.values())
    history = json.loads((out / "history.json").read_text())
    assert len(history) == 3 and all(len(h["objectives"]) == 2 and len(h["hard"]) == 2 for h in history)
    assert data["hard_objective_final"] <= min(history[-1]["hard"])  # the polish accepts only improvements
    for name in ("cma_es", "random_search"):
        assert data["gradient_free"][name]["simulations"] >= 4 and np.isfinite(data["gradient_free"][name]["best"])
    cases = data["robustness"]["cases"]
    assert len(cases) == 6 and cases["nominal"]["objective"] == pytest.approx(data["hard_objective_final"], rel=1e-12)
    assert all(v >= 0 for v in data["robustness"]["spread"].values())
    assert (out / "design.png").stat().st_size > 50_000


@pytest.mark.slow  # ~40 s of compiles
def test_steering_angle_gradient_matches_central_differences():
    """d(steering angle)/d(logit) through a striker scene (Hertz law, exact) against central differences."""
    from gcjax.studies.design import steer_problem

    problem = steer_problem(rows=4, width=7, duration=4e-5, smoothing=0.0)
    design = problem.design
    scene = design.scene.replace(law=ContactLaw(kind="hertz"))
    run = gcjax.make_rollout(scene, steps=problem.steps, dt=problem.dt, observe=problem.observe)
    angle = gcjax.transmitted_angle(scene)

    def f(logits):
        return angle(run(design.material(logits, 1.0)), None, None)

    logits = design.initial_logits(None, seed=2) + 0.3 * jax.random.normal(jax.random.PRNGKey(0), (design.n_free, 2))
    gradient = np.asarray(jax.jit(jax.grad(f))(logits))
    k = np.unravel_index(np.argmax(np.abs(gradient)), gradient.shape)
    h = 1e-4
    step = jnp.zeros_like(logits).at[k].set(h)
    central = (float(jax.jit(f)(logits + step)) - float(jax.jit(f)(logits - step))) / (2 * h)
    assert abs(gradient[k]) > 1e-4 and gradient[k] == pytest.approx(central, rel=1e-5)


def test_replot_redraws_a_finished_study_without_optimising(tmp_path, monkeypatch):
    """``gcjax design STUDY --replot`` redraws design.png from the committed result.json and history.json of
    design/graded_chain (no optimisation: the optimiser is made to fail); a missing result file and a result
    of another study are refused with errors that name the file and the fix."""
    import shutil

    import gcjax.studies.design as design_study

    root = Path(__file__).resolve().parents[1] / "design" / "graded_chain"
    study = tmp_path / "config.toml"
    shutil.copy(root / "config.toml", study)
    (tmp_path / "results").mkdir()
    for name in ("result.json", "history.json"):
        shutil.copy(root / "results" / name, tmp_path / "results" / name)

    def no_optimisation(*args, **kwargs):
        raise AssertionError("--replot optimised")

    monkeypatch.setattr(design_study, "optimize", no_optimisation)
    assert main(["design", str(study), "--replot"]) == 0
    assert (tmp_path / "results" / "design.png").stat().st_size > 30_000
    (tmp_path / "results" / "history.json").unlink()
    with pytest.raises(FileNotFoundError, match="history.json.*run the study first"):
        design_study.replot_study(study)
    shutil.copy(root / "results" / "history.json", tmp_path / "results" / "history.json")
    other = tmp_path / "steer.toml"
    other.write_text("[study]\nkind='steer'\n[parameters]\nrows=5\nwidth=7\n")
    with pytest.raises(ValueError, match="'graded_chain' study of 51 particles.*give its own study file"):
        design_study.replot_study(other, tmp_path / "results")
