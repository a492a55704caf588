"""Oblique sphere impacts (gcjax.studies.oblique): the measures against exact ledgers and the geometry of
frictionless contacts."""

import math

import numpy as np
import pytest

from gcjax import ContactLaw
from gcjax.studies import oblique

HERTZ = ContactLaw(kind="hertz")
SMALL = dict(rows=7, width=11, duration=1e-4)


@pytest.mark.slow  # ~25 s: three small impacts
def test_oblique_impacts_obey_the_momentum_ledger_and_the_contact_normals():
    normal = oblique.oblique_impact(0.0, target="sphere", law=HERTZ, **SMALL)
    on_sphere = oblique.oblique_impact(45.0, target="sphere", law=HERTZ, **SMALL)
    on_valley = oblique.oblique_impact(45.0, target="valley", law=HERTZ, **SMALL)
    # a head-on impact on a sphere of a crystal symmetric about it delivers no lateral impulse
    assert abs(normal["delivered_impulse"][0]) <= 1e-12 * normal["normal_impulse"]
    for r in (normal, on_sphere, on_valley):
        assert r["separated"] and r["contacts"] >= 1
        # the base is frictionless: the crystal's lateral momentum is what the striker gave it (pair forces)
        assert r["crystal_momentum"][0] == pytest.approx(r["delivered_impulse"][0], rel=1e-9, abs=1e-15)
        # elastic: the striker leaves slower than it came
        assert np.linalg.norm(r["rebound_velocity"]) < 5.0
    # frictionless: the impulse on the crystal lies within the cone of the contact normals; on top of a
    # sphere the normal is vertical (the striker slides 0.05 R at most: the impulse stays within 1 degree),
    # in a valley the two normals lean +-30 degrees, and an impact towards +x loads the +x one more
    assert abs(on_sphere["impulse_angle_deg"]) < 1.0 and on_sphere["striker_travel"] < 0.1
    assert 5.0 < on_valley["impulse_angle_deg"] <= 30.0 + 1e-9
    # the normal impulse of a head-on impact exceeds that of a 45 degree one on the same sphere (~cos 45)
    ratio = on_sphere["normal_impulse"] / normal["normal_impulse"]
    assert ratio == pytest.approx(math.cos(math.radians(45.0)), rel=0.05)


def test_oblique_series_rejects_bad_angles_before_running():
    with pytest.raises(ValueError, match="angles: got 90.0"):
        oblique.oblique_series((0.0, 90.0))
    with pytest.raises(ValueError, match="targets: got 'edge'"):
        oblique.oblique_series((0.0,), targets=("edge",))


@pytest.mark.slow  # ~20 s: one small impact with friction
def test_friction_turns_the_impulse_of_a_strike_on_a_sphere():
    """mu 0.3: a 45 degree strike on top of a sphere delivers an impulse that leans forward (> 5 degrees;
    frictionless it stays within 1 degree of vertical, above), and the striker spins forward (about +y)."""
    r = oblique.oblique_impact(45.0, target="sphere", law=HERTZ, friction=0.3, **SMALL)
    assert r["separated"] and r["impulse_angle_deg"] > 5.0
    assert r["spin"] > 100.0 and r["rebound_velocity"][0] < 5.0 * math.sin(math.radians(45.0))
