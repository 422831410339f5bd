"""Sensor calibration from a recording: hard/soft iron, gyroscope bias at rest, rest noise (ZUPT threshold).

* Hard iron by the paper's eq. (1): a_i = (max_i + min_i) / 2 per axis (:func:`hard_iron_minmax`).
* Soft iron and hard iron together by an ellipsoid fit (:func:`fit_ellipsoid`): linear least squares on
  the quadric x'Mx + 2v'x = 1 (numpy, no scipy), then m_cal = W (m - c) with W the symmetric square root
  of the normalised M (det W = 1: the field's scale is unobservable without a reference, so W keeps the
  volume; pass ``field_ut`` to scale to a known local field).
* Both refuse (:class:`CoverageError`) when the recording did not turn the sensor through enough
  directions: eq. (1) on a recording without rotation returns the Earth field itself.
* Gyroscope bias and rest noise from the rest segments (:func:`rest_segments`).

A calibration per IMU (:class:`ImuCalibration`) is written to TOML by a small writer here and read back
with ``tomllib`` (:func:`load_calibration`). ``vimu-mav calibrate`` (:mod:`vimu_mav.calibrate`, the I/O shell) calls :func:`calibrate_imu`.
"""
from __future__ import annotations

import logging
import math
import pathlib
import tomllib
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

log = logging.getLogger(__name__)

#: Each axis must swing over at least this fraction of ±|B| (half-range / field radius).
MIN_AXIS_SWING = 0.5
#: Smallest eigenvalue of the scatter matrix of field directions (1/3 for a uniform sphere).
MIN_DIRECTION_EIG = 0.03
#: The Earth's field is 22-67 µT everywhere; a centre-to-sample radius below this means no rotation.
MIN_RADIUS_UT = 10.0
#: ZUPT threshold = this factor × measured rest noise (moving σ of the accelerometer at rest).
ZUPT_FACTOR = 1.25


class CoverageError(ValueError):
    """The calibration recording does not cover enough directions for the requested fit."""


@dataclass
class ImuCalibration:
    """Calibration of one IMU (sensor axes). ``mag_cal = soft_iron @ (mag - hard_iron_ut)``."""

    imu: int
    hard_iron_ut: tuple[float, float, float] = (0.0, 0.0, 0.0)
    soft_iron: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    field_ut: float = math.nan            # radius of the fitted sphere after correction
    gyr_bias_rads: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acc_rest_noise_mps2: float = math.nan  # moving σ (vector) of the accelerometer at rest
    gyr_rest_noise_rads: float = math.nan
    zupt_th_mps2: float = math.nan
    n_samples: int = 0
    rest_s: float = 0.0
    method: str = "ellipsoid"             # "ellipsoid" or "minmax" (eq. 1 only)
    notes: str = ""

    def apply_mag(self, mag_ut: Sequence[float]) -> tuple[float, float, float]:
        h, W = self.hard_iron_ut, self.soft_iron
        d = (mag_ut[0] - h[0], mag_ut[1] - h[1], mag_ut[2] - h[2])
        return (W[0][0] * d[0] + W[0][1] * d[1] + W[0][2] * d[2],
                W[1][0] * d[0] + W[1][1] * d[1] + W[1][2] * d[2],
                W[2][0] * d[0] + W[2][1] * d[1] + W[2][2] * d[2])


# ------------------------------------------------------------------------------------------ magnetometer

def check_coverage(mag_ut: np.ndarray, center: np.ndarray | None = None) -> dict[str, float]:
    """Raise :class:`CoverageError` unless every axis swings over ≥ MIN_AXIS_SWING of the field radius
    and the field directions (about ``center``, default the min-max centre) span all three dimensions."""
    m = np.asarray(mag_ut, float)
    m = m[np.all(np.isfinite(m), axis=1)]
    if len(m) < 20:
        raise CoverageError(f"only {len(m)} magnetometer samples; a calibration rotation needs hundreds")
    c = (m.max(0) + m.min(0)) / 2.0 if center is None else np.asarray(center, float)
    r = float(np.median(np.linalg.norm(m - c, axis=1)))
    swing = (m.max(0) - m.min(0)) / 2.0
    rel = swing / max(r, 1e-9)
    u = m - c
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    eig = np.linalg.eigvalsh(u.T @ u / len(u))
    info = {"swing_x": float(rel[0]), "swing_y": float(rel[1]), "swing_z": float(rel[2]),
            "direction_eig_min": float(eig[0]), "radius_ut": r}
    bad = [ax for ax, v in zip("xyz", rel) if v < MIN_AXIS_SWING]
    if r < MIN_RADIUS_UT:
        raise CoverageError(
            f"calibration rotation missing: the samples lie within {r:.1f} µT of their centre (the Earth "
            f"field is 22-67 µT, need ≥ {MIN_RADIUS_UT:g}); eq. (1) on a recording without rotation "
            "returns the Earth field itself. Turn the sensor through all orientations")
    if bad or eig[0] < MIN_DIRECTION_EIG:
        raise CoverageError(
            "calibration rotation does not cover enough directions: axis swing "
            + ", ".join(f"{ax} {v:.2f}" for ax, v in zip("xyz", rel))
            + f" of the field radius (need ≥ {MIN_AXIS_SWING}), direction spread {eig[0]:.3f} "
              f"(need ≥ {MIN_DIRECTION_EIG}); turn the sensor through all orientations (eq. (1) on a "
              "recording without rotation would return the Earth field itself)")
    return info


def hard_iron_minmax(mag_ut: np.ndarray, check: bool = True) -> np.ndarray:
    """Eq. (1): a_i = (max_i + min_i) / 2 per axis, µT. Refuses a recording without enough rotation."""
    m = np.asarray(mag_ut, float)
    m = m[np.all(np.isfinite(m), axis=1)]
    if check:
        check_coverage(m)
    return (m.max(0) + m.min(0)) / 2.0


def fit_ellipsoid(mag_ut: np.ndarray, field_ut: float | None = None, check: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """Ellipsoid fit: returns (hard iron c (3,), soft-iron correction W (3, 3) symmetric, radius µT).

    Least squares on a x² + b y² + c z² + 2d xy + 2e xz + 2f yz + 2g x + 2h y + 2i z = 1; the centre is
    -M⁻¹v, and (x - c)' M (x - c) = 1 + c'Mc; W = (M / (1 + c'Mc))^½ scaled to det W = 1 (or so that
    the corrected radius is ``field_ut``).
    """
    m = np.asarray(mag_ut, float)
    m = m[np.all(np.isfinite(m), axis=1)]
    if check:
        check_coverage(m)
    mu = m.mean(0)
    s = max(float(np.abs(m - mu).max()), 1e-9)
    x, y, z = ((m - mu) / s).T                  # conditioning: centred and scaled
    D = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z], axis=1)
    p, *_ = np.linalg.lstsq(D, np.ones(len(m)), rcond=None)
    M = np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])
    v = p[6:9]
    try:
        c_n = -np.linalg.solve(M, v)
    except np.linalg.LinAlgError as e:
        raise CoverageError(f"ellipsoid fit is singular ({e}); record a fuller calibration rotation")
    k = 1.0 + c_n @ M @ c_n
    Mn = M / k
    w, V = np.linalg.eigh(Mn)
    if np.any(w <= 0):
        raise CoverageError("ellipsoid fit did not return an ellipsoid (the data do not cover enough "
                            "directions or are dominated by disturbances)")
    W_unit = V @ np.diag(np.sqrt(w)) @ V.T      # maps the ellipsoid (scaled units) to the unit sphere
    center = mu + s * c_n
    # W_unit maps (m - c)/s to unit length; radius of the corrected field with det W = 1:
    det = float(np.prod(np.sqrt(w)))
    W = W_unit / det ** (1.0 / 3.0)
    radius = s / det ** (1.0 / 3.0)             # |W (m - c)| for points on the ellipsoid
    if field_ut is not None:
        W = W * (field_ut / radius)
        radius = float(field_ut)
    return center, W, float(radius)


# ------------------------------------------------------------------------------------------ rest

def moving_std(x: np.ndarray, n: int) -> np.ndarray:
    """σ = √(Σ_axes var) over trailing windows of n samples (NaN for the first n - 1)."""
    x = np.asarray(x, float)
    out = np.full(len(x), np.nan)
    if len(x) < n:
        return out
    c = np.cumsum(np.vstack([np.zeros((1, 3)), x]), axis=0)
    c2 = np.cumsum(np.vstack([np.zeros((1, 3)), x * x]), axis=0)
    s = (c[n:] - c[:-n]) / n
    s2 = (c2[n:] - c2[:-n]) / n
    out[n - 1:] = np.sqrt(np.maximum(s2 - s * s, 0.0).sum(1))
    return out


def moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Mean over trailing windows of n samples, (N, 3); NaN for the first n - 1."""
    x = np.asarray(x, float)
    out = np.full(x.shape, np.nan)
    if len(x) >= n:
        c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
        out[n - 1:] = (c[n:] - c[:-n]) / n
    return out


def rest_segments(acc_mps2: np.ndarray, gyr_rads: np.ndarray, dt_s: float, window_s: float = 0.5,
                  acc_th_mps2: float = 0.3, gyr_th_rads: float = math.radians(3.0),
                  max_rate_rads: float = math.radians(2.0)) -> np.ndarray:
    """Boolean mask of rest samples: accelerometer moving σ under ``acc_th_mps2``, gyro moving σ under
    ``gyr_th_rads`` and the gyro's moving mean under ``max_rate_rads`` per axis (a slow steady turn has
    a small σ; 2 °/s is above any BNO055 zero-rate offset). Loose bounds that only separate rest from
    a calibration rotation; the noise level itself is then measured on these samples."""
    n = max(5, int(round(window_s / dt_s)))
    sa = moving_std(acc_mps2, n)
    sg = moving_std(gyr_rads, n)
    mg = np.abs(moving_mean(gyr_rads, n)).max(axis=1)
    rest = (sa < acc_th_mps2) & (sg < gyr_th_rads) & (mg < max_rate_rads)
    if rest.any():
        # second pass at the noise level found: the slow start and end of a motion (a rate ramping up
        # through 1 °/s) pass the loose bounds but are not rest; keep windows near the quietest
        ka = 2.0 * float(np.median(sa[rest]))
        kg = 2.0 * float(np.median(sg[rest]))
        rest &= (sa < ka) & (sg < kg)
    # the window trails: a window under threshold means all its n samples are rest
    idx = np.flatnonzero(rest)
    mask = np.zeros(len(rest), bool)
    for i in idx:
        mask[i - n + 1:i + 1] = True
    return mask


def calibrate_imu(imu: int, t_s: np.ndarray, acc_mps2: np.ndarray, gyr_rads: np.ndarray,
                  mag_ut: np.ndarray, soft_iron: bool = True, field_ut: float | None = None
                  ) -> ImuCalibration:
    """Full calibration of one IMU from a recording with rests and a calibration rotation."""
    t = np.asarray(t_s, float)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.01
    acc, gyr, mag = (np.asarray(a, float) for a in (acc_mps2, gyr_rads, mag_ut))
    cal = ImuCalibration(imu=imu, n_samples=len(t))
    rest = rest_segments(acc, gyr, dt)
    n_w = max(5, int(round(0.5 / dt)))
    if rest.sum() >= n_w:
        cal.gyr_bias_rads = tuple(float(v) for v in gyr[rest].mean(0))  # type: ignore[assignment]
        sa = moving_std(acc, n_w)
        sg = moving_std(gyr, n_w)
        inner = rest & np.isfinite(sa)
        cal.acc_rest_noise_mps2 = float(np.median(sa[inner]))
        cal.gyr_rest_noise_rads = float(np.median(sg[inner]))
        cal.zupt_th_mps2 = ZUPT_FACTOR * cal.acc_rest_noise_mps2
        cal.rest_s = float(rest.sum() * dt)
    else:
        cal.notes = "no rest found: gyro bias and rest noise not measured; "
    # magnetometer: repeated (stale) readings carry no information
    keep = np.r_[True, np.any(np.diff(mag, axis=0) != 0.0, axis=1)]
    mm = mag[keep]
    if soft_iron:
        c, W, r = fit_ellipsoid(mm, field_ut)
        cal.hard_iron_ut = tuple(float(v) for v in c)  # type: ignore[assignment]
        cal.soft_iron = tuple(tuple(float(v) for v in row) for row in W)
        cal.field_ut = r
        cal.method = "ellipsoid"
    else:
        c = hard_iron_minmax(mm)
        cal.hard_iron_ut = tuple(float(v) for v in c)  # type: ignore[assignment]
        cal.field_ut = float(np.median(np.linalg.norm(mm - c, axis=1)))
        cal.method = "minmax"
    return cal


# ------------------------------------------------------------------------------------------ TOML

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def calibration_to_toml(cals: Sequence[ImuCalibration]) -> str:
    """TOML text: one ``[[imu]]`` table per IMU (field names as in :class:`ImuCalibration`)."""
    lines = ["# vimu-mav calibration (vimu-mav calibrate); units in the key names, sensor axes",
             "# mag_cal = soft_iron @ (mag - hard_iron_ut)", ""]
    for c in cals:
        lines.append("[[imu]]")
        for name in ImuCalibration.__dataclass_fields__:
            lines.append(f"{name} = {_toml_value(getattr(c, name))}")
        lines.append("")
    return "\n".join(lines)


def write_calibration(path: str | pathlib.Path, cals: Sequence[ImuCalibration]) -> None:
    pathlib.Path(path).write_text(calibration_to_toml(cals), encoding="utf-8")


def load_calibration(path: str | pathlib.Path) -> dict[int, ImuCalibration]:
    """Read a calibration file; returns {imu index: ImuCalibration}. Unknown keys are an error."""
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    out: dict[int, ImuCalibration] = {}
    known = set(ImuCalibration.__dataclass_fields__)
    for i, t in enumerate(doc.get("imu", [])):
        extra = set(t) - known
        if extra:
            raise ValueError(f"{path}: [[imu]] #{i + 1}: unknown keys {sorted(extra)}; accepted: {sorted(known)}")
        if "imu" not in t:
            raise ValueError(f"{path}: [[imu]] #{i + 1}: missing 'imu' index")
        kw = dict(t)
        for k in ("hard_iron_ut", "gyr_bias_rads"):
            if k in kw:
                kw[k] = tuple(float(v) for v in kw[k])
        if "soft_iron" in kw:
            kw["soft_iron"] = tuple(tuple(float(v) for v in row) for row in kw["soft_iron"])
        out[int(kw["imu"])] = ImuCalibration(**kw)
    return out


# ------------------------------------------------------------------------------------------ CLI
