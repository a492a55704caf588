"""Other crystal orientations (issue 13 item 4): FCC cut on its (111) and (100) planes, and the plane-wave
scaling of PHYSICS.md section 4 through them."""

import math

import numpy as np
import pytest

import gcjax
from gcjax import fcc, hcp, make_scene
from gcjax._wavespeed import DRIVE_DURATION, wave_lattice, wave_speed
from gcjax.cli import main

RADIUS = 3.175e-3


def _stacking(lattice, period):
    """Whether layer k + ``period`` repeats layer k's sphere positions in x-y."""
    xy = lambda k: np.sort(np.round(lattice.positions[lattice.layer == k, :2] / RADIUS, 9), axis=0)  # noqa: E731
    return np.array_equal(xy(0), xy(period))


@pytest.mark.parametrize("face,ny,contacts,cos_theta", [("111", 6, 3, math.sqrt(2 / 3)), ("100", 4, 4, math.sqrt(0.5))])
def test_fcc_faces_are_fcc(face, ny, contacts, cos_theta):
    """Every sphere of the periodic crystal touches 12 (6 fewer on the top and bottom faces for (111),
    4 for (100)) at exactly 2R, its bonds to the next layer are n_c at theta; (111) stacks ABC, not HCP's AB."""
    lattice = fcc(7, 4, ny, face=face)
    scene = make_scene(lattice, "ss302")  # checks the coordination against the lattice's own
    i, j, d0 = scene.bonds
    np.testing.assert_allclose(np.linalg.norm(d0, axis=1), 2 * RADIUS, rtol=1e-12)
    coordination = np.bincount(np.concatenate([i, j]), minlength=lattice.n_particles)
    inner = (lattice.layer > 0) & (lattice.layer < lattice.n_layers - 1)
    assert np.all(coordination[inner] == 12) and np.all(coordination[~inner] == 12 - contacts)
    down = lattice.layer[j] == lattice.layer[i] + 1
    np.testing.assert_allclose(np.abs(d0[down, 2]) / (2 * RADIUS), cos_theta, rtol=1e-12)
    assert np.sum(down) == contacts * np.sum(lattice.layer < lattice.n_layers - 1)
    if face == "111":
        assert _stacking(lattice, 3) and not _stacking(lattice, 2) and _stacking(hcp(4, 4, 6), 2)
    else:
        assert _stacking(lattice, 2) and not _stacking(lattice, 1)


def test_fcc_options_are_checked():
    with pytest.raises(ValueError, match="face: got '110'"):
        fcc(3, 4, 4, face="110")
    with pytest.raises(ValueError, match="even number of rows"):
        fcc(3, 4, 5, face="111")
    with pytest.raises(ValueError, match="orientation: 'fcc100' is a 3D crystal"):
        wave_lattice(2, 10, orientation="fcc100")
    assert main(["wavespeed", "--dim", "2", "--material", "ss302", "--orientation", "fcc111"]) == 2


def test_plane_wave_through_fcc_100_equals_the_chain():
    """FCC (100): n_c = 4 at 45 deg, A = sqrt(4) cos^2 45 = 1. With the drive scaled to the reduced chain's time
    (1 / (sqrt(n_c) cos theta)) and the linearised kinematics, the plane wave is exactly a chain's (2e-5)."""
    lattice = wave_lattice(3, 50, orientation="fcc100")
    scale = 1.0 / (math.sqrt(lattice.contacts_to_next_layer) * lattice.cos_theta)
    crystal = wave_speed(3, "ss302", orientation="fcc100", drive_duration=DRIVE_DURATION * scale, small_strain=True)
    chain = wave_speed(1, "ss302", small_strain=True)
    assert crystal["simulated_particles"] == 50  # one particle per layer
    assert abs(crystal["speed"] / chain["speed"] - lattice.geometry_factor) < 2e-5


def test_plane_wave_does_not_see_the_stacking():
    """HCP (ABAB) and FCC (111) (ABC) have the same layers and the same bonds to the next layer: the seed's
    plane wave travels through both at the same speed (1e-12)."""
    speeds = [wave_speed(3, "ss302", orientation=o)["speed"] for o in ("hcp", "fcc111")]
    assert abs(speeds[0] - speeds[1]) < 1e-12 * speeds[0]


def test_orientation_command_json(tmp_path, capsys):
    assert main(["orientation", "--out", str(tmp_path), "--json"]) == 0
    rows = gcjax.cli.json.loads(capsys.readouterr().out)["rows"]
    exact = [r for r in rows if r["protocol"] == "scaled drive, linearised kinematics"]
    assert len(exact) == 5 and max(abs(r["deviation"]) for r in exact) < 2e-5
    seed = {r["crystal"]: r for r in rows if r["protocol"] == "seed (100 us drive)"}
    assert seed["FCC (100)"]["ratio_to_chain"] < 1.0 < seed["HCP (0001)"]["ratio_to_chain"]
    assert (tmp_path / "orientation.png").exists()
