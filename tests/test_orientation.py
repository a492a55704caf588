"""Other crystal orientations (issue 13 item 4): FCC cut on its (111) and (100) planes, close-packed rows normal
to the face (2D hexagonal, HCP (11-20)), and the plane wave through them against PHYSICS.md section 4."""

import math

import numpy as np
import pytest

import gcjax
from gcjax import ContactLaw, Observe, chain, fcc, hcp, hexagonal, make_scene, simulate, wave_drive
from gcjax._contact import contact_parameters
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
    with pytest.raises(ValueError, match="orientation: got 'fcc100' for dim = 2; use one of hcp, rows_normal"):
        wave_lattice(2, 10, orientation="fcc100")
    with pytest.raises(ValueError, match="orientation: got 'rows_normal' for dim = 3"):
        wave_lattice(3, 10, orientation="rows_normal")
    assert main(["wavespeed", "--dim", "2", "--material", "ss302", "--orientation", "fcc111"]) == 2
    assert main(["wavespeed", "--dim", "3", "--material", "ss302", "--orientation", "rows_normal"]) == 2
    with pytest.raises(ValueError, match="rows: got 'diagonal'"):
        hexagonal(4, 4, rows="diagonal")
    with pytest.raises(ValueError, match="basal: got 'tilted'"):
        hcp(4, 4, 4, basal="tilted")
    with pytest.raises(ValueError, match="nx: got 5; .* even number of basal planes"):
        hcp(4, 5, 2, basal="normal")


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
    linearised = [r for r in rows if r["protocol"] == "scaled drive, linearised kinematics"]
    exact = [r for r in linearised if r["reduces_to_chain"]]
    assert len(linearised) == 7 and len(exact) == 5 and max(abs(r["deviation"]) for r in exact) < 2e-5
    farther = [r for r in linearised if not r["reduces_to_chain"]]
    assert {r["crystal"] for r in farther} == {"hexagonal, rows normal to the face", "HCP (11-20), basal plane normal"}
    assert all(0.01 < r["deviation"] < 0.05 for r in farther)  # measured +3.3 % and +3.0 %: dispersion, no reduction
    seed = {r["crystal"]: r for r in rows if r["protocol"] == "seed (100 us drive)"}
    assert seed["FCC (100)"]["ratio_to_chain"] < 1.0 < seed["HCP (0001)"]["ratio_to_chain"]
    assert (tmp_path / "orientation.png").exists()


def _bond_vectors(lattice):
    """The crystal's bond directions (d0 and -d0, rounded in units of R) as a set."""
    _, _, d0 = make_scene(lattice, "ss302").bonds
    return {tuple(v) for v in np.round(np.concatenate([d0, -d0]) / RADIUS, 9) + 0.0}


@pytest.mark.parametrize("lattice,turned", [
    (hexagonal(8, 4, rows="normal"), lambda d: d[:, [2, 1, 0]]),  # rows parallel, turned 90 deg in x-z
    (hcp(8, 4, 3, basal="normal"), lambda d: d[:, [2, 1, 0]]),  # basal planes normal to z, c axis turned onto x
])
def test_rows_normal_crystals_are_the_seed_crystals_turned(lattice, turned):
    """Close-packed rows normal to the face: every sphere touches 6 (2D) or 12 (3D) at exactly 2R, fewer only at
    the top and bottom faces, and the bond directions are the seed crystal's with its x and z axes swapped (a
    quarter turn up to the bonds' inversion symmetry); contacts reach 2 layers: n_c at 60 deg to the next layer
    and 1 straight down to the one after, as :class:`gcjax.Lattice` says (make_scene checks the coordination)."""
    seed = hexagonal(8, 4) if lattice.dimension == 2 else hcp(8, 4, 4)
    _, _, seed_d0 = make_scene(seed, "ss302").bonds
    seed_vectors = {tuple(v) for v in np.round(turned(np.concatenate([seed_d0, -seed_d0])) / RADIUS, 9) + 0.0}
    assert _bond_vectors(lattice) == seed_vectors
    i, j, d0 = make_scene(lattice, "ss302").bonds
    np.testing.assert_allclose(np.linalg.norm(d0, axis=1), 2 * RADIUS, rtol=1e-12)
    apart = np.abs(lattice.layer[j] - lattice.layer[i])
    cos = np.abs(d0[:, 2]) / np.linalg.norm(d0, axis=1)
    np.testing.assert_allclose(cos[apart == 1], 0.5, atol=1e-12)
    np.testing.assert_allclose(cos[apart == 2], 1.0, atol=1e-12)
    deep = lattice.layer < lattice.n_layers - 2
    assert np.sum(apart == 1) == lattice.contacts_to_next_layer * np.sum(lattice.layer < lattice.n_layers - 1)
    assert np.sum(apart == 2) == np.sum(deep) and lattice.contact_reach == 2 and not lattice.plane_wave_is_a_chain


@pytest.mark.parametrize("lattice", [chain(6), hexagonal(6, 4), hexagonal(6, 4, rows="normal"), hcp(6, 3, 4),
                                     hcp(6, 4, 2, basal="normal"), fcc(6, 3, 4), fcc(6, 3, 3, face="100")],
                         ids=lambda lat: f"{lat.kind}-{lat.n_particles}")
def test_geometry_factor_and_load_sharing_from_the_bonds(lattice):
    """A and the drive's load sharing from the bonds of a sphere in the middle, independently of the lattice's
    own description: the layered lattice's long-wave stiffness sum_b cos^2 theta_b dz_b^2 / 2 over its bonds
    (against the chain's (2R)^2) gives A^2, and sum cos theta_b over its bonds down gives the load sharing."""
    i, j, d0 = make_scene(lattice, "ss302").bonds
    middle = np.flatnonzero(lattice.layer == lattice.n_layers // 2)[0]
    mine = np.concatenate([d0[i == middle], -d0[j == middle]])
    length = np.linalg.norm(mine, axis=1)
    cos_squared = (mine[:, 2] / length) ** 2
    stiffness = 0.5 * np.sum(cos_squared * mine[:, 2] ** 2) / (2 * RADIUS) ** 2
    assert abs(math.sqrt(stiffness) - lattice.geometry_factor) < 1e-12
    down = mine[:, 2] < -1e-9 * RADIUS
    assert abs(np.sum(-mine[down, 2] / length[down]) - lattice.load_sharing) < 1e-12


def test_plane_wave_with_contacts_two_layers_down_is_its_layer_equation():
    """Rows normal to the face, Hertz law, linearised kinematics: a plane wave is the layer equation
    m u_k'' = sum_m n_m cos(theta_m) [f(cos theta_m (u_{k-m} - u_k)) - f(cos theta_m (u_k - u_{k+m}))] with
    f = k_H delta^1.5 and families (1, 2, 1/2), (2, 1, 1) (u down, the drive on layer 0): gcjax's periodic
    crystal equals that equation integrated by scipy's DOP853 (rtol 1e-11) to 1e-6 of the peak speed (measured
    1e-9 with RK4 at dt 2 ns) in every layer at every step, the last layer reached."""
    from scipy.integrate import solve_ivp

    layers, force, duration, stop = 12, 200.0, 10e-6, 45e-6
    lattice = hexagonal(layers, 3, rows="normal")
    load = wave_drive(lattice, force, duration=duration)
    scene = make_scene(lattice, "ss302", law=ContactLaw(kind="hertz"), loads=[load], small_strain=True)
    result = simulate(scene, duration=stop, dt=2e-9, observe=Observe(peak_force=False, flat_force=False,
                                                                      layer_speed=True, peak_speed=False))
    gcjax_speed = np.asarray(result.observables.layer_speed)  # m/s, along the drive (down)
    steel = gcjax.material("ss302")
    params = contact_parameters(steel, steel, RADIUS, RADIUS)
    k_hertz, mass = float(params.hertz_coefficient), float(steel.density) * 4 / 3 * np.pi * RADIUS ** 3
    drive = force * lattice.load_sharing

    def rate(t, y):
        u, v = y[:layers], y[layers:]
        a = np.zeros(layers)
        for apart, count, cos in lattice.contact_families:
            delta = np.clip(cos * (u[:-apart] - u[apart:]), 0.0, None)
            push = count * cos * k_hertz * delta ** 1.5
            a[:-apart] -= push
            a[apart:] += push
        a[0] += drive if t < duration else 0.0
        return np.concatenate([v, a / mass])

    times = result.times
    reference = solve_ivp(rate, (0.0, stop), np.zeros(2 * layers), method="DOP853", rtol=1e-11, atol=1e-16,
                          t_eval=times, max_step=duration / 50).y[layers:].T
    peak = np.abs(reference).max()
    assert peak > 0.1 and np.abs(gcjax_speed[:, -1]).max() > 0.1 * peak  # the wave reached the last layer
    np.testing.assert_allclose(gcjax_speed, reference, atol=1e-6 * peak)
