"""rimr-sim targets: point targets (corner-reflector stand-ins) -> radar-only dataset (+ DCA1000 .bin)."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import click
import numpy as np

from .common import NON_NEGATIVE_INT

SHARD_NAME = "shard-00000.h5"
CAPTURE_NAME = "capture.bin"


def _dbm(power_w: float) -> float:
    return 10.0 * math.log10(power_w * 1e3)


def _refine(values: np.ndarray, i: int, axis: np.ndarray) -> float:
    """Axis value at the sub-bin peak near index i (parabola through the log magnitudes)."""
    if 0 < i < len(values) - 1 and values[i - 1] > 0 and values[i + 1] > 0 and values[i] > 0:
        a, b, c = np.log(values[i - 1:i + 2].astype(np.float64))
        den = a - 2 * b + c
        if den < 0:
            return float(np.interp(i + 0.5 * (a - c) / den, np.arange(len(axis)), axis))
    return float(axis[i])


def simulate_targets(targets, rig, *, seed: int, noise: bool, adc: bool) -> np.ndarray:
    """IF samples complex64 [A, N] of point targets through the receiver model."""
    from rimr.simulator.radar.signal import add_thermal_noise, dequantize_adc, quantize_adc, synthesize_if
    from rimr.simulator.radar.targets import point_targets

    x = synthesize_if(point_targets(targets, rig), rig)
    if noise:
        x = add_thermal_noise(x, rig, np.random.default_rng(seed))
    if adc:
        x = dequantize_adc(quantize_adc(x, rig), rig)
    return x


@click.command("targets")
@click.option("--target", "target_specs", multiple=True, required=True, metavar="R_M,AZ_DEG,EL_DEG[,RCS_M2]",
              help="A point target: range [m], azimuth [deg, + right], elevation [deg, + up], RCS "
                   "[m^2, default 1]. Repeat for several.")
@click.option("--rig", "rig_name", default="iwr6843isk", show_default=True,
              help="Rig preset name or TOML file.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output dataset folder (created).")
@click.option("--dca1000", is_flag=True, help="Also write capture.bin + capture.json as a DCA1000EVM records it.")
@click.option("--seed", default=0, show_default=True, type=NON_NEGATIVE_INT, help="Seed of the thermal noise.")
@click.option("--no-noise", is_flag=True, help="Leave out thermal noise.")
@click.option("--no-adc", is_flag=True, help="Leave out int16 ADC quantisation (and clipping).")
def targets_command(target_specs, rig_name, out_dir, dca1000, seed, no_noise, no_adc) -> None:
    """Simulate point targets and write a radar-only dataset folder (shard format, docs/contract.md)."""
    from rimr.dataset.processing import azimuth_sines, elevation_sines, radar_cube, range_axis_m
    from rimr.dataset.shards import write_manifest, write_shard
    from rimr.simulator.radar.dca1000 import write_capture
    from rimr.simulator import provenance
    from rimr.simulator.radar.rig import load_rig
    from rimr.simulator.radar.signal import thermal_noise_power_w
    from rimr.simulator.radar.targets import PointTarget, check_in_range, received_power_w
    from rimr.simulator.errors import RimrError
    from rimr.simulator.files import atomic_output_folder
    from rimr.simulator.geometry import spherical_to_sensor

    targets = [PointTarget.parse(s) for s in target_specs]
    rig = load_rig(rig_name)
    check_in_range(targets, rig)
    x = simulate_targets(targets, rig, seed=seed, noise=not no_noise, adc=not no_adc)  # A N

    scene = {"kind": "point-targets", "noise": not no_noise, "adc": not no_adc, "seed": seed,
             "targets": [{"range_m": t.range_m, "azimuth_deg": t.azimuth_deg,
                          "elevation_deg": t.elevation_deg, "rcs_m2": t.rcs_m2} for t in targets]}
    config_hash = hashlib.sha256(json.dumps({"rig": rig.to_dict(), "scene": scene},
                                            sort_keys=True).encode()).hexdigest()
    generator = provenance.generator(config_hash, command="rimr-sim targets")
    arrays = {
        "radar/if": x[None, None].astype(np.complex64),  # S V A N
        "radar/antennas": rig.virtual_positions_m.astype(np.float32),
        "radar/tx": rig.tx_positions_m.astype(np.float32),
        "radar/rx": rig.rx_positions_m.astype(np.float32),
        "sample/seed": np.array([seed], np.int64),
    }
    with atomic_output_folder(out_dir, "exists and is not empty; choose another --out") as tmp:  # all or nothing
        digest = write_shard(tmp / SHARD_NAME, arrays, {"rig": rig.to_json(), "scene": scene, "generator": generator})
        write_manifest(tmp, [{"file": SHARD_NAME, "num_samples": 1, "sha256": digest}],
                       config_hash=config_hash, split=None,
                       extra={"rig": rig.name, "scene": scene, "generator": generator})
        if dca1000:
            write_capture(tmp / CAPTURE_NAME, x, rig)
    click.echo(f"wrote {out_dir / SHARD_NAME} (radar/if {list(arrays['radar/if'].shape)}, rig {rig.name})")
    if dca1000:
        bin_path = out_dir / CAPTURE_NAME
        click.echo(f"wrote {bin_path} + {bin_path.with_suffix('.json').name} ({bin_path.stat().st_size} bytes)")

    # what the user should see in a capture of the same targets: predicted power and measured peaks
    cube = radar_cube(x, rig)  # Az El R
    u, v, r_axis = azimuth_sines(rig), elevation_sines(rig), range_axis_m(rig)
    noise_dbm = _dbm(thermal_noise_power_w(rig))
    for i, t in enumerate(targets, 1):
        p = spherical_to_sensor(t.range_m, math.radians(t.azimuth_deg), math.radians(t.elevation_deg))
        pr = float(received_power_w(rig, t.range_m, t.rcs_m2, p / t.range_m))
        k = int(np.clip(np.round(t.range_m / r_axis[1]), 1, len(r_axis) - 2))
        near = cube[..., max(k - 2, 0):k + 3]  # the strongest cell within 2 range bins of the target
        ia, ie, ir = np.unravel_index(int(np.argmax(near)), near.shape)
        ir += max(k - 2, 0)
        r_pk = _refine(cube[ia, ie, :], ir, r_axis)
        u_pk, v_pk = _refine(cube[:, ie, ir], ia, u), _refine(cube[ia, :, ir], ie, v)
        click.echo(f"target {i}: {t.range_m:.3f} m, az {t.azimuth_deg:+.1f} deg, el {t.elevation_deg:+.1f} deg, "
                   f"RCS {t.rcs_m2:g} m^2: P_r {_dbm(pr):.1f} dBm (SNR {_dbm(pr) - noise_dbm:.1f} dB per "
                   f"sample); cube peak at {r_pk:.3f} m, u {u_pk:+.3f}, v {v_pk:+.3f} "
                   f"(expected u {p[0] / t.range_m:+.3f}, v {-p[1] / t.range_m:+.3f})")
