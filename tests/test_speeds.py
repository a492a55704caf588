"""Higher impact speeds (issue 13 item 6): the speed at which the contact law's range check stops a run."""

import json

import numpy as np
import pytest

from gcjax import ContactLaw, Observe, SimulationError, chain, make_rollout, make_scene, simulate
from gcjax.cli import main
from gcjax.studies import speeds
from gcjax.studies.impact import impact_scene


def _pair(speed, law):
    """Two free spheres of brass meeting head on at relative speed ``speed`` (m/s)."""
    return make_scene(chain(2), "brass260", law=law, velocity=[[0.0, 0.0, -0.5 * speed], [0.0, 0.0, 0.5 * speed]])


@pytest.mark.parametrize("law", [ContactLaw(), ContactLaw(kind="hertz")], ids=["plastic", "hertz"])
def test_two_free_spheres_stop_at_the_closed_form_speed(law):
    """m v^2 / 4 = W(0.5 r*): 1 % below it the run completes with the largest overlap within 2 % of the
    range check's, 1 % above it the run stops with code 2 and a message that names the fix."""
    limit = speeds.pair_stop_speed("brass260", law=law)
    below = simulate(_pair(0.99 * limit, law), duration=6e-5).observables
    assert int(below.error[1]) == 0 and 0.98 < float(below.peak_overlap_ratio) < 1.0
    with pytest.raises(SimulationError, match="overlap beyond the contact law's range.*lower the impact energy") as stop:
        simulate(_pair(1.01 * limit, law), duration=6e-5)
    assert stop.value.code == 2


def test_speed_scale_equals_a_scene_built_at_that_speed():
    scene = make_scene(chain(6), "ss302", law=ContactLaw(kind="hertz"),
                       velocity=[[0.0, 0.0, -2.0]] + [[0.0, 0.0, 0.0]] * 5)
    faster = scene.replace(velocity=3.0 * scene.velocity)
    observe = Observe(energy=True)
    scaled = make_rollout(scene, steps=400, dt=2e-8, observe=observe)(scene.particle_material(), speed_scale=3.0)
    built = make_rollout(faster, steps=400, dt=2e-8, observe=observe)(faster.particle_material())
    for field in ("displacement", "velocity", "peak_force", "energy"):
        np.testing.assert_allclose(getattr(scaled, field), getattr(built, field), rtol=1e-13, atol=0, err_msg=field)


def test_stop_speed_in_a_crystal_is_bracketed_and_a_faster_strike_stops():
    """The search's bracket on a small brass crystal holds for simulate() with its own default dt: 2 % above
    the slowest stopped speed the run stops (code 2), 2 % below the fastest completed one it completes; the
    crystal behind the struck sphere lowers the stop speed below the free pair's (by < 10 %)."""
    result = speeds.stop_speed("brass260", rows=5, width=9, tolerance=0.02)
    assert result["speed_completed"] < result["speed_stopped"] <= 1.02 * result["speed_completed"]
    assert 0.9 * result["pair_stop_speed"] < result["speed_completed"] < result["pair_stop_speed"]
    assert "overlap beyond the contact law's range" in result["stop_message"]

    def strike(speed):
        return simulate(impact_scene(rows=5, width=9, materials=("brass260",), striker_material="brass260",
                                     striker_speed=speed, neighbour_list=speeds.NeighbourList()),
                        steps=result["steps"])

    with pytest.raises(SimulationError, match="overlap beyond") as stop:
        strike(1.02 * result["speed_stopped"])
    assert stop.value.code == 2
    assert float(strike(0.98 * result["speed_completed"]).observables.peak_overlap_ratio) < 1.0


def test_speeds_command_json(tmp_path, capsys):
    assert main(["speeds", "--materials", "al2017", "--tolerance", "0.05", "--out", str(tmp_path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)["results"][0]
    assert result["material"] == "al2017" and result["speed_completed"] < result["speed_stopped"]
    assert result["validity_speed"] < result["speed_completed"]
    assert (tmp_path / "stop_speeds.png").exists() and (tmp_path / "stop_speeds.json").exists()
    assert main(["speeds", "--materials", "steel"]) == 2
