"""Rig presets, derived quantities, the virtual array, and one-line errors for configs that cannot work."""
import numpy as np
import pytest

from rimr.simulator.radar.rig import Rig, RigError, load_rig, rig_presets


def test_presets_ship_and_load():
    assert {"iwr6843isk", "3drimr-2snap", "3drimr-sar"} <= set(rig_presets())
    for name in rig_presets():
        assert load_rig(name).name == name


def test_derived_chirp_quantities():
    c = load_rig("iwr6843isk").chirp
    assert c.bandwidth_hz == pytest.approx(3.75e9, rel=1e-3)  # 29.982 MHz/us x 256 / 2.047 Msps
    assert c.range_resolution_m == pytest.approx(0.0400, abs=5e-5)
    assert round(c.max_range_m, 2) == 10.23
    assert c.wavelength_m == pytest.approx(299_792_458.0 / 60e9)


@pytest.mark.parametrize("name, count, grid", [("iwr6843isk", 12, (8, 2)), ("3drimr-2snap", 48, (24, 2)),
                                                ("3drimr-sar", 1536, (24, 64))])
def test_virtual_arrays(name, count, grid):
    rig = load_rig(name)
    assert rig.num_antennas == count
    g = rig.virtual_grid
    assert tuple(g.max(axis=0) + 1) == grid
    if name != "iwr6843isk":  # the SAR layouts fill their grid exactly once
        assert len(np.unique(g, axis=0)) == grid[0] * grid[1] == count
    # the (tx + rx) sum position, in grid pitches, steps exactly like the grid cell index
    lam = rig.chirp.wavelength_m
    pitch = rig.array.grid_unit_wavelengths * lam
    s = rig.tx_positions_m + rig.rx_positions_m
    np.testing.assert_allclose((s[:, 0] - s[0, 0]) / pitch, g[:, 0] - g[0, 0], atol=1e-9)
    np.testing.assert_allclose(-(s[:, 1] - s[0, 1]) / pitch, g[:, 1] - g[0, 1], atol=1e-9)
    np.testing.assert_allclose(rig.virtual_positions_m.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_array_equal(rig.tx_positions_m[:, 2], 0.0)


def test_iwr6843_layout_matches_the_datasheet():
    g = load_rig("iwr6843isk").virtual_grid
    expected = [(a, 0) for a in range(4)] + [(a, 1) for a in range(2, 6)] + [(a, 0) for a in range(4, 8)]
    assert [tuple(v) for v in g] == expected


def test_json_round_trip_keeps_the_rig():
    rig = load_rig("3drimr-2snap")
    again = Rig.from_json(rig.to_json())
    assert again == rig
    d = rig.to_dict()
    assert d["chirp"]["slope_hz_per_s"] == 29.982e12 and d["derived"]["num_antennas"] == 48


def _toml(tmp_path, text, name="rig.toml"):
    p = tmp_path / name
    p.write_text('base = "iwr6843isk"\n' + text)
    return p


@pytest.mark.parametrize("text, needle", [
    ("[chirp]\nslope_hz_per_s = -1.0\n", "chirp.slope_hz_per_s"),
    ("[chirp]\nsample_rate_hz = 0.0\n", "chirp.sample_rate_hz"),
    ("[chirp]\nnum_samples = 0\n", "chirp.num_samples"),
    ("[receiver]\ntemperature_k = -3.0\n", "receiver.temperature_k"),
    ("[array]\ngrid_unit_wavelengths = 0.6\n", "grid_unit_wavelengths = 0.6"),
    ("[chirp]\nsample_rate_hz = 1.0e6\n", "max range 5.00 m is shorter than the scene"),
    ("[chirp]\nfoo = 1\n", "unknown key(s) ['foo'] in [chirp]"),
    ("[radar]\nx = 1\n", "unknown key(s) ['radar'] (known: antenna, array"),
])
def test_bad_configs_are_refused_with_the_value_named(tmp_path, text, needle):
    path = _toml(tmp_path, text)
    with pytest.raises(RigError) as err:
        load_rig(path)
    msg = str(err.value)
    assert needle in msg and str(path) in msg and "\n" not in msg


def test_bad_toml_file_names_the_file(tmp_path):
    path = _toml(tmp_path, "[chirp\nslope = \n")
    with pytest.raises(RigError, match="not valid TOML") as err:
        load_rig(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_unknown_preset_lists_the_presets():
    with pytest.raises(KeyError, match="iwr6843isk"):
        load_rig("no-such-rig")
