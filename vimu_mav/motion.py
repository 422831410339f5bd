"""Rigid-body truth motion for the board simulator: attitude, rates and accelerations that are exact
derivatives of each other.

Every scenario is built from a few smooth primitives of time with analytic first and second
derivatives:

* ``step``: a quintic minimum-jerk transition ``Δ·s(τ)``, ``s = 10τ³ − 15τ⁴ + 6τ⁵`` (C², rest at both ends);
* ``osc``: ``A·sin(2πf(t − t0) + φ)·w(t)`` with a C² window ``w`` (quintic ramps in and out).

Attitude is three such signals, the aerospace ZYX Euler angles (roll φ, pitch θ, yaw ψ), so
``q_nb = qz(ψ)·qy(θ)·qx(φ)`` is smooth even through θ = ±90° (only the inverse map is singular there);
the body rate FRD follows exactly from the Euler rates,

    p = φ̇ − ψ̇ sθ,   q = θ̇ cφ + ψ̇ sφ cθ,   r = −θ̇ sφ + ψ̇ cφ cθ,

and the angular acceleration is its analytic time derivative. Position NED is three more signals
(position, velocity, acceleration of the board's reference point). Gravity is +9.80665 m/s² down (NED z).
No I/O, no clock, deterministic for a seed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .rotations import quat_from_euler

G0 = 9.80665
GRAVITY_NED = np.array([0.0, 0.0, G0])

#: Scenario name -> description (``vimu-mav sim --list``).
SCENARIOS: dict[str, str] = {
    "static": "board at rest, slightly tilted (roll 1.5°, pitch -2°, yaw 40°)",
    "oscillation_z": "yaw oscillation ±45° at 0.5 Hz between rests of 3 s (paper Figs. 5 and 6)",
    "shuttle_x": "two fast oscillations along x (±0.15 m, 1.5 Hz, about 1.4 g) with rests between (Fig. 7)",
    "circle": "5 cm radius circle on a bench, 2 s per turn, attitude fixed, rests at both ends (Fig. 8)",
    "flight": "flight-like profile: rest, take-off, hover with small attitude changes, translations with "
              "tilts up to 30°, yaw turns, altitude changes, motor vibration, landing, rest (>= 20 s)",
    "hover": "position-hold flight: the flight profile without its translations (rest, take-off, hover with "
             "small attitude changes, yaw turns, altitude changes, motor vibration, landing, rest; >= 20 s)",
    "mag_cal": "calibration rotation covering all directions: level yaw turn, full roll, full pitch, "
               "yaw turn pitched 45°, yaw turn rolled 90°; rests at both ends (>= 20 s, 60 s advised)",
    "tumble": "large rotations with pitch through ±90° (110° amplitude), roll and yaw swings, for "
              "gimbal-lock tests",
}


# ------------------------------------------------------------------------------------------ primitives

def _smooth(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic minimum-jerk step s(τ) and its first two derivatives in τ, τ clipped to [0, 1]."""
    t = np.clip(tau, 0.0, 1.0)
    t2 = t * t
    s = t2 * t * (10.0 + t * (-15.0 + 6.0 * t))
    inside = (tau > 0.0) & (tau < 1.0)
    ds = np.where(inside, 30.0 * t2 * (1.0 - t) ** 2, 0.0)
    d2s = np.where(inside, 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t), 0.0)
    return s, ds, d2s


class Signal:
    """A scalar function of time as a constant plus ``step`` and ``osc`` terms (value, d/dt, d²/dt²)."""

    def __init__(self, const: float = 0.0) -> None:
        self.const = float(const)
        self._steps: list[tuple[float, float, float]] = []          # t0, t1, delta
        self._oscs: list[tuple[float, float, float, float, float, float]] = []  # t0, t1, ramp, A, f, phase
        self._arr: tuple[np.ndarray, np.ndarray] | None = None

    def step(self, t0: float, t1: float, delta: float) -> "Signal":
        if not t1 > t0:
            raise ValueError("step needs t1 > t0")
        self._steps.append((float(t0), float(t1), float(delta)))
        self._arr = None
        return self

    def osc(self, t0: float, t1: float, amp: float, freq_hz: float, phase: float = 0.0,
            ramp: float = 1.0) -> "Signal":
        """Windowed sinusoid on [t0, t1] (t1 may be inf), ramped in and out over ``ramp`` seconds."""
        ramp = min(ramp, 0.5 * (t1 - t0))
        if not ramp > 0:
            raise ValueError("osc needs t1 > t0")
        self._oscs.append((float(t0), float(t1), float(ramp), float(amp), float(freq_hz), float(phase)))
        self._arr = None
        return self

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self._arr is None:
            self._arr = (np.array(self._steps, dtype=float).reshape(-1, 3),
                         np.array(self._oscs, dtype=float).reshape(-1, 6))
        return self._arr

    def eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(value, first derivative, second derivative) at times ``t`` (1-D array, s)."""
        t = np.asarray(t, dtype=float)
        v = np.full(t.shape, self.const)
        d1 = np.zeros(t.shape)
        d2 = np.zeros(t.shape)
        if t.size == 0:
            return v, d1, d2
        lo, hi = float(t.min()), float(t.max())
        steps, oscs = self._arrays()
        if len(steps):
            done = steps[:, 1] <= lo
            v += steps[done, 2].sum()
            act = steps[(~done) & (steps[:, 0] < hi)]
            if len(act):
                T = act[:, 1] - act[:, 0]
                s, ds, d2s = _smooth((t[:, None] - act[:, 0]) / T)
                v += s @ act[:, 2]
                d1 += ds @ (act[:, 2] / T)
                d2 += d2s @ (act[:, 2] / (T * T))
        if len(oscs):
            act = oscs[(oscs[:, 0] < hi) & (oscs[:, 1] > lo)]
            if len(act):
                t0, t1, ramp, amp, f, ph = (act[:, i] for i in range(6))
                tt = t[:, None]
                w1, dw1, d2w1 = _smooth((tt - t0) / ramp)
                fin = np.isfinite(t1)
                w2, dw2, d2w2 = _smooth(np.where(fin, (tt - np.where(fin, t1, 0.0) + ramp) / ramp, -1.0))
                w = w1 - w2
                dw = (dw1 - dw2) / ramp
                d2w = (d2w1 - d2w2) / (ramp * ramp)
                om = 2.0 * math.pi * f
                arg = om * (tt - t0) + ph
                sn, cs = np.sin(arg), np.cos(arg)
                v += np.sum(amp * sn * w, axis=1)
                d1 += np.sum(amp * (om * cs * w + sn * dw), axis=1)
                d2 += np.sum(amp * (-om * om * sn * w + 2.0 * om * cs * dw + sn * d2w), axis=1)
        return v, d1, d2


@dataclass(frozen=True)
class MotionState:
    """Truth at times ``t_s`` (N,): attitude body→NED, body FRD rates, NED kinematics of the reference point."""

    t_s: np.ndarray
    q_nb: np.ndarray              # (N, 4)
    gyr_body_rads: np.ndarray     # (N, 3) ω, body FRD
    alpha_body_rads2: np.ndarray  # (N, 3) dω/dt, body FRD
    pos_ned_m: np.ndarray         # (N, 3)
    vel_ned_mps: np.ndarray       # (N, 3)
    acc_ned_mps2: np.ndarray      # (N, 3) kinematic acceleration (gravity not included)
    euler_rad: np.ndarray         # (N, 3) the generating roll, pitch, yaw (not wrapped)


class Motion:
    """A scenario: six signals (roll, pitch, yaw, north, east, down) evaluated on demand."""

    def __init__(self, name: str, roll: Signal, pitch: Signal, yaw: Signal, north: Signal, east: Signal,
                 down: Signal) -> None:
        self.name = name
        self.att = (roll, pitch, yaw)
        self.pos = (north, east, down)

    def eval(self, t_s: np.ndarray) -> MotionState:
        t = np.asarray(t_s, dtype=float).reshape(-1)
        (phi, dphi, ddphi), (th, dth, ddth), (psi, dpsi, ddpsi) = (s.eval(t) for s in self.att)
        sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(th), np.cos(th)
        p = dphi - dpsi * st
        q = dth * cf + dpsi * sf * ct
        r = -dth * sf + dpsi * cf * ct
        dp = ddphi - ddpsi * st - dpsi * dth * ct
        dq = (ddth * cf - dth * dphi * sf + ddpsi * sf * ct + dpsi * dphi * cf * ct
              - dpsi * dth * sf * st)
        dr = (-ddth * sf - dth * dphi * cf + ddpsi * cf * ct - dpsi * dphi * sf * ct
              - dpsi * dth * cf * st)
        pv = [s.eval(t) for s in self.pos]
        return MotionState(
            t_s=t,
            q_nb=quat_from_euler(phi, th, psi),
            gyr_body_rads=np.stack((p, q, r), axis=-1),
            alpha_body_rads2=np.stack((dp, dq, dr), axis=-1),
            pos_ned_m=np.stack([x[0] for x in pv], axis=-1),
            vel_ned_mps=np.stack([x[1] for x in pv], axis=-1),
            acc_ned_mps2=np.stack([x[2] for x in pv], axis=-1),
            euler_rad=np.stack((phi, th, psi), axis=-1),
        )


# ------------------------------------------------------------------------------------------ scenarios

def _deg(x: float) -> float:
    return math.radians(x)


def _need(duration_s: float, minimum: float, name: str) -> None:
    if not duration_s >= minimum:
        raise ValueError(f"scenario {name!r} needs a duration of at least {minimum:g} s, got {duration_s:g}")


def make_motion(name: str, duration_s: float, seed: int = 0) -> Motion:
    """Build scenario ``name`` (see :data:`SCENARIOS`) for ``duration_s`` seconds (inf allowed where the
    scenario is periodic: static, oscillation_z, circle, tumble)."""
    D = float(duration_s)
    sig = Signal
    if name == "static":
        return Motion(name, sig(_deg(1.5)), sig(_deg(-2.0)), sig(_deg(40.0)), sig(), sig(), sig())
    if name == "oscillation_z":
        _need(D, 8.0, name)
        yaw = sig(_deg(40.0)).osc(3.0, D - 3.0, _deg(45.0), 0.5, ramp=1.0)
        return Motion(name, sig(_deg(0.8)), sig(_deg(-0.5)), yaw, sig(), sig(), sig())
    if name == "shuttle_x":
        _need(D, 10.0, name)
        if not math.isfinite(D):
            raise ValueError("shuttle_x needs a finite duration")
        tb = min(4.0, (D - 7.0) / 2.0)
        north = sig().osc(2.0, 2.0 + tb, 0.15, 1.5, ramp=0.4).osc(5.0 + tb, 5.0 + 2 * tb, 0.15, 1.5, ramp=0.4)
        return Motion(name, sig(), sig(), sig(), north, sig(), sig())
    if name == "circle":
        _need(D, 10.0, name)
        r, f = 0.05, 0.5
        north = sig().osc(3.0, D - 3.0, r, f, phase=math.pi / 2, ramp=1.0)
        east = sig().osc(3.0, D - 3.0, r, f, phase=0.0, ramp=1.0)
        return Motion(name, sig(), sig(), sig(_deg(10.0)), north, east, sig())
    if name == "mag_cal":
        _need(D, 20.0, name)
        if not math.isfinite(D):
            raise ValueError("mag_cal needs a finite duration")
        u = (D - 6.0) / 7.0
        t = 3.0
        roll, pitch, yaw = sig(), sig(), sig()
        yaw.step(t, t + u, 2 * math.pi)                       # level yaw turn
        roll.step(t + u, t + 2 * u, 2 * math.pi)              # full roll
        pitch.step(t + 2 * u, t + 3 * u, 2 * math.pi)         # full pitch (through ±90°)
        t += 3 * u
        for ax, ang in ((pitch, 45.0), (roll, 90.0)):         # yaw turns pitched up, then on the side
            ax.step(t, t + 0.25 * u, _deg(ang))
            yaw.step(t + 0.25 * u, t + 1.75 * u, 2 * math.pi)
            ax.step(t + 1.75 * u, t + 2 * u, -_deg(ang))
            t += 2 * u
        return Motion(name, roll, pitch, yaw, sig(), sig(), sig())
    if name == "tumble":
        _need(D, 10.0, name)
        pitch = sig().osc(2.0, D - 2.0, _deg(110.0), 0.1, ramp=1.5)
        roll = sig().osc(2.0, D - 2.0, _deg(60.0), 0.13, phase=0.5, ramp=1.5)
        yaw = sig(_deg(20.0)).osc(2.0, D - 2.0, _deg(90.0), 0.07, phase=1.0, ramp=1.5)
        return Motion(name, roll, pitch, yaw, sig(), sig(), sig())
    if name in ("flight", "hover"):
        return _flight(D, seed, translate=name == "flight")
    raise ValueError(f"unknown scenario {name!r}; accepted: {', '.join(SCENARIOS)}")


def _flight(D: float, seed: int, translate: bool = True) -> Motion:
    """Flight-like profile: rests, take-off, a seeded sequence of manoeuvres, landing, vibration; without
    ``translate`` the sequence has no translations (``hover``: a position hold, the vehicle stays above
    its take-off point)."""
    name = "flight" if translate else "hover"
    _need(D, 20.0, name)
    if not math.isfinite(D):
        raise ValueError(f"{name} needs a finite duration")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x6F11])
    roll, pitch, yaw = Signal(), Signal(), Signal(_deg(rng.uniform(0, 360)))
    north, east, down = Signal(), Signal(), Signal()
    rest = 3.0
    climb = min(4.0, (D - 2 * rest) / 4)
    h = 3.0
    down.step(rest, rest + climb, -h)
    t_land0 = D - rest - climb
    down.step(t_land0, D - rest, h)
    t = rest + climb + 1.0
    end = t_land0 - 1.0
    psi = yaw.const
    # motor vibration: about 0.4 m/s² along z at 85 Hz, 0.02° roll/pitch at 45/52 Hz while airborne
    a_vib, f_vib = 0.4, 85.0
    down.osc(rest + 0.2, D - rest - 0.2, a_vib / (2 * math.pi * f_vib) ** 2, f_vib, ramp=0.5)
    roll.osc(rest + 0.2, D - rest - 0.2, _deg(0.02), 45.0, ramp=0.5)
    pitch.osc(rest + 0.2, D - rest - 0.2, _deg(0.02), 52.0, phase=1.0, ramp=0.5)
    kinds = (("hover", "translate", "turn", "translate", "altitude", "hover", "translate", "turn") if translate
             else ("hover", "turn", "altitude", "hover", "turn"))
    i = 0
    while True:
        kind = kinds[i % len(kinds)]
        i += 1
        if kind == "hover":
            T = rng.uniform(2.0, 4.0)
            if t + T > end:
                break
            roll.osc(t, t + T, _deg(rng.uniform(1.0, 3.0)), rng.uniform(0.3, 0.8), ramp=0.5)
            pitch.osc(t, t + T, _deg(rng.uniform(1.0, 3.0)), rng.uniform(0.3, 0.8), phase=1.3, ramp=0.5)
        elif kind == "translate":
            T = rng.uniform(3.0, 6.0)
            if t + T > end:
                break
            tilt = _deg(rng.uniform(10.0, 30.0))
            # peak acceleration of a quintic step of length L over T is 10/sqrt(3)·L/T²
            a_pk = G0 * math.tan(tilt)
            L = a_pk * T * T / (10.0 / math.sqrt(3.0))
            head = rng.uniform(0, 2 * math.pi)
            north.step(t, t + T, L * math.cos(head))
            east.step(t, t + T, L * math.sin(head))
            rel = head - psi
            # tilt into the acceleration during the first half and against it in the second half
            fwd, right = math.cos(rel), math.sin(rel)
            half = T / 2
            for sgn, t0 in ((1.0, t), (-1.0, t + half)):
                pitch.step(t0, t0 + half / 2, -sgn * tilt * fwd).step(t0 + half / 2, t0 + half, sgn * tilt * fwd)
                roll.step(t0, t0 + half / 2, sgn * tilt * right).step(t0 + half / 2, t0 + half, -sgn * tilt * right)
        elif kind == "turn":
            T = rng.uniform(3.0, 5.0)
            if t + T > end:
                break
            d = _deg(rng.choice([-180.0, -90.0, 90.0, 135.0]))
            yaw.step(t, t + T, d)
            psi += d
        else:  # altitude
            T = rng.uniform(2.5, 4.0)
            if t + T > end:
                break
            dz = rng.uniform(-1.5, 1.5)
            if h - dz < 1.0:
                dz = -dz
            down.step(t, t + T, dz)
            h -= dz
        t += T + rng.uniform(0.3, 1.0)
    if h != 3.0:   # land from the current height
        down._steps[1] = (t_land0, D - rest, h)
        down._arr = None
    return Motion(name, roll, pitch, yaw, north, east, down)
