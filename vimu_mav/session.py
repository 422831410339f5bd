"""One vimu-mav session: the pure core and the MAVLink component, wired from a :class:`~vimu_mav.config.Config`.

The live service (service.py) and ``vimu-mav replay`` (replay.py) both drive a :class:`Session` with the
same calls in the same order — :meth:`Session.on_event` for every decoded board event, and
:meth:`Session.on_message` for every MAVLink message received — so a replay of a recorded session
reproduces its outputs exactly. Nothing here reads a clock or touches a socket.

Parameters: every tunable is a MAVLink parameter (:func:`param_specs`). Stream rates and the ODOMETRY mode
act at once; estimator, fusion, navigation and mounting parameters are persisted and take effect when the
pipeline is next built (the service announces it with a STATUSTEXT), as ArduPilot does for its sensor
orientation parameters — a running filter is never reconfigured under the vehicle.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any, Iterable

from .align import MountConfig
from .calib import ImuCalibration, load_calibration
from .config import Config
from .fusion import FusionParams
from .mavlink import MavComponent, Rates, TextLimit, mavlink_param_specs
from .nav import NavParams
from .params import ParamRegistry, ParamSpec
from .pipeline import Pipeline, PipelineConfig
from .rotations import ROTATION_IDS, ROTATION_NAMES
from .samples import BoardEvent, BoardStatus, Epoch, ImuSample

log = logging.getLogger(__name__)

# (parameter, FusionParams field, min, max, units, description)
FUSION_PARAMS: tuple[tuple[str, str, float, float, str, str], ...] = (
    ("FU_READMIT_S", "readmit_s", 0.5, 600.0, "s", "healthy time before an excluded IMU is readmitted"),
    ("FU_TIMEOUT_P", "timeout_periods", 1.0, 50.0, "", "sample periods of silence before TIMEOUT"),
    ("FU_GYR_THR", "gyr_thr_rads", 0.001, 1.0, "rad/s", "gyro disagreement gate"),
    ("FU_ACC_THR", "acc_thr_mps2", 0.01, 20.0, "m/s/s", "accelerometer disagreement gate"),
    ("FU_PERSIST_S", "persist_s", 0.01, 5.0, "s", "accumulated excess before a gate fires"),
    ("FU_NOISE_RAT", "noise_ratio", 1.5, 1000.0, "", "noise blow-up: variance ratio"),
    ("FU_NOISE_FLR", "noise_floor_ratio", 1.5, 1000.0, "", "noise blow-up: spectral noise floor ratio"),
    ("FU_W_CAP", "weight_cap_factor", 1.0, 10.0, "", "no weight above factor/n_used"),
    ("FU_RAMP_S", "ramp_s", 0.0, 60.0, "s", "weight ramp after readmission"),
    ("FU_MAG_THR", "mag_thr_ut", 0.5, 200.0, "uT", "magnetometer disagreement gate"),
)
# (parameter, QuatParams / PaperParams field, min, max, units, description)
QUAT_PARAMS: tuple[tuple[str, str, float, float, str, str], ...] = (
    ("EST_TAU_ACC", "tau_acc_s", 0.1, 60.0, "s", "inclination correction time constant"),
    ("EST_TAU_MAG", "tau_mag_s", 0.1, 600.0, "s", "heading correction time constant"),
    ("EST_BIAS", "bias_est", 0, 1, "", "estimate the gyroscope bias"),
    ("EST_MAG_REJ", "mag_dist_rejection", 0, 1, "", "reject magnetic disturbances"),
    ("EST_MAG_DECL", "mag_declination_rad", -math.pi, math.pi, "rad", "magnetic declination, east positive"),
)
PAPER_PARAMS: tuple[tuple[str, str, float, float, str, str], ...] = (
    ("EST_LP_TAU", "lp_tau_s", 0.001, 60.0, "s", "gravity low-pass tau, eqs. (2)-(4)"),
    ("EST_CF_TAU", "cf_tau_s", 0.001, 60.0, "s", "complementary filter tau, eq. (8)"),
)
NAV_PARAMS: tuple[tuple[str, str, float, float, str, str], ...] = (
    ("NAV_ZUPT_TH", "zupt_th_mps2", 0.005, 5.0, "m/s/s", "rest: accelerometer std-dev below this"),
    ("NAV_ZUPT_WIN", "window_s", 0.05, 10.0, "s", "rest detection window"),
    ("NAV_ZUPT_MIN", "zupt_min_s", 0.0, 30.0, "s", "rest must last this long"),
)
#: parameters whose change the running pipeline does not follow (they act at the next start)
RESTART_PREFIXES = ("FU_", "EST_", "NAV_", "IMU")


def _kind(v: Any) -> str:
    return "bool" if isinstance(v, bool) else "int" if isinstance(v, int) else "float"


def _specs(table, obj) -> list[ParamSpec]:
    out = []
    for pname, fname, lo, hi, units, doc in table:
        v = getattr(obj, fname)
        if isinstance(v, float) and not math.isfinite(v):
            continue
        out.append(ParamSpec(pname, float(v), lo, hi, _kind(v), doc, units))
    return out


def estimator_params(cfg: Config) -> Any:
    """The estimator's Params dataclass as the config gives it."""
    return cfg.estimator.params


def nav_params(cfg: Config) -> NavParams:
    return cfg.navigation.params


def fusion_params(cfg: Config) -> FusionParams:
    return cfg.fusion


def imu_indices(cfg: Config) -> list[int]:
    """Board indices of the IMUs the session fuses, in slot order: the configured ``[[imu]]`` tables that
    are enabled (an IMU with ``enabled = false`` is left out entirely), or 0 and 1 when none is listed."""
    if not cfg.imu:
        return [0, 1]
    return sorted(c.index for c in cfg.imu if c.enabled)


def param_specs(cfg: Config) -> list[ParamSpec]:
    """Every tunable as a MAVLink parameter, defaults from the configuration."""
    from .config import odometry_config
    specs = mavlink_param_specs(cfg.mavlink.rates, odometry_config(cfg))
    specs += _specs(FUSION_PARAMS, fusion_params(cfg))
    est = estimator_params(cfg)
    if cfg.estimator.method == "quaternion":
        specs += _specs(QUAT_PARAMS, est)
    elif cfg.estimator.method == "paper":
        specs += _specs(PAPER_PARAMS, est)
    specs += _specs(NAV_PARAMS, nav_params(cfg))
    for k in imu_indices(cfg):
        c = cfg.imu_config(k)
        if isinstance(c.rotation, str):
            rid = ROTATION_IDS[c.rotation.upper().removeprefix("ROTATION_")]
            specs.append(ParamSpec(f"IMU{k}_ROT", float(rid), 0, max(ROTATION_IDS.values()), "int",
                                   f"IMU{k} mounting, ArduPilot rotation enum ({ROTATION_NAMES[0]}=0 …)"))
        for axis, v in zip("XYZ", c.lever_arm_m):
            specs.append(ParamSpec(f"IMU{k}_POS_{axis}", float(v), -10.0, 10.0, "float",
                                   f"IMU{k} lever arm {axis}, body FRD", "m"))
    return specs


def _apply(obj: Any, table, params: ParamRegistry) -> Any:
    kw = {}
    for pname, fname, *_ in table:
        if pname in params:
            v = params.get(pname)
            cur = getattr(obj, fname)
            kw[fname] = bool(v) if isinstance(cur, bool) else int(v) if isinstance(cur, int) else float(v)
    return dataclasses.replace(obj, **kw) if kw else obj


def pipeline_config(cfg: Config, params: ParamRegistry | None = None,
                    calibrations: dict[int, ImuCalibration] | None = None,
                    max_dt_s: float = 0.1) -> PipelineConfig:
    """The core's configuration: the file's values, overridden by persisted parameters."""
    fus = fusion_params(cfg)
    est = estimator_params(cfg)
    nav = nav_params(cfg)
    mounts = []
    for k in imu_indices(cfg):
        c = cfg.imu_config(k)
        rot: Any = c.rotation if isinstance(c.rotation, str) else [list(r) for r in c.rotation]
        arm = list(c.lever_arm_m)
        if params is not None:
            if f"IMU{k}_ROT" in params:
                rot = int(params.get(f"IMU{k}_ROT"))
            for i, axis in enumerate("XYZ"):
                if f"IMU{k}_POS_{axis}" in params:
                    arm[i] = params.get(f"IMU{k}_POS_{axis}")
        mounts.append(MountConfig(rotation=rot, lever_arm_m=tuple(arm)))
    if params is not None:
        fus = _apply(fus, FUSION_PARAMS, params)
        est = _apply(est, QUAT_PARAMS if cfg.estimator.method == "quaternion" else
                     PAPER_PARAMS if cfg.estimator.method == "paper" else (), params)
        nav = _apply(nav, NAV_PARAMS, params)
    if calibrations is None:
        calibrations = load_calibrations(cfg)
    slots = imu_indices(cfg)
    return PipelineConfig(mounts=tuple(mounts), estimator=cfg.estimator.method, estimator_params=est,
                          fusion=fus, nav=nav, calibrations=calibrations, max_dt_s=max_dt_s,
                          board_index=tuple(slots), tau_acc_scaling=cfg.estimator.tau_acc_scaling,
                          tau_acc_manoeuvre_mps2=cfg.estimator.tau_acc_manoeuvre_mps2)


def load_calibrations(cfg: Config) -> dict[int, ImuCalibration]:
    """Per-IMU calibration files named by ``[[imu]].calibration`` (relative paths already resolved)."""
    out: dict[int, ImuCalibration] = {}
    for c in cfg.imu:
        if not c.calibration:
            continue
        cals = load_calibration(c.calibration)
        if c.index in cals:
            out[c.index] = cals[c.index]
        elif len(cals) == 1:
            out[c.index] = dataclasses.replace(next(iter(cals.values())), imu=c.index)
        else:
            raise ValueError(f"{c.calibration}: no calibration for IMU {c.index} "
                             f"(it holds IMUs {sorted(cals)})")
    return out


class Session:
    """Pipeline + MAVLink component. ``on_event`` / ``on_message`` return the MAVLink messages to send."""

    def __init__(self, cfg: Config, params: ParamRegistry | None = None, *,
                 calibrations: dict[int, ImuCalibration] | None = None, max_dt_s: float = 0.1) -> None:
        from .config import mavlink_identity, odometry_config
        self.cfg = cfg
        self.params = params if params is not None else ParamRegistry(param_specs(cfg))
        self.pipeline = Pipeline(pipeline_config(cfg, self.params, calibrations, max_dt_s))
        rates: Rates = cfg.mavlink.rates
        self.component = MavComponent(mavlink_identity(cfg), rates, self.params,
                                      odometry=odometry_config(cfg), text_limit=TextLimit())
        self.params.subscribe(self._on_param)
        self.link_errors = 0
        self.samples = 0
        self.epochs = 0
        self.last_epoch: Epoch | None = None
        self.restart_pending: set[str] = set()

    def _on_param(self, name: str, value: float) -> None:
        if name.startswith(RESTART_PREFIXES):
            self.restart_pending.add(name)
            self.component.statustext(5, f"vIMU: {name} set, takes effect at restart")   # NOTICE
            log.info("parameter %s = %g (takes effect at the next start)", name, value)

    def on_event(self, ev: BoardEvent, link_errors: int | None = None) -> list[Any]:
        """One decoded board event → the MAVLink messages due (packed with our identity)."""
        if isinstance(ev, ImuSample):
            self.samples += 1
            epochs = self.pipeline.step_sample(ev)
            if not epochs:
                return []                    # the epoch is still open: nothing due (every other sample)
            out: list[Any] = []
        else:
            out = []
            if isinstance(ev, BoardStatus):
                out += self.component.on_board_status(ev, link_errors)
            epochs = self.pipeline.step(ev)
        for e in epochs:
            self.epochs += 1
            self.last_epoch = e
            out += self.component.on_epoch(e)
        return out

    def on_events(self, events: Iterable[BoardEvent], link_errors: int | None = None) -> list[Any]:
        out: list[Any] = []
        for ev in events:
            out += self.on_event(ev, link_errors)
        return out

    def on_message(self, msg: Any, endpoint: object = None) -> list[Any]:
        """A received MAVLink message (command, parameter request, heartbeat …) → replies."""
        t = self.last_epoch.t_us if self.last_epoch is not None else None
        return self.component.on_message(msg, endpoint, t)

    def on_tick(self, t_us: int) -> list[Any]:
        """Board silent: keep HEARTBEAT / SYS_STATUS going (reported unhealthy)."""
        return self.component.on_tick(t_us)

    def finish(self) -> list[Any]:
        """End of input: the epoch still open."""
        out: list[Any] = []
        for e in self.pipeline.flush():
            self.epochs += 1
            self.last_epoch = e
            out += self.component.on_epoch(e)
        return out
