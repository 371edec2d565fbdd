"""IF synthesis against closed forms and the direct sum; thermal noise; ADC quantisation."""
import numpy as np
import pytest

from rimr.simulator.constants import BOLTZMANN_J_PER_K, SPEED_OF_LIGHT_M_PER_S
from rimr.simulator.radar.paths import PathSet
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.radar.signal import (add_thermal_noise, dequantize_adc, quantize_adc, synthesize_if,
                                   thermal_noise_power_w)

C = SPEED_OF_LIGHT_M_PER_S


def _random_paths(rng, n, interior_max_m=3.0, near=(3.0, 7.0)):
    first = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(*near, n)], axis=1)
    last = first + rng.normal(0.0, 0.5, (n, 3))
    amp = rng.normal(size=n) + 1j * rng.normal(size=n)
    return PathSet(first, last, rng.uniform(0, interior_max_m, n), amp, np.zeros(n), np.zeros(n),
                   np.full(n, 2))


def _rel_err(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def test_single_path_matches_the_if_model():
    """One two-bounce path: every antenna's samples equal a exp(j2pi(f0 tau + S tau t - S tau^2/2))."""
    rig = load_rig("iwr6843isk")
    first, last = np.array([[0.4, -0.2, 3.0]]), np.array([[-0.3, 0.1, 4.0]])
    paths = PathSet(first, last, [1.7], [0.3 - 0.1j], [-1], [-1], [2])
    c = rig.chirp
    t = np.arange(c.num_samples) / c.sample_rate_hz
    tau = (np.linalg.norm(first - rig.tx_positions_m, axis=1) + 1.7
           + np.linalg.norm(last - rig.rx_positions_m, axis=1)) / C  # A
    expected = (0.3 - 0.1j) * np.exp(2j * np.pi * (c.start_freq_hz * tau[:, None]
                                                   + c.slope_hz_per_s * tau[:, None] * t
                                                   - 0.5 * c.slope_hz_per_s * tau[:, None] ** 2))
    # float64 rounding of a ~1e4 rad phase for the direct sum; the finufft tolerance for the fast one
    for method, tol in (("direct", 1e-10), ("fast", 1e-7)):
        got = synthesize_if(paths, rig, method=method, dtype=np.complex128)
        assert got.shape == (12, 256)
        assert np.abs(got - expected).max() <= tol * abs(0.3 - 0.1j), method


def test_fast_matches_direct_with_multipath_and_aliased_returns():
    rig = load_rig("3drimr-2snap")
    rng = np.random.default_rng(1)
    # interior lengths up to 40 m put some returns far beyond the 10.23 m max range (aliased)
    paths = _random_paths(rng, 400, interior_max_m=40.0)
    d = synthesize_if(paths, rig, method="direct", dtype=np.complex128)
    f = synthesize_if(paths, rig, method="fast", dtype=np.complex128, nthreads=1)
    assert _rel_err(f, d) <= 1e-5
    assert np.abs(f - d).max() <= 1e-5 * np.abs(d).max()
    f32 = synthesize_if(paths, rig, nthreads=1)  # the default: fast, complex64
    assert f32.dtype == np.complex64 and _rel_err(f32, d) <= 1e-5


def test_fast_keeps_per_antenna_range_migration_on_the_sar_aperture():
    """Near-field, off-axis targets on 3drimr-sar: the range moves across the aperture by more than a
    range bin, which a shared-delay shortcut gets wrong and the per-antenna NUFFT gets right."""
    rig = load_rig("3drimr-sar")
    rng = np.random.default_rng(2)
    n = 300
    r = rng.uniform(1.0, 2.5, n)
    az, el = np.radians(rng.uniform(-50, 50, n)), np.radians(rng.uniform(35, 60, n))
    pts = np.stack([r * np.sin(az) * np.cos(el), -r * np.sin(el), r * np.cos(az) * np.cos(el)], 1)
    paths = PathSet(pts, pts, np.zeros(n), rng.normal(size=n) + 1j * rng.normal(size=n),
                    np.full(n, -1), np.full(n, -1), np.ones(n))
    sub = np.r_[0:rig.num_antennas:97, rig.num_antennas - 1]  # 17 antennas spanning the aperture
    tx, rx = rig.tx_positions_m[sub], rig.rx_positions_m[sub]
    lengths = paths.total_length_m(tx, rx)  # a P
    migration_bins = (lengths.max(axis=0) - lengths.min(axis=0)) / 2 / rig.chirp.range_resolution_m
    assert migration_bins.max() > 1.5  # the test case really migrates

    d = synthesize_if(paths, rig, method="direct", tx_m=tx, rx_m=rx, dtype=np.complex128)
    f = synthesize_if(paths, rig, method="fast", tx_m=tx, rx_m=rx, dtype=np.complex128, nthreads=1)
    assert _rel_err(f, d) <= 1e-5

    # the shortcut: exact carrier phase per antenna but the beat frequency of the central antenna
    c = rig.chirp
    t = np.arange(c.num_samples) / c.sample_rate_hz
    tau = lengths / C
    tau0 = paths.total_length_m(np.zeros((1, 3)), np.zeros((1, 3)))[0] / C
    shortcut = np.stack([(paths.amplitude * np.exp(2j * np.pi * (c.start_freq_hz * ta - 0.5 * c.slope_hz_per_s
                                                                  * ta ** 2)))
                         @ np.exp(2j * np.pi * c.slope_hz_per_s * tau0[:, None] * t) for ta in tau])
    assert _rel_err(shortcut, d) > 1e-2


def test_zero_amplitude_paths_and_empty_sets():
    rig = load_rig("iwr6843isk")
    rng = np.random.default_rng(3)
    paths = _random_paths(rng, 20)
    padded = PathSet.concat([paths, PathSet(paths.first_m, paths.last_m, paths.interior_m,
                                            np.zeros(20), paths.object_id, paths.triangle_id, paths.bounces)])
    np.testing.assert_array_equal(synthesize_if(padded, rig), synthesize_if(paths, rig))
    assert not synthesize_if(PathSet.empty(), rig).any()
    with pytest.raises(ValueError, match="method"):
        synthesize_if(paths, rig, method="nope")


def test_thermal_noise_power_and_seeding():
    rig = load_rig("iwr6843isk")
    expected = BOLTZMANN_J_PER_K * 290.0 * 10 ** (12.0 / 10) * 2.047e6  # k T F fs
    assert thermal_noise_power_w(rig) == pytest.approx(expected, rel=1e-12)
    zeros = np.zeros((400, 256), np.complex64)
    n1 = add_thermal_noise(zeros, rig, np.random.default_rng(7))
    assert n1.dtype == np.complex64
    assert np.mean(np.abs(n1) ** 2) == pytest.approx(expected, rel=0.02)  # 1e5 samples: 0.3 % std
    assert np.var(n1.real) == pytest.approx(expected / 2, rel=0.02)
    assert abs(np.mean(n1.real * n1.imag)) < 0.02 * expected / 2  # circular
    np.testing.assert_array_equal(n1, add_thermal_noise(zeros, rig, np.random.default_rng(7)))
    assert not np.array_equal(n1, add_thermal_noise(zeros, rig, np.random.default_rng(8)))


def test_adc_quantisation_rounds_clips_and_inverts():
    rig = load_rig("iwr6843isk")
    fs = rig.receiver.full_scale_amplitude
    lsb = fs / 32767
    rng = np.random.default_rng(4)
    x = (rng.uniform(-fs, fs, 1000) + 1j * rng.uniform(-fs, fs, 1000)).astype(np.complex64)
    codes = quantize_adc(x, rig)
    assert codes.dtype == np.int16 and codes.shape == (1000, 2)
    back = dequantize_adc(codes, rig)
    assert np.abs(back.real - x.real).max() <= 0.5 * lsb * (1 + 1e-6)
    assert np.abs(back.imag - x.imag).max() <= 0.5 * lsb * (1 + 1e-6)
    np.testing.assert_array_equal(quantize_adc(back, rig), codes)  # idempotent
    big = np.array([3 * fs - 5j * fs, fs + 0j], np.complex64)
    np.testing.assert_array_equal(quantize_adc(big, rig), [[32767, -32768], [32767, 0]])
    rig12 = load_rig("iwr6843isk", overrides={"receiver": {"adc_bits": 12}})
    np.testing.assert_array_equal(quantize_adc(big, rig12), [[2047, -2048], [2047, 0]])


def test_fast_on_a_jittered_sar_rig_is_exact_and_thread_count_independent():
    """Per-stop jitter makes every antenna position distinct; long interior lengths (to 300 m) put
    carrier phases near 1e6 rad and theta far beyond the max range, exercising the compiled
    reduction. Threads split the antennas: the bytes must not depend on how many."""
    rig = load_rig("3drimr-sar", overrides={"sar": {"jitter_std_m": 0.002, "jitter_seed": 5}})
    rng = np.random.default_rng(5)
    paths = _random_paths(rng, 500, interior_max_m=300.0, near=(0.8, 6.0))
    sub = np.r_[0:rig.num_antennas:151, rig.num_antennas - 1]  # 12 antennas across the aperture
    tx, rx = rig.tx_positions_m[sub], rig.rx_positions_m[sub]
    assert len(np.unique(tx, axis=0)) == len(sub)
    d = synthesize_if(paths, rig, method="direct", tx_m=tx, rx_m=rx, dtype=np.complex128)
    f1 = synthesize_if(paths, rig, method="fast", tx_m=tx, rx_m=rx, dtype=np.complex128, nthreads=1)
    f3 = synthesize_if(paths, rig, method="fast", tx_m=tx, rx_m=rx, dtype=np.complex128, nthreads=3)
    assert _rel_err(f1, d) <= 1e-5
    assert np.abs(f1 - d).max() <= 1e-5 * np.abs(d).max()
    np.testing.assert_array_equal(f1, f3)
    basic = synthesize_if(paths, rig, method="nufft-basic", tx_m=tx, rx_m=rx, dtype=np.complex128, nthreads=1)
    assert _rel_err(basic, d) <= 1e-5


def test_fast_sums_path_blocks(monkeypatch):
    """More paths than one block: the NUFFTs of the blocks add up to the direct sum."""
    from rimr.simulator.radar import signal

    monkeypatch.setattr(signal, "_PATH_BLOCK", 64)
    rig = load_rig("iwr6843isk")
    paths = _random_paths(np.random.default_rng(6), 200)
    d = synthesize_if(paths, rig, method="direct", dtype=np.complex128)
    f = synthesize_if(paths, rig, method="fast", dtype=np.complex128, nthreads=2)
    assert _rel_err(f, d) <= 1e-5


def test_the_compiled_pre_pass_comes_from_numbas_cache_in_a_new_process(tmp_path):
    """Each generate worker is a new process: the IF pre-pass must load from numba's on-disk cache
    there, not compile again (a closure would miss the cache every time)."""
    import os
    import subprocess
    import sys
    code = ("from rimr.simulator.radar.rig import load_rig\n"
            "from rimr.simulator.radar.targets import PointTarget, point_targets\n"
            "from rimr.simulator.radar.signal import synthesize_if\n"
            "from rimr.simulator.radar.if_kernels import prepass\n"
            "rig = load_rig('3drimr-2snap')\n"
            "synthesize_if(point_targets([PointTarget(4.0, 0.0, 0.0)], rig), rig, nthreads=1)\n"
            "print(sum(prepass.stats.cache_hits.values()), sum(prepass.stats.cache_misses.values()))\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            for _ in range(2)]
    first, second = ([int(v) for v in r.stdout.split()] for r in runs)
    assert first == [0, 1]  # compiled once, written to the cache
    assert second == [1, 0]  # loaded from it
