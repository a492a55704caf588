"""Scene files and the run / wavespeed commands."""

import json

import numpy as np
import pytest

import gcjax
from gcjax.cli import main


def write(tmp_path, text, name="scene.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


SMALL = """
[lattice]
kind = "hcp"
layers = 2
nx = 6
ny = 6
periodic = false
[materials]
names = ["brass260", "ss302"]
layers = [0, 1]
[[flats]]
kind = "base"
[[flats]]
kind = "impactor"
mass = 0.2
speed = 1.0
hexagon_side = 8e-3
[run]
duration = 6e-5
[observe]
energy = true
"""


def test_scene_file_builds_what_it_says(tmp_path):
    scene, options, observe = gcjax.load_scene_file(write(tmp_path, SMALL))
    assert scene.lattice.kind == "hcp" and scene.n_particles == 72
    assert [f.name for f in scene.flats] == ["base", "impactor"]
    assert scene.flats[1].velocity == -1.0 and scene.flats[1].mass == 0.2
    np.testing.assert_array_equal(scene.layout.argmax(axis=1), scene.lattice.layer % 2)
    assert options["duration"] == 6e-5 and observe.energy


def test_scene_file_fcc_lattice(tmp_path):
    scene, _, _ = gcjax.load_scene_file(write(tmp_path, "[lattice]\nkind='fcc'\nface='100'\nlayers=4\nnx=3\nny=3\n"
                                                         "[run]\nduration=1e-5\n"))
    assert scene.lattice.kind == "fcc" and scene.lattice.contacts_to_next_layer == 4 and scene.n_particles == 36


@pytest.mark.parametrize("text,particles", [("kind='hexagonal'\nrows='normal'\nwidth=3", 18),
                                            ("kind='hcp'\nbasal='normal'\nnx=4\nny=2", 48)])
def test_scene_file_rows_normal_to_the_face(tmp_path, text, particles):
    scene, _, _ = gcjax.load_scene_file(write(tmp_path, f"[lattice]\n{text}\nlayers=6\n[run]\nduration=1e-5\n"))
    assert scene.lattice.farther_contacts == ((2, 1, 1.0),) and scene.n_particles == particles


@pytest.mark.parametrize("text,match", [
    ("[lattice]\nkind='cubic'\n[run]\nduration=1e-5", "kind"),
    ("[lattice]\nlayres=3\n[run]\nduration=1e-5", "unknown key 'layres'"),
    ("[materials]\nnames=['steel']\n[run]\nduration=1e-5", "unknown material"),
    ("[lattice]\nkind='chain'\n", "duration"),
    ("[[flats]]\nkind='impactor'\n[run]\nduration=1e-5", "mass"),
    ("[bogus]\n", "unknown section"),
    ("[lattice]\nkind='hcp'\nface='100'\n[run]\nduration=1e-5", "face: applies to kind = 'fcc' only"),
    ("[lattice]\nkind='fcc'\nface='110'\n[run]\nduration=1e-5", "face: got '110'"),
    ("[lattice]\nkind='hcp'\nrows='normal'\n[run]\nduration=1e-5", "rows: applies to kind = 'hexagonal' only"),
    ("[lattice]\nkind='hexagonal'\nbasal='normal'\n[run]\nduration=1e-5", "basal: applies to kind = 'hcp' only"),
    ("[lattice]\nkind='hexagonal'\nrows='up'\n[run]\nduration=1e-5", "rows: got 'up'"),
])
def test_scene_file_errors_name_the_field(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        gcjax.load_scene_file(write(tmp_path, text))


def test_run_command_writes_outputs(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(write(tmp_path, SMALL)), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scene"]["particles"] == 72
    assert summary["simulated_particles"] == 72  # free sides and a footprint: the whole crystal runs
    assert summary["flats"]["impactor"]["peak_force"] > 0
    # the 8 mm hexagon centred on the middle top sphere covers it and its 6 neighbours (6.35 mm < inradius 6.93)
    assert summary["flats"]["impactor"]["spheres"] == 7 and summary["flats"]["base"]["spheres"] == 36
    assert -1.0 < summary["flats"]["impactor"]["final_velocity"] < 1.0
    assert summary["energy"]["balance_error"] < 1e-6
    data = np.load(out / "observables.npz")
    assert data["flat_force"].shape == (summary["steps"], 2)
    assert (out / "peak_force.png").stat().st_size > 10_000
    assert "peak force" in capsys.readouterr().out


STRIKER = """
[lattice]
kind = "hexagonal"
layers = 4
width = 7
periodic = false
[materials]
names = ["ss440c", "al2017"]
[[flats]]
kind = "base"
[striker]
speed = 2.0
material = "al2017"
[run]
duration = 4e-5
[observe]
flat_contacts = true
flat_force = false
"""


def test_scene_file_striker_and_per_sphere_base_forces(tmp_path, capsys):
    """[striker] over the top-centre sphere by default; [observe] flat_contacts gives each base sphere's peak
    force and impulse, summarised per flat with the steering angle (near 0 for this nearly symmetric strike)."""
    path = write(tmp_path, STRIKER)
    scene, _, observe = gcjax.load_scene_file(path)
    assert scene.n_particles == 29 and scene.striker.material == "al2017" and observe.flat_contacts
    np.testing.assert_allclose(scene.lattice.positions[-1], [6 * 3.175e-3, 0.0, 2 * 3.175e-3], rtol=1e-12)
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    base = summary["flats"]["base"]
    data = np.load(out / "observables.npz")
    assert base["largest_sphere_peak_force"] == pytest.approx(data["flat_contact_peak_force"].max())
    assert data["flat_contact_impulse"].sum() > 0 and abs(base["steering_angle_deg"]) < 1.0  # a symmetric strike
    assert summary["striker"]["particle"] == 28 and summary["striker"]["velocity"] == [0.0, 0.0, -2.0]
    assert "largest force from one sphere" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"\[striker\] speed: missing"):
        gcjax.load_scene_file(write(tmp_path, STRIKER.replace("speed = 2.0", ""), "bad.toml"))


def test_contacts_section_chooses_the_neighbour_list(tmp_path):
    scene, _, _ = gcjax.load_scene_file("examples/striker_from_distance.toml")
    assert scene.neighbour_list == gcjax.NeighbourList(skin=0.2) and scene.striker.standoff == 1.6e-3
    base = "[lattice]\nkind='hexagonal'\nlayers=3\nwidth=4\n[run]\nduration=1e-5\n"
    scene, _, _ = gcjax.load_scene_file(write(tmp_path, base))
    assert scene.neighbour_list is None  # static bonds by default
    for text, match in (("[contacts]\nkind='verlet'\n", r"\[contacts\] kind: got 'verlet'"),
                        ("[contacts]\nskin=0.1\n", r"\[contacts\] skin: applies to kind = 'neighbour_list'"),
                        ("[contacts]\nkind='neighbour_list'\nskin=-1\n", "skin: got -1"),
                        ("[contacts]\nkind='neighbour_list'\ncapacity=1.5\n", "capacity: got 1.5; it must be an")):
        with pytest.raises(ValueError, match=match):
            gcjax.load_scene_file(write(tmp_path, base + text, "bad.toml"))


def test_run_reports_the_neighbour_list(tmp_path, capsys):
    """A striker from 0.3 R above a small crystal through `gcjax run`: the summary gives the list's rebuilds and
    its slots, and the striker leaves moving up."""
    text = STRIKER.replace("speed = 2.0", "speed = 10.0\nstandoff = 1e-3").replace("duration = 4e-5", "duration = 1.6e-4")
    path = write(tmp_path, text + "[contacts]\nkind = 'neighbour_list'\nskin = 0.1\n")
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    contacts = summary["contacts"]
    assert contacts["rebuilds"] >= 1 and 0 < contacts["listed_at_end"] <= contacts["capacity"]
    assert summary["striker"]["final_velocity"][2] > 0  # it rebounded
    assert "neighbour list (skin 0.1 R): rebuilt" in capsys.readouterr().out


def test_examples_parse():
    for name in ("drop_tower", "wave_2d", "striker_2d", "striker_from_distance", "striker_friction"):
        scene, options, _ = gcjax.load_scene_file(f"examples/{name}.toml")
        assert scene.n_particles > 0 and options["duration"] > 0


def test_wavespeed_command_json(capsys):
    assert main(["wavespeed", "--dim", "1", "--material", "ss302", "--layers", "12", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert sorted(data) == sorted(["speed", "local_speeds", "arrival_times", "normalized_speed", "stiffness",
                                   "steps", "dt", "simulated_particles"])
    assert len(data["arrival_times"]) == 12 and len(data["local_speeds"]) == 11
    assert 0.85 < data["normalized_speed"] < 0.97  # PHYSICS.md section 6 expects 0.86-0.96
    assert data["speed"] == pytest.approx(np.mean(data["local_speeds"][4:11]))


def test_wavespeed_custom_material_and_errors(capsys):
    assert main(["wavespeed", "--dim", "1", "--density", "5000", "--youngs-modulus", "100e9", "--yield-stress",
                 "500e6", "--layers", "10", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["stiffness"] == pytest.approx(1.3711e7, rel=1e-4)
    assert main(["wavespeed", "--dim", "1", "--density", "5000"]) == 2
    assert "--youngs-modulus" in capsys.readouterr().err
    assert main(["wavespeed", "--dim", "4", "--material", "ss302"]) == 2
