"""DCA1000EVM raw files: the 2-lane word order, bit-exact round trips, refusal of bad files."""
import json

import numpy as np
import pytest

from rimr.dataset.processing import radar_cube, range_axis_m
from rimr.simulator.radar.dca1000 import read_capture, sidecar_path, write_capture, write_codes
from rimr.simulator.errors import RimrError
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.radar.signal import add_thermal_noise, dequantize_adc, quantize_adc, synthesize_if
from rimr.simulator.radar.targets import PointTarget, point_targets


def test_word_order_is_frame_chirp_rx_then_lane_pairs(tmp_path):
    """codes[f, c, r, n] = (I, Q) with I = 1000 f + 100 c + 10 r + n and Q = -I: the file must read
    I0 I1 Q0 Q1 I2 I3 Q2 Q3 ... per RX, RX after RX, chirp after chirp, frame after frame."""
    f, c, r, n = 2, 3, 4, 6
    i = (1000 * np.arange(f)[:, None, None, None] + 100 * np.arange(c)[None, :, None, None]
         + 10 * np.arange(r)[None, None, :, None] + np.arange(n)).astype(np.int16)
    codes = np.stack([i, -i], axis=-1)
    meta = {"frame": {"num_frames": f, "chirps_per_frame": c, "num_rx": r, "num_samples": n}}
    path, _ = write_codes(tmp_path / "x.bin", codes, meta)
    words = np.fromfile(path, dtype="<i2")
    assert words.size == f * c * r * n * 2
    np.testing.assert_array_equal(words[:12], [0, 1, 0, -1, 2, 3, -2, -3, 4, 5, -4, -5])
    np.testing.assert_array_equal(words[12:16], [10, 11, -10, -11])  # next RX
    np.testing.assert_array_equal(words[4 * 12:4 * 12 + 4], [100, 101, -100, -101])  # next chirp
    np.testing.assert_array_equal(words[c * r * 12:c * r * 12 + 4], [1000, 1001, -1000, -1001])
    assert path.read_bytes()[:4] == b"\x00\x00\x01\x00"  # little-endian
    np.testing.assert_array_equal(read_capture(path).codes, codes)


@pytest.mark.parametrize("rig_name", ["iwr6843isk", "3drimr-2snap"])
def test_simulated_capture_round_trip_is_bit_exact(tmp_path, rig_name):
    rig = load_rig(rig_name)
    x = synthesize_if(point_targets([PointTarget(4.5, 10.0, 5.0)], rig), rig)
    x = add_thermal_noise(np.stack([x, x]), rig, np.random.default_rng(0))  # 2 samples: [2, A, N]
    bin_path, side = write_capture(tmp_path / "capture.bin", x, rig)
    assert side == sidecar_path(bin_path) and side.is_file()
    cap = read_capture(bin_path)
    stops = rig.sar.horizontal_stops * rig.sar.vertical_stops
    assert cap.codes.shape == (2 * stops, len(rig.array.tdm_order), 4, 256, 2)
    np.testing.assert_array_equal(cap.codes.reshape(2, rig.num_antennas, 256, 2), quantize_adc(x, rig))
    assert cap.rig == rig and cap.meta["chirp"]["slope_hz_per_s"] == 29.982e12
    back = cap.to_if()
    assert back.shape == x.shape and back.dtype == np.complex64
    np.testing.assert_array_equal(back, dequantize_adc(quantize_adc(x, rig), rig))
    # the capture goes through the same DSP: the target is where it was put
    cube = radar_cube(back[0], rig)
    ir = np.unravel_index(np.argmax(cube), cube.shape)[2]
    assert abs(range_axis_m(rig)[ir] - 4.5) <= rig.chirp.range_resolution_m
    # same data, same bytes
    again, _ = write_capture(tmp_path / "again.bin", x, rig)
    assert again.read_bytes() == bin_path.read_bytes()


def test_truncated_and_mis_sized_files_are_refused(tmp_path):
    rig = load_rig("iwr6843isk")
    x = np.zeros((12, 256), np.complex64)
    path, _ = write_capture(tmp_path / "c.bin", x, rig)
    full = path.read_bytes()
    cap = read_capture(path)
    assert cap.to_if().shape == (12, 256)  # a single [A, N] comes back as it went in
    path.write_bytes(full[:-100])
    with pytest.raises(RimrError) as err:
        read_capture(path)
    msg = str(err.value)
    assert str(path) in msg and "truncated" in msg and f"{len(full) - 100} bytes" in msg
    assert f"expected {len(full)} bytes" in msg and "\n" not in msg
    path.write_bytes(full + b"\x00\x00")
    with pytest.raises(RimrError, match=f"mis-sized: {len(full) + 2} bytes, expected {len(full)}"):
        read_capture(path)


def test_missing_or_broken_sidecar_is_refused(tmp_path):
    rig = load_rig("iwr6843isk")
    path, side = write_capture(tmp_path / "c.bin", np.zeros((12, 256), np.complex64), rig)
    side.write_text("{not json")
    with pytest.raises(RimrError, match="not valid JSON"):
        read_capture(path)
    side.write_text(json.dumps({"frame": {"num_frames": 1}}))
    with pytest.raises(RimrError, match="chirps_per_frame"):
        read_capture(path)
    side.unlink()
    with pytest.raises(RimrError, match="sidecar c.json not found"):
        read_capture(path)
    with pytest.raises(RimrError, match="capture file not found"):
        read_capture(tmp_path / "none.bin")
    with pytest.raises(RimrError, match="does not end in"):
        write_capture(tmp_path / "bad.bin", np.zeros((5, 256), np.complex64), rig)
