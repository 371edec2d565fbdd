"""`rimr-sim targets` end to end: a radar-only dataset any outside tool can process from the shard alone."""
import json
import re

import h5py
import numpy as np
import pytest

from rimr.cli.sim import main
from rimr.dataset.shards import SCHEMA_VERSION, read_manifest
from rimr.simulator.files import sha256_file
from rimr.simulator.radar.dca1000 import read_capture


def _run(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def _ok(args, capsys):
    try:
        main(args)
    except SystemExit as exc:  # click's standalone_mode=False returns normally on success
        assert exc.code in (0, None), capsys.readouterr().err
    return capsys.readouterr().out


def test_targets_writes_a_shard_an_outside_tool_can_process(tmp_path, capsys):
    out = tmp_path / "cal"
    text = _ok(["targets", "--target", "5.0,10,0", "--target", "3.2,-20,5,0.5", "--rig", "iwr6843isk",
                "--out", str(out), "--dca1000", "--seed", "3"], capsys)
    assert "target 1: 5.000 m" in text and "capture.bin" in text
    peaks_m = [float(v) for v in re.findall(r"cube peak at ([0-9.]+) m", text)]
    assert len(peaks_m) == 2 and abs(peaks_m[0] - 5.0) < 0.01 and abs(peaks_m[1] - 3.2) < 0.01
    p_r = float(re.search(r"target 1: .*P_r (-?[0-9.]+) dBm", text).group(1))
    assert p_r == -81.4  # 10 log10(P_t G^2 lambda^2 sigma / ((4 pi)^3 R^4)) + 30, with the pattern at 10 deg
    manifest = read_manifest(out)
    assert manifest["num_samples"] == 1
    shard = out / manifest["shards"][0]["file"]
    assert manifest["shards"][0]["sha256"] == sha256_file(shard)
    with h5py.File(shard, "r") as f:
        assert f.attrs["schema_version"] == SCHEMA_VERSION
        rig = json.loads(f.attrs["rig"])
        scene = json.loads(f.attrs["scene"])
        assert json.loads(f.attrs["generator"])["config_hash"] == manifest["config_hash"]
        x = f["radar/if"][()]
        tx, rx, ant = f["radar/tx"][()], f["radar/rx"][()], f["radar/antennas"][()]
    assert x.shape == (1, 1, 12, 256) and x.dtype == np.complex64
    assert tx.shape == rx.shape == ant.shape == (12, 3) and ant.dtype == np.float32
    np.testing.assert_allclose(ant, (tx + rx) / 2, atol=1e-7)
    assert scene["targets"][1] == {"range_m": 3.2, "azimuth_deg": -20.0, "elevation_deg": 5.0, "rcs_m2": 0.5}

    # an outside tool: only the four chirp fields, a plain FFT, no rimr code
    c = rig["chirp"]
    spectrum = np.abs(np.fft.fft(x[0, 0] * np.hanning(c["num_samples"]), axis=-1)).sum(axis=0)
    bin_m = 299_792_458.0 * c["sample_rate_hz"] / (2 * c["slope_hz_per_s"] * c["num_samples"])
    peaks = sorted(np.argsort(spectrum)[::-1][:6] * bin_m)
    assert min(abs(p - 3.2) for p in peaks) < bin_m and min(abs(p - 5.0) for p in peaks) < bin_m

    # the raw capture decodes to the shard's samples (both after the ADC model)
    np.testing.assert_array_equal(read_capture(out / "capture.bin").to_if()[None, None], x)


def test_targets_is_deterministic_and_seeded(tmp_path, capsys):
    args = ["targets", "--target", "4,0,0", "--rig", "3drimr-2snap"]
    _ok(args + ["--out", str(tmp_path / "a"), "--seed", "1"], capsys)
    _ok(args + ["--out", str(tmp_path / "b"), "--seed", "1"], capsys)
    _ok(args + ["--out", str(tmp_path / "c"), "--seed", "2"], capsys)
    a, b, c = (h5py.File(tmp_path / d / "shard-00000.h5", "r")["radar/if"][()] for d in "abc")
    assert a.shape == (1, 1, 48, 256)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert (tmp_path / "a" / "shard-00000.h5").read_bytes() == (tmp_path / "b" / "shard-00000.h5").read_bytes()


@pytest.mark.parametrize("args, needle", [
    (["--target", "5,abc,0"], "--target '5,abc,0': every field must be a number"),
    (["--target", "5,0"], "expected R_M,AZ_DEG,EL_DEG[,RCS_M2]"),
    (["--target", "-1,0,0"], "target range must be > 0 m"),
    (["--target", "12,0,0"], "beyond the max range 10.23 m"),
    (["--target", "5,0,0", "--rig", "no-such-rig"], "unknown rig preset 'no-such-rig'"),
])
def test_bad_targets_give_one_line_errors(tmp_path, capsys, args, needle):
    code, _, err = _run(["targets", *args, "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and needle in err and err.count("\n") == 1
    assert not (tmp_path / "x" / "shard-00000.h5").exists()
