"""``vimu-mav calibrate SOURCE --out CALIB.toml``: the I/O shell around :func:`vimu_mav.calib.calibrate_imu`.

SOURCE is any recording of a calibration rotation (rest, slow turns through all orientations, rest):

* a raw board capture (``PATH.bin`` or ``file:PATH``, e.g. ``vimu-mav sim --scenario mag_cal --out``);
* one of our tlogs (``vimu-mav run --tlog``: the raw board frames recorded in it);
* a live source URL (``/dev/vimu-board``, ``can://socketcan/can0``, ``sim://mag_cal?…``), recorded for
  ``--duration`` seconds (a finite ``sim://`` source ends by itself).

The fit itself (hard iron by eq. (1) and an ellipsoid, gyro bias and rest noise at rest, the refusal when
the rotation did not cover enough directions) is pure and lives in :mod:`vimu_mav.calib`.
"""
from __future__ import annotations

import logging
import pathlib
import time
from typing import Any, Iterable

import numpy as np

from .calib import CoverageError, calibrate_imu, write_calibration
from .protocol import StreamDecoder, decode_all
from .samples import BoardEvent, ImuSample

log = logging.getLogger(__name__)


def _is_tlog(path: pathlib.Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(9)
    return len(head) == 9 and int.from_bytes(head[:8], "big") > 10**15 and head[8] in (0xFE, 0xFD)


def events_from(source: str, duration_s: float = 0.0) -> Iterable[BoardEvent]:
    """Decoded board events of a capture file, one of our tlogs, or a live source URL."""
    path = pathlib.Path(source[5:] if source.startswith("file:") else source)
    if "://" not in source and path.is_file():
        if _is_tlog(path):
            from .tlog import board_wire
            dec = StreamDecoder()
            for t, chunk in board_wire(path):
                yield from dec.feed(chunk, t)
            if not dec.counters.frames_ok:
                raise ValueError(f"{path}: a tlog without recorded board frames (record with "
                                 "tlog.record_raw = true)")
            return
        events, _ = decode_all(path.read_bytes())
        yield from events
        return
    from .sources import open_source
    if duration_s <= 0 and not source.startswith("sim://"):
        raise ValueError(f"{source} is a live source: give --duration SECONDS to record")
    with open_source(source) as src:
        t_end = time.monotonic() + duration_s if duration_s > 0 else None
        while not src.eof and (t_end is None or time.monotonic() < t_end):
            yield from src.read(0.2)


def per_imu(events: Iterable[BoardEvent], only: set[int] | None = None) -> dict[int, list[ImuSample]]:
    """Valid samples by IMU index (I2C_ERROR samples are never used)."""
    out: dict[int, list[ImuSample]] = {}
    for e in events:
        if isinstance(e, ImuSample) and e.valid and (only is None or e.imu in only):
            out.setdefault(e.imu, []).append(e)
    return out


def main_calibrate(args: Any) -> int:
    try:
        per = per_imu(events_from(str(args.source), float(args.duration or 0.0)),
                      set(args.imu) if args.imu else None)
    except (OSError, ValueError) as e:
        log.error("%s", e)
        print(f"vimu-mav calibrate: {e}")
        return 2
    if not per:
        print(f"vimu-mav calibrate: no IMU samples in {args.source}")
        return 2
    cals = []
    for imu, ss in sorted(per.items()):
        t = np.array([s.t_us for s in ss], float) * 1e-6
        acc = np.array([s.acc_mps2 for s in ss])
        gyr = np.array([s.gyr_rads for s in ss])
        mag = np.array([s.mag_ut for s in ss])
        try:
            cal = calibrate_imu(imu, t, acc, gyr, mag)
        except CoverageError as e:
            print(f"vimu-mav calibrate: IMU {imu}: {e}")
            return 3
        print(f"IMU {imu}: {len(ss)} samples; hard iron {np.round(cal.hard_iron_ut, 2).tolist()} µT, field "
              f"{cal.field_ut:.1f} µT, gyro bias {np.round(cal.gyr_bias_rads, 5).tolist()} rad/s, rest noise "
              f"{cal.acc_rest_noise_mps2:.4f} m/s² (ZUPT threshold {cal.zupt_th_mps2:.3f})")
        cals.append(cal)
    write_calibration(args.out, cals)
    print(f"wrote {args.out}: {len(cals)} IMU(s)")
    return 0
