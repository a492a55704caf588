"""Property-based tests (hypothesis) of scene files: every invalid file gets a clear one-line error naming
its section or key before anything is compiled; every valid one runs, or stops with SimulationError, and
never ends in a traceback or a silent NaN."""

import json
import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gcjax
from gcjax.cli import main


def _toml_value(value):
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def to_toml(data: dict) -> str:
    """A scene dict as TOML: tables, arrays of tables (lists of dicts) and plain values."""
    lines = []

    def tables(name, entry):
        plain = {k: v for k, v in entry.items() if not (isinstance(v, list) and v and isinstance(v[0], dict))}
        lines.extend(f"{key} = {_toml_value(value)}" for key, value in plain.items())
        for key, value in entry.items():
            if key not in plain:
                for sub in value:
                    lines.append(f"[[{name}.{key}]]")
                    tables(f"{name}.{key}", sub)

    for section, body in data.items():
        for entry in body if isinstance(body, list) else [body]:
            lines.append(f"[[{section}]]" if isinstance(body, list) else f"[{section}]")
            tables(section, entry)
    return "\n".join(lines) + "\n"


MATERIALS = st.sampled_from(["ss440c", "ss302", "al2017", "brass260"])


@st.composite
def valid_scenes(draw):
    kind = draw(st.sampled_from(["chain", "hexagonal"]))
    layers = draw(st.integers(2, 5 if kind == "chain" else 3))
    lattice = dict(kind=kind, layers=layers)
    if kind == "hexagonal":
        lattice.update(width=draw(st.integers(2, 4)), periodic=False)
    data = dict(lattice=lattice, materials=dict(names=draw(st.lists(MATERIALS, min_size=1, max_size=2,
                                                                    unique=True))))
    data["materials"]["layers"] = draw(st.lists(st.integers(0, len(data["materials"]["names"]) - 1), min_size=1,
                                                max_size=layers))
    data["law"] = dict(kind=draw(st.sampled_from(["plastic", "hertz"])))
    flats = []
    if draw(st.booleans()):
        flats.append(dict(kind="base"))
    if draw(st.booleans()):
        flats.append(dict(kind="impactor", mass=draw(st.floats(0.01, 1.0)), speed=draw(st.floats(0.1, 5.0))))
    if flats:
        data["flats"] = flats
    if draw(st.booleans()):
        data["velocities"] = [dict(layers=[0], velocity=[0.0, 0.0, -draw(st.floats(0.1, 5.0))])]
    if draw(st.booleans()):
        data["loads"] = [dict(layers=[0], force=[0.0, 0.0, -draw(st.floats(1.0, 500.0))],
                              duration=draw(st.floats(1e-6, 1e-5)))]
    data["run"] = dict(duration=draw(st.floats(1e-6, 4e-6)))
    data["observe"] = dict(energy=True, frames_every=draw(st.sampled_from([0, 50])))
    return data


# one mutation that makes a valid file invalid: (what it breaks, the word the error must name)
def _mutations(data):
    return [
        (lambda d: d["lattice"].update(layers=0), "layers"),
        (lambda d: d["lattice"].update(layers="ten"), "layers"),
        (lambda d: d["lattice"].update(radius=-1e-3), "radius"),
        (lambda d: d["lattice"].update(kind="cubic"), "kind"),
        (lambda d: d["lattice"].update(layres=3), "layres"),
        (lambda d: d["materials"].update(names=["steel"]), "steel"),
        (lambda d: d["materials"].update(layers=[7]), "layout"),
        (lambda d: d["law"].update(kind="linear"), "kind"),
        (lambda d: d["law"].update(smoothing=2.0), "smoothing"),
        (lambda d: d["run"].update(duration=-1.0), "duration"),
        (lambda d: d["run"].update(duration=float("nan")), "duration"),
        (lambda d: d["run"].update(dt=0.0), "dt"),
        (lambda d: d["run"].update(dtype="float16"), "dtype"),
        (lambda d: d["run"].pop("duration"), "duration"),
        (lambda d: d["observe"].update(frames_every=-5), "frames_every"),
        (lambda d: d["observe"].update(energy="yes"), "energy"),
        (lambda d: d.update(flats=[dict(kind="impactor", mass=-1.0, speed=1.0)]), "mass"),
        (lambda d: d.update(flats=[dict(kind="impactor", mass=0.1, speed=float("inf"))]), "speed"),
        (lambda d: d.update(flats=[dict(kind="wall")]), "kind"),
        (lambda d: d.update(loads=[dict(layers=[99], force=[0.0, 0.0, -1.0], duration=1e-6)]), "layers"),
        (lambda d: d.update(loads=[dict(layers=[0], force=[0.0, -1.0], duration=1e-6)]), "force"),
        (lambda d: d.update(loads=[dict(layers=[0], force=[0.0, 0.0, -1.0], duration=-1e-6)]), "duration"),
        (lambda d: d.update(velocities=[dict(particles=[-1], velocity=[0.0, 0.0, 1.0])]), "particles"),
        (lambda d: d.update(velocities=[dict(layers=[0], velocity=[0.0, 0.0, float("nan")])]), "velocity"),
        (lambda d: d.update(bogus=dict(x=1)), "bogus"),
        (lambda d: d.update(materials=dict(custom=[dict(name="m", youngs_modulus=-1.0, poisson_ratio=0.3,
                                                        density=8000.0, yield_stress=5e8)])), "youngs_modulus"),
    ]


@st.composite
def invalid_scenes(draw):
    data = draw(valid_scenes())
    mutations = _mutations(data)
    mutate, word = mutations[draw(st.integers(0, len(mutations) - 1))]
    mutate(data)
    return data, word


def _run(tmp_path, data, capsys):
    path = tmp_path / "scene.toml"
    path.write_text(to_toml(data))
    code = main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    return code, *capsys.readouterr()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(invalid_scenes())
def test_invalid_scene_files_get_a_clear_error_before_compiling(tmp_path, capsys, monkeypatch, case):
    data, word = case

    def no_compile(*args, **kwargs):
        raise AssertionError("an invalid scene file reached the rollout")

    for module in (gcjax._rollout, gcjax._simulate):  # make_rollout, and simulate's name for it
        monkeypatch.setattr(module, "make_rollout", no_compile)
    code, out, err = _run(tmp_path, data, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and out == ""
    assert len(lines) == 1 and lines[0].startswith("gcjax: error:"), err
    assert word in lines[0], (word, lines[0])


@settings(max_examples=2, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(valid_scenes())
def test_valid_scene_files_run_or_stop_cleanly(tmp_path, capsys, data):
    code, out, err = _run(tmp_path, data, capsys)
    assert "Traceback" not in err
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    if code == 2:  # stopped: one error line, the partial results marked
        assert [line for line in err.splitlines() if line.startswith("gcjax: error:")] and "stopped" in summary
    else:
        assert code == 0 and "stopped" not in summary
        assert all(math.isfinite(v) for v in summary["energy"].values())
        # 1e-5 as in test_rollout's ledger tests: RK4 loses its order at contact onset (F ~ delta^1.5), and a
        # 2-bead plastic chain at 1 m/s run for 4 default steps closes its ledger to 1.2e-6 (found by hypothesis)
        assert summary["energy"]["balance_error"] < 1e-5
