"""``vimu-mav plot TLOG --out DIR``: the paper's figures and a fault timeline from one of our tlogs.

What each figure uses (a figure whose data the tlog lacks is skipped with a log line, never faked):

* ``fig5_complementary.png`` — one axis (roll or pitch, whichever moved more): the service's attitude
  (ATTITUDE), the paper's complementary filter (eqs. 1-8, :class:`vimu_mav.ahrs.PaperFilter`) re-run on
  the virtual IMU (HIGHRES_IMU id 0, body FRD), gyro-only integration of the same gyro from the first
  ATTITUDE, and the accelerometer reference (eqs. 5-6). Needs ATTITUDE and HIGHRES_IMU id 0.
* ``fig6_attitude_per_imu.png`` — roll, pitch, yaw of each physical IMU (the default quaternion filter
  re-run on HIGHRES_IMU id 1..N, body FRD) and the fused ATTITUDE. Needs per-IMU HIGHRES_IMU
  (``mavlink.rates.highres_imu_per_imu_hz`` > 0 when recording).
* ``fig7_velocity_zupt.png`` — ODOMETRY velocity, rotated to NED, with rest (zero-velocity update)
  intervals shaded: HEARTBEAT system_status STANDBY is the service's rest flag. Needs finite ODOMETRY
  velocity (``navigation.dead_reckoning = true``).
* ``fig8_xy_position.png`` — ODOMETRY north/east position (the fused solution) and, when the tlog has
  per-IMU tracks, each IMU's. Needs finite ODOMETRY position.
* ``faults_timeline.png`` — per-IMU weight (NAMED_VALUE_FLOAT ``IMU<k>_W``) and health state
  (``IMU<k>_ST``: 0 healthy, 1 suspect, 2 excluded, 3 readmitting) with exclusions shaded and the
  service's STATUSTEXT messages marked.

The time axis is the service's sample time (board time: ``time_usec`` / ``time_boot_ms`` of the messages;
messages without one take the latest preceding sample time) from the first message, so a replay or a
non-real-time simulated run plots on the same axis as a live one.
"""
from __future__ import annotations

import logging
import math
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

logger = logging.getLogger(__name__)

__all__ = ["Series", "load_series", "gyro_only_attitude", "accel_roll_pitch", "render_all", "main_plot"]

GAUSS_TO_UT = 100.0
STANDBY = 3          # MAV_STATE_STANDBY: the service's rest flag in HEARTBEAT.system_status
HEALTH_NAMES = ("healthy", "suspect", "excluded", "readmitting")
EXCLUDED = 2
TIME_LABEL = "sample time (s)"


@dataclass
class Imu:
    """HIGHRES_IMU of one id: plot time (s from the first sample), sample time (s), acc m/s², gyr rad/s, mag µT (NaN if none)."""

    t_s: list[float] = field(default_factory=list)
    t_sample_s: list[float] = field(default_factory=list)
    acc_mps2: list[tuple[float, float, float]] = field(default_factory=list)
    gyr_rads: list[tuple[float, float, float]] = field(default_factory=list)
    mag_ut: list[tuple[float, float, float]] = field(default_factory=list)


@dataclass
class Rerun:
    """The recorded raw board samples run again through the pipeline at output level (paper Figs. 6, 8):
    each IMU's own attitude and position next to the fused ones, at the full sample rate. Times are
    sample time (s), shifted like the rest of the series."""

    t_s: list[float] = field(default_factory=list)
    fused_pos_ned_m: list[tuple[float, float, float]] = field(default_factory=list)
    imu_rpy_rad: dict[int, list[tuple[float, float, float]]] = field(default_factory=lambda: defaultdict(list))
    imu_pos_ned_m: dict[int, list[tuple[float, float, float]]] = field(default_factory=lambda: defaultdict(list))


@dataclass
class Series:
    """What the figures need, pulled out of a tlog once."""

    att_t_s: list[float] = field(default_factory=list)
    att_rpy_rad: list[tuple[float, float, float]] = field(default_factory=list)
    imu: dict[int, Imu] = field(default_factory=lambda: defaultdict(Imu))
    odo_t_s: list[float] = field(default_factory=list)
    odo_pos_ned_m: list[tuple[float, float, float]] = field(default_factory=list)
    odo_vel_ned_mps: list[tuple[float, float, float]] = field(default_factory=list)
    hb_t_s: list[float] = field(default_factory=list)
    hb_rest: list[bool] = field(default_factory=list)
    named: dict[str, tuple[list[float], list[float]]] = field(default_factory=lambda: defaultdict(lambda: ([], [])))
    texts: list[tuple[float, int, str]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    t0_s: float = 0.0          # sample time of the plots' zero
    rerun: Rerun | None = None  # output-level re-run of the recorded raw samples (rerun_raw)

    def named_series(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        t, v = self.named.get(name, ([], []))
        return np.asarray(t, float), np.asarray(v, float)

    @property
    def imu_indices(self) -> list[int]:
        """0-based indices of the physical IMUs seen (HIGHRES_IMU id - 1, or IMU<k>_W names)."""
        ids = {i - 1 for i in self.imu if i >= 1}
        for name in self.named:
            if name.startswith("IMU") and name.endswith("_W") and name[3:-2].isdigit():
                ids.add(int(name[3:-2]) - 1)
        return sorted(ids)


def _rot_body_to_ned(q: tuple[float, float, float, float], v: tuple[float, float, float]) -> tuple[float, ...]:
    w, x, y, z = q
    vx, vy, vz = v
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz, vz + w * tz + x * ty - y * tx)


def _ours(path: str | os.PathLike[str], sysid: int | None) -> tuple[int, int] | None:
    """(sysid, compid) of the vimu-mav component in a tlog: the sender of our NAMED_VALUE_FLOAT
    ``VIMU_NUSED`` / ``IMU<k>_W`` or of a "vIMU" STATUSTEXT, else of the first ATTITUDE or HIGHRES_IMU."""
    from .tlog import TlogReader
    first = None
    for _, m in TlogReader(path):
        mtype = m.get_type()
        if sysid is not None and mtype != "BAD_DATA" and m.get_srcSystem() != sysid:
            continue
        src = (m.get_srcSystem(), m.get_srcComponent())
        if mtype == "NAMED_VALUE_FLOAT" and _text(m.name).startswith(("VIMU_", "IMU")):
            return src
        if mtype == "STATUSTEXT" and _text(m.text).startswith("vIMU"):
            return src
        if first is None and mtype in ("ATTITUDE", "HIGHRES_IMU"):
            first = src
    return first


def _text(v: Any) -> str:
    return (v if isinstance(v, str) else bytes(v).decode(errors="replace")).rstrip("\0")


def load_series(path: str | os.PathLike[str], sysid: int | None = None) -> Series:
    """Read a tlog (our own: ATTITUDE, HIGHRES_IMU, ODOMETRY, NAMED_VALUE_FLOAT, HEARTBEAT, STATUSTEXT).

    Only the vimu-mav component's messages are kept (:func:`_ours`), so that an autopilot's own ATTITUDE
    or a ground station's HEARTBEAT in the same tlog do not mix in; ``sysid`` narrows the search.
    """
    from .tlog import TlogReader

    s = Series()
    src = _ours(path, sysid)
    last: float | None = None            # sample time (s) of the latest message that carries one
    for _, m in TlogReader(path):
        mtype = m.get_type()
        if mtype == "BAD_DATA" or (m.get_srcSystem(), m.get_srcComponent()) != src:
            continue
        s.counts[mtype] += 1
        own = _sample_time_s(m)
        if own is not None:
            last = own
        if last is None:
            continue                         # before the first timed message: no place on the axis
        t = last
        if mtype == "ATTITUDE":
            s.att_t_s.append(t)
            s.att_rpy_rad.append((m.roll, m.pitch, m.yaw))
        elif mtype == "HIGHRES_IMU":
            rec = s.imu[int(getattr(m, "id", 0))]
            rec.t_s.append(t)
            rec.t_sample_s.append(m.time_usec * 1e-6)
            rec.acc_mps2.append((m.xacc, m.yacc, m.zacc))
            rec.gyr_rads.append((m.xgyro, m.ygyro, m.zgyro))
            if m.fields_updated & 0x01C0:
                rec.mag_ut.append((m.xmag * GAUSS_TO_UT, m.ymag * GAUSS_TO_UT, m.zmag * GAUSS_TO_UT))
            else:
                rec.mag_ut.append((math.nan, math.nan, math.nan))
        elif mtype == "ODOMETRY":
            q = tuple(m.q)
            s.odo_t_s.append(t)
            s.odo_pos_ned_m.append((m.x, m.y, m.z))
            s.odo_vel_ned_mps.append(_rot_body_to_ned(q, (m.vx, m.vy, m.vz)))     # velocity is body FRD
        elif mtype == "NAMED_VALUE_FLOAT":
            ts_, vs_ = s.named[_text(m.name)]
            ts_.append(t)
            vs_.append(m.value)
        elif mtype == "HEARTBEAT":
            s.hb_t_s.append(t)
            s.hb_rest.append(m.system_status == STANDBY)
        elif mtype == "STATUSTEXT":
            s.texts.append((t, int(m.severity), _text(m.text)))
    _relative(s)
    return s


def _sample_time_s(m: Any) -> float | None:
    """The message's own sample time in s (``time_usec`` / ``time_boot_ms``), None if it has none."""
    if hasattr(m, "time_usec"):
        return m.time_usec * 1e-6
    if hasattr(m, "time_boot_ms"):
        return m.time_boot_ms * 1e-3
    return None


def _relative(s: Series) -> None:
    """Shift every time axis so that the first sample time is 0."""
    starts = [x[0] for x in (s.att_t_s, s.odo_t_s, s.hb_t_s) if x]
    starts += [r.t_s[0] for r in s.imu.values() if r.t_s] + [v[0][0] for v in s.named.values() if v[0]]
    starts += [s.texts[0][0]] if s.texts else []
    if not starts:
        return
    t0 = min(starts)
    s.t0_s = t0
    for lst in (s.att_t_s, s.odo_t_s, s.hb_t_s):
        lst[:] = [t - t0 for t in lst]
    for r in s.imu.values():
        r.t_s[:] = [t - t0 for t in r.t_s]
    for ts_, _ in s.named.values():
        ts_[:] = [t - t0 for t in ts_]
    s.texts[:] = [(t - t0, sev, txt) for t, sev, txt in s.texts]


def rerun_raw(path: str | os.PathLike[str], cfg: Any = None, t0_s: float = 0.0) -> Rerun | None:
    """Run the raw board samples recorded in one of our tlogs through the pipeline at fusion level
    "output" (each IMU estimated and navigated on its own, then fused; paper Figs. 6 and 8), with the
    mountings of ``cfg`` (a :class:`~vimu_mav.config.Config`; None: the embedded default). None when the
    tlog holds no raw samples (recorded with ``tlog.record_raw = false``, or a third-party tlog)."""
    import dataclasses
    from .config import load_config
    from .pipeline import Pipeline
    from .protocol import StreamDecoder
    from .session import pipeline_config
    from .tlog import board_wire
    cfg = cfg or load_config(None)
    pc = pipeline_config(cfg)
    pipe = Pipeline(dataclasses.replace(pc, fusion=dataclasses.replace(pc.fusion, level="output")))
    dec = StreamDecoder()
    r = Rerun()
    for t, chunk in board_wire(path):
        for ev in dec.feed(chunk, t):
            for e in pipe.step(ev):
                r.t_s.append(e.t_us * 1e-6 - t0_s)
                r.fused_pos_ned_m.append(e.nav.pos_ned_m)
                for k, a in enumerate(e.per_imu_att):
                    nav = pipe.imu_navs[k]
                    if a is None or nav is None:
                        r.imu_rpy_rad[k].append((math.nan,) * 3)
                        r.imu_pos_ned_m[k].append((math.nan,) * 3)
                        continue
                    r.imu_rpy_rad[k].append(_euler(a.q))
                    r.imu_pos_ned_m[k].append((nav.pos[0], nav.pos[1], nav.pos[2]))
    return r if r.t_s else None


def _euler(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


# ------------------------------------------------------------------------------------- computations

def gyro_only_attitude(q0: tuple[float, float, float, float], t_sample_s: np.ndarray,
                       gyr_rads: np.ndarray) -> np.ndarray:
    """Strapdown integration of body rates from ``q0`` (q_nb): ``q_{k+1} = q_k ⊗ exp(ω_k dt / 2)``.

    Returns (roll, pitch, yaw) rad per sample, shape (N, 3). Negative or zero steps integrate nothing.
    """
    from .rotations import quat_from_rotvec, quat_mul, quat_to_euler
    q = np.asarray(q0, float)
    out = np.empty((len(t_sample_s), 3))
    for k in range(len(t_sample_s)):
        if k:
            dt = t_sample_s[k] - t_sample_s[k - 1]
            if dt > 0:
                q = quat_mul(q, quat_from_rotvec(np.asarray(gyr_rads[k - 1]) * dt))
                q = q / np.linalg.norm(q)
        out[k] = quat_to_euler(q)
    return out


def accel_roll_pitch(acc_mps2: np.ndarray) -> np.ndarray:
    """Roll and pitch (rad) from the specific force alone, eqs. (5)-(6); shape (N, 2)."""
    from .ahrs import paper_roll_pitch
    return np.array([paper_roll_pitch((-a[0], -a[1], -a[2])) for a in acc_mps2]).reshape(-1, 2)


def _rerun(method: str, imu: Imu) -> np.ndarray:
    """(roll, pitch, yaw) rad after each sample of one of our estimators re-run on a HIGHRES_IMU series."""
    from .ahrs import make_estimator, quat_to_euler_zyx
    est = make_estimator(method)
    out = np.full((len(imu.t_sample_s), 3), np.nan)     # NaN until the first step with a known dt
    prev = None
    started = False
    for k, (ts, g, a, m) in enumerate(zip(imu.t_sample_s, imu.gyr_rads, imu.acc_mps2, imu.mag_ut)):
        if prev is not None and ts > prev:
            est.update(g, a, None if math.isnan(m[0]) else m, ts - prev)
            started = True
        prev = ts
        if started:
            out[k] = quat_to_euler_zyx(est.quat)
    return out


def _spans(t: np.ndarray, flag: np.ndarray) -> list[tuple[float, float]]:
    """Intervals where ``flag`` holds (each sample holds until the next)."""
    spans = []
    start = None
    for k in range(len(t)):
        if flag[k] and start is None:
            start = t[k]
        elif not flag[k] and start is not None:
            spans.append((start, t[k]))
            start = None
    if start is not None and len(t):
        spans.append((start, t[-1]))
    return spans


def _deg(a: np.ndarray) -> np.ndarray:
    """Degrees, unwrapped across ±180° (NaN entries stay NaN and do not break the unwrapping)."""
    a = np.asarray(a, float).copy()
    ok = np.isfinite(a)
    a[ok] = np.unwrap(a[ok])
    return np.degrees(a)


# ------------------------------------------------------------------------------------- figures

def _fig5(plt: Any, s: Series, out: Path) -> Path | None:
    v = s.imu.get(0)
    if not s.att_t_s or v is None or len(v.t_s) < 2:
        logger.info("fig5 skipped: needs ATTITUDE and HIGHRES_IMU id 0 (virtual IMU); tlog has %d ATTITUDE, "
                    "%d HIGHRES_IMU id 0", len(s.att_t_s), 0 if v is None else len(v.t_s))
        return None
    from .ahrs import quat_from_euler_zyx
    att = np.asarray(s.att_rpy_rad)
    axis = 0 if np.ptp(att[:, 0]) >= np.ptp(att[:, 1]) else 1
    name = ("roll", "pitch")[axis]
    t_imu = np.asarray(v.t_s)
    q0 = quat_from_euler_zyx(*att[0])
    gyro = gyro_only_attitude(q0, np.asarray(v.t_sample_s), np.asarray(v.gyr_rads))
    acc_ref = accel_roll_pitch(np.asarray(v.acc_mps2))
    paper = _rerun("paper", v)
    fig, ax = plt.subplots(figsize=(10, 5))
    ax.plot(t_imu, np.degrees(acc_ref[:, axis]), color="0.7", lw=0.8, label="accelerometer reference (eqs. 5-6)")
    ax.plot(t_imu, _deg(gyro[:, axis]), color="tab:red", lw=1.2, label="gyro-only integration")
    ax.plot(t_imu, _deg(paper[:, axis]), color="tab:green", lw=1.2, label="complementary filter (paper, re-run)")
    ax.plot(s.att_t_s, _deg(att[:, axis]), color="tab:blue", lw=1.2, ls="--", label="vimu-mav output (ATTITUDE)")
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel(f"{name} (°)")
    ax.set_title(f"Fig. 5: complementary filter against gyro-only integration and the reference ({name})")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(plt, fig, out / "fig5_complementary.png")


def _fig6(plt: Any, s: Series, out: Path) -> Path | None:
    if s.rerun is not None and s.att_t_s:
        return _fig6_rerun(plt, s, out)
    per = sorted(i for i in s.imu if i >= 1 and len(s.imu[i].t_s) >= 2)
    if not per or not s.att_t_s:
        logger.info("fig6 skipped: needs HIGHRES_IMU id 1..N (record with mavlink.rates.highres_imu_per_imu_hz "
                    "> 0) and ATTITUDE; tlog has per-IMU ids %s, %d ATTITUDE", per, len(s.att_t_s))
        return None
    traces = []
    for i in per:
        traces.append((s.imu[i].t_s, _rerun("quaternion", s.imu[i]), f"IMU{i} (id {i}, filter re-run)"))
    return _draw_fig6(plt, s, out, traces, "Fig. 6: attitude of each IMU and the fused attitude")


def _draw_fig6(plt: Any, s: Series, out: Path, traces: list[tuple[Any, np.ndarray, str]], title: str) -> Path:
    """Roll, pitch, yaw of each (time s, rpy rad (N,3), label) trace and the fused ATTITUDE."""
    att = np.asarray(s.att_rpy_rad)
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for t, rpy, label in traces:
        for j in range(3):
            axes[j].plot(t, _deg(rpy[:, j]), lw=1.0, label=label)
    for j, name in enumerate(("roll", "pitch", "yaw")):
        axes[j].plot(s.att_t_s, _deg(att[:, j]), color="k", lw=1.4, ls="--", label="fused (ATTITUDE)")
        axes[j].set_ylabel(f"{name} (°)")
        axes[j].grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel(TIME_LABEL)
    axes[0].set_title(title)
    return _save(plt, fig, out / "fig6_attitude_per_imu.png")


def _fig6_rerun(plt: Any, s: Series, out: Path) -> Path:
    r = s.rerun
    assert r is not None
    traces = [(r.t_s, np.asarray(r.imu_rpy_rad[k], float), f"IMU{k + 1} alone") for k in sorted(r.imu_rpy_rad)]
    return _draw_fig6(plt, s, out, traces,
                      "Fig. 6: attitude of each IMU (recorded samples re-run per IMU) and the fused attitude")


def _rest_spans(s: Series) -> list[tuple[float, float]]:
    return _spans(np.asarray(s.hb_t_s), np.asarray(s.hb_rest, bool))


def _fig7(plt: Any, s: Series, out: Path) -> Path | None:
    vel = np.asarray(s.odo_vel_ned_mps, float).reshape(-1, 3)
    ok = np.all(np.isfinite(vel), axis=1)
    if not ok.any():
        logger.info("fig7 skipped: needs ODOMETRY with finite velocity (navigation.dead_reckoning = true); "
                    "tlog has %d ODOMETRY, none with velocity", len(s.odo_t_s))
        return None
    t = np.asarray(s.odo_t_s)[ok]
    fig, ax = plt.subplots(figsize=(10, 5))
    for k, (name, c) in enumerate(zip(("north", "east", "down"), ("tab:blue", "tab:orange", "tab:green"))):
        ax.plot(t, vel[ok, k], color=c, lw=1.0, label=f"v {name}")
    spans = _rest_spans(s)
    for j, (a, b) in enumerate(spans):
        ax.axvspan(a, b, color="tab:gray", alpha=0.2, label="rest: ZUPT applied" if j == 0 else None)
    if not spans:
        logger.info("fig7: no rest interval (HEARTBEAT STANDBY) in the tlog: no ZUPT marked")
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel("velocity (m/s), NED")
    ax.set_title("Fig. 7: velocity with zero-velocity updates")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(plt, fig, out / "fig7_velocity_zupt.png")


def _fig8(plt: Any, s: Series, out: Path) -> Path | None:
    if s.rerun is not None:
        return _fig8_rerun(plt, s, out)
    pos = np.asarray(s.odo_pos_ned_m, float).reshape(-1, 3)
    ok = np.all(np.isfinite(pos[:, :2]), axis=1)
    if not ok.any():
        logger.info("fig8 skipped: needs ODOMETRY with finite position (navigation.dead_reckoning = true); "
                    "tlog has %d ODOMETRY, none with position", len(s.odo_t_s))
        return None
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(pos[ok, 1], pos[ok, 0], color="k", lw=1.4, label="fused (ODOMETRY)")
    ax.plot(pos[ok, 1][:1], pos[ok, 0][:1], "o", color="k", ms=5, label="start")
    logger.info("fig8: the tlog carries no per-IMU position: only the fused track is drawn")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("Fig. 8: horizontal position")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(plt, fig, out / "fig8_xy_position.png")


def _fig8_rerun(plt: Any, s: Series, out: Path) -> Path:
    r = s.rerun
    assert r is not None
    fig, ax = plt.subplots(figsize=(7, 7))
    for k in sorted(r.imu_pos_ned_m):
        p = np.asarray(r.imu_pos_ned_m[k], float)
        ax.plot(p[:, 1], p[:, 0], lw=1.0, label=f"IMU{k + 1} alone")
    f = np.asarray(r.fused_pos_ned_m, float)
    ax.plot(f[:, 1], f[:, 0], color="k", lw=1.4, label="fused (output level, eqs. 9-10)")
    ax.plot(f[:1, 1], f[:1, 0], "o", color="k", ms=5, label="start")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("Fig. 8: x-y position of each IMU and the fused one (ZUPT dead reckoning)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(plt, fig, out / "fig8_xy_position.png")


def _faults(plt: Any, s: Series, out: Path) -> Path | None:
    imus = [i for i in s.imu_indices if len(s.named_series(f"IMU{i + 1}_W")[0])]
    if not imus:
        logger.info("fault timeline skipped: no NAMED_VALUE_FLOAT IMU<k>_W in the tlog (mavlink.rates."
                    "named_value_hz > 0 when recording)")
        return None
    fig, (axw, axs) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for i in imus:
        t, w = s.named_series(f"IMU{i + 1}_W")
        line, = axw.step(t, w, where="post", lw=1.2, label=f"IMU{i + 1}")
        ts, st = s.named_series(f"IMU{i + 1}_ST")
        if len(ts):
            axs.step(ts, st + 0.06 * (i - (len(imus) - 1) / 2), where="post", color=line.get_color(),
                     lw=1.2, label=f"IMU{i + 1}")
            for j, (a, b) in enumerate(_spans(ts, st == EXCLUDED)):
                for ax in (axw, axs):
                    ax.axvspan(a, b, color=line.get_color(), alpha=0.15,
                               label=f"IMU{i + 1} excluded" if (j == 0 and ax is axw) else None)
    for t, sev, text in s.texts:
        if text.startswith("vIMU"):
            axs.axvline(t, color="tab:red" if sev <= 3 else "0.5", lw=0.6, alpha=0.6)
    axw.set_ylabel("weight in the virtual IMU (0-1)")
    axw.set_ylim(-0.05, 1.05)
    axw.grid(alpha=0.3)
    axw.legend(loc="best", fontsize=8)
    axs.set_yticks(range(4))
    axs.set_yticklabels(HEALTH_NAMES)
    axs.set_ylim(-0.5, 3.5)
    axs.set_ylabel("health state")
    axs.set_xlabel(f"{TIME_LABEL}; vertical lines: vIMU STATUSTEXT (red: error or worse)")
    axs.grid(alpha=0.3)
    axw.set_title("Fault timeline: per-IMU weight and health")
    return _save(plt, fig, out / "faults_timeline.png")


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    logger.info("wrote %s", path)
    return path


FIGURES = (_fig5, _fig6, _fig7, _fig8, _faults)


def render_all(series: Series, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Draw every figure the data allows into ``out_dir``; returns the files written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for fig in FIGURES:
        p = fig(plt, series, out)
        if p is not None:
            written.append(p)
    return written


def main_plot(args) -> int:
    """``vimu-mav plot TLOG --out DIR``: 0 when at least one figure was written."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        logger.error("matplotlib is not installed: pip install 'vimu-mav[plot]'")
        print("error: matplotlib is not installed: pip install 'vimu-mav[plot]'", flush=True)
        return 2
    path = Path(args.tlog)
    if not path.is_file():
        print(f"error: {path}: no such file")
        return 2
    series = load_series(path)
    if not sum(series.counts.values()):
        print(f"error: {path}: no MAVLink messages")
        return 1
    from .config import ConfigError, load_config
    try:
        cfg = load_config(getattr(args, "config", None))
    except ConfigError as e:
        print(f"error: {e}")
        return 2
    series.rerun = rerun_raw(path, cfg, series.t0_s)     # None without recorded raw samples
    if series.rerun is None:
        logger.info("no raw samples in %s: Fig. 6 re-runs the filter on HIGHRES_IMU, Fig. 8 needs ODOMETRY", path)
    written = render_all(series, args.out)
    for p in written:
        print(p)
    if not written:
        print(f"no figure: {path} lacks the messages they need (run with -v to see why)")
        return 1
    return 0
