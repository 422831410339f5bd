"""The magnetometers, checked and fused on their own (part of :class:`vimu_mav.fusion.VirtualImu`).

A magnetometer may be set aside alone (a magnetic disturbance near one IMU, issue 6), while its IMU's
gyro and accelerometer stay in use: its residual against the others with persistence, and |B| against
the calibrated field where the mounts carry a calibration (or ``mag_field_ut`` is given). Of two, the one
whose |B| is off, else the one whose field moved in NED since they last agreed (the attitude reference;
needs no calibration); unresolved, both are left out rather than the wrong one. The fused field is one per
round of the chips' readings, each carried forward by the fused gyro to the epoch of the round's last
one, weighted as eqs. (9)-(10) with the weight cap.

:class:`MagnetometerChecks` is a mixin of VirtualImu, as :class:`vimu_mav.attribution.TwoImuAttribution`
is; its state is initialised by :meth:`MagnetometerChecks._init_mag_checks`.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

from .ahrs import quat_rotate
from .align import MountConfig
from .imustate import EXCLUDED, R_MAG_DISTURBED, ImuState
from .magref import MagRefMonitor
from .samples import Vec3
from .vecmath import carry_vec, ewma_winsorised, mean3, median, norm3
from .weighting import cap_weights

if TYPE_CHECKING:
    from .fusion import FusionParams


class MagnetometerChecks:
    """The magnetometer checks and the fused field of :class:`vimu_mav.fusion.VirtualImu` (a mixin)."""

    params: FusionParams
    _imus: list[ImuState]
    _f: list[float]                # the fused (offset-corrected) gyro and accel of the epoch (VirtualImu)

    def _init_mag_checks(self, mounts: Sequence[MountConfig]) -> None:
        """The magnetometer checks' state, set by ``VirtualImu.__init__``."""
        p = self.params
        self._B_ref = p.mag_field_ut
        # |B| is a reference only for calibrated magnetometers (or a given field strength)
        self._mag_calibrated = all(m.mag_matrix is not None or any(m.mag_offset_ut) for m in mounts)
        self._mag_norm_check = p.mag_field_ut is not None or self._mag_calibrated
        self._B_n = 0
        self._mag_learn_n = 0
        self._mag_unresolved = False
        self._mref = MagRefMonitor(p, self._mag_norm_check)

    def _mag_checks(self, dt: float, t: int) -> None:
        p = self.params
        hold_us = p.mag_hold_s * 1e6
        cands = [im for im in self._imus if im.state != EXCLUDED and im.mag is not None
                 and t - im.mag_t <= hold_us]
        # variances from second differences of fresh mags
        k_mag = min(1.0, 0.05 / p.tau_var_s)
        for im in self._imus:
            if im.mag_new:
                m = im.mag
                m1, m2 = im.mag1, im.mag2
                if m1 is not None and m2 is not None:
                    a = 1.0 / (im.mag_nvar + 2)
                    if a < k_mag:
                        a = k_mag
                    im.mag_nvar += 1
                    im.mag_D = ewma_winsorised(im.mag_D, [u - 2.0 * v + w for u, v, w in zip(m, m1, m2)], a)
                im.mag2, im.mag1 = m1, m
        if not cands:
            return
        newc = [im for im in cands if im.mag_new]
        if not newc:
            return
        good = [im for im in cands if not im.mag_excl]
        if self._mag_learn_n * 0.05 < p.offset_learn_s and len(good) >= 2 and not self._mag_calibrated:
            # start: the relative offsets (uncalibrated hard-iron differences, tens of µT) are learned
            # first, by a running mean over offset_learn_s of magnetometer readings; no test meanwhile.
            # Calibrated magnetometers have none to learn (the calibration removed them; what is left is
            # learned while they agree, below) and are tested from their first readings: a disturbance
            # near one of them at power-on was learned as its offset and half of it put on the other
            # (40 µT near IMU1 over 0.3-8 s, flight seed 994: the virtual IMU 25° off until 20 s)
            self._mag_learn_n += 1
            a = 1.0 / self._mag_learn_n
            mean = mean3([im.mag for im in good])
            for im in good:
                for c in range(3):
                    im.mo[c] += a * (im.mag[c] - mean[c])
            return
        if len(good) >= 2 and p.slow_var_tau_s > 0.0:
            if self._mag_slow_t is not None:
                shares = self._mag_slow.update([im.k for im in good], [im.mag for im in good],
                                               (t - self._mag_slow_t) * 1e-6)
                for im, sv in zip(good, shares):
                    if sv is not None:
                        im.mag_svar = sv
            self._mag_slow_t = t
        # |B| reference: calibrated, else learned while the magnetometers agree
        for im in newc:
            others = [o for o in good if o is not im]
            if others:
                ref = others[0].mag if len(others) == 1 else \
                    [median([o.mag[c] for o in others]) for c in range(3)]
                m = im.mag
                lp = im.mag_lp_r = [l + 0.3 * ((u - v) - l) for l, u, v in zip(im.mag_lp_r, m, ref)]
                e = math.sqrt(lp[0] * lp[0] + lp[1] * lp[1] + lp[2] * lp[2]) / p.mag_thr_ut
                # (this reading alone: the low-pass lets the first of a disturbance pass under the gate)
                calm = norm3(m[0] - ref[0], m[1] - ref[1], m[2] - ref[2]) < p.mag_thr_ut
            else:
                e = 0.0
                calm = True
            S = im.mag_S + 0.05 * (e - 1.0)       # ≈ 20 Hz steps, kept within [0, 1]
            im.mag_S = (S if S < 1.0 else 1.0) if S > 0.0 else 0.0
            if self._mag_norm_check and self._B_ref is not None and \
                    abs(norm3(im.mag[0], im.mag[1], im.mag[2]) - self._B_ref) > p.mag_norm_tol_ut:
                im.mag_norm_s += 0.05
            else:
                im.mag_norm_s = 0.0
            if im.mag_S == 0.0 and im.mag_norm_s == 0.0 and calm:
                im.mag_ok_t = t
                if self._ref_q is not None:
                    im.mag_ok_n = quat_rotate(self._ref_q, im.mag)
        fired = [im for im in newc if not im.mag_excl and (im.mag_S >= p.mag_persist_s
                                                           or im.mag_norm_s >= p.mag_persist_s)]
        if fired:
            moved = self._mag_moved(good) if len(good) == 2 else None
            if len(good) >= 3 or self._B_ref is None:
                bad = [max(fired, key=lambda im: (im.mag_norm_s, norm3(*im.mag_lp_r)))] if len(good) >= 3 \
                    else [im for im in fired if im.mag_norm_s >= p.mag_persist_s] or ([moved] if moved else fired)
            else:
                dev = {im.k: abs(norm3(*im.mag) - self._B_ref) for im in good}
                worst = max(good, key=lambda im: dev[im.k])
                rest = [dev[im.k] for im in good if im is not worst]
                if any(im.mag_norm_s >= p.mag_persist_s for im in fired):
                    bad = [im for im in fired if im.mag_norm_s >= p.mag_persist_s]
                elif not rest:
                    # one magnetometer left, its |B| in tolerance: its residual gate still holds the excess
                    # against the one just excluded, which is no evidence against it
                    bad = []
                elif dev[worst.k] >= p.attr_ratio * max(rest) and dev[worst.k] > 0.5 * p.mag_norm_tol_ut:
                    bad = [worst]
                elif moved is not None:
                    bad = [moved]
                else:
                    bad = list(good)  # unresolved: use no magnetometer rather than the wrong one
            for im in bad:
                im.mag_excl = True
                im.mag_clean_s = 0.0
                im.reasons |= R_MAG_DISTURBED
                self._emit(im, t, im.state, im.state, im.reasons | R_MAG_DISTURBED,
                           "magnetometer excluded")
        for im in self._imus:
            if im.mag_excl and im.mag_new:
                ok = im.mag_S == 0.0 and im.mag_norm_s == 0.0
                im.mag_clean_s = im.mag_clean_s + 0.05 if ok else 0.0
                if im.mag_clean_s >= p.readmit_s:
                    im.mag_excl = False
                    im.reasons &= ~R_MAG_DISTURBED
                    self._emit(im, t, im.state, im.state, im.reasons, "magnetometer re-admitted")
        good = [im for im in cands if not im.mag_excl]
        if good and not fired and all(im.mag_S == 0.0 for im in good):
            mean = mean3([im.mag for im in good])
            self._B_n += 1
            a = max(1.0 / self._B_n, 0.002)
            if self._mag_norm_check and self.params.mag_field_ut is None:
                nb = norm3(*mean)
                self._B_ref = nb if self._B_ref is None else self._B_ref + a * (nb - self._B_ref)
            if len(good) >= 2:
                # relative offsets (hard-iron differences are constant in the body frame), sum kept;
                # the other magnetometers' latest readings are up to mag_hold_s old: small gain
                for im in good:
                    mo, m = im.mo, im.mag
                    for c in range(3):
                        mo[c] += a * (m[c] - mean[c])

    def _mag_moved(self, pair: Sequence[ImuState]) -> ImuState | None:
        """Of two disagreeing magnetometers, the one whose field moved in NED since it last agreed, by the
        attitude reference: a disturbance near one IMU moves its field by the disturbance, the other's
        stays, up to the common hard iron turned with the body (uncalibrated) and the reference's own
        small error. The one that moved by at least ``attr_ratio`` × the other's change and by
        ``mag_thr_ut``, else None (|B| is the evidence where calibrated; without it the first to fire)."""
        q = self._ref_q
        if q is None:
            return None
        moved = []
        for im in pair:
            n0 = im.mag_ok_n
            if n0 is None:
                return None
            n = quat_rotate(q, im.mag)
            moved.append(norm3(n[0] - n0[0], n[1] - n0[1], n[2] - n0[2]))
        i = 0 if moved[0] >= moved[1] else 1
        big, small = moved[i], moved[1 - i]
        p = self.params
        return pair[i] if big >= p.mag_thr_ut and big >= p.attr_ratio * small else None

    def _fuse_mag(self, t: int) -> Vec3 | None:
        p = self.params
        hold_us = p.mag_hold_s * 1e6
        sel = self._single()
        mu = [im for im in self._imus if im.state != EXCLUDED and not im.mag_excl and im.mag is not None
              and t - im.mag_t <= hold_us and (sel is None or im.k == sel)]
        if not mu:
            for im in self._imus:
                im.mag_weight = 0.0
            return None
        # one fused field per round of the chips' readings (each used once): the magnetometers run at
        # their own unsynchronised rate, and a field emitted on every new reading of either would mix a
        # fresh and a held one at twice the chip rate (the estimator's heading then differs from both
        # IMUs': fusion gain seed 18, 1.63 vs 1.41/1.57 deg)
        if not all(im.mag_pend for im in mu):
            return None
        for im in mu:
            im.mag_pend = False
        for im in self._imus:
            im.mag_weight = 0.0
        # each reading carried forward to this epoch by the fused gyro over its age (a fixed field turns
        # by −ω × B in the body): the round's first reading is up to a magnetometer period older than its
        # last, and their mean stood ω·age behind the readings the estimator on each IMU alone takes
        # fresh, a heading lag in every turn (30 °/s, 25 ms: 0.75°)
        f = self._f
        wx, wy, wz = f[0], f[1], f[2]
        ms = [carry_vec(im.mag, wx, wy, wz, (t - im.mag_t) * 1e-6) if t != im.mag_t else im.mag for im in mu]
        fl = p.mag_var_floor_ut2
        if len(mu) == 2:
            a, b = mu
            ma, mb = ms
            cap = self._cap2
            lo = 1.0 - cap
            out = [0.0, 0.0, 0.0]
            wsum = 0.0
            for c in range(3):
                va = (a.mag_D[c] if a.mag_D[c] > fl else fl) + a.mag_svar[c]
                vb = (b.mag_D[c] if b.mag_D[c] > fl else fl) + b.mag_svar[c]
                wa = vb / (va + vb)
                wa = cap if wa > cap else (lo if wa < lo else wa)
                out[c] = wa * ma[c] + (1.0 - wa) * mb[c]
                wsum += wa
            if self.n != 2:
                for im in self._imus:
                    im.mag_weight = 0.0
            a.mag_weight = wsum / 3.0
            b.mag_weight = 1.0 - wsum / 3.0
            return (out[0], out[1], out[2])
        out = [0.0, 0.0, 0.0]
        share = [0.0] * len(mu)
        for c in range(3):
            inv = [1.0 / (max(fl, im.mag_D[c]) + im.mag_svar[c]) for im in mu]
            G = sum(inv)
            w = [x / G for x in inv]
            cap = min(1.0, p.weight_cap_factor / len(mu)) if len(mu) > 1 else 1.0
            if max(w) > cap:
                w = cap_weights(w, cap, [1.0] * len(mu))
            for i, m in enumerate(ms):
                out[c] += w[i] * m[c]
                share[i] += w[i] / 3.0
        for im, s in zip(mu, share):
            im.mag_weight = s
        return (out[0], out[1], out[2])
