"""The simulated TM4C123 + BNO055 board: board timing, faults, encoding (``../shared/protocol.md``).

Layers: :mod:`vimu_mav.motion` (truth motion) → :mod:`vimu_mav.bno055` (one chip: errors, its own
clock, registers) → this module (the board: poll schedule, shared I²C bus, crystal drift, ``t_us``,
``seq``, STATUS/LOG, faults, protocol bodies, link faults on the wire).

Board model
    Poll ticks every ``1/rate_hz`` of *board* time; the board crystal runs ``drift_ppm`` fast against true
    time. At each tick the IMUs are read one after the other (two BNO055 per I²C bus at 0x28/0x29, buses
    i2c0..i2c3 for more, read by a blocking driver, so all bursts are serialised); a burst takes
    ``i2c_burst_us`` plus clock-stretching jitter (a small exponential part, and with probability
    ``stretch_prob`` a tail of ``stretch_mean_us`` on average, capped at 8 ms). A round that starts late
    delays the next; a tick that arrives while the previous one is still pending is lost (frames_dropped,
    OVERRUN on the next frame). ``t_us`` is board time at the start of that IMU's burst. A frame is ready
    20 µs after its burst and then queues on the UART (``baud``, 10 bits per byte); the time yielded with
    each body is when its last byte has left the UART (true seconds since power-on).
    STATUS at boot (the "change" of every field), then every second of board time; the modelled chips
    keep their configuration and SYS_STATUS for a whole boot, so no other change occurs. LOG lines
    follow the boot STATUS. A frame that finds the UART's TX buffer (``tx_buffer_bytes``) full is
    dropped (frames_dropped; OVERRUN on that IMU's next frame).

Ground truth (:meth:`BoardSim.truth`, ``*.truth.npz``): one row per executed poll round, stamped with the
start of the round (IMU 0's burst): ``t_s`` true time, ``t_us`` board time unwrapped to int64 (per boot:
boot 0 starts at ``t0_us``, later boots at 0), ``boot`` and ``boot_id``; motion of the reference point; per IMU (second
axis) the burst's ``imu_t_us``, the chip sample instant actually read ``imu_sample_t_s``, the true biases
(sensor axes, injected bias faults included), temperature and the chip quaternion before quantisation.

No wall clock and no global RNG: every random draw comes from ``numpy`` Generators seeded from
``SimConfig.seed`` (separate streams per IMU, bus, faults and link, so a fault on one IMU does not change
the noise of another, nor anything outside its window).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Iterator

import numpy as np

from . import protocol as P
from .bno055 import (ACC_RANGE_CODE, DEG, GYR_RANGE_CODE, OPR_MODE_AMG, OPR_MODE_NDOF, Q_ENU_NED,
                     ST_RESULT_ALL_OK, SYS_STATUS_FUSION, SYS_STATUS_NO_FUSION, ChipParams, NoiseSpec,
                     calib_levels, chip_quat_error, chip_quaternion, draw_chip, earth_field_ned,
                     ideal_readings, pack_calib, temperature_c)
from .motion import SCENARIOS, Motion, make_motion
from .samples import ImuConfigStatus, RawCounts, SampleFlags

logger = logging.getLogger(__name__)

__all__ = ["SimConfig", "Fault", "BoardSim", "parse_fault", "write_capture", "main_sim", "FAULT_KINDS",
           "SCENARIOS", "DEFAULT_MOUNTS", "DEFAULT_LEVERS_M"]

#: Fault kind -> description (VALUE meaning and default in brackets).
FAULT_KINDS: dict[str, str] = {
    "stuck": "chip output frozen at the last sample before T0 (the firmware then flags STALE)",
    "dropout": "no frames from this IMU in the window (seq does not advance; frames_dropped counts)",
    "noise": "white noise multiplied by VALUE [10]",
    "gyro_bias_step": "gyro bias +VALUE °/s on every sensor axis [2]",
    "acc_bias_step": "accel bias +VALUE m/s² on every sensor axis [0.5]",
    "gyro_bias_ramp": "gyro bias growing by VALUE °/s per s from T0 on every sensor axis [0.2]",
    "saturation": "acc and gyro readings pinned at full range (sign of the true value), SATURATED",
    "i2c_error": "bursts fail with probability VALUE [1]: I2C_ERROR flag, zero data, i2c_err_count",
    "calib_drop": "CALIB_STAT fields all drop to level VALUE [0]",
    "mag_disturbance": "magnetic disturbance of VALUE µT [30], fixed in the body frame",
    "reset": "board reset at T0, boots again at T1 (new boot_id, t_us and seq restart; target ignored)",
    "corrupt": "link: VALUE random bytes [1] of every frame in the window replaced (never by 0x00)",
    "truncate": "link: frames lose their tail with probability VALUE [1]",
    "drop": "link: frames lost with probability VALUE [1]",
    "duplicate": "link: frames sent twice with probability VALUE [1]",
}
LINK_KINDS = frozenset({"corrupt", "truncate", "drop", "duplicate"})
_DEFAULT_VALUE = {"noise": 10.0, "gyro_bias_step": 2.0, "acc_bias_step": 0.5, "gyro_bias_ramp": 0.2,
                  "i2c_error": 1.0, "calib_drop": 0.0, "mag_disturbance": 30.0, "corrupt": 1.0,
                  "truncate": 1.0, "drop": 1.0, "duplicate": 1.0}

#: Mounting (ArduPilot rotation names, sensor -> body FRD) and lever arms (m, body FRD) of IMU 0..7.
DEFAULT_MOUNTS = ("NONE", "ROLL_180_YAW_90", "YAW_90", "ROLL_180", "PITCH_180", "YAW_270", "ROLL_90",
                  "ROLL_270")
DEFAULT_LEVERS_M = ((0.02, -0.015, 0.0), (-0.02, 0.015, 0.005), (0.02, 0.015, 0.0), (-0.02, -0.015, 0.0),
                    (0.04, 0.0, 0.0), (-0.04, 0.0, 0.0), (0.0, 0.03, 0.0), (0.0, -0.03, 0.0))

FAULT_GRAMMAR = ("IMU:KIND:T0:T1[:VALUE] with IMU an index 0..7 or 'link' (link kinds; 'board' also "
                 "accepted for reset), KIND one of " + ", ".join(FAULT_KINDS) + ", T0 < T1 in seconds")


@dataclass(frozen=True)
class Fault:
    """One injected fault: ``target`` is the IMU index, or None for link/board faults; window [t0, t1)."""

    target: int | None
    kind: str
    t0_s: float
    t1_s: float
    value: float | None = None

    @property
    def v(self) -> float:
        return self.value if self.value is not None else _DEFAULT_VALUE.get(self.kind, 0.0)

    def active(self, t: np.ndarray) -> np.ndarray:
        return (t >= self.t0_s) & (t < self.t1_s)

    def __str__(self) -> str:
        tgt = "link" if self.target is None else str(self.target)
        s = f"{tgt}:{self.kind}:{self.t0_s:g}:{self.t1_s:g}"
        return s if self.value is None else f"{s}:{self.value:g}"


def parse_fault(spec: str) -> Fault:
    """Parse ``IMU:KIND:T0:T1[:VALUE]`` (see :data:`FAULT_GRAMMAR`); ValueError names the grammar."""
    parts = str(spec).strip().split(":")
    bad = f"bad fault spec {spec!r}: expected {FAULT_GRAMMAR}"
    if len(parts) not in (4, 5):
        raise ValueError(bad)
    tgt, kind = parts[0].strip().lower(), parts[1].strip().lower()
    if kind not in FAULT_KINDS:
        raise ValueError(f"unknown fault kind {kind!r} in {spec!r}: expected {FAULT_GRAMMAR}")
    try:
        t0, t1 = float(parts[2]), float(parts[3])
        value = float(parts[4]) if len(parts) == 5 and parts[4].strip() != "" else None
    except ValueError:
        raise ValueError(bad) from None
    if not (math.isfinite(t0) and t1 > t0 and t0 >= 0):
        raise ValueError(f"fault window must be 0 <= T0 < T1 in {spec!r}: expected {FAULT_GRAMMAR}")
    if kind in LINK_KINDS:
        if tgt != "link":
            raise ValueError(f"fault kind {kind!r} needs target 'link' in {spec!r}: expected {FAULT_GRAMMAR}")
        target = None
    elif kind == "reset":
        if tgt not in ("link", "board") and not tgt.isdigit():
            raise ValueError(bad)
        target = None
    else:
        if not tgt.isdigit() or int(tgt) >= P.MAX_IMUS:
            raise ValueError(f"fault kind {kind!r} needs an IMU index 0..7 in {spec!r}: expected {FAULT_GRAMMAR}")
        target = int(tgt)
    if value is not None and not math.isfinite(value):
        raise ValueError(bad)
    return Fault(target, kind, t0, t1, value)


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines one simulated board session (deterministic for a seed)."""

    scenario: str = "static"
    duration_s: float = 10.0
    seed: int = 0
    n_imu: int = 2
    rate_hz: float = 100.0               # board poll rate per IMU
    full: bool = False                   # NDOF fusion mode: IMU_FULL with the chip quaternion
    t0_us: int = 0                       # board t_us at power-on (u32; near 2³² to test the wrap)
    faults: tuple[Fault, ...] = ()       # Fault or spec strings
    unit_sel: int = 0                    # BNO055 UNIT_SEL: bit 0 accel mg, bit 1 gyro rad/s
    odr_hz: float | None = None          # chip acc/gyr ODR in AMG mode; None: 100 Hz (fixed in NDOF)
    mag_odr_hz: float | None = None      # None: 20 Hz (fixed in NDOF; <= 30 Hz in AMG)
    ext_clock: bool = False              # chips on an external 32.768 kHz crystal (EXT_CLOCK flag)
    acc_range_g: int = 4
    gyr_range_dps: int = 2000
    gyr_lsb_dps: float = 16.0            # chip's true gyro gain; 16.384 models the forum-reported error
    mounts: tuple = ()                   # per-IMU rotation names or 3x3 R_bs; default DEFAULT_MOUNTS
    levers_m: tuple = ()                 # per-IMU lever arms, body FRD, m; default DEFAULT_LEVERS_M
    mount_error_deg: float = 0.0         # random mounting error σ around the nominal rotation
    drift_ppm: float | None = None       # board crystal error; None: drawn from the seed in ±30 ppm
    baud: int = 921600
    tx_buffer_bytes: int = 2048          # board UART TX buffer; a frame that does not fit is dropped
    i2c_burst_us: float | None = None    # None: 500 µs (raw), 750 µs (full, quaternion registers too)
    stretch_prob: float = 0.01
    stretch_mean_us: float = 1500.0
    i2c_error_rate: float = 0.0          # spontaneous I2C_ERROR probability per burst
    earth_field: tuple[float, float, float] = (50.0, 68.0, 4.0)   # µT, inclination °, declination °
    fw_version: int = 0x0102
    noise: NoiseSpec = field(default_factory=NoiseSpec)

    def __post_init__(self) -> None:
        object.__setattr__(self, "faults", tuple(f if isinstance(f, Fault) else parse_fault(f)
                                                 for f in self.faults))
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; accepted: {', '.join(SCENARIOS)}")
        if not 1 <= self.n_imu <= P.MAX_IMUS:
            raise ValueError(f"n_imu must be 1..{P.MAX_IMUS}, got {self.n_imu}")
        if not 1.0 <= self.rate_hz <= 2000.0:
            raise ValueError(f"rate_hz must be in 1..2000, got {self.rate_hz}")
        if not 0 <= self.t0_us < 1 << 32:
            raise ValueError("t0_us must be a u32")
        if self.acc_range_g not in ACC_RANGE_CODE or self.gyr_range_dps not in GYR_RANGE_CODE:
            raise ValueError("acc_range_g must be 2/4/8/16 and gyr_range_dps 125/250/500/1000/2000")
        if not self.duration_s > 0:
            raise ValueError("duration_s must be > 0 (inf allowed for periodic scenarios)")
        if self.full and ((self.odr_hz and self.odr_hz != 100.0) or (self.mag_odr_hz and self.mag_odr_hz != 20.0)):
            raise ValueError("fusion mode (full) runs at a fixed 100 Hz (magnetometer 20 Hz): leave odr_hz "
                             "and mag_odr_hz unset, poll faster to see STALE repeats")
        if self.mag_odr_hz and not 0 < self.mag_odr_hz <= 30.0:
            raise ValueError("mag_odr_hz must be in (0, 30] Hz")
        if self.odr_hz and not 1.0 <= self.odr_hz <= 2000.0:
            raise ValueError("odr_hz must be in 1..2000 Hz")
        for f in self.faults:
            if f.target is not None and f.target >= self.n_imu:
                raise ValueError(f"fault {f} targets IMU {f.target} but the board has {self.n_imu}")

    @property
    def chip_odr_hz(self) -> float:
        return float(self.odr_hz) if self.odr_hz else 100.0

    @property
    def chip_mag_odr_hz(self) -> float:
        return float(self.mag_odr_hz) if self.mag_odr_hz else 20.0

    @property
    def burst_us(self) -> float:
        return float(self.i2c_burst_us) if self.i2c_burst_us else (750.0 if self.full else 500.0)

    def to_json(self) -> str:
        d = asdict(self)
        d["faults"] = [str(f) for f in self.faults]
        d["mounts"] = [m if isinstance(m, str) else np.asarray(m).tolist() for m in self.mounts]
        return json.dumps(d, default=lambda o: o.tolist() if hasattr(o, "tolist") else float(o))


# ------------------------------------------------------------------------------------------- helpers

def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed) & ((1 << 63) - 1), spawn_key=key))


def _mag_config(odr: float) -> int:
    rates = (2, 6, 8, 10, 15, 20, 25, 30)
    code = int(np.argmin([abs(r - odr) for r in rates]))
    return code | (1 << 3)                      # regular operation mode, normal power


@dataclass
class _ChipState:
    """What one IMU carries from one block to the next."""

    last_n: int = -(1 << 60)                    # chip sample index of the last evaluated acc/gyr sample
    last_val: tuple[np.ndarray, ...] | None = None
    last_t: float | None = None                 # its chip time (for the random walk)
    rw_g: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rw_a: np.ndarray = field(default_factory=lambda: np.zeros(3))
    last_m: int = -(1 << 60)
    last_mag: np.ndarray | None = None
    prev_regs: tuple[int, ...] | None = None    # acc, mag, gyr (+ quat) of the last good burst
    last_poll: tuple[np.ndarray, ...] | None = None   # acc, gyr, quat, mag values of the last poll
    seq: int = 0
    i2c_err_count: int = 0
    frames_dropped: int = 0
    overrun: bool = False


# ------------------------------------------------------------------------------------------- board

class BoardSim:
    """One simulated board session. :meth:`bodies` and :meth:`wire` are lazy and restartable."""

    BLOCK_S = 1.0

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        self.motion: Motion = make_motion(cfg.scenario, cfg.duration_s, cfg.seed)
        n = cfg.n_imu
        mounts = tuple(cfg.mounts) + DEFAULT_MOUNTS[len(cfg.mounts):n]
        levers = tuple(cfg.levers_m) + DEFAULT_LEVERS_M[len(cfg.levers_m):n]
        self.chips: list[ChipParams] = [
            draw_chip(_rng(cfg.seed, 1, i), mounts[i], np.asarray(levers[i], float), cfg.chip_odr_hz,
                      cfg.chip_mag_odr_hz, cfg.gyr_lsb_dps, cfg.noise, cfg.mount_error_deg, cfg.ext_clock)
            for i in range(n)]
        brd = _rng(cfg.seed, 4)
        self.drift_ppm = float(cfg.drift_ppm) if cfg.drift_ppm is not None else float(brd.uniform(-30, 30))
        self.boot_id0 = int(brd.integers(0, 1 << 16))
        self.mag_ned_ut = earth_field_ned(*cfg.earth_field)
        self.resets = sorted((f for f in cfg.faults if f.kind == "reset"), key=lambda f: f.t0_s)
        self.link_stats: dict[str, Any] = {}
        self._truth: dict[str, np.ndarray] | None = None
        # register scaling
        us = cfg.unit_sel
        self.acc_lsb = 1.0 / P.acc_scale(us)           # LSB per m/s²
        self.gyr_lsb = 1.0 / P.gyr_scale(us)           # LSB per rad/s (nominal; the chip gain is in R)
        self.acc_lim = min(32767, int(round(cfg.acc_range_g * P.G0 * self.acc_lsb)))
        self.gyr_lim = min(32767, int(round(cfg.gyr_range_dps * DEG * self.gyr_lsb * cfg.gyr_lsb_dps / 16.0)))
        self.mag_lim = 1300 * 16
        self.opr_mode = OPR_MODE_NDOF if cfg.full else OPR_MODE_AMG
        self.sys_status = SYS_STATUS_FUSION if cfg.full else SYS_STATUS_NO_FUSION
        self.acc_config = ACC_RANGE_CODE[cfg.acc_range_g] | (3 << 2)     # 62.5 Hz bandwidth, normal
        self.gyr_config0 = GYR_RANGE_CODE[cfg.gyr_range_dps] | (7 << 3)  # 32 Hz bandwidth
        self.mag_config = _mag_config(cfg.chip_mag_odr_hz)

    # -- public API -------------------------------------------------------------------------------
    @property
    def mounts(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per IMU ``(R_bs, lever_m)``: sensor -> body FRD rotation and position (m, body FRD)."""
        return [(c.R_bs.copy(), c.lever_m.copy()) for c in self.chips]

    def bodies(self) -> Iterator[tuple[float, bytes]]:
        """Protocol bodies in time order: (true time in s when the frame has left the UART, body)."""
        for t, body in self._run(None):
            yield t, body

    def wire(self) -> Iterator[tuple[float, bytes]]:
        """Framed bytes (COBS + CRC + 0x00) with the link faults applied, one item per frame sent."""
        faults = [f for f in self.cfg.faults if f.kind in LINK_KINDS]
        yield from self._link(self.bodies(), faults)

    def truth(self) -> dict[str, np.ndarray]:
        """Ground truth; runs the whole session once if needed (finite durations only).

        Rows = executed poll rounds: ``t_s`` (true s), ``t_us`` (board µs, int64, per boot), ``boot`` (0, 1, … a
        count of resets) and its STATUS ``boot_id``, ``q_nb``, ``gyr_body_rads``, ``alpha_body_rads2``,
        ``acc_ned_mps2``, ``vel_ned_mps``, ``pos_ned_m``; per round and IMU: ``imu_t_us``, ``imu_sample_t_s``,
        ``gyr_bias_rads``, ``acc_bias_mps2`` (sensor axes, injected bias faults included), ``temp_c``,
        ``chip_q`` (sensor → chip earth ENU, unquantised), ``chip_err_rotvec``. Constants: ``mount_R`` (n, 3, 3)
        R_bs, ``lever_m`` (n, 3), ``mag_earth_ned_ut``, ``gravity_ned_mps2``, ``q_chip_earth_ned``,
        ``chip_earth_frame``, ``hard_iron_ut``, ``soft_iron``, ``acc_scale``, ``gyr_scale`` (incl. the gyro gain
        error), ``acc_noise_mps2``/``gyr_noise_rads``/``mag_noise_ut`` (σ per sample), ``chip_odr_hz``,
        ``chip_mag_odr_hz``, ``drift_ppm``, ``faults`` (spec strings), ``config`` (JSON).
        """
        if not math.isfinite(self.cfg.duration_s):
            raise ValueError("truth needs a finite duration")
        if self._truth is None:
            rec: dict[str, list] = {}
            for _ in self._run(rec):
                pass
            self._truth = self._finish_truth(rec)
        return self._truth

    # -- link ---------------------------------------------------------------------------------------
    def _link(self, items: Iterator[tuple[float, bytes]], faults: list[Fault]) -> Iterator[tuple[float, bytes]]:
        rng = _rng(self.cfg.seed, 6)
        st: dict[str, Any] = {"frames": 0, "bytes": 0, "corrupted": 0, "truncated": 0, "dropped": 0,
                              "duplicated": 0, "dropped_imu": {}, "duplicated_imu": {}, "damaged_imu": {}}
        self.link_stats = st

        def bump(key: str, body: bytes) -> None:
            if body[0] in (P.MSG_IMU_RAW, P.MSG_IMU_FULL):
                st[key][body[1]] = st[key].get(body[1], 0) + 1

        for t, body in items:
            wire = P.frame(body)
            act = [f for f in faults if f.t0_s <= t < f.t1_s] if faults else ()
            dup = False
            damaged = False
            for f in act:
                if f.kind == "drop" and rng.random() < f.v:
                    st["dropped"] += 1
                    bump("dropped_imu", body)
                    wire = b""
                    break
                if f.kind == "duplicate" and rng.random() < f.v:
                    dup = True
            if wire:
                clean = wire
                for f in act:
                    if f.kind == "corrupt":
                        b = bytearray(wire)
                        k = max(1, int(round(f.v)))
                        for pos in rng.choice(len(b) - 1, size=min(k, len(b) - 1), replace=False):
                            new = int(rng.integers(1, 255))
                            b[pos] = new if new != b[pos] else (new % 254) + 1
                        wire = bytes(b)
                        st["corrupted"] += 1
                        damaged = True
                    elif f.kind == "truncate" and rng.random() < f.v and len(wire) > 2:
                        # (> 2: two overlapping truncations may meet a frame one has cut to a byte and its 0x00)
                        cut = int(rng.integers(1, len(wire) - 1))
                        wire = wire[:len(wire) - 1 - cut] + b"\x00"
                        st["truncated"] += 1
                        damaged = True
                if damaged:
                    bump("damaged_imu", body)
                st["frames"] += 1
                st["bytes"] += len(wire)
                yield t, wire
                if dup:
                    st["duplicated"] += 1
                    bump("duplicated_imu", body)
                    st["frames"] += 1
                    st["bytes"] += len(clean)
                    yield t, clean

    # -- the board ----------------------------------------------------------------------------------
    def _boots(self) -> list[tuple[float, float, int]]:
        """(start, end, t0_us) in true seconds of each boot of the board."""
        D = self.cfg.duration_s
        out = []
        start, t0 = 0.0, self.cfg.t0_us
        for f in self.resets:
            if f.t0_s <= start:
                continue
            out.append((start, min(f.t0_s, D), t0))
            start, t0 = f.t1_s, 0
            if start >= D:
                return out
        out.append((start, D, t0))
        return out

    def _run(self, rec: dict[str, list] | None) -> Iterator[tuple[float, bytes]]:
        cfg = self.cfg
        n = cfg.n_imu
        k_drift = 1.0 + self.drift_ppm * 1e-6
        noise_rng = [_rng(cfg.seed, 2, i) for i in range(n)]
        bus_rng = _rng(cfg.seed, 3)
        fault_rng = [_rng(cfg.seed, 5, j) for j in range(len(cfg.faults))]
        chips = [_ChipState() for _ in range(n)]
        stuck_n: dict[tuple[int, int], tuple[np.ndarray, ...] | None] = {}
        uart_free = 0.0
        tx_buf_s = cfg.tx_buffer_bytes * 10.0 / cfg.baud
        tx_overrun: set[int] = set()
        period = 1.0 / cfg.rate_hz
        boot_id = self.boot_id0
        per_block = max(16, int(round(cfg.rate_hz * self.BLOCK_S)))
        for b_i, (b_start, b_end, t0_us) in enumerate(self._boots()):
            if b_i:
                boot_id = (boot_id + 1 + int(_rng(cfg.seed, 7, b_i).integers(0, 1000))) & 0xFFFF
                for c in chips:     # the board restarts: its counters, not the chips
                    c.seq = 0
                    c.i2c_err_count = 0
                    c.frames_dropped = 0
                    c.overrun = False
                    c.prev_regs = None
            board_seq = 0
            bt_to_true = lambda tb: b_start + tb / k_drift            # noqa: E731
            # boot: STATUS first (so that a host re-bases on the new boot_id), then LOG lines
            pending: list[tuple[float, bytes]] = []
            tb = 0.002
            pending.append((bt_to_true(tb), self._status(board_seq, t0_us + int(tb * 1e6), boot_id, chips)))
            board_seq += 1
            for text in self._boot_logs(boot_id):
                tb += 0.0005
                pending.append((bt_to_true(tb), P.encode_log(board_seq, t0_us + int(tb * 1e6), text)))
                board_seq += 1
            next_status_tb = 1.0
            prev_end_tb = tb
            k = int(tb / period) + 1            # first poll tick after the boot frames
            while True:
                # ticks of this block (board time); stop at the end of the boot
                ks = np.arange(k, k + per_block)
                tick_tb = ks * period
                alive = bt_to_true(tick_tb) < b_end
                if not alive.any():
                    break
                ks, tick_tb = ks[alive], tick_tb[alive]
                k = int(ks[-1]) + 1
                m = len(ks)
                # I²C burst durations (board s), drawn for every tick and IMU regardless of faults
                dur = (cfg.burst_us + bus_rng.exponential(20.0, (m, n))) * 1e-6
                tail = bus_rng.random((m, n)) < cfg.stretch_prob
                dur += np.where(tail, np.minimum(bus_rng.exponential(cfg.stretch_mean_us, (m, n)), 8000.0),
                                0.0) * 1e-6
                spont_err = bus_rng.random((m, n)) < cfg.i2c_error_rate
                # sequential schedule: a round starts at its tick or when the previous ends; a tick
                # that finds the previous one still pending is lost
                start = np.empty(m)
                done = np.ones(m, dtype=bool)
                rdur = dur.sum(axis=1).tolist()
                tl = tick_tb.tolist()
                pe = prev_end_tb
                for j in range(m):
                    s = tl[j] if tl[j] > pe else pe
                    if s >= tl[j] + period:
                        done[j] = False
                        start[j] = np.nan
                        continue
                    start[j] = s
                    pe = s + rdur[j]
                prev_end_tb = pe
                lost_ticks = np.flatnonzero(~done)
                if len(lost_ticks):
                    for c in chips:
                        c.frames_dropped += len(lost_ticks)
                        c.overrun = True        # approximate: flags the first frame of the block's rest
                    logger.debug("%d poll ticks lost (bus busy)", len(lost_ticks))
                ks, tick_tb, start, dur, spont_err = ks[done], tick_tb[done], start[done], dur[done], spont_err[done]
                m = len(ks)
                if m == 0:
                    continue
                offs = np.concatenate((np.zeros((m, 1)), np.cumsum(dur, axis=1)[:, :-1]), axis=1)
                burst_tb = start[:, None] + offs                   # (m, n) board s
                burst_true = bt_to_true(burst_tb)
                ready_true = bt_to_true(burst_tb + dur + 20e-6)
                t_us_unwr = t0_us + np.rint(burst_tb * 1e6).astype(np.int64)
                events: list[tuple[float, int, bytes]] = []
                truth_imu: list[dict[str, np.ndarray]] = []
                for i in range(n):
                    ev, tr = self._imu_block(i, chips[i], noise_rng[i], fault_rng, stuck_n,
                                             burst_true[:, i], ready_true[:, i], t_us_unwr[:, i],
                                             spont_err[:, i])
                    events.extend(ev)
                    truth_imu.append(tr)
                # STATUS every second of board time, after the round that crosses the second
                round_end_tb = start + dur.sum(axis=1)
                while True:
                    j = int(np.searchsorted(tick_tb, next_status_tb))
                    if j >= m:
                        break
                    tb_s = round_end_tb[j] + 30e-6
                    events.append((bt_to_true(tb_s), 1, self._status(board_seq, t0_us + int(tb_s * 1e6),
                                                                     boot_id, chips)))
                    board_seq += 1
                    next_status_tb += 1.0
                if pending:
                    events.extend((t, 0, b) for t, b in pending)
                    pending = []
                events.sort(key=lambda e: (e[0], e[1]))
                for t_ready, src, body in events:
                    if t_ready < uart_free - tx_buf_s and src >= 2:
                        # the TX buffer is full: the frame is lost, the next of this IMU says OVERRUN
                        c = chips[src - 2]
                        c.frames_dropped += 1
                        tx_overrun.add(src - 2)
                        continue
                    if src >= 2 and (src - 2) in tx_overrun:
                        tx_overrun.discard(src - 2)
                        body = body[:29] + bytes((body[29] | SampleFlags.OVERRUN,)) + body[30:]
                    t_tx = max(t_ready, uart_free) + (len(body) + 4) * 10.0 / cfg.baud
                    uart_free = t_tx
                    yield t_tx, body
                if rec is not None:
                    self._record(rec, b_i, boot_id, start, t0_us, bt_to_true, truth_imu)
            for t_ready, body in pending:        # a boot too short for a single poll
                uart_free = max(t_ready, uart_free) + (len(body) + 4) * 10.0 / cfg.baud
                yield uart_free, body

    def _boot_logs(self, boot_id: int) -> list[str]:
        cfg = self.cfg
        fw = cfg.fw_version
        lines = [f"vimu-fw {fw >> 8}.{fw & 0xFF} TM4C123GH6PM boot_id={boot_id} imus={cfg.n_imu} "
                 f"rate={cfg.rate_hz:g}Hz baud={cfg.baud} drift_cal=none"]
        for i in range(cfg.n_imu):
            lines.append(f"BNO055 #{i} i2c{i // 2} addr=0x{0x28 + (i % 2):02x} chip_id=0xA0 sw_rev=0x0311 "
                         f"st_result=0x{ST_RESULT_ALL_OK:02X} mode={'NDOF' if cfg.full else 'AMG'} "
                         f"unit_sel=0x{cfg.unit_sel:02X}")
        return lines

    def _status(self, seq: int, t_us: int, boot_id: int, chips: list[_ChipState]) -> bytes:
        cfg = self.cfg
        imus = [ImuConfigStatus(self.opr_mode, cfg.unit_sel, self.acc_config, self.gyr_config0,
                                self.mag_config, ST_RESULT_ALL_OK, self.sys_status, 0, c.i2c_err_count,
                                c.frames_dropped, int(round(cfg.rate_hz))) for c in chips]
        return P.encode_status(seq, t_us, cfg.fw_version, boot_id, imus)

    # -- one IMU over one block ---------------------------------------------------------------------
    def _imu_block(self, i: int, cs: _ChipState, rng: np.random.Generator, fault_rng: list[np.random.Generator],
                   stuck_n: dict, t_read: np.ndarray, t_ready: np.ndarray, t_us: np.ndarray,
                   spont_err: np.ndarray) -> tuple[list[tuple[float, int, bytes]], dict[str, np.ndarray]]:
        cfg = self.cfg
        p = self.chips[i]
        faults = [(j, f) for j, f in enumerate(cfg.faults) if f.target == i]
        m = len(t_read)
        # chip sample indices read by each poll (its own clock)
        n_idx = np.floor((t_read - p.phase_s) * p.odr_hz).astype(np.int64)
        m_idx = np.floor((t_read - p.mag_phase_s) * p.mag_odr_hz).astype(np.int64)
        acc, gyr, qc, gb, ab, ts = self._chip_samples(p, cs, rng, faults, n_idx)
        mag = self._mag_samples(p, cs, rng, faults, m_idx)
        # stuck: the output registers freeze at what the last poll before T0 read (the chip itself,
        # and so every random stream, runs on underneath)
        for j, f in faults:
            if f.kind == "stuck":
                act = np.flatnonzero(f.active(t_read))
                if len(act):
                    if (i, j) not in stuck_n:
                        k0 = act[0]
                        stuck_n[(i, j)] = (tuple(x[k0 - 1].copy() for x in (acc, gyr, qc, mag)) if k0 > 0
                                           else cs.last_poll)
                    frozen = stuck_n[(i, j)]
                    if frozen is not None:
                        acc, gyr, qc, mag = (x.copy() for x in (acc, gyr, qc, mag))
                        for x, v in zip((acc, gyr, qc, mag), frozen):
                            x[act] = v
        cs.last_poll = tuple(x[-1].copy() for x in (acc, gyr, qc, mag))
        # registers (quantised, clipped)
        acc_c = np.clip(np.rint(acc * self.acc_lsb), -self.acc_lim, self.acc_lim).astype(np.int64)
        gyr_c = np.clip(np.rint(gyr * self.gyr_lsb), -self.gyr_lim, self.gyr_lim).astype(np.int64)
        mag_c = np.clip(np.rint(mag * P.MAG_LSB_PER_UT), -self.mag_lim, self.mag_lim).astype(np.int64)
        for j, f in faults:
            if f.kind == "saturation":
                act = f.active(ts)[:, None]
                acc_c = np.where(act, np.where(acc >= 0, self.acc_lim, -self.acc_lim), acc_c)
                gyr_c = np.where(act, np.where(gyr >= 0, self.gyr_lim, -self.gyr_lim), gyr_c)
        sat = (np.abs(acc_c) >= self.acc_lim).any(axis=1) | (np.abs(gyr_c) >= self.gyr_lim).any(axis=1)
        q_c = None
        if cfg.full:
            qn = qc / np.linalg.norm(qc, axis=1, keepdims=True)
            qn = np.where(qn[:, :1] < 0, -qn, qn)                   # firmware keeps qw >= 0
            q_c = np.rint(qn * P.QUAT_LSB).astype(np.int64)
        temp = np.rint(temperature_c(p, t_read)).astype(np.int64)
        lv = calib_levels(p, t_read)
        for j, f in faults:
            if f.kind == "calib_drop":
                act = f.active(t_read)
                lv = np.where(act[:, None], np.minimum(lv, int(f.v)), lv)
        calib = pack_calib(lv)
        # board-level faults: dropout (no frame), I²C errors
        send = np.ones(m, dtype=bool)
        i2c = spont_err.copy()
        for j, f in faults:
            act = f.active(t_read)
            if f.kind == "dropout":
                send &= ~act
            elif f.kind == "i2c_error" and act.any():
                hit = fault_rng[j].random(int(act.sum())) < f.v
                i2c[np.flatnonzero(act)[hit]] = True
        sys_b = (0 << 4) | self.sys_status
        regs = np.concatenate((acc_c, mag_c, gyr_c) + ((q_c,) if q_c is not None else ()), axis=1).tolist()
        acc_l, mag_l, gyr_l = acc_c.tolist(), mag_c.tolist(), gyr_c.tolist()
        q_l = q_c.tolist() if q_c is not None else None
        temp_l, calib_l, sat_l = temp.tolist(), calib.tolist(), sat.tolist()
        send_l, i2c_l = send.tolist(), i2c.tolist()
        tus_l, tr_l = t_us.tolist(), t_ready.tolist()
        events: list[tuple[float, int, bytes]] = []
        prev = cs.prev_regs
        zero3 = (0, 0, 0)
        ext = int(SampleFlags.EXT_CLOCK) if cfg.ext_clock else 0
        for j in range(m):
            if not send_l[j]:
                cs.frames_dropped += 1
                continue
            r = regs[j]
            flags = ext
            if i2c_l[j]:
                flags |= SampleFlags.I2C_ERROR
                cs.i2c_err_count += 1
                raw = RawCounts(zero3, zero3, zero3, temp_l[j], calib_l[j], sys_b, int(flags | self._ovr(cs)),
                                (0, 0, 0, 0) if q_l is not None else None)
            else:
                if prev is not None:
                    if r == prev:
                        flags |= SampleFlags.STALE
                    if r[3:6] != prev[3:6]:
                        flags |= SampleFlags.MAG_NEW
                else:
                    flags |= SampleFlags.MAG_NEW
                if q_l is not None:
                    flags |= SampleFlags.QUAT_VALID
                if sat_l[j]:
                    flags |= SampleFlags.SATURATED
                prev = r
                raw = RawCounts(tuple(acc_l[j]), tuple(mag_l[j]), tuple(gyr_l[j]), temp_l[j], calib_l[j],
                                sys_b, int(flags | self._ovr(cs)), tuple(q_l[j]) if q_l is not None else None)
            body = P.encode_imu(i, cs.seq, int(tus_l[j]) & 0xFFFFFFFF, raw)
            cs.seq = (cs.seq + 1) & 0xFFFF
            events.append((tr_l[j], 2 + i, body))
        cs.prev_regs = prev
        truth = {"imu_t_us": t_us, "imu_sample_t_s": ts, "gyr_bias_rads": gb, "acc_bias_mps2": ab,
                 "temp_c": temperature_c(p, t_read), "chip_q": qc,
                 "chip_err_rotvec": chip_quat_error(p, ts)}
        return events, truth

    @staticmethod
    def _ovr(cs: _ChipState) -> int:
        if cs.overrun:
            cs.overrun = False
            return int(SampleFlags.OVERRUN)
        return 0

    def _chip_samples(self, p: ChipParams, cs: _ChipState, rng: np.random.Generator,
                      faults: list[tuple[int, Fault]], n_idx: np.ndarray):
        """acc (m/s²), gyr (rad/s), chip quaternion, biases and sample times for each poll's sample."""
        uniq, inv = np.unique(n_idx, return_inverse=True)
        carried = cs.last_val is not None and uniq[0] == cs.last_n
        new = uniq[1:] if carried else uniq
        k = len(new)
        cols: tuple[np.ndarray, ...]
        if k:
            ts = p.phase_s + new / p.odr_hz
            mo = self.motion.eval(ts)
            f_s, w_s, _ = ideal_readings(p, mo, self.mag_ned_ut)
            # bias: turn-on + temperature + random walk (+ injected faults)
            t_prev = cs.last_t if cs.last_t is not None else ts[0]
            dt = np.diff(np.concatenate(([t_prev], ts)))
            dt = np.maximum(dt, 0.0)
            rg = cs.rw_g + np.cumsum(rng.standard_normal((k, 3)) * (p.gyr_rw_rads_rts * np.sqrt(dt))[:, None], axis=0)
            ra = cs.rw_a + np.cumsum(rng.standard_normal((k, 3)) * (p.acc_rw_mps2_rts * np.sqrt(dt))[:, None], axis=0)
            cs.rw_g, cs.rw_a = rg[-1].copy(), ra[-1].copy()
            dT = temperature_c(p, ts) - p.temp_amb_c
            gb = p.gyr_bias0_rads + dT[:, None] * p.gyr_tempco_rads_k + rg
            ab = p.acc_bias0_mps2 + ra
            na = rng.standard_normal((k, 3)) * p.acc_sigma_mps2
            ng = rng.standard_normal((k, 3)) * p.gyr_sigma_rads
            for _, f in faults:
                act = f.active(ts)
                if not act.any():
                    continue
                a1 = act[:, None]
                if f.kind == "noise":
                    na = np.where(a1, na * f.v, na)
                    ng = np.where(a1, ng * f.v, ng)
                elif f.kind == "gyro_bias_step":
                    gb = gb + a1 * (f.v * DEG)
                elif f.kind == "acc_bias_step":
                    ab = ab + a1 * f.v
                elif f.kind == "gyro_bias_ramp":
                    gb = gb + a1 * (f.v * DEG * (ts - f.t0_s))[:, None]
            acc = f_s @ p.acc_scale.T + ab + na
            gyr = w_s @ p.gyr_scale.T + gb + ng
            qc = chip_quaternion(p, mo.q_nb, ts)
            cols = (acc, gyr, qc, gb, ab, ts)
            if carried:
                cols = tuple(np.concatenate((c0[None], c1)) for c0, c1 in zip(cs.last_val, cols))
            cs.last_t = float(ts[-1])
        else:
            cols = tuple(c0[None] for c0 in cs.last_val)
        cs.last_n = int(uniq[-1])
        cs.last_val = tuple(c[-1].copy() for c in cols)
        return tuple(c[inv] for c in cols)

    def _mag_samples(self, p: ChipParams, cs: _ChipState, rng: np.random.Generator,
                     faults: list[tuple[int, Fault]], m_idx: np.ndarray) -> np.ndarray:
        uniq, inv = np.unique(m_idx, return_inverse=True)
        carried = cs.last_mag is not None and uniq[0] == cs.last_m
        new = uniq[1:] if carried else uniq
        if len(new):
            ts = p.mag_phase_s + new / p.mag_odr_hz
            mo = self.motion.eval(ts)
            _, _, m_s = ideal_readings(p, mo, self.mag_ned_ut)
            d_b = np.array([1.0, 1.0, 1.0]) / math.sqrt(3.0)
            for _, f in faults:
                if f.kind == "mag_disturbance":
                    act = f.active(ts)
                    m_s = m_s + act[:, None] * (f.v * (p.R_bs.T @ d_b))
            mag = m_s @ p.soft_iron.T + p.hard_iron_ut + rng.standard_normal((len(new), 3)) * p.mag_sigma_ut
            if carried:
                mag = np.concatenate((cs.last_mag[None], mag))
        else:
            mag = cs.last_mag[None]
        cs.last_m = int(uniq[-1])
        cs.last_mag = mag[-1].copy()
        return mag[inv]

    # -- truth --------------------------------------------------------------------------------------
    def _record(self, rec: dict[str, list], boot: int, boot_id: int, start_tb: np.ndarray, t0_us: int,
                bt_to_true, truth_imu: list[dict[str, np.ndarray]]) -> None:
        t_s = bt_to_true(start_tb)
        mo = self.motion.eval(t_s)
        rows = {"t_s": t_s, "t_us": t0_us + np.rint(start_tb * 1e6).astype(np.int64),
                "boot": np.full(len(t_s), boot, dtype=np.int64),
                "boot_id": np.full(len(t_s), boot_id, dtype=np.int64), "q_nb": mo.q_nb,
                "gyr_body_rads": mo.gyr_body_rads, "alpha_body_rads2": mo.alpha_body_rads2,
                "acc_ned_mps2": mo.acc_ned_mps2, "vel_ned_mps": mo.vel_ned_mps, "pos_ned_m": mo.pos_ned_m}
        for key in truth_imu[0]:
            rows[key] = np.stack([tr[key] for tr in truth_imu], axis=1)
        for key, v in rows.items():
            rec.setdefault(key, []).append(v)

    def _finish_truth(self, rec: dict[str, list]) -> dict[str, np.ndarray]:
        out = {k: np.concatenate(v) for k, v in rec.items()}
        out["mount_R"] = np.stack([c.R_bs for c in self.chips])
        out["lever_m"] = np.stack([c.lever_m for c in self.chips])
        out["mag_earth_ned_ut"] = self.mag_ned_ut.copy()
        out["gravity_ned_mps2"] = np.array([0.0, 0.0, P.G0])
        out["q_chip_earth_ned"] = Q_ENU_NED.copy()
        out["chip_earth_frame"] = np.array("ENU")
        out["hard_iron_ut"] = np.stack([c.hard_iron_ut for c in self.chips])
        out["soft_iron"] = np.stack([c.soft_iron for c in self.chips])
        out["acc_scale"] = np.stack([c.acc_scale for c in self.chips])
        out["gyr_scale"] = np.stack([c.gyr_scale for c in self.chips])
        out["acc_noise_mps2"] = np.array([c.acc_sigma_mps2 for c in self.chips])
        out["gyr_noise_rads"] = np.array([c.gyr_sigma_rads for c in self.chips])
        out["mag_noise_ut"] = np.array([c.mag_sigma_ut for c in self.chips])
        out["chip_odr_hz"] = np.array([c.odr_hz for c in self.chips])
        out["chip_mag_odr_hz"] = np.array([c.mag_odr_hz for c in self.chips])
        out["drift_ppm"] = np.array(self.drift_ppm)
        out["faults"] = np.array([str(f) for f in self.cfg.faults], dtype=str)
        out["config"] = np.array(self.cfg.to_json())
        return out


# ------------------------------------------------------------------------------------------- files

def write_capture(cfg: SimConfig, path: str | os.PathLike) -> dict[str, Any]:
    """Write the wire bytes to ``path`` and the ground truth to ``path`` + ``.truth.npz``; returns stats."""
    if not math.isfinite(cfg.duration_s):
        raise ValueError("a capture needs a finite duration")
    sim = BoardSim(cfg)
    rec: dict[str, list] = {}
    faults = [f for f in cfg.faults if f.kind in LINK_KINDS]
    n_bytes = 0
    with open(path, "wb") as fh:
        buf = bytearray()
        for _, w in sim._link(sim._run(rec), faults):
            buf += w
            if len(buf) > 1 << 16:
                fh.write(buf)
                n_bytes += len(buf)
                buf.clear()
        fh.write(buf)
        n_bytes += len(buf)
    truth = sim._finish_truth(rec)
    sim._truth = truth
    np.savez_compressed(truth_path(path), **truth)
    stats = dict(sim.link_stats)
    stats["bytes_written"] = n_bytes
    return stats


def truth_path(path: str | os.PathLike) -> str:
    """``capture.bin`` -> ``capture.bin.truth.npz`` (the truth file written beside a capture)."""
    return os.fspath(path) + ".truth.npz"


# ------------------------------------------------------------------------------------------- CLI

def _config_from_args(args: argparse.Namespace) -> SimConfig:
    return SimConfig(scenario=args.scenario, duration_s=args.duration, seed=args.seed, n_imu=args.imus,
                     rate_hz=args.rate, full=args.full, t0_us=args.t0_us,
                     faults=tuple(parse_fault(s) for s in args.fault))


def _print_list() -> None:
    print("scenarios:")
    for k, v in SCENARIOS.items():
        print(f"  {k:16s} {v}")
    print("fault kinds (--fault IMU:KIND:T0:T1[:VALUE]):")
    for k, v in FAULT_KINDS.items():
        print(f"  {k:16s} {v}")
    sys.stdout.flush()


def _realtime(items: Iterator[tuple[float, Any]]) -> Iterator[list[Any]]:
    """Group items by their true time and release them when the host's monotonic clock reaches it."""
    t_start = time.monotonic()
    batch: list[Any] = []
    for t, x in items:
        now = time.monotonic() - t_start
        if t > now and batch:
            yield batch
            batch = []
            now = time.monotonic() - t_start
        if t > now:
            time.sleep(t - now)
        batch.append(x)
    if batch:
        yield batch


def _stream_pty(sim: BoardSim) -> int:
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    print(os.ttyname(slave), flush=True)
    lost = 0
    try:
        for batch in _realtime(sim.wire()):
            data = b"".join(batch)
            try:
                os.write(master, data)
            except BlockingIOError:
                lost += len(data)       # nobody reading: the bytes are gone, as on a real UART
            except OSError as exc:
                logger.warning("pty write failed: %s", exc)
                break
    except KeyboardInterrupt:
        pass
    finally:
        if lost:
            logger.info("%d bytes not read from the pty were discarded", lost)
        os.close(master)
        os.close(slave)
    return 0


def _parse_can_url(url: str) -> tuple[str, str]:
    if not url.startswith("can://"):
        raise ValueError(f"CAN URL must look like can://INTERFACE/CHANNEL, got {url!r}")
    rest = url[len("can://"):]
    iface, _, chan = rest.partition("/")
    if not iface or not chan:
        raise ValueError(f"CAN URL must look like can://INTERFACE/CHANNEL, got {url!r}")
    return iface, chan


def _stream_can(sim: BoardSim, url: str, realtime: bool = True) -> int:
    import can
    from . import canbus
    iface, chan = _parse_can_url(url)
    bus = can.Bus(interface=iface, channel=chan)
    try:
        items = ((t, m) for t, body in sim.bodies() for m in canbus.body_to_can(body))
        batches = _realtime(items) if realtime else ([x] for _, x in items)
        for batch in batches:
            for arb, data in batch:
                bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    return 0


def _sigterm(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def _sigterm_stops() -> Iterator[None]:
    """While streaming, SIGTERM ends the stream like Ctrl-C (the previous handler is restored)."""
    try:
        old = signal.signal(signal.SIGTERM, _sigterm)
    except ValueError:            # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def main_sim(args: argparse.Namespace) -> int:
    """``vimu-mav sim``: --list, --out CAPTURE.bin, --pty, or --can URL (see cli.py)."""
    if args.list:
        _print_list()
        return 0
    try:
        cfg = _config_from_args(args)
    except ValueError as exc:
        print(f"vimu-mav sim: {exc}", file=sys.stderr)
        return 2
    if args.can:
        try:
            _parse_can_url(args.can)
        except ValueError as exc:
            print(f"vimu-mav sim: {exc}", file=sys.stderr)
            return 2
        with _sigterm_stops():
            return _stream_can(BoardSim(cfg), args.can)
    if args.out:
        t0 = time.perf_counter()
        stats = write_capture(cfg, args.out)
        el = time.perf_counter() - t0
        logger.info("wrote %s (%d bytes, %d frames) and %s in %.2f s (%.0fx real time)", args.out,
                    stats["bytes_written"], stats["frames"], truth_path(args.out), el,
                    cfg.duration_s / max(el, 1e-9))
        print(f"{args.out}: {stats['bytes_written']} bytes, {stats['frames']} frames; truth in "
              f"{truth_path(args.out)}")
        return 0
    if args.pty:
        with _sigterm_stops():
            return _stream_pty(BoardSim(cfg))
    print("vimu-mav sim: one of --out, --pty, --can or --list is required", file=sys.stderr)
    return 2
