import math

import pytest

import gcjax


@pytest.mark.parametrize("name", ["SS440c", "ss302", "Al2017", "BRASS260", "brass 260"])
def test_named_materials_case_insensitive(name):
    mat = gcjax.material(name)
    assert mat.poisson_ratio == 0.3
    assert mat.name in gcjax.MATERIALS


def test_table1_values():
    m = gcjax.material("al2017")
    assert (m.density, m.youngs_modulus, m.yield_stress) == (2700.0, 75e9, 400e6)
    assert gcjax.material("ss440c").rate_constant == 0.035


def test_unknown_material_names_choices():
    with pytest.raises(ValueError, match="unknown material 'steel'.*ss440c"):
        gcjax.material("steel")


@pytest.mark.parametrize("field,value", [("youngs_modulus", -1.0), ("density", 0.0),
                                         ("yield_stress", math.nan), ("density", math.inf),
                                         ("poisson_ratio", 0.5), ("rate_constant", -0.1)])
def test_invalid_values_name_the_field(field, value):
    kwargs = dict(youngs_modulus=100e9, density=5000.0, yield_stress=500e6)
    kwargs[field] = value
    with pytest.raises(ValueError, match=field):
        gcjax.custom_material(**kwargs)


def test_law_validity_range():
    # E*/sigma_y = 1.83: c1 > 0 but delta_p <= delta_y (PHYSICS.md 1a: the law needs E*/sigma_y > ~2.4)
    with pytest.raises(ValueError, match="delta_p .* <= delta_y"):
        gcjax.custom_material(youngs_modulus=10e9, density=5000.0, yield_stress=3e9)
    with pytest.raises(ValueError, match="c1 .* <= 0"):  # E*/sigma_y = 1.37 < 1.67
        gcjax.custom_material(youngs_modulus=10e9, density=5000.0, yield_stress=4e9)
    assert gcjax.custom_material(youngs_modulus=100e9, density=5000.0, yield_stress=2500e6).yield_stress == 2500e6


def test_mix_materials_linear():
    mats = [gcjax.material("ss440c"), gcjax.material("al2017")]
    mixed = gcjax.mix_materials(mats, [[1.0, 0.0], [0.25, 0.75]])
    assert float(mixed.density[0]) == 7650.0
    assert float(mixed.density[1]) == pytest.approx(0.25 * 7650 + 0.75 * 2700)
