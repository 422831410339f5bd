"""Two IMUs that disagree: which one is at fault (part of :class:`vimu_mav.fusion.VirtualImu`).

With two IMUs a disagreement can be detected but not attributed from the residual alone (issue 6). The
reference checks start at its onset: at rest |ω| ≈ 0 and |f| ≈ g; in motion each IMU's gyro propagates
gravity's direction (against its own accelerometer, from a calm anchor) and the magnetic field's (against
the pair's mean field, within the error bound :class:`vimu_mav.magref.MagRefMonitor` measures), and each
accelerometer's NED linear acceleration since the onset is scored against what the fused one looked like
before. Only credible evidence attributes, and it must persist ``attr_persist_s``. Unresolved, one IMU is
held alone (the output flagged degraded, the two never averaged) and attribution goes on.

:class:`TwoImuAttribution` is a mixin of VirtualImu: its methods and state are VirtualImu's, kept in this
module by subject as PX4 keeps the methods of its ``Ekf`` class in ekf.cpp, covariance.cpp,
mag_fusion.cpp and more. Its state is initialised by :meth:`TwoImuAttribution._init_attribution`.
"""
from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Sequence

from .imustate import (EXCLUDED, G0_MPS2, HARD_BUT_I2C, HARD_REASONS, HEALTHY, R_CALIBRATION, R_CHIP_ERROR,
                       R_DISAGREE_ACC, R_DISAGREE_GYR, R_I2C_ERRORS, R_NOISE, R_REFERENCE, R_SATURATION, R_STUCK,
                       R_TIMEOUT, R_NO_VALUE_EVIDENCE, R_UNRESOLVED, SUSPECT, ImuState, no_value_evidence)
from .samples import FaultReason, Health, Quat
from .stepcheck import StepHistory
from .vecmath import norm3, propagate_dir, unit3

# the BNO055's output resolution (1 LSB: 1 mg as 0.01 m/s²; 1/16 °/s): the step test's variance floor
ACC_LSB_MPS2 = 0.01
GYR_LSB_RADS = math.radians(1.0 / 16.0)

if TYPE_CHECKING:
    from .fusion import FusionParams

log = logging.getLogger("vimu_mav.fusion")


def _along(gs: Sequence[Sequence[float] | None], rs: Sequence[Sequence[float] | None]
           ) -> tuple[list[float], float]:
    """Two IMUs' propagated directions ``gs`` against their references ``rs`` (unit vectors, body FRD):
    the distances |(g_k − r_k)·d̂| along their disagreement d̂ = (g_1 − g_0)/|g_1 − g_0|, the only
    component that tells the two apart, and the mean remainder across it (rad), an error the two share
    (a linear acceleration in the accelerometers, a common gyro bias since the anchor)."""
    g0, g1 = gs
    r0, r1 = rs
    if g0 is None or g1 is None or r0 is None or r1 is None:
        return [math.inf, math.inf], math.inf
    d = unit3([g1[0] - g0[0], g1[1] - g0[1], g1[2] - g0[2]])
    if d is None:
        return [0.0, 0.0], 0.0
    out, across = [], 0.0
    for g, r in ((g0, r0), (g1, r1)):
        ex, ey, ez = g[0] - r[0], g[1] - r[1], g[2] - r[2]
        a = ex * d[0] + ey * d[1] + ez * d[2]
        out.append(abs(a))
        across += 0.5 * math.sqrt(max(0.0, ex * ex + ey * ey + ez * ez - a * a))
    return out, across


def _pair_key(a: ImuState, b: ImuState) -> tuple[int, int, bool, bool]:
    """Which two IMUs, and whether each one's magnetometer is out of the pair's mean field."""
    return a.k, b.k, a.mag_excl or a.mag is None, b.mag_excl or b.mag is None


class TwoImuAttribution:
    """The two-IMU attribution and the unresolved hold of :class:`vimu_mav.fusion.VirtualImu` (a mixin)."""

    params: FusionParams
    _imus: list[ImuState]
    _any_mag_new: bool

    def _init_attribution(self) -> None:
        """The attribution's state, set by ``VirtualImu.__init__``."""
        self._held: int | None = None  # unresolved two-IMU disagreement: the IMU held alone
        self._wait_t0: int | None = None  # unresolved, waiting for evidence before holding one (µs)
        self._tentative = 0               # the IMU used alone meanwhile
        self._wait_ev = 0.0               # integrated statistic difference over the wait (rad·s)
        self._obs_early = False           # observers started by the slow gyro statistic, before any gate held excess
        self._unres_kind = 0
        # (the last IMU in use, a challenger back from a timeout or I²C errors)
        self._chal: tuple[int, int] | None = None
        self._held_ignore = 0                       # evidence bits the held split's attribution leaves out
        self._obs_on = False
        self._obs_g: list[float] | None = None
        self._obs_T = 0.0
        self._obs_rot = 0.0            # rotation (rad) since the observers started (and of their field's start)
        self._obs_a_anchored = False   # gravity observers seeded at a calm epoch
        self._calm_s = 0.0             # how long every IMU's low-passed |f| has been within attr_calm_mps2 of g
        self._obs_calm_s = 0.0         # the same for the observed pair, s
        self._attr_cand = -1           # IMU designated by the last reference checks
        self._attr_cand_s = 0.0
        self._obs_q: list[float] | None = None
        self._attr_bits = R_REFERENCE
        # the virtual IMU's linear acceleration R_nb·f + g (NED, m/s²) by the attitude reference, low-passed
        # over attr_lin_lp_s, and its mean square per NED axis over attr_lin_var_tau_s (m²/s⁴; the plain
        # mean of the first updates until they span it), while no disagreement is observed: what a common
        # linear acceleration looks like, for the hold of an accelerometer split (before the first
        # update: 0.3 m/s² on every axis, attr_min_acc_mps2's scale)
        self._lin_lp: list[float] | None = None
        self._lin_var = [0.09, 0.09, 0.09]
        self._lin_n = 0
        # the field observers' anchor (_track_field): the two IMUs in use, their mean field direction
        # (unit, body FRD) low-passed, when it was last carried and last blended (µs), readings blended,
        # the rotation (rad) from its readings to now, weighted as they are
        self._fa: list[float] | None = None
        self._fa_key: tuple[int, int, bool, bool] | None = None
        self._fa_t = 0
        self._fa_tb = 0
        self._fa_n = 0
        self._fa_rot = 0.0
        # every IMU's aligned samples of the last seconds, for the step test of a split's hold
        # (_step_scores), and that test's last result, by (epoch, pair, kind)
        p = self.params
        self._steps = (StepHistory(p.attr_step_fit_s + p.attr_step_search_s + 0.1)
                       if p.attr_hold_step_ratio > 0.0 else None)
        self._step_key: tuple[int, int, int, int] | None = None
        self._step_val: list[float] | None = None

    def _track_linear_acc(self, q: Quat) -> None:
        """Low-pass the fused linear acceleration R_nb·f + g (NED) and its mean square per axis."""
        p = self.params
        w, x, y, z = q
        f = self._f
        fx, fy, fz = f[3], f[4], f[5]
        xx, yy, zz = x * x, y * y, z * z
        xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
        cn = (1.0 - 2.0 * (yy + zz)) * fx + 2.0 * ((xy - wz) * fy + (xz + wy) * fz)
        ce = (1.0 - 2.0 * (xx + zz)) * fy + 2.0 * ((xy + wz) * fx + (yz - wx) * fz)
        cd = (1.0 - 2.0 * (xx + yy)) * fz + 2.0 * ((xz - wy) * fx + (yz + wx) * fy) + G0_MPS2
        lp = self._lin_lp
        if lp is None:
            self._lin_lp = [cn, ce, cd]
            return
        dt = self._dt
        kl = dt / (p.attr_lin_lp_s + dt)
        n = self._lin_n = self._lin_n + 1
        kv = max(dt / (p.attr_lin_var_tau_s + dt), 1.0 / n)
        v = self._lin_var
        ln = lp[0] + kl * (cn - lp[0])
        le = lp[1] + kl * (ce - lp[1])
        ld = lp[2] + kl * (cd - lp[2])
        lp[0], lp[1], lp[2] = ln, le, ld
        v[0] += kv * (ln * ln - v[0])
        v[1] += kv * (le * le - v[1])
        v[2] += kv * (ld * ld - v[2])

    def _disagreement(self, dt: float, t: int) -> None:
        p = self.params
        used = [im for im in self._imus if im.present and im.state != EXCLUDED]
        h = p.persist_s
        if self._held is not None:
            self._unresolved_step(dt, t)
            return
        if len(used) <= 2 and self.n > len(used) and self._skipped():
            # a split epoch: nothing is decided; the observers propagate on the absent IMU's last
            # sample (zero-order hold)
            live = [im for im in self._imus if im.state != EXCLUDED]
            if self._obs_on and len(live) == 2:
                self._step_observers(dt, live)
            return
        if self._n_out and self._fallback is None and p.timeout_challenge and self._challenge(dt, t):
            return
        if len(used) >= 3:
            fired = [im for im in used if im.S_g > h or im.S_a > h]
            if fired:
                bad = max(fired, key=lambda im: max(im.e_g, im.e_a))
                self._exclude(bad, t, self._gate_bits_fired(bad))
            self._obs_on = False
            self._wait_t0 = None
            return
        if len(used) != 2:
            self._obs_on = False
            self._wait_t0 = None
            return
        a, b = used
        onset = a.S_g > 0.0 or a.S_a > 0.0
        early = p.attr_slow_start > 0.0
        if early:
            # a slowly growing gyro disagreement (a ramp): the observers start once the slow statistic
            # passes attr_slow_start, before its gate holds excess, so that the references have
            # separated when it fires (they stop below 3/4 of it)
            es = a.e_slow
            onset = onset or es > p.attr_slow_start or (self._obs_on and es > 0.75 * p.attr_slow_start)
        if onset and not self._obs_on:
            self._start_observers(used)
            self._obs_early = not (a.S_g > 0.0 or a.S_a > 0.0)
        elif not onset and self._obs_on:
            self._obs_on = False
        if self._obs_on:
            self._step_observers(dt, used)
        if not (a.S_g > h or a.S_a > h):
            self._wait_t0 = None
            if early and self._obs_on and a.S_g > 0.0 and a.e_slow >= 1.0:
                # the slow gyro statistic above its threshold, its excess not yet persistent: its
                # tau_slow_s low-pass is persistence already, so the references alone (credible, for
                # attr_persist_s; no soft evidence) may attribute now
                self._attr_bits = R_REFERENCE
                culprit = self._attribute(used, R_DISAGREE_GYR, soft=False)
                if culprit is not None:
                    self._exclude(culprit, t, R_DISAGREE_GYR | self._attr_bits)
                    self._obs_on = False
            return
        kind = self._gate_bits_fired(a)
        self._attr_bits = R_REFERENCE
        culprit = self._attribute(used, kind)
        if culprit is not None:
            self._wait_t0 = None
            self._exclude(culprit, t, kind | self._attr_bits)
            self._obs_on = False
            return
        # unresolved: which one to hold alone? Without evidence for either, the decision (an exclusion)
        # waits up to attr_hold_wait_s: meanwhile the favoured one is used alone, tentatively (flagged
        # degraded, never averaged), and the choice is made again at the end with the evidence then
        if self._wait_t0 is None:
            self._wait_t0 = t
            self._wait_ev = 0.0
            self._tentative = self._choose_held(used, kind).k
        if (t - self._wait_t0) * 1e-6 < p.attr_hold_wait_s and not self._choice_supported(used, kind, dt):
            return
        held = self._choose_held(used, kind)
        self._wait_t0 = None
        other = b if held is a else a
        self._held = held.k
        self._held_ignore = 0
        self._unres_kind = kind
        held.reasons |= kind | R_UNRESOLVED
        if held.state != SUSPECT:
            self._set_state(held, SUSPECT, t, held.reasons, "disagreement unresolved: held alone")
        self._exclude(other, t, kind | R_UNRESOLVED)

    @staticmethod
    def _challenger_seen(im: ImuState) -> bool:
        """An IMU excluded for a timeout or I²C errors alone (``R_NO_VALUE_EVIDENCE``: no evidence against
        its values) that delivers a reading with no per-sensor evidence against it now but, perhaps, its
        bus still failing reads (those are flagged and never reach the gates): the challenge may watch
        it, so that its observers start at the disagreement's onset."""
        return (im.state == EXCLUDED and no_value_evidence(im.excl_reasons) and im.present
                and not im.reasons & HARD_BUT_I2C and not im.saturated)

    @classmethod
    def _challenger_ok(cls, im: ImuState) -> bool:
        """:meth:`_challenger_seen`, and its bus has recovered too: it may take over."""
        return cls._challenger_seen(im) and not im.reasons & R_I2C_ERRORS

    def _challenger_for(self, last: ImuState) -> ImuState | None:
        """An IMU back from a timeout or I²C errors alone that could take over from ``last``, the last one
        in use: no per-sensor evidence against it (noise, a frozen reading included)."""
        p = self.params
        if not p.timeout_challenge or self._fallback is not None or self._held is not None:
            return None
        if any(o is not last and o.state != EXCLUDED for o in self._imus):
            return None
        for im in self._imus:
            if im is not last and self._challenger_ok(im) and im.noise_s == 0.0 \
                    and im.stuck_n < p.stuck_min_samples:
                return im
        return None

    def _restore_challenger(self, t: int, last: ImuState) -> None:
        """After ``last``, the last IMU in use, was excluded for per-sensor evidence: an IMU back from a
        timeout or I²C errors alone with no evidence against it (:meth:`_challenger_for`) takes over."""
        cand = self._challenger_for(last)
        if cand is not None:
            self._chal = None
            self._clear_unresolved(t, cand)

    def _challenge_onset(self, im: ImuState) -> bool:
        """The challenger's gates against the last IMU hold excess, or (a slowly growing gyro
        disagreement) its slow statistic passed ``attr_slow_start`` (3/4 of it once the observers run)."""
        if im.S_g > 0.0 or im.S_a > 0.0:
            return True
        lvl = self.params.attr_slow_start
        return lvl > 0.0 and im.e_slow > (0.75 * lvl if self._chal is not None else lvl)

    def _challenge(self, dt: float, t: int) -> bool:
        """An IMU back from a timeout or I²C errors, disagreeing with the last IMU in use: a two-IMU
        disagreement like any.

        The last IMU in use is never excluded for evidence, and a re-admission needs agreement with it:
        a fault on it while another IMU was out for a timeout held the faulty one for the whole
        re-admission period (bench/fault_combos.py --seed 1 --cases 40, case 38: 19.4° RMS against 0.7°
        for the other IMU alone, until 28 s). An IMU excluded for a timeout or I²C errors alone
        (``R_NO_VALUE_EVIDENCE``; an I²C burst on one IMU, then a ramp on the other before the first was
        re-admitted, was followed to 9° in bench/fault_combos.py --seed 7, case 8) carries no evidence
        against its values; once it delivers again its gates against the last IMU (``S_g``, ``S_a``;
        the slow gyro statistic from ``attr_slow_start``) start the observers on the pair, and the
        reference checks attribute as :meth:`_disagreement` does (at ``persist_s``; a slow split from
        the slow statistic's threshold, on the references alone): the last IMU at fault is excluded and
        the challenger restored (the lane switch follows the exclusion); the challenger at fault keeps
        its exclusion with that evidence; unresolved, one is held alone (:meth:`_choose_held`), the
        output flagged degraded, and :meth:`_unresolved_step` goes on attributing. Returns whether the
        epoch was the challenge's."""
        imus = self._imus
        live = [im for im in imus if im.state != EXCLUDED]
        if len(live) != 1:
            if self._chal is not None:
                self._chal = None
                self._obs_on = False
            return False
        last = live[0]
        if self._chal is not None:
            k_last, k_cand = self._chal
            cand = imus[k_cand]
            if k_last != last.k or cand.state != EXCLUDED or not no_value_evidence(cand.excl_reasons):
                self._chal = None
                self._obs_on = False
                return False
            pair = [last, cand]
            if not (last.present and cand.present):
                if (last.reasons | cand.reasons) & R_TIMEOUT or not (last.present or cand.present):
                    self._chal = None
                    self._obs_on = False
                else:
                    self._step_observers(dt, pair)   # a skipped sample: zero-order hold, as _skipped
                return True
            if not self._challenger_seen(cand) or not self._challenge_onset(cand):
                self._chal = None                    # agreement (or evidence against it): over
                self._obs_on = False
                return True
            self._step_observers(dt, pair)
        else:
            if not last.present:
                return False
            cand = None
            for im in imus:
                if im is not last and self._challenger_seen(im) and self._challenge_onset(im):
                    cand = im
                    break
            if cand is None:
                return False
            pair = [last, cand]
            self._start_observers(pair)
            self._obs_early = not (cand.S_g > 0.0 or cand.S_a > 0.0)
            self._chal = (last.k, cand.k)
            log.info("t=%.3f s IMU%d, back from %s, disagrees with IMU%d, the last in use: attributing",
                     t * 1e-6, cand.k + 1, "a timeout" if cand.excl_reasons & R_TIMEOUT else "I2C errors",
                     last.k + 1)
        if not self._challenger_ok(cand):
            # its bus still fails reads (the I²C burst that excluded it has not leaked away): observed from
            # the onset, decided once it could take over (restored with its reads failing, it was excluded
            # again for them at once, with no IMU left in use)
            return True
        p = self.params
        self._attr_bits = R_REFERENCE
        if not (cand.S_g > p.persist_s or cand.S_a > p.persist_s):
            if p.attr_slow_start > 0.0 and cand.S_g > 0.0 and cand.e_slow >= 1.0:
                # as _disagreement: the slow statistic's low-pass is persistence already
                culprit = self._attribute(pair, R_DISAGREE_GYR, soft=False)
                if culprit is not None:
                    self._challenge_decided(t, pair, culprit, R_DISAGREE_GYR)
            return True
        kind = self._gate_bits_fired(cand)
        # (the I²C errors the challenger was out for are no evidence against its values: the failed reads
        # never reach the gates; counted, they blamed a challenger whose burst was leaking away for the last
        # IMU's gyro step, flight seed 3, tests/test_availability.py)
        self._challenge_decided(t, pair, self._attribute(pair, kind, ignore=R_I2C_ERRORS), kind)
        return True

    def _challenge_decided(self, t: int, pair: list[ImuState], culprit: ImuState | None, kind: int) -> None:
        """The challenge's outcome (:meth:`_challenge`): ``culprit`` of ``pair`` = (last, challenger), or
        None (unresolved)."""
        last, cand = pair
        self._chal = None
        if culprit is last:
            self._obs_on = False
            self._exclude(last, t, kind | self._attr_bits)
            self._clear_unresolved(t, cand)
        elif culprit is cand:
            self._obs_on = False
            cand.excl_reasons = (cand.excl_reasons & R_NO_VALUE_EVIDENCE) | kind | self._attr_bits
            cand.reasons = cand.excl_reasons & ~R_NO_VALUE_EVIDENCE
            cand.clean_s = 0.0
            self._emit(cand, t, EXCLUDED, EXCLUDED, cand.excl_reasons, "fault attributed")
        else:
            # unresolved: one is held alone, chosen as in any two-IMU split (_choose_held: the evidence so
            # far), the output flagged degraded; the observers go on (_unresolved_step). Holding the last
            # IMU always was worse on average (bench/timeout_challenge.py --duration 30, flight: a ramp on
            # the last IMU 2.50° RMS against 1.43°, on the challenger 0.84° against 1.17°)
            held = self._choose_held(pair, kind)
            self._held = held.k
            self._held_ignore = R_I2C_ERRORS             # (as the decision's, above)
            self._unres_kind = kind
            why = "disagreement unresolved: held alone"
            if held is cand:
                self._exclude(last, t, kind | R_UNRESOLVED)
                self._held = cand.k                   # (the exclusion reset it)
                self._restore(cand, t, SUSPECT, kind | R_UNRESOLVED, why)
            else:
                cand.excl_reasons = (cand.excl_reasons & R_NO_VALUE_EVIDENCE) | kind | R_UNRESOLVED
                cand.reasons = cand.excl_reasons & ~R_NO_VALUE_EVIDENCE
                cand.clean_s = 0.0
                self._emit(cand, t, EXCLUDED, EXCLUDED, cand.excl_reasons, "disagreement unresolved")
                last.reasons |= kind | R_UNRESOLVED
                self._set_state(last, SUSPECT, t, last.reasons, why)

    def _gate_bits_fired(self, im: ImuState) -> int:
        h = self.params.persist_s
        r = 0
        if im.S_g > h:
            r |= R_DISAGREE_GYR
        if im.S_a > h:
            r |= R_DISAGREE_ACC
        return r

    def _skipped(self) -> bool:
        """A split epoch: an IMU in use (not excluded, no hold) has no sample in it but is not silent (no
        TIMEOUT), while another has one. At 2 × 400 Hz about 1 % of the epochs are split (a bus stall or
        clock stretch puts the two reads more than ``max_skew_frac`` of the 2.5 ms period apart; at
        100 Hz the same stall fits in half a period); such an epoch is no evidence either way, so the
        consistency gates, attribution, observers and timers hold instead of restarting."""
        if self._held is not None:
            return False
        present = absent = False
        for im in self._imus:
            if im.state == EXCLUDED:
                continue
            if im.present:
                present = True
            elif not im.reasons & R_TIMEOUT:
                absent = True
        return present and absent

    def _reference_gravity(self) -> list[float] | None:
        """Specific force predicted by the attitude reference, body FRD (m/s²), if recent."""
        q = self._ref_q
        if q is None or self._ref_t is None or self._t_last is None or \
                (self._t_last - self._ref_t) * 1e-6 > self.params.reference_max_age_s:
            return None
        w, x, y, z = q
        # R_nb^T (0, 0, -g): third row of R_nb times -g
        return [-G0_MPS2 * 2.0 * (x * z - w * y), -G0_MPS2 * 2.0 * (y * z + w * x),
                -G0_MPS2 * (1.0 - 2.0 * (x * x + y * y))]

    def _field_now(self, pair: list[ImuState]) -> list[float] | None:
        """The pair's mean field direction (unit, body FRD) at this epoch: each magnetometer's newest
        reading (up to a mag period old, 50 ms at 20 Hz) carried forward by the pair's mean gyro over its
        age, dv/dt = −ω × v; at 0.5 rad/s an old reading would otherwise stand 1.4° behind."""
        mags = [im for im in pair if im.mag is not None and not im.mag_excl]
        if not mags:
            return None
        n = len(pair)
        wx = sum(im.y[0] for im in pair) / n
        wy = sum(im.y[1] for im in pair) / n
        wz = sum(im.y[2] for im in pair) / n
        t = self._t_last or 0
        acc = [0.0, 0.0, 0.0]
        for im in mags:
            m = im.mag
            u = unit3([m[0], m[1], m[2]])
            if u is None:
                continue
            age = (t - im.mag_t) * 1e-6
            if age > 0.0:
                propagate_dir(u, wx, wy, wz, age)
            acc[0] += u[0]
            acc[1] += u[1]
            acc[2] += u[2]
        return unit3(acc)

    def _track_field(self, a: ImuState, b: ImuState, t: int) -> None:
        """The field observers' anchor: the two IMUs' mean field direction (:meth:`_field_now`), carried by
        their mean gyro each epoch and blended at each new magnetometer reading over
        ``attr_field_anchor_tau_s`` (the plain mean of the readings since a restart until they span it;
        restarted when the pair or a magnetometer's use changes, or after 0.1 s untracked). One reading's
        noise is common to both observers, and against the disagreement it can make the faulty IMU's
        term the smaller (flight seed 20, 5 °/s step: the healthy IMU's term 0.015–0.02 rad from the
        onset on, whichever IMU stepped)."""
        key = _pair_key(a, b)
        v = self._fa
        gap = (t - self._fa_t) * 1e-6
        self._fa_t = t
        if v is not None and (key != self._fa_key or gap > 0.1):
            v = None
        if v is not None:
            ya, yb = a.y, b.y
            wx, wy, wz = 0.5 * (ya[0] + yb[0]), 0.5 * (ya[1] + yb[1]), 0.5 * (ya[2] + yb[2])
            propagate_dir(v, wx, wy, wz, gap)
            self._fa_rot += gap * math.sqrt(wx * wx + wy * wy + wz * wz)
            if not self._any_mag_new:
                return
        um = self._field_now([a, b])
        if um is None:
            self._fa = None
            return
        if v is None:
            self._fa, self._fa_key, self._fa_tb, self._fa_n, self._fa_rot = list(um), key, t, 1, 0.0
            return
        dtb = (t - self._fa_tb) * 1e-6
        self._fa_tb = t
        self._fa_n += 1
        k = max(dtb / (self.params.attr_field_anchor_tau_s + dtb), 1.0 / self._fa_n)
        self._fa_rot *= 1.0 - k
        x, y, z = v[0] + k * (um[0] - v[0]), v[1] + k * (um[1] - v[1]), v[2] + k * (um[2] - v[2])
        n = math.sqrt(x * x + y * y + z * z)
        v[0], v[1], v[2] = x / n, y / n, z / n

    def _field_anchor(self, pair: list[ImuState]) -> tuple[list[float] | None, float]:
        """Where the field observers start, and the rotation (rad) its readings were carried over, which
        the reference's error bound counts (:meth:`_mag_budget`): the tracked anchor when it is this pair's
        and current and the field is trusted, else the pair's mean field now (an untrusted field's error
        per radian of rotation is taken as 1, and the tracked one's rotation would then take most of the
        bound)."""
        fa = self._fa
        if fa is not None and self._fa_t == self._t_last and self._mref.trusted and len(pair) == 2 \
                and self._fa_key == _pair_key(pair[0], pair[1]):
            return list(fa), self._fa_rot
        return self._field_now(pair), 0.0

    def _start_observers(self, pair: list[ImuState]) -> None:
        g_ref = self._reference_gravity()
        ga = g_ref if g_ref is not None else self._f[3:6]
        # each IMU's gyro observers start from its own specific force direction (what it is compared
        # with: a healthy IMU is self-consistent whatever the other's accelerometer does) and the
        # pair's mean field direction; the
        # gravity direction is a reference only from a calm epoch on (else it holds the linear
        # acceleration of the onset, common to both and mistaken for a gyro error): re-anchored later
        um, rot0 = self._field_anchor(pair)
        for im in pair:
            # gyro channels from the sample; specific force from its gyro-carried low-pass (one sample's
            # direction carries the vibration through the lever arm, a plain low-pass lags the rotation)
            im.lp_y = im.y[0:3] + (im.lp_a if im.lp_a is not None else im.y[3:6])
        self._obs_calm_s = self._calm_s            # calm before the onset counts
        self._obs_a_anchored = self._calm_held()
        for im in pair:
            im.obs_a = unit3(im.lp_y[3:6])
            im.obs_a_lp = None if im.obs_a is None else list(im.obs_a)
            im.obs_m = list(um) if um is not None else None
            im.acc_sum = [0.0, 0.0, 0.0]
        self._obs_rot = rot0
        self._attr_cand = -1
        self._attr_cand_s = 0.0
        self._obs_g = list(ga)
        # attitude at the onset (the reference's, not yet driven by the fault), propagated by the gyros
        self._obs_q = list(self._ref_q) if g_ref is not None and self._ref_q is not None else None
        self._obs_T = 0.0
        self._obs_on = True

    def _calm_held(self) -> bool:
        """The observed pair calm now and for ``attr_calm_hold_s``: its accelerometers may stand for
        gravity."""
        return 0.0 < self._obs_calm_s >= self.params.attr_calm_hold_s

    def _calm(self, pair: list[ImuState]) -> bool:
        """| |f| − g | < ``attr_calm_mps2`` on each of the pair's low-passed accelerometers (m/s²): the
        measured specific force may stand for gravity's direction."""
        thr = self.params.attr_calm_mps2
        for im in pair:
            y = im.lp_y if im.lp_y is not None else im.y
            if not abs(norm3(y[3], y[4], y[5]) - G0_MPS2) < thr:
                return False
        return True

    def _gravity_terms(self, pair: list[ImuState]) -> list[float]:
        """Per IMU: its gyro-propagated gravity direction against its own accelerometer's (rad), low-passed
        (``tau_resid_s``: vibration through the lever arms moves one accelerometer's direction by several
        centiradians per sample); the propagated direction goes through the same low-pass, so the lags
        cancel."""
        out = []
        for im in pair:
            ua = self._lp_dir(im)
            oa = unit3(im.obs_a_lp) if im.obs_a_lp is not None else None
            out.append(norm3(oa[0] - ua[0], oa[1] - ua[1], oa[2] - ua[2])
                       if ua is not None and oa is not None else math.inf)
        return out

    @staticmethod
    def _lp_dir(im: ImuState) -> list[float] | None:
        """The IMU's low-passed specific force direction (unit, body FRD), what its gyro-propagated
        gravity is compared with."""
        return unit3(im.lp_y[3:6] if im.lp_y is not None else im.y[3:6])

    def _gravity_along(self, pair: list[ImuState]) -> tuple[list[float], float]:
        """:func:`_along` of the pair's gyro-propagated gravity against each IMU's own accelerometer."""
        return _along([unit3(im.obs_a_lp) if im.obs_a_lp is not None else None for im in pair],
                      [self._lp_dir(im) for im in pair])

    def _anchor_poor(self, pair: list[ImuState]) -> bool:
        """Whether a gravity anchor taken in motion should be re-taken at a calm epoch: its common error
        (the remainder across the disagreement) at least the separation it has gathered along it (unless
        ``attr_keep_anchor``, always)."""
        if not self.params.attr_keep_anchor or any(im.obs_a_lp is None for im in pair):
            return True
        along, across = self._gravity_along(pair)
        return across >= abs(along[0] - along[1])

    def _gravity_off(self, pair: list[ImuState]) -> bool:
        """Both gravity terms beyond ``attr_max_lo_rad``: the gravity reference is not credible."""
        return min(self._gravity_terms(pair)) > self.params.attr_max_lo_rad

    def _step_observers(self, dt: float, pair: list[ImuState]) -> None:
        kr = dt / (self.params.tau_resid_s + dt)
        n = len(pair)
        self._obs_rot += dt * norm3(sum(im.y[0] for im in pair) / n, sum(im.y[1] for im in pair) / n,
                                     sum(im.y[2] for im in pair) / n)
        for im in pair:
            y = im.y
            lp = im.lp_y
            if lp is None:
                im.lp_y = lp = list(y)
            for c in range(6):
                lp[c] += kr * (y[c] - lp[c])
            oa = im.obs_a
            if oa is not None:
                propagate_dir(oa, y[0], y[1], y[2], dt)
                ol = im.obs_a_lp
                if ol is None:
                    im.obs_a_lp = list(oa)
                else:
                    for c in range(3):
                        ol[c] += kr * (oa[c] - ol[c])
            if im.obs_m is not None:
                propagate_dir(im.obs_m, y[0], y[1], y[2], dt)
        if self._calm(pair):
            self._obs_calm_s += dt
        else:
            self._obs_calm_s = 0.0
        if self._calm_held() and (not self._obs_a_anchored and self._anchor_poor(pair)
                                  or self._gravity_off(pair)):
            # (re-)anchor at a calm epoch: first (unless the anchor taken in motion has gathered more
            # separation than error), or when both IMUs' propagated gravity disagrees with their own
            # accelerometers (the anchor held a linear acceleration: start afresh)
            for im in pair:
                im.obs_a = self._lp_dir(im)
                im.obs_a_lp = None if im.obs_a is None else list(im.obs_a)
            self._obs_a_anchored = True
        g = self._obs_g
        if g is not None:
            # the accelerometers' reference is propagated by the mean gyro (the gyros agree then)
            wx = sum(im.y[0] for im in pair) / len(pair)
            wy = sum(im.y[1] for im in pair) / len(pair)
            wz = sum(im.y[2] for im in pair) / len(pair)
            n = norm3(*g)
            propagate_dir(g, wx, wy, wz, dt)
            g[0] *= n
            g[1] *= n
            g[2] *= n
            q = self._obs_q
            if q is not None:
                # q_nb ← q_nb ⊗ exp(ω dt / 2); the down row of R_nb projects each accelerometer
                hx, hy, hz = 0.5 * dt * wx, 0.5 * dt * wy, 0.5 * dt * wz
                w, x, y_, z = q
                w, x, y_, z = (w - x * hx - y_ * hy - z * hz, x + w * hx + y_ * hz - z * hy,
                               y_ - x * hz + w * hy + z * hx, z + x * hy - y_ * hx + w * hz)
                nq = 1.0 / math.sqrt(w * w + x * x + y_ * y_ + z * z)
                w, x, y_, z = w * nq, x * nq, y_ * nq, z * nq
                q[0], q[1], q[2], q[3] = w, x, y_, z
                n0, n1, n2 = 1.0 - 2.0 * (y_ * y_ + z * z), 2.0 * (x * y_ - w * z), 2.0 * (x * z + w * y_)
                e0, e1, e2 = 2.0 * (x * y_ + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y_ * z - w * x)
                r0, r1, r2 = 2.0 * (x * z - w * y_), 2.0 * (y_ * z + w * x), 1.0 - 2.0 * (x * x + y_ * y_)
                for im in pair:
                    y, a = im.y, im.acc_sum
                    # linear acceleration (NED): the vertical (down) one does not hold a small tilt
                    # error, and its mean since the onset is Δv_down / T → 0 for a healthy accelerometer;
                    # the horizontal ones serve the hold (_lin_scores)
                    a[0] += dt * (n0 * y[3] + n1 * y[4] + n2 * y[5])
                    a[1] += dt * (e0 * y[3] + e1 * y[4] + e2 * y[5])
                    a[2] += dt * (r0 * y[3] + r1 * y[4] + r2 * y[5] + G0_MPS2)
            else:
                for im in pair:
                    y, a = im.y, im.acc_sum
                    a[0] += dt * (y[3] - g[0])
                    a[1] += dt * (y[4] - g[1])
                    a[2] += dt * (y[5] - g[2])
        self._obs_T += dt

    def _stats(self, pair: list[ImuState], kind: FaultReason) -> tuple[list[float], float]:
        """Per-IMU attribution statistic (larger = more likely faulty) and the minimum separation."""
        p = self.params
        if kind & R_DISAGREE_GYR:
            if self._ref_rest and self._reference_gravity() is not None:
                return [norm3(*im.lp_y[0:3]) if im.lp_y else 0.0 for im in pair], p.attr_min_rest_rads
            # Gravity: each IMU's own accelerometer (a faulty one cannot corrupt the healthy one's
            # reference), low-passed like its propagated direction, compared along the two propagated
            # directions' disagreement only: across it the error is common (a linear acceleration, now
            # or at the anchor; a common gyro bias) and tells nothing. When |f| ≈ g now and at the
            # observers' anchor, as it is; else (unless attr_calm_only) the separation required grows
            # by that remainder across, a measure of the common error along. Field, unfiltered (a
            # low-pass would lag the propagated one): the pair's mean (magnetometers agree on a gyro
            # fault; the common noise cancels in the difference), within a bound b_m (rad) on its own
            # error: the monitored error per radian of rotation (uncalibrated, or not yet checked: 1)
            # times the rotation since the onset; a common reference error e moves the two statistics
            # apart by at most 2e, typically by about e (the rate is already the peak seen): the
            # separation required grows by b_m. A term whose smaller value exceeds attr_max_lo_rad is not
            # credible (the reference disagrees with both IMUs) and is left out.
            st = [0.0] * len(pair)
            n_terms = 0
            extra = 0.0
            calm = self._obs_a_anchored and self._calm_held()
            if (calm or not p.attr_calm_only) and all(im.obs_a is not None for im in pair):
                ga = self._gravity_terms(pair)
                if min(ga) <= p.attr_max_lo_rad and max(ga) < math.inf:
                    st, across = self._gravity_along(pair)
                    n_terms += 1
                    if not calm:
                        extra += across
            field = self._field_terms(pair)
            if field is not None:
                gm, b_m = field
                st = [x + y for x, y in zip(st, gm)]
                n_terms += 1
                extra += b_m
            if not n_terms:
                return st, math.inf      # no credible reference now: no attribution
            return st, p.attr_min_rad + extra
        g = self._obs_g
        if g is None:
            return [0.0] * len(pair), p.attr_min_acc_mps2
        if self._ref_rest:
            # at rest |f| = g: a reference-free check (the attitude reference may already follow the
            # IMU held alone, and a bias along gravity is what tilt cannot show)
            return [abs(norm3(im.lp_y[3], im.lp_y[4], im.lp_y[5]) - G0_MPS2) if im.lp_y else 0.0
                    for im in pair], p.attr_min_rest_acc_mps2
        # in motion: the mean, since the onset, of each accelerometer minus the predicted gravity (with
        # an attitude reference: of its vertical NED component only); the common linear acceleration
        # averages out (velocity stays bounded), a bias does not (how far: _dv_bound)
        T = self._obs_T if self._obs_T > 0.0 else 1.0
        if self._obs_q is not None:
            return [abs(im.acc_sum[2]) / T for im in pair], p.attr_min_acc_mps2
        return [norm3(*im.acc_sum) / T for im in pair], p.attr_min_acc_mps2

    def _field_terms(self, pair: list[ImuState]) -> tuple[list[float], float] | None:
        """The field-direction term of a gyro split: per IMU, its gyro-propagated field direction against
        the pair's mean field now (rad), and the bound b_m on that reference's own error (rad), when
        credible: both magnetometers in use, b_m at most ``attr_mag_max_err_rad`` and the smaller term
        at most ``attr_max_lo_rad`` + b_m. Else None."""
        p = self.params
        b_m = self._mag_budget()
        if b_m > p.attr_mag_max_err_rad or not all(im.mag is not None and not im.mag_excl
                                                   and im.obs_m is not None for im in pair):
            return None
        um = self._field_now(pair)
        if um is None:
            return None
        gm = [norm3(im.obs_m[0] - um[0], im.obs_m[1] - um[1], im.obs_m[2] - um[2]) for im in pair]
        return (gm, b_m) if min(gm) <= p.attr_max_lo_rad + b_m else None

    def _lin_scores(self, pair: list[ImuState], kind: FaultReason) -> list[float] | None:
        """An accelerometer split in motion, with an attitude reference: per IMU, the squared Mahalanobis
        distance Σ_c m_c² / σ_c² of the mean since the onset of its NED linear acceleration m (m/s²,
        by the reference's attitude at the onset, carried by the mean gyro) against what the fused
        linear acceleration looked like before (σ_c², ``attr_lin_var_tau_s``). If IMU k is the faulty
        one, the other's m is the common linear acceleration: its likelihood is exp(−score/2), so the
        larger score marks the likelier culprit. Else None."""
        if kind & R_DISAGREE_GYR or self._ref_rest or self._obs_q is None or not self._obs_T > 0.0 \
                or self.params.attr_hold_acc_ratio <= 0.0:
            return None
        T = self._obs_T
        v = [max(x, 1e-6) for x in self._lin_var]
        return [sum((im.acc_sum[c] / T) ** 2 / v[c] for c in range(3)) for im in pair]

    def _lin_decisive(self, sc: list[float] | None) -> bool:
        r = self.params.attr_hold_acc_ratio
        return sc is not None and max(sc) > 0.0 and max(sc) >= r * min(sc)

    def _dv_bound(self, kind: FaultReason) -> float:
        """The separation (m/s²) of the vertical means (:meth:`_stats`, an accelerometer split in motion
        with an attitude reference) that only the faulty IMU can reach: the healthy IMU's mean is the
        common |Δv_down| / T, at most ``attr_max_dv_down_mps`` / T (a landing: 1.4 m/s in 2 s, 0.7 m/s²),
        and the statistics are not negative. Else 0."""
        if kind & R_DISAGREE_GYR or self._ref_rest or self._obs_q is None or not self._obs_T > 0.0:
            return 0.0
        return self.params.attr_max_dv_down_mps / self._obs_T

    def _lin_against(self, pair: list[ImuState], kind: FaultReason, hi: int) -> bool:
        """Whether the linear-acceleration scores (:meth:`_lin_scores`) name the other IMU than
        ``pair[hi]``, by ``attr_lin_veto_ratio`` or more: an accelerometer split in motion is then not
        attributed by the vertical mean. That mean is Δv_down / T for the healthy IMU, which a common
        vertical manoeuvre longer than the observation keeps away from 0: a landing decelerates at up to
        1.4 m/s² for 1.75 s, and where the bias's vertical part has the other sign the faulty IMU's mean
        is the smaller (20 s flights, a 1 m/s² step at 15 s mid-landing: 24 of 48 healthy IMUs
        excluded at 17.2 s, the scores 14–250× for the faulty one on each). The split stays held until
        the vertical mean agrees or the vehicle rests."""
        r = self.params.attr_lin_veto_ratio
        if r <= 0.0:
            return False
        sc = self._lin_scores(pair, kind)
        return sc is not None and sc[1 - hi] > 0.0 and sc[1 - hi] >= r * sc[hi]

    def _mag_budget(self) -> float:
        """Bound (rad) on the field-direction reference's own error since the observers' start."""
        m = self._mref
        rate = m.rate if m.trusted else 1.0
        return rate * self._obs_rot

    def _attribute(self, pair: list[ImuState], kind: FaultReason, soft: bool = True,
                   ignore: int = 0) -> ImuState | None:
        """The one of ``pair`` at fault for a ``kind`` disagreement, None while undecided: per-sensor
        evidence on exactly one of them (unless not ``soft``; its ``ignore`` bits left out), else the
        reference checks of the observers (:meth:`_stats`), designated for ``attr_persist_s``."""
        p = self.params
        # 1) per-sensor evidence on exactly one of the two
        ev = [self._soft_evidence(im) & ~ignore for im in pair] if soft else [0, 0]
        if bool(ev[0]) != bool(ev[1]):
            bad = pair[0] if ev[0] else pair[1]
            self._attr_bits = ev[0] or ev[1]
            return bad
        if not self._obs_on:
            return None
        if not (kind & R_DISAGREE_GYR) and not self._ref_rest and self._obs_T < p.attr_min_dyn_s:
            return None  # accelerometers in motion: wait for the linear acceleration to average out
        if kind & R_DISAGREE_GYR and not self._ref_rest and self._obs_T < p.attr_min_obs_s:
            return None  # gyros in motion: let the propagated directions separate beyond the noise
        st, dmin = self._stats(pair, kind)
        hi = 0 if st[0] >= st[1] else 1
        lo = 1 - hi
        if st[hi] - st[lo] >= max(dmin, self._dv_bound(kind)) and st[hi] >= p.attr_ratio * st[lo] \
                and not self._lin_against(pair, kind, hi):
            # the same IMU designated for attr_persist_s (a leaky count: a failed
            # check takes half a period off, designating the other restarts it), so a reference that
            # swings with the motion does not decide on one epoch
            if self._attr_cand != pair[hi].k:
                self._attr_cand = pair[hi].k
                self._attr_cand_s = 0.0
            else:
                self._attr_cand_s += self._dt
            if self._attr_cand_s >= p.attr_persist_s:
                return pair[hi]
            return None
        if self._attr_cand_s > 0.0:
            self._attr_cand_s = max(0.0, self._attr_cand_s - 0.5 * self._dt)
        return None

    def _soft_evidence(self, im: ImuState) -> int:
        """Reason bits of per-sensor evidence below the exclusion thresholds (used to attribute)."""
        p = self.params
        r = 0
        if im.calib_drop:
            r |= R_CALIBRATION
        if im.noise_s > 0.0:
            r |= R_NOISE
        if im.stuck_n >= p.stuck_min_samples:
            r |= R_STUCK
        if im.sat_s > 0.0:
            r |= R_SATURATION
        if im.chip_n > 0:
            r |= R_CHIP_ERROR
        if im.i2c_bucket >= 0.5 * p.i2c_burst:
            r |= R_I2C_ERRORS
        return r

    def _single(self) -> int | None:
        """The one IMU in use during an unresolved disagreement (held, or tentatively while waiting)."""
        if self._held is not None:
            return self._held
        return self._tentative if self._wait_t0 is not None else None

    def _step_scores(self, pair: list[ImuState], kind: FaultReason) -> list[float] | None:
        """The step test of a ``kind`` split (:class:`vimu_mav.stepcheck.StepHistory`: per IMU, its own
        series' innovations at the epoch where the disagreement stepped, χ²-like; larger = that IMU
        stepped) on the channels that disagree (both sensors' scores summed where both do), None while
        off, without the samples, or for a chip polled faster than its rate (``oversampled``: its series
        holds each reading over several epochs, and the one whose fresh reading falls on the step's epoch
        would score the larger); computed once per epoch."""
        h = self._steps
        if h is None or pair[0].oversampled or pair[1].oversampled:
            return None
        a, b = pair[0].k, pair[1].k
        key = (self._t_last, a, b, int(kind))
        if key == self._step_key:
            return self._step_val
        p = self.params
        out: list[float] | None = None
        for bit, ch, floor in ((R_DISAGREE_GYR, slice(0, 3), GYR_LSB_RADS ** 2 / 12.0),
                               (R_DISAGREE_ACC, slice(3, 6), ACC_LSB_MPS2 ** 2 / 12.0)):
            if not kind & bit:
                continue
            r = h.scores(a, b, ch, p.attr_step_fit_s, p.attr_step_search_s, p.attr_step_order, floor)
            if r is None:
                out = None
                break
            out = list(r.scores) if out is None else [x + y for x, y in zip(out, r.scores)]
        self._step_key, self._step_val = key, out
        return out

    def _step_decisive(self, sc: list[float] | None) -> bool:
        """Whether the step test names one IMU: the larger score at least ``attr_hold_step_min`` and
        ``attr_hold_step_ratio`` × the smaller."""
        p = self.params
        return (sc is not None and max(sc) >= p.attr_hold_step_min
                and max(sc) >= p.attr_hold_step_ratio * min(sc))

    def _choice_supported(self, pair: list[ImuState], kind: FaultReason, dt: float) -> bool:
        """Whether evidence favours one IMU to hold: good for clearly longer, or reference statistics at
        least 3/4 of the attribution separation apart (and 2× in ratio). Meanwhile the difference of the
        statistics is integrated (``_wait_ev``, rad·s, > 0: the second looks worse) for the choice."""
        a, b = pair
        if abs(a.healthy_since - b.healthy_since) > 1_000_000:
            return True
        if self._step_decisive(self._step_scores(pair, kind)):
            return True
        if not self._obs_on:
            return False
        if self._lin_decisive(self._lin_scores(pair, kind)):
            return True
        st, dmin = self._stats(pair, kind)
        if dmin == math.inf:
            return False
        self._wait_ev += dt * (st[1] - st[0])
        hi, lo = (st[0], st[1]) if st[0] >= st[1] else (st[1], st[0])
        return hi - lo >= 0.75 * dmin and hi >= 2.0 * lo

    def _choose_held(self, pair: list[ImuState], kind: FaultReason) -> ImuState:
        a, b = pair
        # the one good for longer (not recently re-admitted) ...
        if abs(a.healthy_since - b.healthy_since) > 1_000_000:
            return a if a.healthy_since < b.healthy_since else b
        # ... else the one whose own series went on as its past predicts where the disagreement stepped,
        # while the other's jumped (a bias step in one; the common motion, a landing's deceleration or
        # vibration, is in both), ...
        st = self._step_scores(pair, kind)
        if self._step_decisive(st):
            held, other = (a, b) if st[0] < st[1] else (b, a)  # type: ignore[index]
            log.debug("IMU%d's own series stepped where the split began (step scores %.0f against %.0f)",
                      other.k + 1, max(st), min(st))  # type: ignore[type-var]
            return held
        # ... else (an accelerometer disagreement in motion) the one under whose health the common linear
        # acceleration is clearly likelier, ...
        sc = self._lin_scores(pair, kind) if self._obs_on else None
        if self._lin_decisive(sc):
            return a if sc[0] < sc[1] else b  # type: ignore[index]
        # ... else (a gyro disagreement in motion, observed for attr_min_obs_s, its observers started by
        # a gate) the one whose propagated field direction lies clearly nearer the pair's mean field,
        # apart by more than that reference's error bound (a linear acceleration does not move it;
        # sooner, one noisy magnetometer sample could decide; at rest gravity is clean; a ramp's early
        # start leaves a drift within the field's noise at the hold: hover seed 8's faster ramp, field
        # 0.0138 rad for the healthy IMU against 0.0043, gravity 0.0054 against 0.0122), ...
        p = self.params
        field = (self._field_terms(pair) if p.attr_hold_field_ratio > 0.0 and self._obs_on and not self._obs_early
                 and kind & R_DISAGREE_GYR and not self._ref_rest and self._obs_T >= p.attr_min_obs_s else None)
        if field is not None:
            gm, b_m = field
            if max(gm) >= p.attr_hold_field_ratio * min(gm) and abs(gm[0] - gm[1]) >= p.attr_hold_field_rad + b_m:
                return a if gm[0] < gm[1] else b
        # ... else the one whose propagated gravity lies clearly nearer its accelerometer along the
        # disagreement, apart by more than the common error across it, ...
        grav = (self._gravity_along(pair) if self._obs_on and kind & R_DISAGREE_GYR
                and all(im.obs_a_lp is not None for im in pair) else None)
        if grav is not None and p.attr_hold_gravity_ratio > 0.0:
            h, across = grav
            sep = abs(h[0] - h[1])
            if max(h) < math.inf and max(h) >= p.attr_hold_gravity_ratio * min(h) \
                    and sep >= p.attr_hold_gravity_rad and across < sep:
                return a if h[0] < h[1] else b
        # ... else the one the reference checks favoured over the wait (integrated), ...
        if self._wait_t0 is not None and self._wait_ev != 0.0:
            return a if self._wait_ev > 0.0 else b
        # ... else the one the reference checks favour, else (a gyro disagreement) the one whose
        # propagated gravity lies nearer its accelerometer along the disagreement even where the
        # common error makes that no attribution (uncalibrated field in a manoeuvre: 2 × 100 Hz, 12
        # boards, 5 of 24 gyro steps held the faulty IMU by the lower index, 2 by this), else the
        # lower index
        if self._obs_on:
            st, _ = self._stats(pair, kind)
            if st[0] != st[1]:
                return a if st[0] < st[1] else b
            if grav is not None:
                h = grav[0]
                if h[0] != h[1] and max(h) < math.inf:
                    return a if h[0] < h[1] else b
        return a

    def _unresolved_step(self, dt: float, t: int) -> None:
        """While one IMU is held alone: keep trying to attribute; resume averaging if they agree."""
        held = self._imus[self._held]  # type: ignore[index]
        others = [im for im in self._imus if im is not held
                  and im.state == EXCLUDED and im.excl_reasons & R_UNRESOLVED]
        if not others:
            self._clear_unresolved(t, None)
            return
        other = others[0]
        pair = [held, other]
        if not held.present or not other.present:
            if self._obs_on and not ((held.reasons | other.reasons) & R_TIMEOUT) \
                    and (held.present or other.present):
                self._step_observers(dt, pair)   # a skipped sample: zero-order hold, as _skipped
            return
        if self._obs_on:
            self._step_observers(dt, pair)
        self._attr_bits = R_REFERENCE
        culprit = self._attribute(pair, self._unres_kind, ignore=self._held_ignore)
        if culprit is other:
            other.excl_reasons = (other.excl_reasons & ~R_UNRESOLVED) | self._attr_bits
            other.reasons = other.excl_reasons
            self._emit(other, t, EXCLUDED, EXCLUDED, other.excl_reasons, "fault attributed")
            self._clear_unresolved(t, None)
        elif culprit is held:
            kind = self._unres_kind
            self._held = None
            self._obs_on = False
            held.reasons &= ~R_UNRESOLVED
            self._exclude(held, t, kind | self._attr_bits)
            self._clear_unresolved(t, other)

    def _clear_unresolved(self, t: int, restore: ImuState | None) -> None:
        held = self._imus[self._held] if self._held is not None else None
        self._held = None
        self._obs_on = False
        if held is not None:
            held.reasons &= ~(R_UNRESOLVED | R_DISAGREE_GYR | R_DISAGREE_ACC)
            if held.state == SUSPECT and not (held.reasons & HARD_REASONS):
                self._set_state(held, HEALTHY, t, held.reasons, "disagreement resolved")
        if restore is not None:
            self._restore(restore, t, HEALTHY, 0, "the other IMU was at fault")

    def _restore(self, im: ImuState, t: int, new: Health, reasons: int, why: str) -> None:
        """An excluded IMU back in use at once (the other of a pair was at fault, or is held out): its
        exclusion and gates cleared, state ``new``."""
        im.excl_reasons = 0
        im.reasons = reasons
        im.lp_r = [0.0] * 6
        im.lp_slow = [0.0, 0.0, 0.0]
        im.S_g = im.S_a = 0.0
        self._set_state(im, new, t, reasons, why)
        im.healthy_since = t
