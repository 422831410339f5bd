"""``vimu-mav estimate``: run one IMU's estimator offline on a CSV or a BROAD ``.npz`` (I/O shell).

    vimu-mav estimate INPUT --output OUT.csv [--method quaternion|paper] [--no-mag] [--rate HZ]

INPUT
    CSV with header ``t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z`` (s, rad/s, m/s², µT,
    sensor axes; the mag columns may be empty or absent), or a BROAD ``.npz`` (``imu_gyr``, ``imu_acc``,
    ``imu_mag``, ``sampling_rate``; t = arange(N) / sampling_rate).
OUT.csv
    ``t_s,qw,qx,qy,qz,vn,ve,vd,pn,pe,pd,rest``: the sensor frame's orientation relative to **NED**
    (v ↦ q v q* maps sensor to NED), velocity and position in NED (m/s, m; ZUPT navigation,
    :mod:`vimu_mav.nav`), rest flag (0/1, the ZUPT detector). BROAD's ``opt_quat`` is relative to ENU:
    to compare, q_enu = Q_ENU_NED ⊗ q_ned with Q_ENU_NED = (0, √½, √½, 0) (what ``bench/broad.py`` does).
``--rate HZ``
    block-average the input to this rate first (bins of 1/HZ s); each output row is the block's end.

Invalid input is refused with a message naming the line: missing columns, non-numeric values, NaN or
empty gyro/accelerometer values, time not strictly increasing.
"""
from __future__ import annotations

import csv
import logging
import math
import pathlib
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

REQUIRED = ("t_s", "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z")
MAG = ("mag_x", "mag_y", "mag_z")
OUT_HEADER = "t_s,qw,qx,qy,qz,vn,ve,vd,pn,pe,pd,rest"


class InputError(ValueError):
    """The input file cannot be used; the message names the file and the line."""


def block_average(t_s: np.ndarray, arrays, rate_hz: float):
    """Average samples in consecutive blocks of 1/rate_hz seconds (bins floor((t - t0)·rate)).

    Returns (averaged arrays, index of the last input sample of every block): the average of a block is
    the measurement over that interval, so a filter fed it at dt = 1/rate describes the block's end.
    NaN rows (e.g. missing magnetometer) are left out of a block's mean; an all-NaN block stays NaN.
    """
    t = np.asarray(t_s, float)
    b = np.floor((t - t[0]) * rate_hz + 1e-9).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    last = np.r_[starts[1:] - 1, len(t) - 1]
    out = []
    for a in arrays:
        a = np.asarray(a, float)
        ok = np.isfinite(a)
        s = np.add.reduceat(np.where(ok, a, 0.0), starts, axis=0)
        c = np.add.reduceat(ok.astype(float), starts, axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            out.append(np.where(c > 0, s / np.maximum(c, 1), np.nan))
    return out, last


def read_csv(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(t_s, gyr, acc, mag or None) from a CSV; raises :class:`InputError` naming the line."""
    with open(path, newline="", encoding="utf-8") as f:
        rd = csv.reader(f)
        try:
            header = [h.strip() for h in next(rd)]
        except StopIteration:
            raise InputError(f"{path}: empty file (line 1 must be the header "
                             f"{','.join(REQUIRED + MAG)})") from None
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise InputError(f"{path}: line 1 (header): missing column(s) {', '.join(missing)}; "
                             f"expected {','.join(REQUIRED + MAG)} (mag columns optional)")
        col = {c: header.index(c) for c in REQUIRED}
        has_mag = [c in header for c in MAG]
        if any(has_mag) and not all(has_mag):
            raise InputError(f"{path}: line 1 (header): magnetometer columns must be all of "
                             f"{', '.join(MAG)} or none")
        mcol = [header.index(c) for c in MAG] if all(has_mag) else None
        rows, mags, lines = [], [], []
        for line, rec in enumerate(rd, start=2):
            if not rec or all(not x.strip() for x in rec):
                continue
            if len(rec) < len(header):
                rec = rec + [""] * (len(header) - len(rec))
            vals = []
            for c in REQUIRED:
                s = rec[col[c]].strip()
                if s == "":
                    raise InputError(f"{path}: line {line}: empty value in column {c}")
                try:
                    v = float(s)
                except ValueError:
                    raise InputError(f"{path}: line {line}: column {c}: not a number: {s!r}") from None
                if not math.isfinite(v):
                    raise InputError(f"{path}: line {line}: column {c} is {s} (NaN/inf gyro, accelerometer "
                                     "or time values are not accepted)")
                vals.append(v)
            rows.append(vals)
            lines.append(line)
            if mcol is not None:
                mv = []
                for c, j in zip(MAG, mcol):
                    s = rec[j].strip()
                    try:
                        mv.append(float(s) if s else math.nan)
                    except ValueError:
                        raise InputError(f"{path}: line {line}: column {c}: not a number: {s!r}") from None
                mags.append(mv)
    if not rows:
        raise InputError(f"{path}: no data rows after the header")
    a = np.array(rows, float)
    t = a[:, 0]
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        raise InputError(f"{path}: line {lines[i]}: time t_s={float(t[i])!r} does not increase "
                         f"(previous row t_s={float(t[i - 1])!r}); rows must be in strictly increasing time")
    mag = np.array(mags, float) if mcol is not None else None
    if mag is not None and not np.isfinite(mag).any():
        mag = None
    return t, a[:, 1:4], a[:, 4:7], mag


def read_npz(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(t_s, gyr, acc, mag) from a BROAD ``.npz``."""
    try:
        d = np.load(path)
    except Exception as e:  # noqa: BLE001 - any unreadable archive
        raise InputError(f"{path}: not a readable .npz ({e})") from None
    need = ("imu_gyr", "imu_acc", "sampling_rate")
    missing = [k for k in need if k not in d.files]
    if missing:
        raise InputError(f"{path}: missing array(s) {', '.join(missing)}; a BROAD .npz has "
                         "imu_gyr, imu_acc, imu_mag, sampling_rate")
    gyr, acc = np.asarray(d["imu_gyr"], float), np.asarray(d["imu_acc"], float)
    for name, a in (("imu_gyr", gyr), ("imu_acc", acc)):
        bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
        if len(bad):
            raise InputError(f"{path}: {name} row {int(bad[0])}: NaN/inf values")
    mag = np.asarray(d["imu_mag"], float) if "imu_mag" in d.files else None
    fs = float(d["sampling_rate"])
    return np.arange(len(gyr)) / fs, gyr, acc, mag


def run_estimate(t: np.ndarray, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray | None,
                 method: str = "quaternion", rate_hz: float | None = None) -> np.ndarray:
    """Run estimator + navigation; returns the output table (N, 12) in OUT_HEADER order."""
    from .ahrs import make_estimator
    from .nav import Navigator
    if rate_hz:
        arrays = (gyr, acc) if mag is None else (gyr, acc, mag)
        avg, last = block_average(t, arrays, rate_hz)
        gyr, acc = avg[0], avg[1]
        mag = avg[2] if mag is not None else None
        t = t[last]
    n = len(t)
    dts = np.diff(t)
    dt0 = float(np.median(dts)) if n > 1 else 0.01
    dt_all = np.r_[dt0, dts]
    est = make_estimator(method)
    nav = Navigator()
    g, a = gyr.tolist(), acc.tolist()
    m = mag.tolist() if mag is not None else None
    out = np.empty((n, 12))
    for i in range(n):
        mi = None
        if m is not None:
            mi = m[i]
            if mi[0] != mi[0] or mi[1] != mi[1] or mi[2] != mi[2]:
                mi = None
        dt = float(dt_all[i])
        est.update(g[i], a[i], mi, dt)
        q = est.quat
        st = nav.update(int(round(t[i] * 1e6)), q, a[i], dt, g[i], est.att_var, est.reset_count)
        out[i, 0] = t[i]
        out[i, 1:5] = q
        out[i, 5:8] = st.vel_ned_mps
        out[i, 8:11] = st.pos_ned_m
        out[i, 11] = 1.0 if st.rest else 0.0
    return out


def write_output(path: str, table: np.ndarray) -> None:
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(OUT_HEADER + "\n")
        for r in table:
            f.write(f"{r[0]:.6f}," + ",".join(f"{v:.9g}" for v in r[1:11]) + f",{int(r[11])}\n")


def main_estimate(args: Any) -> int:
    src = str(args.input)
    if not pathlib.Path(src).is_file():
        log.error("%s: no such file", src)
        return 2
    try:
        if src.endswith(".npz"):
            t, gyr, acc, mag = read_npz(src)
        else:
            t, gyr, acc, mag = read_csv(src)
    except InputError as e:
        log.error("%s", e)
        return 2
    if args.no_mag:
        mag = None
    if args.rate is not None and not args.rate > 0:
        log.error("--rate must be > 0 Hz, got %s", args.rate)
        return 2
    table = run_estimate(t, gyr, acc, mag, method=args.method, rate_hz=args.rate)
    write_output(args.output, table)
    log.info("%s: %d rows (%s, %s) -> %s", src, len(table), args.method, "6D" if mag is None else "9D",
             args.output)
    return 0
