"""DCA1000EVM raw captures of an IWR6843: write and read `.bin` + JSON sidecar.

The `.bin` is what mmWave Studio's raw-data post-processing leaves (`adc_data.bin`, no packet
headers): int16 little-endian, complex samples, 2 LVDS lanes, so every 4 words are
I(n) I(n+1) Q(n) Q(n+1) of one RX channel (I first, TI's default IQ order). Order of the complex
samples: frame -> chirp (loop, then TX in TDM order) -> RX -> sample.

The sidecar (`<name>.json`, same stem) carries the chirp and frame configuration, so a real
capture with a hand-written sidecar goes through the same reader and DSP; a simulated capture also
carries the rig (name and full JSON).

SAR rigs: one file holds the whole capture, one frame per slider stop in the virtual-element order
of the rig (vertical-major), i.e. frame f = stop f; a dataset of S samples x V views is written as
S * V * stops frames with `leading_shape` = [S, V] in the sidecar. This keeps one file per
measurement, as a slider capture script that triggers one frame per stop records it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RimrError
from .rig import Rig
from .signal import dequantize_adc, quantize_adc
from ..files import read_json, write_bytes, write_text

SIDECAR_FORMAT = "rimr-dca1000"
SIDECAR_VERSION = 1
_WORD_BYTES = 2  # int16
_REQUIRED_FRAME_KEYS = ("num_frames", "chirps_per_frame", "num_rx", "num_samples")
#: the chirp settings a sidecar records (and `Capture.to_if` checks against the rig)
_CHIRP_KEYS = ("start_freq_hz", "slope_hz_per_s", "num_samples", "sample_rate_hz")


def sidecar_path(bin_path: str | Path) -> Path:
    return Path(bin_path).with_suffix(".json")


def _interleave(codes: np.ndarray) -> np.ndarray:
    """int16 codes [..., N, 2] (I, Q) -> words [... * N * 2] in 2-lane order I0 I1 Q0 Q1 I2 I3 ..."""
    n = codes.shape[-2]
    if n % 2:
        raise RimrError(f"2-lane LVDS needs an even number of ADC samples, got {n}")
    pairs = codes.reshape(codes.shape[:-2] + (n // 2, 2, 2))  # ... pair sample(2) iq(2)
    return np.ascontiguousarray(np.swapaxes(pairs, -1, -2)).reshape(-1)  # ... pair iq sample


def _deinterleave(words: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of `_interleave`: words -> codes [*shape, N, 2] with shape[-1] = N."""
    n = shape[-1]
    pairs = words.reshape(tuple(shape[:-1]) + (n // 2, 2, 2))  # ... pair iq sample
    return np.ascontiguousarray(np.swapaxes(pairs, -1, -2)).reshape(tuple(shape) + (2,))


def frame_config(rig: Rig, num_frames: int, leading_shape: tuple[int, ...]) -> dict[str, Any]:
    a = rig.array
    return {
        "num_frames": int(num_frames),
        "chirps_per_frame": len(a.tdm_order),
        "chirp_loops": 1,
        "tdm_order": list(a.tdm_order),
        "num_rx": len(a.rx),
        "num_samples": rig.chirp.num_samples,
        "sar_stops": rig.sar.horizontal_stops * rig.sar.vertical_stops,
        "leading_shape": [int(v) for v in leading_shape],
        "frame_meaning": "slider stop" if rig.sar.horizontal_stops * rig.sar.vertical_stops > 1
        else "capture",
    }


def write_capture(bin_path: str | Path, if_samples: np.ndarray, rig: Rig) -> tuple[Path, Path]:
    """Quantize IF samples [..., A, N] (A = rig.num_antennas) and write `.bin` + sidecar.

    Returns (bin path, sidecar path). Files are written to temporary names and renamed.
    """
    x = np.asarray(if_samples)
    if x.ndim < 2 or x.shape[-2:] != (rig.num_antennas, rig.chirp.num_samples):
        raise RimrError(f"{bin_path}: IF shape {x.shape} does not end in (antennas, samples) = "
                        f"({rig.num_antennas}, {rig.chirp.num_samples}) of rig {rig.name!r}")
    codes = quantize_adc(x, rig)  # ... A N 2
    lead = x.shape[:-2]
    per_frame = len(rig.array.tdm_order) * len(rig.array.rx)
    stops = rig.num_antennas // per_frame
    frames = int(np.prod(lead, dtype=np.int64)) * stops
    shaped = codes.reshape(frames, len(rig.array.tdm_order), len(rig.array.rx), x.shape[-1], 2)
    meta = {
        "format": SIDECAR_FORMAT,
        "version": SIDECAR_VERSION,
        "device": "IWR6843",
        "capture_card": "DCA1000EVM",
        "layout": "int16 little-endian, complex, 2 LVDS lanes: I(n) I(n+1) Q(n) Q(n+1); "
                  "frame -> chirp (TDM order) -> RX -> sample",
        "bin_file": Path(bin_path).name,
        "chirp": {k: getattr(rig.chirp, k) for k in _CHIRP_KEYS},
        "frame": frame_config(rig, frames, lead),
        "adc": {"bits": rig.receiver.adc_bits,
                "full_scale_amplitude_sqrt_w": rig.receiver.full_scale_amplitude},
        "rig_name": rig.name,
        "rig": rig.to_dict(),
    }
    return write_codes(bin_path, shaped, meta)


def write_codes(bin_path: str | Path, codes: np.ndarray, meta: dict[str, Any]) -> tuple[Path, Path]:
    """Write int16 codes [F, C, R, N, 2] and the sidecar `meta` (its "frame" must match)."""
    path = Path(bin_path)
    c = np.asarray(codes)
    if c.dtype != np.int16 or c.ndim != 5 or c.shape[-1] != 2:
        raise RimrError(f"{path}: codes must be int16 [frames, chirps, rx, samples, 2], got "
                        f"{c.dtype} {c.shape}")
    words = _interleave(c).astype("<i2", copy=False)
    side = sidecar_path(path)
    write_bytes(path, words.tobytes())
    write_text(side, json.dumps(meta, indent=1, sort_keys=True))
    return path, side


@dataclass(frozen=True)
class Capture:
    """A DCA1000 capture: ADC codes and the sidecar."""

    path: Path
    codes: np.ndarray  #: int16 [F, C, R, N, 2]: frames, chirps (TDM order), RX, samples, (I, Q)
    meta: dict[str, Any]

    @property
    def rig(self) -> Rig | None:
        """The rig from the sidecar (simulated captures), else None."""
        if "rig" not in self.meta:
            return None
        return Rig.from_dict(self.meta["rig"], source=f"{sidecar_path(self.path)} rig")

    def to_if(self, rig: Rig | None = None) -> np.ndarray:
        """Dequantized IF complex64 [*leading_shape, A, N], virtual-element order of the rig.

        `rig` is needed for captures whose sidecar carries none (it must match the frame config).
        """
        rig = rig or self.rig
        if rig is None:
            raise RimrError(f"{sidecar_path(self.path)}: no rig in the sidecar; pass one")
        chirp = self.meta.get("chirp") or {}
        for key in _CHIRP_KEYS:  # a capture is only read right with the chirp it was recorded with
            if key in chirp and not np.isclose(float(chirp[key]), float(getattr(rig.chirp, key)), rtol=1e-9):
                raise RimrError(f"{sidecar_path(self.path)}: chirp.{key} = {chirp[key]!r}, rig {rig.name!r} has "
                                f"{getattr(rig.chirp, key)!r}")
        f, c, r, n, _ = self.codes.shape
        per_frame = len(rig.array.tdm_order) * len(rig.array.rx)
        if (c * r, n) != (per_frame, rig.chirp.num_samples):
            raise RimrError(f"{self.path}: capture has {c} chirps x {r} RX x {n} samples per frame; "
                            f"rig {rig.name!r} needs {len(rig.array.tdm_order)} x "
                            f"{len(rig.array.rx)} x {rig.chirp.num_samples}")
        stops = rig.num_antennas // per_frame
        lead = self.meta["frame"].get("leading_shape")
        lead = (f // stops,) if lead is None else tuple(int(v) for v in lead)  # [] = one [A, N]
        if int(np.prod(lead, dtype=np.int64)) * stops != f:
            raise RimrError(f"{self.path}: {f} frames do not split into leading shape {list(lead)} "
                            f"x {stops} slider stops")
        x = dequantize_adc(self.codes, rig)  # F C R N
        return x.reshape(lead + (rig.num_antennas, n))


def read_capture(bin_path: str | Path) -> Capture:
    """Read a `.bin` and its sidecar; refuse missing, malformed or mis-sized files."""
    path = Path(bin_path)
    side = sidecar_path(path)
    if not path.is_file():
        raise RimrError(f"{path}: capture file not found")
    if not side.is_file():
        raise RimrError(f"{path}: sidecar {side.name} not found (chirp and frame configuration)")
    meta = read_json(side)
    frame = meta.get("frame") if isinstance(meta, dict) else None
    if not isinstance(frame, dict) or any(k not in frame for k in _REQUIRED_FRAME_KEYS):
        raise RimrError(f"{side}: sidecar needs a 'frame' object with {', '.join(_REQUIRED_FRAME_KEYS)}")
    try:
        shape = tuple(int(frame[k]) for k in _REQUIRED_FRAME_KEYS)
    except (TypeError, ValueError):
        raise RimrError(f"{side}: frame sizes must be integers, got "
                        f"{[frame[k] for k in _REQUIRED_FRAME_KEYS]}") from None
    if min(shape) < 1 or shape[-1] % 2:
        raise RimrError(f"{side}: frame sizes {list(shape)} must be positive with an even sample count")
    chirp = meta.get("chirp")
    if chirp is not None:
        if not isinstance(chirp, dict):
            raise RimrError(f"{side}: 'chirp' must be an object")
        if "num_samples" in chirp and chirp["num_samples"] != shape[3]:
            raise RimrError(f"{side}: chirp.num_samples = {chirp['num_samples']!r} contradicts "
                            f"frame.num_samples = {shape[3]}")
    expected = int(np.prod(shape, dtype=np.int64)) * 2 * _WORD_BYTES
    actual = path.stat().st_size
    if actual != expected:
        what = "truncated" if actual < expected else "mis-sized"
        raise RimrError(f"{path}: {what}: {actual} bytes, expected {expected} bytes "
                        f"({shape[0]} frames x {shape[1]} chirps x {shape[2]} RX x {shape[3]} "
                        f"samples x 2 (I, Q) x 2 bytes)")
    words = np.fromfile(path, dtype="<i2")
    codes = _deinterleave(words, shape).astype(np.int16, copy=False)
    return Capture(path=path, codes=codes, meta=meta)
