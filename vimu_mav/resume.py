"""What a restarted service takes over from the process before it: the gyro bias estimates.

systemd restarts the service where it crashed or its loop hung, in the air as well
(``systemd/vimu-mav.service``). The board and its IMUs ran on, so the chips' turn-on biases are still
the ones the old process had learned. A new process without them learns them only through the
inclination corrections, which is slow in motion: in hover, 20–30 s after a restart, 4.2° against 0.5°
from boot (``bench/service_restart.py``).

So the service saves the gyro bias estimates of its estimators (the one on the virtual IMU and each IMU's
lane, body FRD) every ``[service] resume_period_s`` and when it stops (``service.save_resume``: atomically).
A new process takes them over (:meth:`vimu_mav.pipeline.Pipeline.resume`) only under three conditions: the
board's boot_id is the one they were learned under (the board was not reset, so the chips kept their
power); the mountings are the same (the biases are in their body frame); and the file is no older than
``resume_max_age_s``. The bias covariance comes with them. The stationary alignment on the ground replaces
them as it replaces any bias. The state is also recorded at the head of the tlog, so a replay of the
session starts from it.

The format is little-endian binary (:data:`HEAD`, then :data:`LANE` per IMU), 128 bytes at most, so a
tlog's TUNNEL message carries it whole.
"""
from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

Vec3 = tuple[float, float, float]

#: magic, version, boot_id, mountings CRC-32, IMU count; the estimator's bias and its variance per axis
HEAD = struct.Struct("<4sBHIB3f3f")
#: per IMU: lane present (0/1), its bias
LANE = struct.Struct("<B3f")
MAGIC = b"VIMR"
VERSION = 1
MAX_IMUS = (128 - HEAD.size) // LANE.size


def mounts_crc(mounts: Sequence) -> int:
    """CRC-32 of the mountings' rotations and lever arms (``align.MountConfig``): the frame the body-frame
    biases are in."""
    text = repr([(m.R_bs, m.lever_arm_m) for m in mounts])
    return zlib.crc32(text.encode())


@dataclass(frozen=True)
class ResumeState:
    """Gyro bias estimates (body FRD, rad/s) learned under one board boot.

    ``estimator_bias_rads`` and ``bias_var_rad2s2`` (its variance per axis, rad²/s²) are the estimator's
    on the virtual IMU; ``lane_bias_rads`` one entry per IMU slot, None where no lane runs."""

    boot_id: int
    mounts_crc: int
    estimator_bias_rads: Vec3
    bias_var_rad2s2: Vec3
    lane_bias_rads: tuple[Vec3 | None, ...] = ()

    def __post_init__(self) -> None:
        if not 0 <= self.boot_id <= 0xFFFF:
            raise ValueError(f"boot_id {self.boot_id} is not a u16")
        if len(self.lane_bias_rads) > MAX_IMUS:
            raise ValueError(f"{len(self.lane_bias_rads)} IMUs: at most {MAX_IMUS} fit")
        vals = list(self.estimator_bias_rads) + list(self.bias_var_rad2s2) + [
            x for b in self.lane_bias_rads if b is not None for x in b]
        if not all(math.isfinite(x) for x in vals) or min(self.bias_var_rad2s2) < 0.0:
            raise ValueError("biases must be finite and variances finite and non-negative")

    def to_bytes(self) -> bytes:
        out = [HEAD.pack(MAGIC, VERSION, self.boot_id, self.mounts_crc & 0xFFFFFFFF, len(self.lane_bias_rads),
                         *self.estimator_bias_rads, *self.bias_var_rad2s2)]
        for b in self.lane_bias_rads:
            out.append(LANE.pack(0, 0.0, 0.0, 0.0) if b is None else LANE.pack(1, *b))
        return b"".join(out)

    @classmethod
    def from_bytes(cls, data: bytes) -> ResumeState:
        """The inverse of :meth:`to_bytes`; ValueError naming what is wrong."""
        if len(data) < HEAD.size:
            raise ValueError(f"{len(data)} bytes, shorter than the {HEAD.size}-byte head")
        magic, version, boot_id, crc, n, *f = HEAD.unpack_from(data)
        if magic != MAGIC:
            raise ValueError(f"not a resume state (magic {magic!r})")
        if version != VERSION:
            raise ValueError(f"format version {version}, this build reads {VERSION}")
        if len(data) != HEAD.size + n * LANE.size:
            raise ValueError(f"{len(data)} bytes for {n} IMUs, expected {HEAD.size + n * LANE.size}")
        lanes: list[Vec3 | None] = []
        for k in range(n):
            present, x, y, z = LANE.unpack_from(data, HEAD.size + k * LANE.size)
            lanes.append((x, y, z) if present else None)
        return cls(boot_id, crc, (f[0], f[1], f[2]), (f[3], f[4], f[5]), tuple(lanes))
