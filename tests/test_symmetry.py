"""The smallest periodic cell (gcjax._symmetry) equals the full cell, and is used only where it applies."""

import numpy as np
import pytest

import gcjax
from gcjax._symmetry import reduce_scene

OBSERVE = gcjax.Observe(peak_speed=True, peak_force=True, flat_force=True, energy=True, layer_speed=True,
                        frames_every=40, flat_contacts=True)


def _scenes():
    """Layer-uniform periodic scenes (name, marks, scene): wave drives, an impactor flat, a striker layer,
    both laws and the rate law, 2D and 3D."""
    hex_lattice = gcjax.hexagonal(12, 5)
    hcp_lattice = gcjax.hcp(8, 3, 4)
    layout = (np.arange(hex_lattice.n_particles) // 5 % 3 == 0).astype(int)  # layers of SS440c in SS302
    yield "hexagonal, plastic, drive, base, layered", (), gcjax.make_scene(
        hex_lattice, ["ss302", "ss440c"], layout, flats=[gcjax.base_flat(hex_lattice)],
        loads=[gcjax.wave_drive(hex_lattice, 3000.0, duration=20e-6)])
    yield "hexagonal, hertz, impactor, base", pytest.mark.slow, gcjax.make_scene(
        hex_lattice, "al2017", law=gcjax.ContactLaw(kind="hertz"),
        flats=[gcjax.base_flat(hex_lattice), gcjax.impactor(hex_lattice, mass=0.05, speed=1.5)])
    velocity = np.zeros((hcp_lattice.n_particles, 3))
    velocity[hcp_lattice.layer == 0, 2] = -1.0
    yield "hcp, plastic, striker layer, base", pytest.mark.slow, gcjax.make_scene(
        hcp_lattice, "ss440c", flats=[gcjax.base_flat(hcp_lattice)], velocity=velocity)
    yield "hcp, rate law, drive", pytest.mark.slow, gcjax.make_scene(
        hcp_lattice, "ss302", law=gcjax.ContactLaw(rate_dependent=True),
        loads=[gcjax.wave_drive(hcp_lattice, 2500.0, duration=15e-6)])


@pytest.mark.parametrize("name,scene", [pytest.param(n, s, marks=m, id=n) for n, m, s in _scenes()])
def test_reduced_cell_equals_full_cell(name, scene):
    """Every record of the one-particle-per-layer run equals the full periodic run to 1e-9 of its scale
    (round-off: the full cell's d0 differ in their last bits between the copies)."""
    full = gcjax.simulate(scene, duration=60e-6, observe=OBSERVE, symmetry=False)
    small = gcjax.simulate(scene, duration=60e-6, observe=OBSERVE)
    copies = scene.n_particles // scene.lattice.n_layers
    assert full.reduction is None and small.reduction.copies == copies
    assert small.simulated_particles == scene.lattice.n_layers
    a, b = full.observables, small.observables
    pairs = dict(peak_speed=(a.peak_speed, b.peak_speed), peak_force=(a.peak_force, b.peak_force),
                 flat_force=(a.flat_force, b.flat_force), energy=(a.energy, b.energy),
                 layer_speed=(a.layer_speed, b.layer_speed), displacement=(a.displacement, b.displacement),
                 velocity=(a.velocity, b.velocity), flat_velocity=(a.flat_velocity, b.flat_velocity),
                 frame_velocity=(a.frames.velocity, b.frames.velocity),
                 frame_force=(a.frames.contact_force, b.frames.contact_force),
                 flat_contact_peak_force=(a.flat_contact_peak_force, b.flat_contact_peak_force),
                 flat_contact_impulse=(a.flat_contact_impulse, b.flat_contact_impulse),
                 **{f"history{k}": (a.history[k], b.history[k]) for k in range(4)})
    for field, (x, y) in pairs.items():
        assert (x is None) == (y is None), field
        if x is None or np.size(x) == 0:
            continue
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, field
        scale = np.max(np.abs(x)) + 1e-300
        assert np.max(np.abs(x - y)) <= 1e-9 * scale, (field, np.max(np.abs(x - y)) / scale)
    assert np.max(np.abs(a.energy[:, 0])) > 0  # the wave ran
    np.testing.assert_allclose(float(a.peak_overlap_ratio), float(b.peak_overlap_ratio), rtol=1e-9)


def test_reduction_reports_why_not():
    """Scenes without the symmetry run on the full cell, with the reason."""
    lat = gcjax.hexagonal(6, 5)
    free = gcjax.hexagonal(6, 5, periodic=False)
    cases = {
        "free side": gcjax.make_scene(free, "ss302", loads=[gcjax.wave_drive(free, 1000.0)]),
        "layout": gcjax.make_scene(lat, ["ss302", "al2017"], np.arange(30) % 2),
        "load": gcjax.make_scene(lat, "ss302", loads=[gcjax.Load(np.array([2]), np.array([0, 0, -1.0]), 1e-5)]),
        "footprint": gcjax.make_scene(lat, "ss302", flats=[gcjax.impactor(
            lat, mass=0.1, speed=1.0, footprint=gcjax.hexagon(4e-3, center=(6e-3, 0.0)))]),
        "chain": gcjax.make_scene(gcjax.chain(6), "ss302"),
    }
    reasons = {name: reduce_scene(scene)[1] for name, scene in cases.items()}
    assert all(reduce_scene(scene)[0] is None for scene in cases.values())
    assert "different contacts" in reasons["free side"]
    assert "layout" in reasons["layout"] and "load" in reasons["load"]
    assert "footprint" in reasons["footprint"] and "one particle" in reasons["chain"]
    result = gcjax.simulate(cases["layout"], duration=5e-6)
    assert result.reduction is None and result.simulated_particles == 30


def test_reduced_error_names_a_full_particle():
    """A run that goes out of range on the reduced cell names a particle of the full scene."""
    lat = gcjax.hexagonal(6, 5)
    velocity = np.zeros((lat.n_particles, 3))
    velocity[lat.layer == 0, 2] = -400.0
    scene = gcjax.make_scene(lat, "al2017", law=gcjax.ContactLaw(kind="hertz"), velocity=velocity,
                             flats=[gcjax.base_flat(lat)])
    errors = []
    for symmetry in (False, True):
        with pytest.raises(gcjax.SimulationError) as caught:
            gcjax.simulate(scene, duration=200e-6, symmetry=symmetry, dt=2e-7, check_time_step=False)
        errors.append(caught.value)
    assert errors[0].step == errors[1].step and errors[0].code == errors[1].code
    if errors[1].code == 2:
        i, j, _ = scene.bonds
        assert scene.lattice.layer[i[errors[1].index]] == scene.lattice.layer[i[errors[0].index]]
    else:
        assert scene.lattice.layer[errors[1].index] == scene.lattice.layer[errors[0].index]
