"""DSP known answers: range, angle, power (radar equation), resolution, Cartesian regrid, CFAR, and
numpy vs torch agreement. Point targets from simulator.radar.targets, IF from the fast synthesis."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from rimr.dataset import processing as P
from rimr.dataset import processing_torch as T
from rimr.simulator.constants import SPEED_OF_LIGHT_M_PER_S
from rimr.simulator.geometry import sensor_to_spherical, spherical_to_sensor
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.radar.signal import add_thermal_noise, synthesize_if
from rimr.simulator.radar.targets import PointTarget, point_targets


def _if(rig, *targets):
    return synthesize_if(point_targets([PointTarget(*t) for t in targets], rig), rig, nthreads=1)


def _parabolic(y, i):
    """Sub-bin peak position from three samples around index i (log magnitude: Gaussian fit)."""
    a, b, c = np.log(y[i - 1]), np.log(y[i]), np.log(y[i + 1])
    return i + 0.5 * (a - c) / (a - 2 * b + c)


def _peak(cube):
    return np.unravel_index(int(np.argmax(cube)), cube.shape)


@pytest.mark.parametrize("range_m", [2.31, 4.777, 6.5, 9.1])
def test_range_peak_within_a_quarter_bin(range_m):
    rig = load_rig("iwr6843isk")
    cube = P.radar_cube(_if(rig, (range_m, 0.0, 0.0)), rig)
    ia, ie, ir = _peak(cube)
    est = _parabolic(cube[ia, ie], ir) * P.range_axis_m(rig)[1]
    assert abs(est - range_m) <= 0.25 * rig.chirp.range_resolution_m


def _beamwidth(rig, axis):
    """-3 dB beamwidth in direction-cosine units of the filled aperture along `axis`: 0.886 / (M g)."""
    m = rig.virtual_grid[:, axis].max() + 1
    return 0.886 / (m * rig.array.grid_unit_wavelengths)


@pytest.mark.parametrize("rig_name, az_deg, el_deg", [
    ("iwr6843isk", -35.0, 0.0), ("iwr6843isk", 12.0, 0.0),
    ("3drimr-2snap", 0.0, 0.0), ("3drimr-2snap", 21.0, 0.0), ("3drimr-2snap", -8.0, 15.0),
])
def test_azimuth_peak_within_a_quarter_beamwidth(rig_name, az_deg, el_deg):
    rig = load_rig(rig_name, overrides={"cube": {"azimuth_bins": 256, "elevation_bins": 16}})
    cube = P.radar_cube(_if(rig, (5.0, az_deg, el_deg)), rig)
    ia, ie, ir = _peak(cube)
    u_est = np.interp(_parabolic(cube[:, ie, ir], ia), np.arange(256), P.azimuth_sines(rig))
    u_true = math.sin(math.radians(az_deg)) * math.cos(math.radians(el_deg))
    assert abs(u_est - u_true) <= 0.25 * _beamwidth(rig, 0)


@pytest.mark.parametrize("rig_name, el_deg", [("3drimr-2snap", 20.0), ("3drimr-sar", -25.0),
                                               ("3drimr-sar", 3.0), ("3drimr-sar", 30.0)])
def test_elevation_peak_within_a_quarter_beamwidth(rig_name, el_deg):
    rig = load_rig(rig_name, overrides={"cube": {"azimuth_bins": 32, "elevation_bins": 256,
                                                 "range_bins": 256}})
    cube = P.radar_cube(_if(rig, (4.0, 10.0, el_deg)), rig)
    ia, ie, ir = _peak(cube)
    v_est = np.interp(_parabolic(cube[ia, :, ir], ie), np.arange(256), P.elevation_sines(rig))
    assert abs(v_est - math.sin(math.radians(el_deg))) <= 0.25 * _beamwidth(rig, 1)


def test_received_power_follows_the_radar_equation():
    """Peak power of a boresight 1 m^2 target vs range: slope -40 dB/decade within 0.5 dB over 2-8 m,
    and the absolute level P_t G_t G_r lambda^2 sigma / ((4 pi)^3 R^4) within 0.1 dB."""
    rig = load_rig("iwr6843isk")
    ranges = np.array([2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    lam = SPEED_OF_LIGHT_M_PER_S / (60e9 + 0.5 * rig.chirp.bandwidth_hz)
    pt_w, g = 10 ** (12.0 / 10) * 1e-3, 10 ** (14.0 / 10)
    power = []
    for r in ranges:
        x = _if(rig, (r, 0.0, 0.0))
        spectrum = np.abs(P.range_fft(x[0], "hann", n_fft=16 * 256))  # 1/16-bin steps: < 0.01 dB scallop
        power.append(spectrum.max() ** 2)
        expected = pt_w * g * lam ** 2 / ((4 * np.pi) ** 3 * r ** 4)
        assert 10 * np.log10(spectrum.max() ** 2 / expected) == pytest.approx(0.0, abs=0.1)
    slope = np.polyfit(np.log10(ranges), 10 * np.log10(power), 1)[0]
    assert slope == pytest.approx(-40.0, abs=0.5)


def test_two_targets_one_range_bin_apart_are_resolved():
    """Targets c/2B apart fall into neighbouring bins of the unwindowed range FFT, each bin holding its
    own target's amplitude and nothing leaking into the bins around them."""
    rig = load_rig("iwr6843isk")
    dr = rig.chirp.range_resolution_m
    k = 120
    x = _if(rig, (k * dr, 0.0, 0.0, 1.0), ((k + 1) * dr, 0.0, 0.0, 2.0))
    a1, a2 = (abs(v) for v in point_targets([PointTarget(k * dr, 0, 0, 1.0),
                                             PointTarget((k + 1) * dr, 0, 0, 2.0)], rig).amplitude)
    s = np.abs(P.range_fft(x[0], "rect"))
    assert s[k] == pytest.approx(a1, rel=0.01) and s[k + 1] == pytest.approx(a2, rel=0.01)
    assert max(s[k - 1], s[k + 2]) < 0.01 * min(a1, a2)


def test_cube_axes_and_peak_level():
    rig = load_rig("3drimr-2snap")
    u, v = P.azimuth_sines(rig), P.elevation_sines(rig)
    # the angle phase is measured at the sweep centre: bins are 1/32 at f0, scaled by f0 / f_c
    f_c = 60e9 + 29.982e12 * 255 / (2 * 2.047e6)
    step = 1 / 32 * 60e9 / f_c
    assert u[32] == 0.0 and u[33] - u[32] == pytest.approx(step, rel=1e-12) and np.all(np.diff(u) > 0)
    np.testing.assert_allclose(v, u)
    assert P.range_axis_m(rig)[1] == pytest.approx(rig.chirp.range_resolution_m)
    # a target on bin centres in range and azimuth (u = 8 steps) peaks at its IF amplitude
    r = 125 * rig.chirp.range_resolution_m
    target = PointTarget(r, math.degrees(math.asin(8 * step)), 0.0)
    cube = P.radar_cube(_if(rig, tuple(vars(target).values())), rig)
    assert cube.shape == (64, 64, 256) and cube.dtype == np.float32
    assert _peak(cube) == (40, 32, 125)
    assert cube.max() == pytest.approx(abs(point_targets([target], rig).amplitude[0]), rel=0.01)


def _rect(rig):
    """The rig without an angle taper: the geometry tests below reason about the unwindowed lobes."""
    return dataclasses.replace(rig, cube=dataclasses.replace(rig.cube, angle_window="rect"))


def test_cartesian_regrid_puts_a_target_in_its_voxel():
    # The target sits 0.11 voxel past a height border; the brightest voxel is the one nearest in the
    # cube's (u, v, r) sampling, which the broad Taylor lobe may make the neighbour: hence rect.
    rig = _rect(load_rig("3drimr-sar"))
    u, v, dr = P.azimuth_sines(rig)[38], P.elevation_sines(rig)[36], rig.chirp.range_resolution_m
    r = 130 * dr
    p = r * np.array([u, -v, math.sqrt(1 - u * u - v * v)])  # sensor frame
    rng_m, az, el = sensor_to_spherical(p)
    cube = P.radar_cube(_if(rig, (rng_m, math.degrees(az), math.degrees(el))), rig)
    cart = P.cartesian_cube(cube, rig)
    assert cart.shape == (64, 64, 256) and cart.dtype == np.float32
    x_c, h_c, d_c = P.cartesian_voxel_centres(rig)
    spec = rig.cube
    want = (int((p[0] - spec.x_bounds_m[0]) / (x_c[1] - x_c[0])),
            int((-p[1] - spec.height_bounds_m[0]) / (h_c[1] - h_c[0])),
            int((p[2] - spec.depth_bounds_m[0]) / (d_c[1] - d_c[0])))
    assert _peak(cart) == want
    # the sample indices of every voxel map back to its centre
    idx = P.cartesian_sample_indices(rig)[:, ::9, ::9, ::37]
    back = P.cell_to_sensor(idx[0], idx[1], idx[2], rig)
    xx, hh, dd = np.meshgrid(x_c[::9], h_c[::9], d_c[::37], indexing="ij")
    np.testing.assert_allclose(back, np.stack([xx, -hh, dd], -1), atol=1e-9)


def _noisy_cube_input(rig, seed=5):
    x = _if(rig, (4.2, 12.0, 5.0, 1.0), (5.6, -20.0, -4.0, 0.5))
    return add_thermal_noise(x, rig, np.random.default_rng(seed))


def test_cfar_finds_the_targets_and_holds_its_false_alarm_rate():
    # rect: the factor-3 band below assumes the unwindowed cube's cell correlation (a taper correlates
    # neighbouring angle cells further, so fewer independent alarms)
    rig = _rect(load_rig("3drimr-2snap"))
    cube = P.radar_cube(_noisy_cube_input(rig), rig)
    pts, inten = P.cfar_points(cube, rig, pfa=1e-4)
    assert pts.shape[1] == 3 and len(pts) == len(inten) and inten.dtype == np.float32
    strongest = pts[np.argsort(inten)[::-1][:2]]
    truth = spherical_to_sensor([4.2, 5.6], np.radians([12.0, -20.0]), np.radians([5.0, -4.0]))
    for t in truth:
        assert np.min(np.linalg.norm(strongest - t, axis=1)) < 0.25  # within an angle bin at 5 m
    # pure noise: the false-alarm count stays near pfa x cells (cells correlate, hence the factor 3)
    noise = P.radar_cube(add_thermal_noise(np.zeros((48, 256), np.complex64), rig,
                                           np.random.default_rng(9)), rig)
    alarms, _ = P.cfar_points(noise, rig, pfa=1e-3, peaks_only=False, min_range_m=0.0)
    expected = 1e-3 * noise.size
    assert expected / 3 < len(alarms) < 3 * expected


def test_numpy_and_torch_agree():
    rig = load_rig("3drimr-2snap")
    x = np.stack([_noisy_cube_input(rig, s) for s in (1, 2)])[:, None]  # S V A N = 2 1 48 256
    xt = torch.from_numpy(x)
    np.testing.assert_allclose(T.range_fft(xt, "hann", 512).numpy(), P.range_fft(x, "hann", 512),
                               atol=1e-6 * np.abs(x).max())
    cube_np, cube_t = P.radar_cube(x, rig), T.radar_cube(xt, rig)
    assert tuple(cube_t.shape) == cube_np.shape == (2, 1, 64, 64, 256) and cube_t.dtype == torch.float32
    np.testing.assert_allclose(cube_t.numpy(), cube_np, atol=1e-5 * cube_np.max())
    cart_np, cart_t = P.cartesian_cube(cube_np, rig), T.cartesian_cube(torch.from_numpy(cube_np), rig)
    assert tuple(cart_t.shape) == cart_np.shape == (2, 1, 64, 64, 256)
    np.testing.assert_allclose(cart_t.numpy(), cart_np, atol=1e-5 * cart_np.max())
    # the torch axes: float32 on the asked device, with the known bins (test_cube_axes_and_peak_level)
    f_c = 60e9 + 29.982e12 * 255 / (2 * 2.047e6)
    step = 1 / 32 * 60e9 / f_c
    u, v, r = (f(rig, device="cpu") for f in (T.azimuth_sines, T.elevation_sines, T.range_axis_m))
    assert all(a.dtype == torch.float32 and a.device.type == "cpu" for a in (u, v, r))
    assert u.shape == v.shape == (64,) and r.shape == (256,)
    np.testing.assert_allclose(u.numpy(), (np.arange(64) - 32) * step, rtol=0, atol=1e-7)
    np.testing.assert_allclose(v.numpy(), (np.arange(64) - 32) * step, rtol=0, atol=1e-7)
    np.testing.assert_allclose(r.numpy(), np.arange(256) * rig.chirp.range_resolution_m, rtol=1e-6)
    # point extraction: the same detections (a cell right at the threshold may flip in float32)
    c = cube_np[0, 0]
    for kwargs in ({"threshold_db": 20.0}, {"pfa": 1e-4}):
        p_np, i_np = P.cfar_points(c, rig, **kwargs)
        p_t, i_t = T.cfar_points(torch.from_numpy(c), rig, **kwargs)
        a = {tuple(np.round(q, 4)) for q in p_np}
        b = {tuple(np.round(q, 4)) for q in p_t.numpy()}
        assert len(a ^ b) <= max(1, len(a | b) // 50), kwargs


def test_taylor_window_matches_its_reference_and_lowers_the_angle_sidelobes():
    from scipy.signal import windows
    for n in (3, 4, 8, 16, 33):
        np.testing.assert_allclose(P.taylor_window(n), windows.taylor(n, nbar=4, sll=30, norm=False),
                                   atol=1e-12)
    # one target on an azimuth bin: the peak sidelobe along azimuth, rect vs the default taper
    psl = {}
    for rig in (_rect(load_rig("3drimr-sar")), load_rig("3drimr-sar")):
        cube = P.radar_cube(_if(rig, (4.0, 0.0, 0.0)), rig)
        i, j, k = _peak(cube)
        cut = cube[:, j, k] ** 2
        # walk down the main lobe to its first null, then take the highest sidelobe
        lo = i
        while lo > 0 and cut[lo - 1] < cut[lo]:
            lo -= 1
        hi = i
        while hi < len(cut) - 1 and cut[hi + 1] < cut[hi]:
            hi += 1
        side = max(cut[:lo].max(initial=0), cut[hi + 1:].max(initial=0))
        psl[rig.cube.angle_window] = 10 * np.log10(side / cut[i])
    assert -14.5 < psl["rect"] < -12.5  # a uniform aperture's -13.3 dB
    assert psl["taylor"] < -25.0


UNEVEN = {"array": {"tx": [[0, 0], [1, 0], [3, 0]], "rx": [[0, 0], [1, 0], [2, 0], [3, 0]]}}


def _mirror_residuals(rig):
    """Max |cube of the mirrored targets - azimuth-mirrored cube| / peak for six pairs of targets, each
    pair in one range bin (so they interfere), at 3-7 m and the same scene 297 m further."""
    rng = np.random.default_rng(11)
    r = rng.uniform(3, 7, 6)
    targets = np.concatenate([np.stack([r, rng.uniform(-40, 40, 6), rng.uniform(-15, 15, 6),
                                        rng.uniform(0.5, 2.0, 6)], 1) for _ in range(2)])
    mirror = P.azimuth_mirror_index(rig.cube.azimuth_bins)
    out = []
    for shift in (0.0, 297.0):
        t = targets + [shift, 0, 0, 0]
        cube = P.radar_cube(_if(rig, *t), rig)
        mirrored = P.radar_cube(_if(rig, *(t * [1, -1, 1, 1])), rig)
        out.append(np.abs(mirrored - cube[mirror]).max() / cube.max())
        if shift == 0.0:  # the index map matters: the plain reversal is one bin off and misses by far more
            assert np.abs(mirrored - cube[::-1]).max() / cube.max() > 0.05
    return out


@pytest.mark.parametrize("rig_name", ["iwr6843isk", "3drimr-2snap", "3drimr-sar"])
def test_a_mirrored_scene_gives_the_azimuth_mirrored_cube(rig_name):
    """Mirror augmentation's premise (models/stage1_task.py): targets at (r, -az, el) give the cube of
    targets at (r, az, el) with its azimuth bins permuted by azimuth_mirror_index; the residual is the
    coarray model's near-field phase, so it falls as 1 / R."""
    rig = load_rig(rig_name)
    assert P.mirror_asymmetry(rig) is None
    near, far = _mirror_residuals(rig)
    assert near < 5e-3
    assert far < near / 30  # 1 / R: (5 m / 302 m) = 1 / 60


def test_an_unevenly_shared_coarray_is_not_mirror_symmetric():
    """Cells 0-6 are all occupied, a symmetric set, but shared 1, 2, 2, 3, 2, 1, 1 times: the centroid,
    the sensor origin, is off the span's centre, and targets that share a range bin interfere with the
    wrong phase at any range. mirror_asymmetry must refuse it."""
    rig = load_rig("iwr6843isk", UNEVEN)
    cells, _, counts = P.grid_cells(rig)
    assert cells[:, 0].tolist() == list(range(7)) and counts.tolist() == [1, 2, 2, 3, 2, 1, 1]
    assert P.mirror_asymmetry(rig) == "its virtual elements are not symmetric about the sensor's vertical plane"
    near, far = _mirror_residuals(rig)
    assert far > 1e-3  # 50 times the symmetric rigs' residual at that range: not a near-field term


def test_mirror_asymmetry_names_what_breaks_the_symmetry():
    assert P.mirror_asymmetry(load_rig("iwr6843isk", {"array": {"rx": [[0, 0], [1, 0], [3, 0]]}})) == \
        "its virtual elements are not symmetric about the sensor's vertical plane"
    assert "jitter" in P.mirror_asymmetry(load_rig("3drimr-2snap", {"sar": {"jitter_std_m": 1e-4}}))
    assert "polarization" in P.mirror_asymmetry(load_rig("iwr6843isk", {"antenna": {"polarization_deg": 45.0}}))
    assert P.mirror_asymmetry(load_rig("iwr6843isk", {"antenna": {"polarization_deg": 0.0}})) is None
    assert list(P.azimuth_mirror_index(8)) == [0, 7, 6, 5, 4, 3, 2, 1]  # u_k -> u_-k, k = i - 4
    assert list(P.azimuth_mirror_index(5)) == [4, 3, 2, 1, 0]  # k = i - 2
