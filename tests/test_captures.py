"""Captures written by rimr-sim come back through import-captures as the same dataset."""

import numpy as np
import pytest
from click.testing import CliRunner

from rimr.cli.sim import cli
from rimr.dataset.captures import export_captures, import_captures
from rimr.dataset.shards import open_dataset, write_manifest, write_shard
from rimr.simulator.errors import RimrError
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.radar.signal import add_thermal_noise, dequantize_adc, quantize_adc, synthesize_if
from rimr.simulator.radar.targets import PointTarget, point_targets


def _make_dataset(root, rig, num_samples=2):
    rng = np.random.default_rng(0)
    views = rig.views.count
    ifs = np.zeros((num_samples, views, rig.num_antennas, rig.chirp.num_samples), np.complex64)
    for s in range(num_samples):
        for v in range(views):
            paths = point_targets([PointTarget(4.0 + 0.5 * s + 0.1 * v, 5.0 * v, 0.0, 1.0)], rig)
            ifs[s, v] = add_thermal_noise(synthesize_if(paths, rig), rig, rng)
    depth = rng.uniform(3, 7, size=(num_samples, views, rig.camera.height, rig.camera.width)).astype(np.float32)
    depth[:, :, :5] = 0.0
    arrays = {
        "radar/if": ifs, "radar/antennas": rig.virtual_positions_m.astype(np.float32),
        "radar/tx": rig.tx_positions_m.astype(np.float32), "radar/rx": rig.rx_positions_m.astype(np.float32),
        "camera/depth": depth, "camera/intrinsics": rig.camera.intrinsics.astype(np.float32),
        "pose/sensor_to_world": np.broadcast_to(rig.views.poses(), (num_samples, views, 4, 4)).astype(np.float32),
        "object/mesh": np.array([f"m{s}" for s in range(num_samples)], object),
        "object/category": np.array(["lbox"] * num_samples, object),
        "sample/seed": np.arange(num_samples, dtype=np.int64),
    }
    root.mkdir()
    digest = write_shard(root / "shard-00000.h5", arrays, {"rig": rig.to_json(), "scene": "{}", "generator": "{}"})
    write_manifest(root, [{"file": "shard-00000.h5", "num_samples": num_samples, "sha256": digest}],
                   config_hash="test", split=["train", "test"][:num_samples])
    return arrays


@pytest.fixture
def small_rig(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text('base = "3drimr-2snap"\n[camera]\nwidth = 16\nheight = 12\n')
    return load_rig(path)


def test_export_import_round_trip(tmp_path, small_rig):
    arrays = _make_dataset(tmp_path / "ds", small_rig)
    export_captures(tmp_path / "ds", tmp_path / "caps")
    assert (tmp_path / "caps" / "captures.toml").is_file()
    assert len(list((tmp_path / "caps").rglob("*.bin"))) == 2 * small_rig.views.count
    import_captures(tmp_path / "caps", tmp_path / "imported")
    ds = open_dataset(tmp_path / "imported")
    assert len(ds) == 2 and ds.rig.to_json() == small_rig.to_json()
    for i in range(2):
        rec = ds.read(i, ["radar/if", "camera/depth", "pose/sensor_to_world", "object/mesh"])
        # the IF went through the int16 ADC: it equals the quantised original exactly
        expected = dequantize_adc(quantize_adc(arrays["radar/if"][i], small_rig), small_rig)
        np.testing.assert_array_equal(rec["radar/if"], expected.astype(np.complex64))
        # 16-bit PNG depth in millimetres: within half a millimetre
        np.testing.assert_allclose(rec["camera/depth"], arrays["camera/depth"][i], atol=0.5e-3 + 1e-6)
        np.testing.assert_allclose(rec["pose/sensor_to_world"], arrays["pose/sensor_to_world"][i], atol=1e-6)
        assert rec["object/mesh"] == f"m{i}"
    assert list(ds.split) == ["train", "test"]


def test_import_cli_and_bad_inputs(tmp_path, small_rig):
    _make_dataset(tmp_path / "ds", small_rig, num_samples=1)
    runner = CliRunner()
    res = runner.invoke(cli, ["export-captures", str(tmp_path / "ds"), "--out", str(tmp_path / "caps"),
                              "--depth-format", "npy"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(cli, ["import-captures", str(tmp_path / "caps"), "--out", str(tmp_path / "imp")])
    assert res.exit_code == 0, res.output
    assert "1 samples, with depth" in res.output
    # a truncated capture is refused with a message naming the file and both sizes
    binfile = tmp_path / "caps" / "sample-00000" / "view0.bin"
    binfile.write_bytes(binfile.read_bytes()[:-100])
    with pytest.raises(RimrError, match=r"view0\.bin: truncated: .* bytes, expected .* bytes"):
        import_captures(tmp_path / "caps", tmp_path / "imp2")
    assert not (tmp_path / "imp2").exists()  # nothing half-written
    # a view without a pose
    export_captures(tmp_path / "ds", tmp_path / "caps2")
    text = (tmp_path / "caps2" / "captures.toml").read_text()
    (tmp_path / "caps2" / "captures.toml").write_text(text.replace("sensor_to_world", "pose_typo"))
    with pytest.raises(RimrError, match="captures.toml sample 0 view 0: give sensor_to_world"):
        import_captures(tmp_path / "caps2", tmp_path / "imp3")
    with pytest.raises(RimrError, match="captures.toml: not found"):
        import_captures(tmp_path / "nowhere", tmp_path / "imp4")
