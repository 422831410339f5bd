"""The virtual IMU: N aligned IMUs fused into one, with fault detection, exclusion and re-admission.

By subject, in modules: this one (parameters, epochs, noise, consistency gates, per-sensor evidence,
exclusion and re-admission, weighting, relative offsets, health); :mod:`vimu_mav.attribution` (two IMUs
that disagree: which one is at fault, and the unresolved hold) and :mod:`vimu_mav.magcheck` (the
magnetometers on their own), both mixins of :class:`VirtualImu`; :mod:`vimu_mav.imustate` (the per-IMU
state), :mod:`vimu_mav.slowerror`, :mod:`vimu_mav.magref`, :mod:`vimu_mav.weighting` (eqs. (9)–(10) as
pure functions), :mod:`vimu_mav.align` (mounting, lever arm, epoch grouping), :mod:`vimu_mav.noisefloor`.

Pipeline per epoch:

* **Noise** of every channel (gyro, accel, mag, per axis) is estimated online from second differences
  ``dd = z[i] − 2 z[i−1] + z[i−2]`` (``E[dd²] = 6 u²`` for white noise, motion mostly cancels),
  winsorised at 3σ (a step is not noise), as an exponential average (``tau_var_s``, updated every 4th
  epoch). The part common to all IMUs (vibration, manoeuvres: rigid board) is removed with the pairwise
  differences, ``u_k² = D_k − c``, ``c = mean_{i<j}(D_i + D_j − P_ij)/2``.
* **Slow error**: second differences see only the white part of an error. Each IMU's share ``s_k²`` of
  the slow one (what the relative offsets leave of its bias, its bias walk, scale and misalignment
  errors times the motion: what an estimator does not average away) comes from the mean squares of
  the pairwise residuals low-passed over ``slow_lp_s`` (:class:`vimu_mav.slowerror.SlowError`; equal for two, the
  three-cornered hat for three or more, the gyro pooled).
* **Weighting**, paper eqs. (9)–(10), per axis: ``f = (1/Γ) Σ z_k / u_k²``, ``Γ = Σ 1/u_k²``, with
  ``u_k² = white_k + s_k²`` (the magnetometer's alike). The white part has a floor (a stuck sensor's
  variance goes to zero) and each weight a cap of
  ``weight_cap_factor / n_used``, so no single sensor ever takes over; the reported fused variance is
  ``Σ w_k² u_k²`` (= 1/Γ when neither bound is active).
* **Relative offsets** (turn-on bias and hard-iron differences) are learned while all IMUs agree
  (running mean at start, then ``offset_tau_s``) and removed before averaging, so excluding one IMU
  does not step the virtual IMU's bias (their sum is kept at zero: the fused bias is the mean of the
  IMUs' biases); after an exclusion the remaining IMU's gyro offset is released over
  ``offset_release_s``, and the resulting change of the fused gyro's bias is reported
  (:attr:`VirtualImu.gyr_bias_shift_rads`) so the estimator on the virtual IMU moves its bias estimate
  with it (pipeline.py); its accelerometer offset is released at once (``offset_release_acc_s``).
* **Consistency**: residuals against the others (two IMUs: the difference; three or more: the low-passed
  difference to the partner of median rank, leave-one-out, so a healthy IMU pairs with a healthy
  one and the faulty one alone stands out), low-passed (``tau_resid_s``) and tested against
  ``thr = abs + rel·|signal|`` with an accumulated-excess (CUSUM) persistence of ``persist_s``, one
  sample adding a bounded amount: a gate never fires on a single sample. A second, slow gyro gate
  (``tau_slow_s``, tighter threshold) catches ramps.
* **Per-sensor evidence**: timeout, stuck output (no change for ``stuck_s`` while another IMU changes),
  saturation (a reading at full range is never fused while another IMU is in range), I2C_ERROR bursts,
  SYS_ERR / SYS_STATUS error, noise blow-up relative to the others (second-difference powers, and
  spectral noise floors that see a white blow-up under vibration, :mod:`vimu_mav.noisefloor`),
  CALIB_STAT drop (soft evidence).
* **Two IMUs**: a disagreement is attributed first by per-sensor evidence, then by reference checks
  started at its onset: at rest (``set_attitude_reference(q, rest=True)``) |ω| ≈ 0 and |f| ≈ g; in
  motion each IMU's gyro propagates gravity's direction (compared with its own accelerometer, from a
  calm anchor and only while |f| ≈ g) and the magnetic-field direction (compared with the pair's mean
  field, each reading carried forward over its age, within an error bound the fusion measures itself,
  see :class:`vimu_mav.magref.MagRefMonitor`: an uncalibrated field is no reference), and each accelerometer's
  vertical NED linear acceleration (attitude reference at the onset, propagated by the agreeing gyros)
  is averaged since the onset (it tends to zero for a healthy one). Only credible evidence attributes:
  a reference term that disagrees with both IMUs is left out, the decision must persist
  ``attr_persist_s``. Unresolved: the IMU good for longest (else the one the checks favour) is held
  alone, after waiting up to ``attr_hold_wait_s`` for evidence to favour one (meanwhile the favoured
  one is used alone); the output is flagged ``degraded``, the two are never averaged; attribution
  continues. A slowly growing gyro disagreement (a ramp) starts the reference checks before its gate
  fires (``attr_slow_start``), and they may attribute it as soon as its slow statistic passes 1.
* **Three or more**: the IMU whose residual (above) is largest is excluded; with two left, the
  two-IMU rules apply.
* **Magnetometer** checked on its own (disagreement; |B| against the calibrated field when the mounts
  carry a magnetometer calibration or ``mag_field_ut`` is given) and excluded alone (``mag_excluded``).
  Of two, the one whose |B| is off, else the one whose field moved in NED since they last agreed (the
  attitude reference; needs no calibration); unresolved, both are left out rather than the wrong one.
  The pipeline then undoes the heading corrections made since it last agreed (pipeline.HeadingRewind,
  :meth:`VirtualImu.mag_agreed_us`) and keeps that IMU's lane off it.
* **Re-admission** after ``readmit_s`` clean (tighter gates: the accelerometer's at ``readmit_frac``
  of its own, the slow gyro gate at ``readmit_slow_frac``, the fast gyro gate below its own, since in
  flight its nominal residual reaches half of it every few seconds), longer after every exclusion
  (``readmit_backoff``, up to ``readmit_max_s``), weight ramped in over ``ramp_s``: an intermittent
  fault cannot flap. The last IMU with data is never excluded for evidence (only for timeout / I²C).
* **A timed-out IMU back** while the other is the last in use: excluded for the timeout alone, no
  evidence against its values, it is attributed against the last one when they disagree, as any two
  IMUs are (:meth:`VirtualImu._challenge`); else its re-admission waited for agreement with a faulty
  last IMU.
* **A second fault** while one IMU is out: when no IMU in use has a reading with motion in it (pinned
  at full range, frozen while an excluded IMU turns, or none delivered), an excluded IMU that has one is
  used alone, the one in use already, else the one clean for longest (:meth:`VirtualImu._spare`): still
  excluded, flagged ``degraded`` (:attr:`VirtualImu.fallback`); its bias or noise still carries the
  motion, a pinned ±2000 °/s does not. Otherwise an epoch with only excluded IMUs gives no output.

Every transition is logged (WARNING for exclusions, INFO otherwise) and queued in :attr:`VirtualImu.events`
for STATUSTEXT (a fallback is logged only: the MAVLink layer names it from the health weights). Level
``"output"`` (the paper's Figs. 6 and 8) fuses per-IMU attitudes and positions with the same weighting:
:func:`vimu_mav.weighting.fuse_attitudes`, :func:`vimu_mav.weighting.fuse_vectors`,
:meth:`VirtualImu.fuse_outputs`.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

from .ahrs import butter2_coeffs, lp2_vec
from .align import AlignParams, EpochAligner, ImuAligner, MountConfig
from .attribution import TwoImuAttribution
from .imustate import (EXCLUDED, FLAG_I2C, FLAG_SAT, FLAG_STALE, G0_MPS2, HARD_REASONS, HEALTHY, R_CALIBRATION,
                       R_CHIP_ERROR, R_DISAGREE_ACC, R_DISAGREE_GYR, R_I2C_ERRORS, R_MAG_DISTURBED, R_NOISE,
                       R_GYRO_IN_DOUBT, R_REFERENCE, R_SATURATION, R_STUCK, R_TIMEOUT, R_UNRESOLVED, READMITTING,
                       SUSPECT, ImuState, no_value_evidence, noise_powers)
from .magcheck import MagnetometerChecks
from .samples import BodyImuSample, FaultReason, Health, ImuHealth, ImuSample, Quat, Vec3, VirtualImuSample
from .slowerror import SlowError
from .vecmath import dead_norm3, ewma_winsorised, median, norm3
from .weighting import cap_weights, fuse_attitudes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FusionParams:
    """Every threshold of the virtual IMU (units in the names; defaults in brackets).

    Epochs: ``max_skew_frac`` [0.5] of a sample period is the most two samples of one epoch may be
    apart; ``timeout_periods`` [3] periods of silence (and at least ``timeout_min_s`` [0 s]) while another
    IMU delivered at least ``timeout_others`` [2] samples make an IMU TIMEOUT (target: within 5 periods;
    a BNO055 clock stretch on the shared bus lets the other deliver only one, align.py). On a link that
    loses frames (``seq`` gaps) the periods grow until such a silence is the loss alone with a chance of
    ``timeout_loss_risk`` [1e-6] at the measured loss rate, to ``timeout_max_periods`` [20] at most
    (align.py, 4.); an IMU excluded for that silence alone whose ``seq`` shows on its return that the
    board sent its frames all along is restored at once.
    Noise: ``tau_var_s`` [1.0 s] averaging time; ``*_var_floor`` the smallest variance credited to a
    sensor (gyro [2.5e-7 (rad/s)²], accel [2e-5 (m/s²)²], mag [0.02 µT²]); ``*_var_init`` the prior
    before data (≈ BNO055 noise at 100 Hz); ``weight_cap_factor`` [1.5]: no weight above factor/n_used.
    Slow error (:class:`vimu_mav.slowerror.SlowError`, added to the white variance in the weights): pairwise residuals
    low-passed over ``slow_lp_s`` [1 s], their mean squares averaged over ``slow_var_tau_s`` [30 s; 0:
    the white part alone]. Measured (``python bench/fusion_gain.py --seeds 20 [--scenario hover]``, two IMUs,
    20 seeds): flight 0.848 against 0.849 with the white part alone, hover 0.765 against 0.770, boards
    worse than their worse single IMU 0 against 1 on each (``--fusion slow_var_tau_s=0``).
    ``slow_gyro_pooled`` [True]: with three or more IMUs the gyro's slow shares are the mean share
    rather than the three-cornered hat's, which weighted the gyros worse (``--imus 3
    --fusion slow_gyro_pooled=false``: flight 0.763 against 0.758, hover 0.609 against 0.595; why is
    not established).
    Offsets: running mean over the first ``offset_learn_s`` [5 s] of agreement, then ``offset_tau_s``
    [30 s], which follows the chips' bias random walk closely enough for the slow gyro gate's 0.4 °/s
    (with 120 s, 0.5 °/s: see the slow gate below); ``offset_max_*``: learned offsets are clipped
    there; ``offset_release_s`` [10 s]: with one IMU left after an attributed exclusion its gyro offset
    decays to zero (the virtual IMU becomes it; an estimator follows the bias shift), its accelerometer
    offset over ``offset_release_acc_s`` [0: at once]: an estimator has no accelerometer bias to follow
    with, and the healthy IMU's lane it adopts at the exclusion (pipeline.LaneRecovery) ran on that
    accelerometer as it is (a gradual release tilted it by the relative bias over τ_acc: 0.28° 15 s
    after a stuck exclusion, 2 × 400 Hz, τ_acc 20 s).
    Consistency: ``tau_resid_s`` [0.1 s] residual low-pass; gyro gate ``gyr_thr_rads`` [0.035 rad/s =
    2 °/s] + ``gyr_thr_rel`` [0.03] × |ω|; a slow gyro gate for ramps: low-pass ``tau_slow_s``
    [1.2 s], threshold ``gyr_slow_thr_rads`` [0.007 rad/s = 0.4 °/s] + ``gyr_slow_thr_rel`` [0.01] ×
    LP(|ω|), after a dead zone of ``gyr_slow_skew_periods`` [1] × T × LP(|ω̇_c|) is taken off each body
    axis c of the residual; LP is the gate's own low-pass, T the smoothed epoch period. A scale mismatch
    D leaves D·LP(ω) in the low-passed residual, at most ‖D‖·LP(|ω|). The chips are not synchronised,
    so the two samples of an epoch were taken up to about a sample period apart and differ by δ·ω̇
    (|δ| ≲ T); over the low-pass that leaves δ·Δω/τ after a change of rate Δω, on axis c at most
    T·LP(|ω̇_c|): a yaw turn leaves no allowance on roll and pitch. In 30 simulated minutes of flight
    at 100 Hz the largest slow residual, 0.75 °/s, is mostly that: 0.39 °/s once the simulator's true
    skew times its 5 Hz ω̇ is taken out (``python bench/gyro_residual.py``). The dead zone per axis
    rather than T·LP(|ω̇|) added to the threshold of every axis: 2 × 100 Hz ramps set aside 0.4 s
    sooner (``python bench/faults.py``), nominal peaks unchanged. ω and ω̇ come from the fused gyro
    low-passed at second order with ``alpha_tau_s`` [0.045 s: f_c 5 Hz], which keeps the manoeuvres and
    removes the motor vibration (bypassed where f_c nears Nyquist: telemetry at a few Hz). The fixed
    part keeps a margin. In 30 simulated minutes (``python bench/faults.py --seeds 0 [--imus 3]
    [--scenario hover] [--rate 400]``) the largest slow statistic is 0.57 (2 IMUs, flight), 0.69
    (hover), 0.75 (3 IMUs), 0.27 (2 × 400 Hz). The relative offsets lag the chips' bias random walk
    (BNO055 model: 0.005 °/s/√s), by up to 0.2 °/s per axis with ``offset_tau_s`` 120 s; at 30 s
    less (with 0.5 °/s, three IMUs 0.73 → 0.61), which pays for 0.4 °/s: 2 × 100 Hz ramps on 24
    boards (``python bench/faults.py --kinds gyro_bias_ramp --nominal 0 --seeds 24 [--scenario
    hover]``), largest fused / healthy ratio 1.216 → 1.149 (flight), hover 2.80 (one wrong hold) →
    1.44 (none), mean latency 4.17 → 3.93 s / 3.20 → 2.94 s; either alone did not (0.4 °/s at 120 s:
    a wrong hold in hover on 12 boards; 30 s at 0.5 °/s: flight 1.217), nor did 0.35 °/s at 30 s or
    0.4 °/s at 20 s (a wrong hold on 12 boards in flight, 1.76 / 1.72). The cost: a drift slower than
    about (thr / √3) / ``offset_tau_s`` per axis, 0.008 °/s² (120 s: 0.0024 °/s²), is followed by the
    offsets until they reach ``offset_max_gyr_rads`` and not by the slow gate; accel
    gate ``acc_thr_mps2`` [0.45 m/s²] + ``acc_thr_rel`` [0.02] × |f|; ``persist_s`` [0.1 s] accumulated
    excess before a gate fires, one sample adding at most ``(cusum_step − 1)·dt`` [3] (at least 5
    samples at 100 Hz); ``cusum_max_s`` [0.5 s] its cap.
    Attribution (two IMUs): ``attr_ratio`` [2.5] between the two statistics and at least
    ``attr_min_rad`` [0.02 rad] apart (gyro in motion: propagated directions, after at least
    ``attr_min_obs_s`` [0.25 s] of propagation, so one noisy magnetometer sample cannot decide);
    ``attr_min_rest_rads`` [0.01 rad/s] (gyro at rest); ``attr_min_acc_mps2`` [0.3 m/s²] (accel in
    motion, judged on the mean since the onset over at least ``attr_min_dyn_s`` [2 s], and at least
    ``attr_max_dv_down_mps`` [3 m/s; 0: no bound] / T apart: the healthy IMU's vertical mean is the
    common |Δv_down| / T, which a vehicle that changes its vertical speed by at most that much cannot
    exceed, and so only the faulty IMU's can lead by it. 3 m/s is PX4's MPC_Z_VEL_MAX_UP default; the
    simulator's 40 s boards change their vertical speed by at most 2.10 m/s within 4 s and 2.94 within
    6 s (``python bench/acc_split_scores.py --duration 40``); at 2 a healthy IMU whose mean was
    0.60 m/s² over 3.55 s of a landing was excluded. A vertical bias part b attributes in motion after
    about 3 m/s / b, 5 s for 0.59 m/s²; until then the split is held, and at rest |f| ≈ g decides);
    ``attr_min_rest_acc_mps2`` [0.15 m/s²] (accel at rest, on | |f| − g |); a gyro disagreement
    compares each IMU's propagated gravity with its accelerometer along the two propagated directions'
    disagreement (across it the error is common to both); as it is while | |f| − g | <
    ``attr_calm_mps2`` [0.3 m/s²], and has been for ``attr_calm_hold_s`` [0.5 s], at an anchor taken
    so (the tail of a manoeuvre is still in the low-passed accelerometers: anchored on it, the healthy
    IMU's term holds the anchor's error and a faulty one's drift can cancel it); else, unless
    ``attr_calm_only`` [False], with the separation required grown by the mean remainder across, which
    measures the common error (a hover's altitude change keeps | |f| − g | above 0.3 m/s² for
    seconds without tilting f:
    ``python bench/faults.py --scenario hover --kinds gyro_bias_ramp --nominal 0 --seeds 12``, wrong
    holds 4 of 24 → 0, largest fused / healthy ratio 2.47 → 1.64; uncalibrated gyro steps 2.85 → 1.68);
    an anchor taken in motion is re-taken at the first calm epoch only when that remainder is at least
    the separation gathered along (``attr_keep_anchor`` [True]; else always: hover ramps 1.64 → 1.47);
    ``reference_max_age_s`` [0.5 s]: an older attitude reference is not used. Safety of the
    attribution: a reference term is used only when its smaller value is at most ``attr_max_lo_rad``
    [0.05 rad] (it must agree with the healthy IMU); the field direction only while its error bound
    (monitored rate × rotation since the onset) is at most ``attr_mag_max_err_rad`` [0.05 rad], the
    separation then growing by that bound; the same IMU designated for ``attr_persist_s``
    [0.1 s]; without evidence for either, the hold waits up to ``attr_hold_wait_s`` [0.5 s]. The hold
    of a gyro split in motion, observed for ``attr_min_obs_s``, goes first to the IMU whose propagated
    field direction lies nearer the pair's mean field when that is ``attr_hold_field_ratio`` [2; 0:
    never] × and ``attr_hold_field_rad`` [0.005 rad] + its error bound apart, credible as in the
    attribution: a linear acceleration that changes moves both accelerometers' direction, and along the
    disagreement it can make the faulty IMU's gravity look the nearer (flight seed 17: 1.4 → 1.7 m/s²
    north in the 0.7 s to the hold, 0.057 rad for the healthy IMU, 0.010 for the faulty one, whichever
    stepped; field 0.008 against 0.043). Flight gyro steps on 24 boards (``python bench/faults.py
    --kinds gyro_bias_step --seeds 24 --nominal 0``): wrong holds 9 of 48 → 1, largest latency 1.31 →
    0.85 s, largest fused / healthy ratio 1.468 → 1.210; the one left was the field's start (0.007
    against 0.024 rad after 0.38 s, the faulty IMU's the smaller; below); 24-board hover steps and
    ramps, flight ramps, 2 × 400 Hz and uncalibrated unchanged. At rest, and sooner than
    ``attr_min_obs_s``, a magnetometer sample's noise is as large as the drift (static seed 4: wrong with
    the field first at 0.16 s). The field observers of both IMUs start from the pair's mean field carried
    by the mean gyro and low-passed over ``attr_field_anchor_tau_s`` [0.15 s; 0: one reading per
    magnetometer]: that start's error is common to both, and against the disagreement it can make the
    faulty IMU's term the smaller (the one left above: the healthy IMU's term 0.015–0.02 rad from the
    onset on, whichever IMU stepped); with it, 0 wrong holds of 48, largest latency 0.73 s, ratio 1.052
    (board 0.914 without the fault). That start is used where the field is trusted, the rotation its
    readings were carried over counted in the bound (over 0.25 s that cost 2 × 400 Hz gyro steps 0.42 →
    0.58 s at most); else one reading. The
    field goes first only where a gate started the observers: a ramp's early start leaves a drift
    within the field's noise at the hold (hover seed 8's faster ramp below: from the low-passed start
    the field held the faulty IMU, 0.0138 rad for the healthy one against 0.0043). Next
    the hold goes to the IMU whose gravity lies nearer its accelerometer along the disagreement
    when that is ``attr_hold_gravity_ratio`` [2; 0: never] × and ``attr_hold_gravity_rad`` [0.005 rad]
    apart, more than the common error across it, before the statistics integrated over the wait:
    those decided hover seed 8's faster ramp (``python bench/faults.py --scenario hover --kinds
    gyro_bias_ramp --value gyro_bias_ramp=0.35 --nominal 0 --seeds 12``) by −0.0006 rad·s for the
    faulty IMU, held alone for 1.0 s, against 0.0054 / 0.0122 rad along (0 wrong holds of 24 with it;
    every other 12-board gyro table, flight, hover, uncalibrated, 2 × 400 Hz, unchanged). Without the
    condition on the common error, flight gyro steps on 12 boards held the faulty IMU 2 times of 24
    rather than 1.
    The hold of an accelerometer split in motion goes first by a likelihood ratio: were IMU k the
    faulty one, the other's mean NED linear acceleration since the onset would be the common one, and
    each is scored by its squared distance against the fused linear acceleration's mean square per
    NED axis while no split was observed (low-passed over ``attr_lin_lp_s`` [0.2 s], mean square over
    ``attr_lin_var_tau_s`` [10 s]); it decides when one score is ``attr_hold_acc_ratio`` [8; 0: never]
    × the other. The vertical mean alone, which attributes after ``attr_min_dyn_s``, is still a hover's
    altitude change when the hold is chosen, after 0.3 s of observation (0.4 s after a step; hover: σ
    0.01–0.07 m/s² north and east, 0.37 m/s² down): 1 m/s² steps in hover on 12 boards held the faulty
    IMU 2 times of 24 for 2.2–2.5 s, 0 with the ratio (24 boards, flight and hover: 0 of 48, at most
    0.43 s). At the hold of 24 boards × both IMUs the healthy IMU's score was the smaller on every
    hover run, at least 21× apart, and in flight, whose translations reach beyond their 10 s of
    statistics, on all but 5 of 48, those within 2.1×; the 20 flight runs 8× apart or more (35–4800×)
    were all right. Before its first 10 s the mean square is the plain mean of the updates (a fixed
    start value, 0.3 m/s², held hover's north and east at 0.14 m/s² at 15 s; the holds were the same on
    those 24 boards).
    The same scores stop the vertical mean's attribution in motion where they name the other IMU,
    ``attr_lin_veto_ratio`` [4; 0: never] × or more (needs ``attr_hold_acc_ratio`` > 0): the split stays
    held until the vertical mean agrees or the vehicle rests. Through a landing's flare the healthy
    IMU's mean is the deceleration, and where the bias's vertical part is opposite to it the faulty
    IMU's is the smaller: 20 s flights landing from 13.5 to 17 s with a 1 m/s² step at 15 s excluded
    the healthy IMU at 17.2 s on 24 of 48 runs, the scores then 14–250× for the faulty one; none with
    the veto (the hold at 0.37–0.41 s, |f| ≈ g attributing at rest). On 24 boards of 40 s flight and
    hover the attributions in motion it lets through had the scores at most 2.1× against them (the
    stopped ones at 20 s at least 7.4×; 4 lies between), and the veto alone left those tables
    unchanged (``python bench/acc_split_scores.py``).
    Before either, a split's hold goes by which IMU's own series stepped (:mod:`vimu_mav.stepcheck`):
    where the disagreement steps (least squares over the last ``attr_step_search_s`` [1.5 s]), each
    IMU's channels that disagree are predicted by an AR(``attr_step_order`` [4]) model fitted on its own
    ``attr_step_fit_s`` [0.8 s] before, and scored by the squared innovations at that epoch and the next
    (χ²-like: about 6 for a healthy IMU on three channels). The common motion is in both IMUs' series, a
    bias step in one only. The hold goes to the smaller score where the larger is at least
    ``attr_hold_step_min`` [50] and ``attr_hold_step_ratio`` [8; 0: never] × the smaller; no test for
    a disagreement that grows (a ramp), across uneven epochs, for oversampled chips, or where the jump
    at the step's epoch is not the step. 40 s flights with a 1 m/s² step in the landing (33–37 s), 12
    boards, both IMUs: the faulty IMU was held on 12 of 24 runs at 34 s and 8 at 35 s (the
    linear-acceleration scores favoured it where the bias cancelled part of the deceleration); none
    now (``python bench/faults.py --kinds acc_bias_step --onset 34 --seeds 12 --nominal 0``). At
    the holds of 4 boards × 4 onsets × both IMUs (``python bench/step_scores.py [--kinds
    gyro_bias_step]``) the faulty IMU's score was at least 14.8× the healthy one's for accelerometer
    steps (healthy scores up to 582 where two chips read a vibration's lever-arm acceleration
    differently); gyro steps 31 of 32 right, 1 undecided (7019 against 4440); on the real IMU of BROAD
    at 100 Hz a healthy score's 99.9 % quantile is 217 (χ²(6): 22), and an injected 1 m/s² step decides
    right on 64 % of epochs against the same epoch's healthy score, wrong on none, undecided elsewhere
    (``--broad``).
    Ramps (two IMUs): the observers start once the slow gyro statistic passes ``attr_slow_start``
    [0.6 of its gate; 0: only once a gate holds excess], and stop below 3/4 of it. From there the slow
    statistic above 1 lets the references attribute at once (credible, for ``attr_persist_s``; the
    low-pass over ``tau_slow_s`` is the persistence), without waiting for its accumulated excess
    (which needs 0.8 s at 1.1–1.3). Once they run, the slow gate's excess over 1 counts
    ``slow_excess_gain`` [4]× (one sample still adds at most ``(cusum_step − 1)·dt``); with three or more
    IMUs in use always, since the residual to the partner of middle rank attributes by itself (3 × 100 Hz
    ramps, ``python bench/faults.py --imus 3``: mean latency 4.17 → 3.82 s, largest 5.40 → 5.01 s,
    30 nominal minutes unchanged: slow peaks 0.75, hover 0.86, no exclusion). 2 × 100 Hz ramps,
    ``python bench/faults.py --kinds gyro_bias_ramp --nominal 0 --seeds 12`` (measured when they were
    added, before the virtual IMU's τ_acc scaling, pipeline.py, which makes it 1.229): largest fused /
    healthy ratio 1.220 against 1.820 with ``attr_slow_start`` 0, no wrong hold against 1, mean latency 4.10 s
    against 4.65 s; in hover (``--scenario hover``) 4 wrong holds of 24 against 3, largest ratio 2.46
    against 7.19. Their evidence integrated from the early start, rather than over the hold's wait,
    chose worse in hover (6 wrong holds of 24). The nominal 30-minute flight peaks (0.57, 2 × 100 Hz;
    0.27, 2 × 400 Hz) never start them; hover's (0.69) does, without an exclusion or an event.
    What bounds a ramp's latency is the attribution, not the gate: ``tau_slow_s`` 0.8 s fires it
    sooner than gravity can tell the two IMUs apart (a ramp's tilt grows as r·t²/2), and held the
    faulty IMU in 3 of 24 flight ramps on 12 boards (largest ratio 1.975, mean latency 3.87 s) and 1
    in hover (2.269), against 0 and 0 at 1.2 s (1.149, 3.88 s; hover 1.409); its nominal 30-minute
    flight peak is 0.73.
    Evidence: ``stuck_s`` [0.1 s] and ``stuck_min_samples`` [5] repeated readings, counted in the chip's
    sample periods (a chip polled faster than its ODR repeats by itself); ``noise_ratio`` [6] variance ratio for
    ``noise_persist_s`` [0.2 s], once ``noise_min_samples`` [50] noise updates were made and only while
    the other IMU's power stays below ``noise_other_stable`` [3] × its own baseline (time constant
    ``noise_base_tau_s`` [10 s]; vibration starting raises both); or while one IMU's spectral noise
    floor (:mod:`vimu_mav.noisefloor`: blocks of ``noise_floor_block`` [24] samples, median of
    ``noise_floor_spectra`` [5]) is ``noise_floor_ratio`` [10] × the other's (three or more: the others'
    median), which vibration lines do not reach, while it stands ``noise_other_stable`` × above its own
    baseline and the other's does not, for ``noise_floor_persist_s`` [0.05 s] (the median over spectra
    is persistence already); the one that rose, by the smaller of its median and its latest two blocks
    that do not overlap (``NoiseFloor.recent``: a gyro bias step lifts only the two blocks it lies in,
    and with two a lost sample had disturbed just before it excluded a 5 °/s step as noise). Each
    repeated sample starts a new block, and repeats cluster where a chip's sampling instant crosses the
    poll's (three within 0.53 s, 2 × 100 Hz, flight seed 21, IMU 2): with
    32 samples that IMU took no spectrum for 0.88 s, and after the last repeat the median needed three
    new spectra, 32 + 2 × 16 samples (0.64 s; 24 + 2 × 12, 0.48 s, with 24), so a ×10 blow-up was
    excluded after 1.04 s, the largest of 48 (24 boards, ``python bench/faults.py --kinds noise --seeds
    24 --nominal 0``); with 24, mean / max 0.589 / 1.040 → 0.459 / 0.880 s, hover the same. Fewer bins
    let more of the vibration lines into the floor: nominal 30-minute peaks of the floor ratio (gate
    10), gyro / accel, flight 4.04 / 3.69 → 4.54 / 5.86, hover 4.47 / 5.58, three IMUs 3.41 / 5.77,
    2 × 400 Hz 3.96 / 4.33, 3 × 400 Hz 4.54 / 3.36 (with 24), 0 exclusions in each. Rejected: bridging
    a repeat instead of a new block (not every repeat is a slow chip's duplicate; one may follow a lost
    sample: 7 false exclusions in 30 minutes, peak 212) and a median of 3 spectra (2, peak 163);
    ``sat_persist_s`` [0.1 s];
    ``i2c_burst`` [5] errors within the leak time ``i2c_window_s`` [1 s]; ``chip_err_samples`` [3]
    consecutive SYS_ERR / SYS_STATUS error.
    Magnetometer: ``mag_thr_ut`` [10 µT] disagreement gate (after the learned relative offsets, the
    hard-iron differences: uncalibrated, over the first ``offset_learn_s`` without a test, then while they
    agree; calibrated, only while they agree, tested from the first readings), ``mag_persist_s`` [0.3 s];
    ``mag_field_ut`` [None] calibrated |B| (None: learned when every mount carries a magnetometer
    calibration, else no |B| check);
    ``mag_norm_tol_ut`` [8 µT]; ``mag_hold_s`` [0.1 s] age limit of another IMU's latest reading.
    Field direction as an attribution reference (:class:`vimu_mav.magref.MagRefMonitor`): windows ending after
    ``mag_ref_min_rot_rad`` [0.3 rad] of rotation within ``mag_ref_window_s`` [3 s]; error per radian of
    rotation beyond ``mag_ref_noise_rad`` [0.015 rad]; trusted below ``mag_ref_max_rate`` [0.12] with a
    configured calibration, else after ``mag_ref_min_windows`` [4] windows below
    ``mag_ref_validate_rate`` [0.05] (uncalibrated hard iron in the simulator: 0.1–0.9).
    Re-admission: ``readmit_s`` [10 s], ``readmit_backoff`` [2], ``readmit_max_s`` [60 s], ``ramp_s``
    [2 s], ``readmit_frac`` [0.5] of the accelerometer gate, ``readmit_slow_frac`` [0.75] of the slow
    gyro gate (0.3 °/s; 0.25 °/s before its threshold went from 0.5 to 0.4 °/s: an IMU's offset, frozen
    at its exclusion, is now the mean over 30 s rather than 120 s, and holds more of that half-minute's
    manoeuvres; at 0.5 of the gate, 0.2 °/s, one board of 6, ``tests/test_faults.py``'s in-flight
    re-admission, came back 9 s later), the fast gyro gate at 1.
    ``fallback`` [true]: when no IMU in use has a reading with motion in it (saturated; frozen while an
    excluded IMU whose gyro is in doubt, ``imustate.R_GYRO_IN_DOUBT``, has a rate ``fallback_frozen_rads``
    [0.35 rad/s, 20 °/s; 0: never against such a spare] from it, or ``fallback_frozen_bias_factor`` [2;
    0: that alone] × its own error if less, the norm of its slow gyro residual to the IMUs in use as of
    the last epoch none repeated its reading (a frozen reading further than twice the spare's error
    from the spare's is the worse of the two; ``python bench/double_faults.py --duration 30``, a 5 °/s
    gyro step then the last IMU frozen: 6.23° RMS, 18.0° at most → 4.14°, 5.7°), or one whose gyro is
    not in doubt ``fallback_frozen_clean_rads`` [0: at once]; or none delivered), an excluded IMU that
    has one is used alone, flagged degraded (``bench/double_faults.py``: a second fault on the last IMU
    in use).
    ``timeout_challenge`` [true]: an IMU excluded for a timeout or I²C errors alone (no evidence against
    its values) that delivers again and disagrees
    with the last IMU in use is attributed against it as a two-IMU disagreement (the last one at fault
    is excluded and the other restored; ``bench/timeout_challenge.py``); false: it waits for its
    re-admission, which needs agreement with the last one.
    ``level`` ["sensor"]: "sensor" fuses samples (HIGHRES_IMU, one estimator on the virtual IMU);
    "output" also reports the weights to fuse per-IMU attitudes/positions (:meth:`VirtualImu.fuse_outputs`).
    """

    level: str = "sensor"
    align: AlignParams = field(default_factory=AlignParams)
    max_skew_frac: float = 0.5
    timeout_periods: float = 3.0
    timeout_min_s: float = 0.0
    timeout_others: int = 2
    timeout_loss_risk: float = 1e-6
    timeout_max_periods: float = 20.0
    tau_var_s: float = 1.0
    slow_lp_s: float = 1.0
    slow_var_tau_s: float = 30.0
    slow_gyro_pooled: bool = True
    gyr_var_floor_rads2: float = 2.5e-7
    acc_var_floor_mps2_2: float = 2e-5
    mag_var_floor_ut2: float = 0.02
    gyr_var_init_rads2: float = 3e-6
    acc_var_init_mps2_2: float = 1.1e-4
    mag_var_init_ut2: float = 0.25
    weight_cap_factor: float = 1.5
    offset_tau_s: float = 30.0
    offset_learn_s: float = 5.0
    offset_release_s: float = 10.0
    offset_release_acc_s: float = 0.0
    offset_max_gyr_rads: float = 0.05
    offset_max_acc_mps2: float = 1.0
    tau_resid_s: float = 0.1
    gyr_thr_rads: float = 0.035
    gyr_thr_rel: float = 0.03
    acc_thr_mps2: float = 0.45
    acc_thr_rel: float = 0.02
    persist_s: float = 0.1
    tau_slow_s: float = 1.2
    gyr_slow_thr_rads: float = 0.007
    gyr_slow_thr_rel: float = 0.01
    gyr_slow_skew_periods: float = 1.0
    alpha_tau_s: float = 0.045
    cusum_max_s: float = 0.5
    cusum_step: float = 3.0
    attr_ratio: float = 2.5
    attr_min_rad: float = 0.02
    attr_min_obs_s: float = 0.25
    attr_min_rest_rads: float = 0.01
    attr_min_acc_mps2: float = 0.3
    attr_max_dv_down_mps: float = 3.0
    reference_max_age_s: float = 0.5
    attr_min_dyn_s: float = 2.0
    attr_min_rest_acc_mps2: float = 0.15
    attr_calm_mps2: float = 0.3
    attr_calm_hold_s: float = 0.5
    attr_calm_only: bool = False
    attr_keep_anchor: bool = True
    attr_mag_max_err_rad: float = 0.05
    attr_persist_s: float = 0.1
    attr_max_lo_rad: float = 0.05
    attr_hold_wait_s: float = 0.5
    attr_hold_gravity_ratio: float = 2.0
    attr_hold_gravity_rad: float = 0.005
    attr_hold_field_ratio: float = 2.0
    attr_hold_field_rad: float = 0.005
    attr_field_anchor_tau_s: float = 0.15
    attr_hold_acc_ratio: float = 8.0
    attr_lin_veto_ratio: float = 4.0
    attr_lin_lp_s: float = 0.2
    attr_lin_var_tau_s: float = 10.0
    attr_hold_step_ratio: float = 8.0
    attr_hold_step_min: float = 50.0
    attr_step_fit_s: float = 0.8
    attr_step_search_s: float = 1.5
    attr_step_order: int = 4
    attr_slow_start: float = 0.6
    slow_excess_gain: float = 4.0
    stuck_s: float = 0.1
    stuck_min_samples: int = 5
    noise_ratio: float = 6.0
    noise_persist_s: float = 0.2
    noise_min_samples: int = 50
    noise_base_tau_s: float = 10.0
    noise_other_stable: float = 3.0
    noise_floor_ratio: float = 10.0
    noise_floor_block: int = 24
    noise_floor_spectra: int = 5
    noise_floor_persist_s: float = 0.05
    sat_persist_s: float = 0.1
    i2c_burst: float = 5.0
    i2c_window_s: float = 1.0
    chip_err_samples: int = 3
    mag_thr_ut: float = 10.0
    mag_persist_s: float = 0.3
    mag_field_ut: float | None = None
    mag_norm_tol_ut: float = 8.0
    mag_hold_s: float = 0.1
    mag_ref_window_s: float = 3.0
    mag_ref_min_rot_rad: float = 0.3
    mag_ref_max_rate: float = 0.12
    mag_ref_min_windows: int = 4
    mag_ref_validate_rate: float = 0.05
    mag_ref_noise_rad: float = 0.015
    readmit_s: float = 10.0
    readmit_backoff: float = 2.0
    readmit_max_s: float = 60.0
    ramp_s: float = 2.0
    readmit_frac: float = 0.5
    readmit_slow_frac: float = 0.75
    fallback: bool = True
    fallback_frozen_rads: float = 0.35
    fallback_frozen_clean_rads: float = 0.0
    fallback_frozen_bias_factor: float = 2.0
    timeout_challenge: bool = True

    def __post_init__(self) -> None:
        if self.level not in ("sensor", "output"):
            raise ValueError(f"level must be 'sensor' or 'output', got {self.level!r}")
        for name in ("tau_var_s", "tau_resid_s", "persist_s", "readmit_s", "timeout_periods",
                     "weight_cap_factor", "noise_ratio", "noise_floor_ratio", "attr_ratio", "alpha_tau_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")
        if not self.slow_lp_s > 0.0:
            raise ValueError("slow_lp_s must be > 0")
        if not self.slow_var_tau_s >= 0.0:
            raise ValueError("slow_var_tau_s must be >= 0 (0: weights on the white noise alone)")
        if not 0.0 <= self.attr_slow_start < 1.0:
            raise ValueError("attr_slow_start must be in [0, 1): a fraction of the slow gyro gate (0: off)")
        # ratios that may also be 0 (off)
        for name, off in (
                ("attr_hold_gravity_ratio", "the hold never goes by gravity first"),
                ("attr_hold_field_ratio", "the hold never goes by the field first"),
                ("attr_hold_acc_ratio",
                 "an accelerometer split's hold never goes by the linear acceleration's likelihood"),
                ("attr_lin_veto_ratio",
                 "the linear acceleration's likelihood never stops the vertical mean's attribution"),
                ("attr_hold_step_ratio", "a split's hold never goes by which IMU's own series stepped"),
        ):
            if not (getattr(self, name) == 0.0 or getattr(self, name) >= 1.0):
                raise ValueError(f"{name} must be >= 1 (0: {off})")
        if not self.attr_hold_gravity_rad >= 0.0:
            raise ValueError("attr_hold_gravity_rad must be >= 0 (rad)")
        if not self.attr_hold_field_rad >= 0.0:
            raise ValueError("attr_hold_field_rad must be >= 0 (rad)")
        if not self.attr_field_anchor_tau_s >= 0.0:
            raise ValueError("attr_field_anchor_tau_s must be >= 0 (s; 0: the field observers start from one "
                             "reading per magnetometer)")
        if not self.attr_max_dv_down_mps >= 0.0:
            raise ValueError("attr_max_dv_down_mps must be >= 0 (m/s: the largest change of vertical velocity "
                             "within an accelerometer split's observation; 0: no bound)")
        for name in ("attr_lin_lp_s", "attr_lin_var_tau_s", "attr_step_fit_s", "attr_step_search_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0 (s)")
        if not self.attr_hold_step_min >= 0.0:
            raise ValueError("attr_hold_step_min must be >= 0 (the larger step score, in units of its fit's "
                             "residual variance)")
        if not (isinstance(self.attr_step_order, int) and self.attr_step_order >= 1):
            raise ValueError("attr_step_order must be an integer >= 1 (the autoregressive model's order)")
        if not self.fallback_frozen_rads >= 0.0:
            raise ValueError("fallback_frozen_rads must be >= 0 (rad/s; 0: a frozen reading never starts the "
                             "fallback on a spare whose gyro is in doubt)")
        if not self.fallback_frozen_bias_factor >= 0.0:
            raise ValueError("fallback_frozen_bias_factor must be >= 0 (0: fallback_frozen_rads alone)")
        if not self.fallback_frozen_clean_rads >= 0.0:
            raise ValueError("fallback_frozen_clean_rads must be >= 0 (rad/s; 0: a frozen reading starts the "
                             "fallback at once on a spare whose gyro is not in doubt)")
        for name in ("readmit_frac", "readmit_slow_frac"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in (0, 1]: a fraction of its gate's threshold")
        if not self.slow_excess_gain >= 1.0:
            raise ValueError("slow_excess_gain must be >= 1 (1: the slow gate's excess counts as the others')")
        if not self.gyr_slow_skew_periods >= 0.0:
            raise ValueError("gyr_slow_skew_periods must be >= 0 (sample periods; 0: no skew term)")
        if not self.timeout_min_s >= 0.0:
            raise ValueError("timeout_min_s must be >= 0")
        if not self.offset_release_acc_s >= 0.0:
            raise ValueError("offset_release_acc_s must be >= 0 (0: at once)")
        if not (isinstance(self.timeout_others, int) and self.timeout_others >= 1):
            raise ValueError("timeout_others must be an integer >= 1")
        if not 0.0 < self.timeout_loss_risk < 1.0:
            raise ValueError("timeout_loss_risk must be in (0, 1): the chance that a timeout is the link's loss")
        if not self.timeout_max_periods >= self.timeout_periods:
            raise ValueError("timeout_max_periods must be >= timeout_periods (sample periods)")
        b = self.noise_floor_block
        if not (isinstance(b, int) and b >= 16 and b % 2 == 0):
            raise ValueError("noise_floor_block must be an even integer >= 16")
        if not (isinstance(self.noise_floor_spectra, int) and self.noise_floor_spectra >= 1):
            raise ValueError("noise_floor_spectra must be an integer >= 1")
        if self.weight_cap_factor < 1.0:
            raise ValueError("weight_cap_factor must be >= 1 (equal weights must be allowed)")


class FusionEvent(NamedTuple):
    """A health transition: board time, IMU index, old and new state, reason bits, a STATUSTEXT line."""

    t_us: int
    imu: int
    old: Health
    new: Health
    reasons: FaultReason
    text: str


def _floor_rose(f: Sequence[float], fo: Sequence[float], base: Sequence[float], base_o: Sequence[float],
                ratio: float, stable: float) -> bool:
    """Two IMUs' spectral noise floors (gyro, accel): whether this one's ``f`` rose, in either group, to
    ``ratio`` × the other's ``fo`` while the other's stayed below ``stable`` × its baseline ``base_o`` and
    this one's stands above ``stable`` × its own ``base`` (a frozen partner is no evidence)."""
    return (f[0] > ratio * fo[0] and fo[0] < stable * base_o[0] and f[0] > stable * base[0]) or \
        (f[1] > ratio * fo[1] and fo[1] < stable * base_o[1] and f[1] > stable * base[1])


def _reason_text(r: int) -> str:
    return "|".join(m.name for m in FaultReason if m and (r & m) and m.name) or "none"


def _any_gate(imus: list[ImuState]) -> bool:
    """Whether a consistency gate of any of ``imus`` holds accumulated excess (S > 0)."""
    for im in imus:
        if im.S_g > 0.0 or im.S_a > 0.0:
            return True
    return False


def _any_challenger(imus: list[ImuState], slow: float) -> bool:
    """An IMU excluded for a timeout or I²C errors alone whose gates hold excess against the last one in
    use, or whose slow gyro statistic passed ``slow`` (attr_slow_start, > 0; 0: never)."""
    for im in imus:
        if im.state == EXCLUDED and no_value_evidence(im.excl_reasons) and im.present and \
                (im.S_g > 0.0 or im.S_a > 0.0 or 0.0 < slow < im.e_slow):
            return True
    return False


def _any_slow(imus: list[ImuState], level: float) -> bool:
    """Whether the slow gyro statistic of any of ``imus`` exceeds ``level`` (> 0; 0: never)."""
    if level > 0.0:
        for im in imus:
            if im.e_slow > level:
                return True
    return False


class VirtualImu(TwoImuAttribution, MagnetometerChecks):
    """N physical IMUs → one virtual IMU (body FRD, reference point), see the module docstring.

    ``push(sample)`` takes every decoded :class:`ImuSample` (any IMU, in arrival order) and returns the
    fused epochs that could be formed, oldest first. :attr:`events` collects health transitions until
    the caller drains it; :attr:`health` is the current per-IMU state; :attr:`last_bodies` the aligned
    per-IMU samples of the last emitted epoch.
    """

    def __init__(self, mounts: Sequence[MountConfig], params: FusionParams | None = None) -> None:
        if not mounts:
            raise ValueError("need at least one IMU mount")
        self.params = p = params or FusionParams()
        self.n = len(mounts)
        self.mounts = tuple(mounts)
        self._aligners = [ImuAligner(k, m, p.align) for k, m in enumerate(mounts)]
        self._align = [a.align for a in self._aligners]
        self._inv_i2c_window = 1.0 / p.i2c_window_s
        self._epochs = EpochAligner(self.n, p.max_skew_frac, p.timeout_periods,
                                    timeout_min_us=p.timeout_min_s * 1e6, timeout_others=p.timeout_others,
                                    loss_risk=p.timeout_loss_risk, loss_max_periods=p.timeout_max_periods)
        self._imus = [ImuState(k, p) for k in range(self.n)]
        self.events: list[FusionEvent] = []
        self._last_epoch: tuple[list, list] | None = None
        self._closed: list[tuple[list, list]] = []
        self._t_last: int | None = None
        self._dt = 0.01
        self._f = [0.0, 0.0, 0.0, 0.0, 0.0, -G0_MPS2]   # last fused (offset-corrected) value
        # the slow gyro gate's allowances (FusionParams): the fused gyro at second order (5 Hz), the
        # slow low-passes of its |ω| and |ω̇|, and the smoothed epoch period T
        self._wl_st = [math.nan] * 6
        self._wl: list[float] | None = None
        self._wl_c: tuple[float, float, float, float, float] | None = None
        self._wl_c_T = 0.0
        self._alpha_lp = [0.0, 0.0, 0.0]  # LP(|ω̇_c|) per body axis, rad/s²
        self._w_lp = 0.0              # LP(|ω|) of the 5 Hz gyro, rad/s
        self._T: float | None = None  # smoothed epoch period, s
        self._dz: Vec3 = (0.0, 0.0, 0.0)  # the slow gate's skew dead zone this epoch (slow_skew_allowance)
        self._cap2 = min(1.0, p.weight_cap_factor / 2.0)
        self._off_lim = (p.offset_max_gyr_rads,) * 3 + (p.offset_max_acc_mps2,) * 3
        self._gyr_shift: Vec3 = (0.0, 0.0, 0.0)   # the fused gyro's bias change by offset releases, rad/s
        self._any_mag_new = False
        self._n_present = 0
        self._n_out = 0            # IMUs EXCLUDED or READMITTING
        self._health_dirty = True
        self._hc = 0
        self._health_n = 0         # IMUs used in the epoch the health tuple was last checked at
        self._noise_tick = 0
        self._w_rep = [(0.0, 0.0)] * self.n
        self._n_off = 0
        # the offsets' slow update: each IMU's summed residuals since the last application (_sum_offsets)
        self._off_sum = [[0.0] * 6 for _ in range(self.n)]
        self._off_n = 0
        # the consistency residuals' two-tap mean (_two_tap): the epoch count, and each residual's last value
        self._n_cons = 0
        self._r_prev: dict[tuple[int, int], tuple[int, list[float]]] = {}
        self._init_attribution()
        self._fallback: int | None = None  # the excluded IMU used alone this epoch (_spare), if any
        self._ref_q: Quat | None = None
        self._ref_rest = False
        self._ref_t: int | None = None
        self._init_mag_checks(mounts)
        self._health: tuple[ImuHealth, ...] = ()
        self._health_key: tuple | None = None
        self._var_floor = (p.gyr_var_floor_rads2,) * 3 + (p.acc_var_floor_mps2_2,) * 3
        self._nf_min = (3.0 * p.gyr_var_floor_rads2, 3.0 * p.acc_var_floor_mps2_2)
        self._P: dict[tuple[int, int], list[float]] = {}   # pairwise second-difference variances
        # three or more IMUs present: low-passed pairwise residuals y_i − y_j (i < j): six fast channels
        # (tau_resid_s), three slow (tau_slow_s)
        self._R: dict[tuple[int, int], list[float]] = {}
        self._nu_last = 0
        self._Pn: dict[tuple[int, int], int] = {}
        # each IMU's share of the slow residual error (gyro, accel; magnetometer), for the weights; the
        # gyro's pooled (slow_gyro_pooled; the accelerometer's and the magnetometer's hat are neutral on
        # the nominal runs and weight a biased one down)
        self._slow = SlowError(6, p.slow_lp_s, p.slow_var_tau_s,
                                pooled=(0, 1, 2) if p.slow_gyro_pooled else ())
        self._mag_slow = SlowError(3, p.slow_lp_s, p.slow_var_tau_s)
        self._mag_slow_t: int | None = None

    # ------------------------------------------------------------------ public API

    @property
    def gyr_bias_shift_rads(self) -> Vec3:
        """How much the offset releases have moved the virtual IMU's gyro bias so far (body FRD, rad/s).

        While all IMUs agree the fused gyro's bias is the mean of theirs; after an exclusion the remaining
        IMU's offset decays (``offset_release_s``) and the bias moves to that IMU's own. An estimator on the
        virtual IMU follows by shifting its bias estimate by each change (pipeline.py). A new tuple only
        when it changes."""
        return self._gyr_shift

    def agreed_us(self, k: int) -> int:
        """Board time (µs) IMU ``k`` last agreed with the others: every low-passed residual (fast and slow
        gyro, accel) below half its gate. An exclusion for disagreement long after it tells that the fault
        built up slowly (a ramp) and had long been in the virtual IMU (pipeline.LaneRecovery)."""
        return self._imus[k].agreed_t

    def mag_agreed_us(self, k: int) -> int:
        """Board time (µs) of IMU ``k``'s newest magnetometer reading with no excess over its gates (the
        disagreement with the others' field, |B| against the reference): a disturbance excluded
        ``mag_persist_s`` later had reached the fused field from about then (pipeline.HeadingRewind)."""
        return self._imus[k].mag_ok_t

    def mag_excluded(self, k: int) -> bool:
        """Whether IMU ``k``'s magnetometer is set aside (MAG_DISTURBED), its IMU otherwise in use or not."""
        return self._imus[k].mag_excl

    def noise_floors(self, k: int) -> tuple[float, float]:
        """IMU ``k``'s spectral noise floors (Σ over the axes: gyro (rad/s)², accel (m/s²)²), the evidence
        of the noise test under vibration (:mod:`vimu_mav.noisefloor`); NaN before its first spectrum."""
        return self._imus[k].nf.floors

    def gate_statistics(self, k: int) -> tuple[float, float, float]:
        """IMU ``k``'s consistency statistics, residual / threshold: gyro (the larger of the fast and slow
        gates), slow gyro gate, accelerometer. A gate fires once its excess over 1 accumulates to
        ``persist_s``; in nominal flight their peaks are the margin left."""
        im = self._imus[k]
        return im.e_g, im.e_slow, im.e_a

    def slow_gate_threshold(self) -> tuple[float, float, float]:
        """The slow gyro gate's threshold now, in its three parts (rad/s): the fixed ``gyr_slow_thr_rads``
        and the scale allowance ``gyr_slow_thr_rel``·LP(|ω|), whose sum divides the residual, and the
        length of the per-axis skew dead zone ``gyr_slow_skew_periods``·T·LP(|ω̇_c|) taken off it first
        (:meth:`slow_skew_allowance`; FusionParams)."""
        p = self.params
        return p.gyr_slow_thr_rads, p.gyr_slow_thr_rel * self._w_lp, norm3(*self.slow_skew_allowance())

    def slow_skew_allowance(self) -> Vec3:
        """The slow gyro gate's skew dead zone per body axis (rad/s): ``gyr_slow_skew_periods``·T·LP(|ω̇_c|).
        The two samples of an epoch were taken up to about T apart and differ by δ·ω̇; low-passed, that
        is LP(δ·ω̇_c) on axis c, at most |δ|·LP(|ω̇_c|). A yaw turn leaves no allowance on roll and pitch."""
        if self._T is None:
            return (0.0, 0.0, 0.0)
        k = self.params.gyr_slow_skew_periods * self._T
        a = self._alpha_lp
        return (k * a[0], k * a[1], k * a[2])

    def acc_offset_mps2(self, k: int) -> Vec3:
        """The relative offset removed from IMU ``k``'s accelerometer (body FRD, m/s²), as
        :meth:`gyr_offset_rads` for the gyro."""
        o = self._imus[k].o
        return (o[3], o[4], o[5])

    def stands_in_for(self, k: int) -> bool:
        """Whether the virtual IMU's last sample may stand in for IMU ``k``'s missing one (a lane's fill,
        pipeline.Pipeline._fill): the IMUs it used, other than ``k``, are all HEALTHY with no reason bits,
        and none was pinned at full range or repeating its reading. Alone in a split epoch, a saturated
        IMU is the virtual IMU: its ±2000 °/s filled the healthy IMU's lane for 2.5 ms at a time
        (bench/faults.py --rate 400, saturation, flight seed 2: ratio 6.98)."""
        used = False
        frozen = self.params.stuck_min_samples
        for im in self._imus:
            if im.k == k or im.weight == 0.0:
                continue
            if im.state != HEALTHY or im.reasons or im.saturated or im.stuck_n >= frozen:
                return False
            used = True
        return used

    def silent_us(self, k: int, t_us: int) -> float:
        """Board µs from IMU ``k``'s latest sample to ``t_us`` (negative when that sample is newer)."""
        return self._epochs.silent_us(k, t_us)

    def timeout_us(self, k: int) -> float:
        """The silence (board µs) after which IMU ``k`` times out now: ``timeout_periods`` of its period,
        longer on a link that loses frames (align.py, 4.)."""
        return self._epochs.timeout_us(k)

    def gyr_offset_rads(self, k: int) -> Vec3:
        """The relative offset removed from IMU ``k``'s gyro (body FRD, rad/s): its input to the fusion is
        its gyro minus this, so an estimator on IMU ``k`` alone whose bias is ``b`` has ``b − offset`` for
        the virtual IMU once ``k`` is the only one used."""
        o = self._imus[k].o
        return (o[0], o[1], o[2])

    @property
    def health(self) -> tuple[ImuHealth, ...]:
        if not self._health:
            self._health = self._build_health()
        return self._health

    @property
    def mag_reference_trusted(self) -> bool:
        """Whether the fused field direction is currently trusted as a gyro-attribution reference (it
        rotates with the gyros, see :class:`vimu_mav.magref.MagRefMonitor`)."""
        return self._mref.trusted

    @property
    def mag_reference_rate(self) -> float:
        """The field direction's measured error per radian of rotation (inf before any window)."""
        return self._mref.rate

    @property
    def degraded(self) -> bool:
        """An unresolved two-IMU disagreement (one IMU held alone, or waiting for evidence to choose), or an
        excluded IMU used as a fallback (:meth:`_spare`)."""
        return self._held is not None or self._wait_t0 is not None or self._fallback is not None

    @property
    def fallback(self) -> int | None:
        """The excluded IMU the virtual IMU is made of this epoch as a fallback, None when none is."""
        return self._fallback

    def set_attitude_reference(self, q_nb: Sequence[float], rest: bool) -> None:
        """The virtual attitude (body → NED) and the rest flag of the estimator that runs on the virtual
        IMU, as of the last emitted epoch; used to attribute a two-IMU disagreement."""
        self._ref_q = q = (float(q_nb[0]), float(q_nb[1]), float(q_nb[2]), float(q_nb[3]))
        self._ref_rest = bool(rest)
        self._ref_t = self._t_last
        if not self._obs_on and self._held is None and self.params.attr_hold_acc_ratio > 0.0:
            self._track_linear_acc(q)

    def drain_events(self) -> list[FusionEvent]:
        ev, self.events = self.events, []
        return ev

    def push_detailed(self, sample: ImuSample
                      ) -> list[tuple[VirtualImuSample, tuple[BodyImuSample | None, ...]]]:
        """As :meth:`push`, with the aligned per-IMU samples (body FRD, reference point) of each epoch."""
        out = []
        for v in self.push(sample):
            out.append((v, None))
        if not out:
            return []  # type: ignore[return-value]
        # the epochs of one push: all but the last were closed by it before the last one
        epochs = self._closed
        return [(v, _bodies(b, r)) for (v, _), (b, r) in zip(out, epochs)]

    def push(self, sample: ImuSample) -> list[VirtualImuSample]:
        """Feed one decoded sample (any IMU, arrival order); return the fused epochs that closed
        (usually 0 or 1; an epoch closes when every expected IMU has delivered, see align.py)."""
        k = sample.imu
        if not 0 <= k < self.n:
            raise ValueError(f"sample from IMU {k}, but {self.n} IMUs are configured")
        body = self._evidence(self._imus[k], sample)
        closed = self._epochs.push(sample, body)
        if not closed:
            return closed  # type: ignore[return-value]
        out = []
        self._closed = []
        for t, bodies, raws in closed:
            v = self._epoch(t, bodies, raws)
            if v is not None:
                self._last_epoch = pair = (bodies, raws)
                self._closed.append(pair)
                out.append(v)
        return out

    @property
    def last_bodies(self) -> tuple[BodyImuSample | None, ...]:
        """The aligned per-IMU samples (body FRD, reference point) of the last emitted epoch (a push that
        closed two epochs: :meth:`push_detailed` has each one's)."""
        if self._last_epoch is None:
            return (None,) * self.n
        return _bodies(*self._last_epoch)

    def flush(self) -> list[VirtualImuSample]:
        """Close the epoch still open (end of a recording)."""
        out = []
        for t, bodies, raws in self._epochs.flush():
            v = self._epoch(t, bodies, raws)
            if v is not None:
                self._last_epoch = (bodies, raws)
                out.append(v)
        return out

    def output_weights(self) -> tuple[float, ...]:
        """Per-IMU share for output-level fusion (0 for unused IMUs, sums to 1)."""
        return tuple(im.weight for im in self._imus)

    def fuse_outputs(self, quats: Sequence[Sequence[float] | None],
                     att_vars: Sequence[Sequence[float] | None] | None = None) -> tuple[Quat, Vec3]:
        """Output level (paper Figs. 6, 8): fuse per-IMU attitudes ``q_nb`` with eqs. (9)–(10) using each
        one's attitude variance when known, masked by the health weights. Returns (q, var)."""
        hw = self.output_weights()
        return fuse_attitudes(quats, att_vars, hw)

    # ------------------------------------------------------------------ per-sample evidence

    def _evidence(self, im: ImuState, s: ImuSample) -> tuple | None:
        """Flags, stuck run, chip status, calibration of one raw sample; returns its body-frame
        ``(acc, gyr, mag)`` (None when the sample is unusable)."""
        flags = s.flags
        t = s.t_us
        last = im.last_sample_t
        dt = 0.0 if last is None else (t - last) * 1e-6
        im.last_sample_t = t
        # a new run after a gap that was a timeout (the aligner has not seen this sample yet; a gap within
        # timeout_periods of the period is none, without asking it)
        ep = self._epochs
        per = ep.period_us[im.k]
        if last is None or ((per == 0.0 or t - last > ep.timeout_periods * per) and not ep.expected(im.k, t)):
            im.run_t0 = t
        if im.reasons & R_TIMEOUT and last is not None and per > 0.0 and t - last > ep.timeout_periods * per:
            # back from a silence that timed it out (by the timeout of then: the link's loss may have
            # lengthened it since)
            self._silence_ended(im, t, last, ep.lost_frames(im.k, s.seq, t), per)
        # polled faster than its ODR (by 1.5 at least) or at it: the share of its reads that are fresh
        im.oversampled = over = im.fresh_share <= 1.0 / 1.5
        if last is not None and per > 0.0 and t - last > 1.5 * per and not over:
            im.nf.reset()   # a bus stall: chip samples were lost, a spectrum's block must be contiguous
        if im.i2c_bucket and dt > 0.0:
            k = 1.0 - dt * self._inv_i2c_window
            im.i2c_bucket *= k if k > 0.0 else 0.0
        if flags & FLAG_I2C:
            im.i2c_bucket += 1.0
            return None
        # SYS_STATUS 1 = system error; SYS_ERR non-zero
        if s.sys_status == 1 or s.sys_err:
            im.chip_n += 1
        elif im.chip_n:
            im.chip_n = 0
        c = s.calib_stat
        if c != im.calib_last:
            im.calib_last = c
            cal = min((c >> 4) & 3, (c >> 2) & 3)
            if cal > im.calib_max:
                im.calib_max = cal
            im.calib_drop = im.calib_max >= 2 and cal == 0
        raw = s.raw
        if raw is not None:
            acc_raw, gyr_raw = raw.acc, raw.gyr
        else:
            acc_raw, gyr_raw = s.acc_mps2, s.gyr_rads
        if (flags & FLAG_STALE) or (acc_raw == im.last_acc_raw and gyr_raw == im.last_gyr_raw):
            if im.rep_n == 0:
                im.stuck_t0 = t
            im.rep_n += 1
            if im.rep_n <= 8:        # (a longer run is a frozen reading or a stall, not the poll's rate)
                im.fresh_share -= 0.01 * im.fresh_share
            # in the chip's periods: polled at 4 × its ODR a chip repeats three reads in four, and a
            # run of five (12.5 ms, a chip a little slower than a quarter of the poll) was taken as a
            # frozen reading: evidence against the healthy IMU in an unresolved split (bench/faults.py
            # --rate 400 --odr 100, acc bias on IMU1, flight seed 2: IMU2 excluded, ratio 2.5)
            im.stuck_n = int((im.rep_n + 1) * im.fresh_share + 0.5) - 1 if over else im.rep_n
        else:
            # the share of fresh reads, a running mean over the received reads (about 100): a link that
            # loses frames loses fresh and repeated ones alike and leaves it alone, where the gaps between
            # fresh samples in board time or in seq do not
            im.fresh_share += 0.01 * (1.0 - im.fresh_share)
            im.rep_n = 0
            im.stuck_n = 0
            im.last_acc_raw = acc_raw
            im.last_gyr_raw = gyr_raw
            # the epoch that carries it takes it as fresh (_epoch): a repeat may close that epoch first
            im.fresh_prev = im.fresh_last
            im.fresh_last = s
        if flags & FLAG_SAT:
            im.saturated = True
            im.sat_s += dt
        elif im.saturated or im.sat_s:
            im.saturated = False
            im.sat_s = im.sat_s - dt if im.sat_s > dt else 0.0
        im.temp_c = s.temp_c
        im.t_host_s = s.t_host_s
        return self._align[im.k](s)

    def _chip_gap(self, im: ImuState, t: int) -> None:
        """A fresh sample at board time ``t``: a gap to the previous one above 1.5 of the chip's period
        (the IMU's period over its share of fresh reads) lost chip samples (a bus stall, a lost frame),
        and a spectrum's block must be contiguous: the noise floor starts a new one. Polled at its ODR, a
        repeat or a late read also start one (_evidence, _update_noise): a read an I²C stretch delayed
        may skip a chip sample unseen, within 1.5 periods. Polled faster (``oversampled``), a repeat is
        no gap: at 4 × its ODR a chip repeats three reads in four and its fresh samples are still its own
        regular sequence (each repeat started a new block before, and no spectrum was ever taken: ×10
        noise in flight went unseen). (A running mean of the gaps themselves was the first chip period:
        on a link losing 47 % of its frames it took lost fresh samples for a slower chip, and IMUs
        polled at their ODR for oversampled ones: 10 exclusions in bench/lossy_link.py where there had
        been 4, fused RMSE 1.48 → 2.00°.)"""
        tf = im.fresh_t
        im.fresh_t = t
        if tf is None:
            return
        gap = t - tf
        per = self._epochs.period_us[im.k]
        if gap <= 0 or (per > 0.0 and gap * im.fresh_share > 1.5 * per):
            im.nf.reset()                    # (gap <= 0: board time went back, a board reset)

    # ------------------------------------------------------------------ one epoch

    def _epoch(self, t: int, bodies: list[tuple | None], raws: list[ImuSample | None]
               ) -> VirtualImuSample | None:
        imus = self._imus
        if self._t_last is not None:
            dt = (t - self._t_last) * 1e-6
            # after a silence of every IMU the first epoch weighs as the time in which a silent IMU is still
            # expected (timeout_periods smoothed periods; 0.1 s at most, and before the period is known).
            # Weighted by the silence, one epoch's residual took half the low-pass and put 0.2 s of excess
            # into a gate with persist_s 0.1 s: a link outage of 0.2-5 s in flight or hover excluded an IMU on its
            # first sample after it (bench/link_gap.py; tests/test_availability.py)
            T = self._T
            cap = 0.1 if T is None else min(0.1, self.params.timeout_periods * T)
            if dt <= 0.0:
                dt = 1e-4
            elif dt > cap:
                dt = cap
            self._dt = dt
        else:
            for im in imus:
                im.healthy_since = im.agreed_t = t
        dt = self._dt
        self._t_last = t

        # --- presence, values, timeouts
        any_mag = False
        n_present = 0
        kr = dt / (self.params.tau_resid_s + dt)
        calm_mps2 = self.params.attr_calm_mps2
        calm = True
        for im, b in zip(imus, bodies):
            if b is not None:
                im.present = True
                n_present += 1
                r = raws[im.k]
                # fresh: not a repeat. Known per sample (_evidence), asked of this epoch's: the IMU's next
                # sample, a repeat, closes an epoch still open with its fresh one (a split epoch), and the
                # IMU's state then described that repeat (polled at 4 × its ODR, that fresh sample was
                # left out of the noise floor's block without a new block: its vibration line leaked into
                # every bin, ×150, and a healthy IMU was excluded for NOISE)
                if r is im.fresh_last or r is im.fresh_prev:
                    im.fresh = True
                    self._chip_gap(im, r.t_us)
                else:
                    im.fresh = False
                a, g, m = b
                o = im.o
                im.y = y = [g[0] - o[0], g[1] - o[1], g[2] - o[2], a[0] - o[3], a[1] - o[4], a[2] - o[5]]
                im.y_body = [g[0], g[1], g[2], a[0], a[1], a[2]]
                la = im.lp_a
                if la is None:
                    im.lp_a = la = y[3:6]
                else:
                    # carried with the body's rotation (v̇ = v × ω for a vector fixed in NED), then
                    # low-passed: the specific force's direction without vibration and without lag
                    l0, l1, l2 = la
                    la[0] = l0 + dt * (l1 * y[2] - l2 * y[1]) + kr * (y[3] - l0)
                    la[1] = l1 + dt * (l2 * y[0] - l0 * y[2]) + kr * (y[4] - l1)
                    la[2] = l2 + dt * (l0 * y[1] - l1 * y[0]) + kr * (y[5] - l2)
                if calm and im.state != EXCLUDED and not abs(
                        math.sqrt(la[0] * la[0] + la[1] * la[1] + la[2] * la[2]) - G0_MPS2) < calm_mps2:
                    calm = False
                if m is not None:
                    mo = im.mo
                    im.mag = (m[0] - mo[0], m[1] - mo[1], m[2] - mo[2])
                    im.mag_t = t
                    im.mag_new = im.mag_pend = any_mag = True
                else:
                    im.mag_new = False
                if im.reasons & R_TIMEOUT:
                    im.reasons &= ~R_TIMEOUT
            else:
                im.present = False
                im.fresh = False
                im.mag_new = False
                if raws[im.k] is not None:
                    if im.reasons & R_TIMEOUT:
                        im.reasons &= ~R_TIMEOUT
                elif not self._epochs.expected(im.k, t):
                    im.reasons |= R_TIMEOUT
        self._any_mag_new = any_mag
        self._n_present = n_present
        if self._steps is not None:
            # a repeated reading (the poll before the chip's next sample) is no sample of the series
            self._steps.push(t, [im.y_body if im.present and im.fresh else None for im in imus])
        # how long the IMUs in use have been calm (|f| ≈ g), for the attribution's gravity anchor
        self._calm_s = self._calm_s + dt if calm else 0.0

        self._update_noise(dt)
        held = self._held
        used = [im for im in imus if im.present and im.state != EXCLUDED
                and (held is None or im.k == held)]
        self._consistency(dt, used)
        for im in used:
            if im.e_g < 0.5 and im.e_a < 0.5:
                im.agreed_t = t
        self._hard_evidence(dt, t)
        if len(used) == 2 and self.params.attr_field_anchor_tau_s > 0.0:
            self._track_field(used[0], used[1], t)
        # the attribution runs only while a gate has evidence, observers run or one IMU is held
        if held is not None or self._obs_on or _any_gate(used) or _any_slow(used, self.params.attr_slow_start) \
                or (self._n_out and len(used) == 1 and self.params.timeout_challenge
                    and _any_challenger(imus, self.params.attr_slow_start)):
            self._disagreement(dt, t)
        if self._n_out:
            self._readmission(dt, t)
        if any_mag:
            self._mag_checks(dt, t)
        held = self._single()
        used = [im for im in imus if im.present and im.state != EXCLUDED
                and (held is None or im.k == held)
                and not (im.state == SUSPECT and im.reasons & HARD_REASONS)]
        if len(used) > 1:
            # a reading pinned at full range is not used while another IMU is within range
            ok = [im for im in used if not im.saturated]
            if ok:
                used = ok
        if not used:
            # nothing usable: a not-excluded IMU with evidence against it (the last one, which is never
            # excluded) is still better than no output
            used = [im for im in imus if im.present and im.state != EXCLUDED
                    and (held is None or im.k == held)]
        fb = None
        p = self.params
        if used:
            go = p.fallback
            for im in used:
                # (the common case, a reading neither pinned nor repeated, without a call)
                if not im.saturated and (im.stuck_n < p.stuck_min_samples or not self._no_motion(im)):
                    go = False
                    break
        else:
            go = p.fallback and all(im.reasons & R_TIMEOUT for im in imus
                                    if im.state != EXCLUDED and (held is None or im.k == held))
        if go:
            # ... unless its reading carries no motion (pinned at full range, or frozen while an excluded
            # IMU turns: _no_motion) or the IMUs in use are silent (timed out or excluded, not one skipped
            # sample): then an excluded IMU that delivers a reading within range is used alone, flagged
            # degraded (a second fault while one IMU is out); else an epoch with only excluded IMUs is
            # skipped
            spare = self._spare()
            if spare is not None:
                used = [spare]
                fb = spare.k
            elif self._fallback is not None and not self._imus[self._fallback].reasons & R_TIMEOUT:
                fb = self._fallback          # its sample skipped this epoch: no output, the fallback holds
        if fb != self._fallback:
            self._set_fallback(fb, t)
        if not used:
            for im in imus:
                im.weight = 0.0
            self._refresh_health()
            # the next epoch with an output reports its weights at once (else a tuple rebuilt here, with
            # the zeros, stood for up to 10 epochs after it)
            self._health_n = 0
            return None
        t_out = t
        if len(used) < n_present:
            # an IMU delivered but is not in use (excluded, set aside, saturated): the virtual sample is
            # stamped with the mean time of the samples it is made of, so that the estimator steps on
            # their times and not on the unused IMU's read jitter
            tot = 0
            for im in used:
                tot += raws[im.k].t_us
            t_out = tot // len(used)
        return self._combine(t, used, t_out)

    # ------------------------------------------------------------------ noise (second differences)

    def _update_noise(self, dt: float) -> None:
        p = self.params
        k_var = dt / p.tau_var_s
        if k_var > 1.0:
            k_var = 1.0
        imus = self._imus
        have: list[ImuState] = []
        dds: list[list[float]] = []
        changed: list[ImuState] = []
        self._noise_tick = (self._noise_tick + 1) & 3
        update = self._noise_tick == 0 or k_var >= 0.25   # every 4th epoch (τ ≫ four periods)
        k_var *= 4.0
        for im in imus:
            if im.present and im.fresh:
                z = im.y
                im.nf.update(z)
                im.z2 = im.z1
                im.z1 = im.z0
                im.z0 = z
                im.dd_new = True
            elif not im.present:
                im.z0 = im.z1 = im.z2 = None
                im.dd_new = False
                if not im.oversampled:
                    im.nf.reset()
            elif not im.oversampled:
                im.nf.reset()   # a repeated sample: the chip's sequence is irregular around it
            # the second difference of the IMU's latest three fresh samples, once each, at the epochs the
            # estimates update (every 4th), by the IMUs fresh at that epoch; polled faster than its ODR,
            # an IMU whose fresh sample missed it takes part with its latest: at 2 × 400 Hz polls of 100 Hz
            # chips one chip missed that epoch for seconds, its D stood still through take-off while the
            # other's rose ×30 with the vibration, and the noise test excluded the one that saw it (flight
            # seed 1, 3.85 s). Polled at its ODR the pair's second differences are then one period apart
            # (a repeat): in hover their common part was underestimated (seeds 2 and 4, +0.013-0.018°)
            if update and im.dd_new and im.z2 is not None and (im.fresh or im.oversampled):
                im.dd_new = False
                dd = [u - 2.0 * v + w for u, v, w in zip(im.z0, im.z1, im.z2)]
                a = 1.0 / (im.nvar + 2)
                if a < k_var:
                    a = k_var
                im.nvar += 1
                # E[dd²] = 6u²; winsorised at 3σ: a step (bias fault) is not noise, while a noise
                # blow-up still grows the estimate by ×(1 + 8a) per sample
                im.D = ewma_winsorised(im.D, dd, a)
                changed.append(im)
                if im.state != EXCLUDED:
                    have.append(im)
                    dds.append(dd)
        fl = self._var_floor
        if len(have) == 2:
            # the general rule below for one pair: c = (D_i + D_j − P_ij)/2 where positive (the general
            # sum, 0.0 + x over one pair, is x where x > 0), u² = D − c above the floor
            im_i, im_j = have
            Di, Dj = im_i.D, im_j.D
            dd_i, dd_j = dds
            P = self._pair_power(im_i, im_j, dd_i, dd_j, k_var)
            var_i = [0.0] * 6
            var_j = [0.0] * 6
            for ch in range(6):
                x = 0.5 * (Di[ch] + Dj[ch] - P[ch])
                cc = x if x > 0.0 else 0.0
                f = fl[ch]
                d = Di[ch] - cc
                var_i[ch] = d if d > f else f
                d = Dj[ch] - cc
                var_j[ch] = d if d > f else f
            im_i.var = var_i
            im_j.var = var_j
        elif len(have) >= 3:
            # part common to all IMUs (rigid board: same vibration and manoeuvres), from the pairs:
            # P_ij = E[(dd_i − dd_j)²]/6 = u_i² + u_j², D_i = c + u_i²  →  c = (D_i + D_j − P_ij)/2
            csum = [0.0] * 6
            npair = 0
            for x in range(len(have)):
                for yy in range(x + 1, len(have)):
                    im_i, im_j = have[x], have[yy]
                    P = self._pair_power(im_i, im_j, dds[x], dds[yy], k_var)
                    csum = [s_ + 0.5 * (u + v - w) for s_, u, v, w in zip(csum, im_i.D, im_j.D, P)]
                    npair += 1
            c = [(x / npair if x > 0.0 else 0.0) for x in csum]
            for im in have:
                im.var = [(d - cc if d - cc > f else f) for d, cc, f in zip(im.D, c, fl)]
        else:
            for im in have:
                im.var = [(d if d > f else f) for d, f in zip(im.D, fl)]
        for im in changed:
            im.pw = noise_powers(im.var, im.D)
        if update and len(have) >= 2 and p.slow_var_tau_s > 0.0 \
                and self._n_off * self._dt >= p.offset_learn_s:
            shares = self._slow.update([im.k for im in have], [im.y for im in have],
                                       4.0 * dt if self._noise_tick == 0 else dt)
            for im, sv in zip(have, shares):
                if sv is not None:
                    im.svar = sv

    def _pair_power(self, im_i: ImuState, im_j: ImuState, dd_i: list[float], dd_j: list[float],
                    k_var: float) -> list[float]:
        """P_ij = E[(dd_i − dd_j)²] per channel, updated with this epoch's second differences (running
        mean at start, then the averaging gain ``k_var``; winsorised like D)."""
        key = (im_i.k, im_j.k)
        P = self._P.get(key)
        if P is None:
            P = [u + v for u, v in zip(im_i.D, im_j.D)]
            self._Pn[key] = 0
        cnt = self._Pn[key]
        a = 1.0 / (cnt + 2)
        if a < k_var:
            a = k_var
        self._Pn[key] = cnt + 1
        P = self._P[key] = ewma_winsorised(P, [u - v for u, v in zip(dd_i, dd_j)], a)
        return P

    # ------------------------------------------------------------------ residual tests

    def _consistency(self, dt: float, used: list[ImuState]) -> None:
        """Low-passed residuals to the others and CUSUM gates, for every IMU with data."""
        p = self.params
        kr = dt / (p.tau_resid_s + dt)
        f = self._f
        w_norm = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])    # |ω| of the last fused epoch, rad/s
        thr_g = p.gyr_thr_rads + p.gyr_thr_rel * w_norm
        thr_a = p.acc_thr_mps2 + p.acc_thr_rel * math.sqrt(f[3] * f[3] + f[4] * f[4] + f[5] * f[5])
        ks = dt / (p.tau_slow_s + dt)
        # the slow gate's allowances on the slow low-pass of |ω| and |ω̇_c| (_track_alpha): a residual
        # low-passed over tau_slow_s still holds a turn that has just ended
        thr_s = p.gyr_slow_thr_rads + p.gyr_slow_thr_rel * self._w_lp
        dz = self._dz = self.slow_skew_allowance()
        nu = len(used)
        self._n_cons += 1
        if nu <= 2 and self.n > nu and self._skipped():
            return   # a split epoch: no pair or median to compare with, gates and low-passes hold
        smax = p.cusum_max_s
        cs = p.cusum_step
        nu_last, self._nu_last = self._nu_last, nu
        if self._n_present >= 3:
            self._update_pairs(kr, ks)       # also while one is out: its pairs are current when it returns
        if nu >= 3:
            self._consistency_many(dt, used, thr_g, thr_s, thr_a)
            return
        if nu == 2 and nu_last >= 3:
            # from three or more down to two: the pair's residual goes on from its pairwise low-pass
            a, b = used
            r = self._R.get((min(a.k, b.k), max(a.k, b.k)))
            if r is not None:
                sg = 1.0 if a.k < b.k else -1.0
                a.lp_r = [sg * x for x in r[0:6]]
                b.lp_r = [-x for x in a.lp_r]
                a.lp_slow = [sg * x for x in r[6:9]]
                b.lp_slow = [-x for x in a.lp_slow]
        if nu == 2 and self._n_present == 2:
            # the common case: one residual, r_0 = y_0 − y_1 = −r_1, low-passed in place (fast: lp_r, all
            # six channels; slow gyro gate: lp_slow, a long low-pass and a tighter threshold for slowly
            # growing faults, ramps)
            a, b = used
            ay, by = a.y, b.y
            lpa, lpb = a.lp_r, b.lp_r
            lsa, lsb = a.lp_slow, b.lp_slow
            r6 = self._two_tap((a.k, b.k), [ay[c] - by[c] for c in range(6)])
            if r6 is None:
                return   # the first epoch of the pair after a gap: gates and low-passes hold
            for c in range(3):
                r = r6[c]
                x = lpa[c] + kr * (r - lpa[c])
                lpa[c] = x
                lpb[c] = -x
                x = lsa[c] + ks * (r - lsa[c])
                lsa[c] = x
                lsb[c] = -x
            for c in range(3, 6):
                x = lpa[c] + kr * (r6[c] - lpa[c])
                lpa[c] = x
                lpb[c] = -x
            eg = math.sqrt(lpa[0] * lpa[0] + lpa[1] * lpa[1] + lpa[2] * lpa[2]) / thr_g
            es = dead_norm3(lsa, dz) / thr_s
            a.e_slow = b.e_slow = es
            kx = 1.0
            if es > eg:
                eg = es
                if es > 1.0 and self._obs_early and self._obs_on:
                    kx = p.slow_excess_gain
            ea = math.sqrt(lpa[3] * lpa[3] + lpa[4] * lpa[4] + lpa[5] * lpa[5]) / thr_a
            # accumulated excess; one sample adds at most (cusum_step − 1)·dt (no gate fires on one sample)
            x = kx * (eg - 1.0)
            sg = a.S_g + dt * (x if x < cs - 1.0 else cs - 1.0)
            sg = 0.0 if sg < 0.0 else (smax if sg > smax else sg)
            sa = a.S_a + dt * (ea - 1.0 if ea < cs else cs - 1.0)
            sa = 0.0 if sa < 0.0 else (smax if sa > smax else sa)
            a.e_g = b.e_g = eg
            a.e_a = b.e_a = ea
            a.S_g = b.S_g = sg
            a.S_a = b.S_a = sa
            return
        if nu == 2:
            ref = None
        elif nu == 1:
            ref = used[0].y
        else:
            return
        repeating: bool | None = None   # an IMU in use repeating its reading (frozen?), when asked
        for im in self._imus:
            if not im.present:
                continue
            y = im.y
            if nu == 2 and im in used:
                other = used[1] if used[0] is im else used[0]
                r = other.y
            elif nu == 2:
                r = [0.5 * (used[0].y[c] + used[1].y[c]) for c in range(6)]
            else:
                r = ref
                if nu == 1 and im is used[0]:
                    im.lp_r = [0.0] * 6
                    im.lp_slow = [0.0, 0.0, 0.0]
                    im.S_g = im.S_a = im.e_g = im.e_a = 0.0
                    continue
            d = self._two_tap((im.k, -1), [y[c] - r[c] for c in range(6)])
            if d is None:
                continue
            lp = im.lp_r
            for c in range(6):
                lp[c] += kr * (d[c] - lp[c])
            ls = im.lp_slow
            for c in range(3):
                ls[c] += ks * (d[c] - ls[c])
            if im.state == EXCLUDED:
                if repeating is None:
                    repeating = any(u.stuck_n >= 2 for u in used)
                if not repeating:
                    im.res_slow = norm3(ls[0], ls[1], ls[2])
            self._gates(im, norm3(lp[0], lp[1], lp[2]) / thr_g, dead_norm3(ls, dz) / thr_s,
                        norm3(lp[3], lp[4], lp[5]) / thr_a, dt)

    def _two_tap(self, key: tuple[int, int], r6: list[float]) -> list[float] | None:
        """The residual ``r6`` (six channels) of ``key`` (a pair of IMUs, or an IMU against the IMUs in use)
        averaged with its value in the epoch before, the input of the consistency low-passes; None when it
        had none there (the first epoch after a gap of either: the low-passes and gates hold).

        Two IMUs read 0.5 ms apart see a vibration near the Nyquist frequency with a skew residual that
        alternates in sign from epoch to epoch (0.1–0.2 rad/s, 48 Hz, simulated hover and flight). A
        low-pass fed every epoch cancels it; one fed the epochs a lossy link left, at random, does not:
        20 % of the frames lost, the fast gyro gate reached 2.1 × its threshold (0.53 × on a sound link)
        and excluded a healthy IMU (hover seed 3; 1.23 × now, tests/test_lossy_link.py). The mean of two
        consecutive epochs has a zero at the Nyquist frequency (6 % left at 48 Hz) whichever epochs reach
        the low-pass. It delays the gates by half a period: the slow gyro ramp is excluded 0.05 s later on
        average (bench/faults.py --kinds gyro_bias_ramp)."""
        n = self._n_cons
        prev = self._r_prev.get(key)
        self._r_prev[key] = (n, r6)
        if prev is None or prev[0] != n - 1:
            return None
        rp = prev[1]
        return [0.5 * (r6[c] + rp[c]) for c in range(6)]

    def _gates(self, im: ImuState, eg: float, es: float, ea: float, dt: float, ranked: bool = False) -> None:
        """One IMU's gate statistics (fast and slow gyro, accelerometer: residual / threshold) and their
        accumulated excess (CUSUM, one sample adding at most ``(cusum_step − 1)·dt``, capped). The slow
        gate's excess counts ``slow_excess_gain``× where the residual attributes itself (``ranked``: three
        or more in use, to a partner of middle rank) or the two-IMU observers run since its early start."""
        p = self.params
        cs, smax = p.cusum_step, p.cusum_max_s
        im.e_fast = eg
        im.e_slow = es
        kx = (p.slow_excess_gain if es > 1.0 and es > eg and (ranked or self._obs_early and self._obs_on)
              else 1.0)
        im.e_g = eg = es if es > eg else eg
        im.e_a = ea
        x = kx * (eg - 1.0)
        x = im.S_g + dt * (x if x < cs - 1.0 else cs - 1.0)
        im.S_g = 0.0 if x < 0.0 else (smax if x > smax else x)
        x = im.S_a + dt * (ea - 1.0 if ea < cs else cs - 1.0)
        im.S_a = 0.0 if x < 0.0 else (smax if x > smax else x)

    def _update_pairs(self, kr: float, ks: float) -> None:
        """Low-passed pairwise residuals y_i − y_j of the IMUs with data (three or more present)."""
        R = self._R
        pres = [im for im in self._imus if im.present]
        for i, a in enumerate(pres):
            ay = a.y
            for b in pres[i + 1:]:
                by = b.y
                key = (a.k, b.k)
                r = R.get(key)
                if r is None:
                    R[key] = r = [0.0] * 9
                d = self._two_tap(key, [ay[c] - by[c] for c in range(6)])
                if d is None:
                    continue             # the pair's first epoch after a gap: its low-passes hold
                for c in range(6):
                    r[c] += kr * (d[c] - r[c])
                for c in range(3):
                    r[6 + c] += ks * (d[c] - r[6 + c])

    def _consistency_many(self, dt: float, used: list[ImuState], thr_g: float, thr_s: float, thr_a: float) -> None:
        """Three or more IMUs in use: each IMU's residual is its low-passed difference to another IMU, the
        one of rank ⌈m/2⌉ (smallest first) among its m partners (the IMUs in use other than itself), per
        gate (fast and slow gyro, accelerometer). A healthy IMU has enough healthy partners for that rank
        to be a healthy pair; a faulty one has none. The residual to the median of all (itself included)
        shrank the faulty one's by the spread of the others: a 1 m/s² accelerometer step under vibration
        stood at 1.1 × its gate and took up to 1.2 s to fire with three IMUs."""
        R = self._R
        dz = self._dz
        for im in self._imus:
            if not im.present:
                continue
            fast, slow, acc = [], [], []
            for j in used:
                if j is im:
                    continue
                r = R[(im.k, j.k) if im.k < j.k else (j.k, im.k)]
                fast.append(norm3(r[0], r[1], r[2]))
                acc.append(norm3(r[3], r[4], r[5]))
                slow.append(dead_norm3(r[6:9], dz))
            m = (len(fast) + 1) // 2 - 1
            fast.sort()
            slow.sort()
            acc.sort()
            self._gates(im, fast[m] / thr_g, slow[m] / thr_s, acc[m] / thr_a, dt, ranked=True)

    # ------------------------------------------------------------------ per-sensor evidence

    def _no_motion(self, im: ImuState) -> bool:
        """Whether the reading of an IMU in use carries no motion: pinned at full range (SATURATED), or
        frozen for ``stuck_s`` while an excluded IMU's rate, low-passed over ``tau_resid_s``, is
        ``fallback_frozen_rads`` from it (or ``fallback_frozen_bias_factor`` × that IMU's own gyro error,
        ``ImuState.res_slow``, if less), or ``fallback_frozen_clean_rads`` (0: at once) where that IMU's
        gyro is not in doubt (``R_GYRO_IN_DOUBT``: excluded for noise, an accelerometer split, a timeout),
        then for as long as it stays frozen. A frozen reading at rest is still the right one, and a spare
        with a gyro bias would be worse: against such a spare frozen counts only where its rate says the
        body turns, further from the frozen reading than its own error could explain. A spare excluded
        for noise or its accelerometer still has a gyro to go by, and no healthy chip's reading stays
        frozen: a simulated BNO055 repeats a reading for one sample at most, 10 ms at 100 Hz, 2.5 ms at
        400 Hz, and ``stuck_s`` is 0.1 s (the frozen IMU's accelerometer is frozen with its gyro, so it
        corrects nothing either)."""
        if im.saturated:
            return True
        p = self.params
        if im.stuck_n < p.stuck_min_samples or (im.last_sample_t or 0) - im.stuck_t0 < p.stuck_s * 1e6 - 1:
            return False
        if self._fallback is not None:
            return True
        for o in self._imus:
            if o.state == EXCLUDED and o.present:
                d = norm3(o.lp_r[0], o.lp_r[1], o.lp_r[2])
                if o.excl_reasons & R_GYRO_IN_DOUBT:
                    thr = p.fallback_frozen_rads
                    if p.fallback_frozen_bias_factor > 0.0 and p.fallback_frozen_bias_factor * o.res_slow < thr:
                        thr = p.fallback_frozen_bias_factor * o.res_slow
                    if p.fallback_frozen_rads > 0.0 and d > thr:
                        return True
                elif d >= p.fallback_frozen_clean_rads:
                    return True
        return False

    def _spare(self) -> ImuState | None:
        """The excluded IMU to use alone when none in use has a reading with motion in it: one that
        delivered one within range this epoch, the one in use already, else one whose gyro is not in doubt
        (``R_GYRO_IN_DOUBT``) before one whose gyro is, and among those the one clean for longest (then the
        lower index), so that two spares delivering in turn do not alternate. Its exclusion stands (it is
        re-admitted only by :meth:`_readmission`); its bias or noise still carries the motion, a pinned
        ±2000 °/s, a frozen reading or a gap in a manoeuvre do not (bench/double_faults.py)."""
        if self._fallback is not None:
            cur = self._imus[self._fallback]
            if cur.state == EXCLUDED and cur.present and not cur.saturated:
                return cur                   # the one in use already, while it delivers
        best = None
        best_key = (False, 0.0)
        for im in self._imus:
            if im.state == EXCLUDED and im.present and not im.saturated:
                key = (not im.excl_reasons & R_GYRO_IN_DOUBT, im.clean_s)
                if best is None or key > best_key:
                    best, best_key = im, key
        return best

    def _set_fallback(self, k: int | None, t: int) -> None:
        """Start (``k``), change or end (None) the fallback (logged; the health weights show it)."""
        old = self._fallback
        self._fallback = k
        self._health_dirty = True
        if k is not None:
            log.log(logging.WARNING if old is None else logging.INFO,
                    "t=%.3f s IMU%d used alone as a fallback: no IMU in use has a reading with motion in it",
                    t * 1e-6, k + 1)
        elif old is not None:
            log.info("t=%.3f s IMU%d fallback ended", t * 1e-6, old + 1)

    def _hard_reasons(self, im: ImuState) -> int:
        """Per-sensor fault reasons active now (without disagreement)."""
        p = self.params
        r = im.reasons & R_TIMEOUT
        others = [o for o in self._imus if o is not im and o.present and o.state != EXCLUDED]
        if im.present:
            if im.stuck_n >= p.stuck_min_samples and \
                    (im.last_sample_t or 0) - im.stuck_t0 >= p.stuck_s * 1e6 - 1 and \
                    any(o.stuck_n < p.stuck_min_samples for o in others):
                r |= R_STUCK
            if im.sat_s >= p.sat_persist_s and any(not o.saturated for o in others):
                r |= R_SATURATION
            if im.noise_s >= p.noise_persist_s or im.noise_fl_s >= p.noise_floor_persist_s:
                r |= R_NOISE
        if im.i2c_bucket >= p.i2c_burst:
            r |= R_I2C_ERRORS
        if im.chip_n >= p.chip_err_samples:
            r |= R_CHIP_ERROR
        return r

    def _noise_ratio(self, im: ImuState, pool: list[ImuState]) -> float:
        others = [o for o in pool if o is not im]
        if not others:
            return 1.0
        vg = im.var[0] + im.var[1] + im.var[2]
        va = im.var[3] + im.var[4] + im.var[5]
        rg = vg / median([o.var[0] + o.var[1] + o.var[2] for o in others])
        ra = va / median([o.var[3] + o.var[4] + o.var[5] for o in others])
        # as with two IMUs, the raw second-difference power must stand out too: the common-part removal
        # can drive the others' noise-only variances to the floor while vibration (sampled at different
        # chip instants, through different lever arms) keeps one IMU's up (3 × 400 Hz nominal flight)
        dg = im.pw[2] / median([o.pw[2] for o in others])
        da = im.pw[3] / median([o.pw[3] for o in others])
        rg = rg if rg < dg else dg
        ra = ra if ra < da else da
        return rg if rg > ra else ra

    def _floors(self, im: ImuState) -> tuple[float, float]:
        """IMU ``im``'s spectral noise floors (Σ gyro (rad/s)², Σ accel (m/s²)²), at least the variance
        floors (a noiseless simulated sensor)."""
        f = im.nf.floors
        lo = self._nf_min
        return (f[0] if f[0] > lo[0] else lo[0], f[1] if f[1] > lo[1] else lo[1])

    def _floors_hi(self, im: ImuState) -> tuple[float, float]:
        """IMU ``im``'s spectral noise floors as evidence that they rose: each the smaller of the median
        floor and of the latest two blocks that do not overlap (``NoiseFloor.recent``; a step in one
        sample lifts only the two overlapping blocks it lies in)."""
        f = self._floors(im)
        r = im.nf.recent
        return (r[0] if r[0] < f[0] else f[0], r[1] if r[1] < f[1] else f[1])

    def _floor_ratio(self, im: ImuState, pool: list[ImuState], gate: float) -> float:
        """The larger of IMU ``im``'s spectral noise floors (gyro, accel) over the others' median; where it
        passes ``gate``, with its floors as :meth:`_floors_hi` (which are at most the median ones)."""
        fo = [self._floors(o) for o in pool if o is not im]
        mg = median([x[0] for x in fo])
        ma = median([x[1] for x in fo])
        f = self._floors(im)
        rg, ra = f[0] / mg, f[1] / ma
        if rg > gate or ra > gate:
            f = self._floors_hi(im)
            rg, ra = f[0] / mg, f[1] / ma
        return rg if rg > ra else ra

    def _hard_evidence(self, dt: float, t: int) -> None:
        p = self.params
        imus = self._imus
        pool = inuse = [im for im in imus if im.present and im.state != EXCLUDED]
        if len(pool) == 1 and self._n_out and p.timeout_challenge and self._fallback is None:
            # the last IMU in use and one back from a timeout or I²C errors alone (_challenge) are a pair for
            # the noise test: else a blow-up on the last one had nothing to be compared with
            for im in imus:
                if self._challenger_ok(im):
                    pool = sorted(pool + [im], key=lambda x: x.k)
                    break
        nr = p.noise_ratio
        nmin = p.noise_min_samples
        if len(pool) == 2 and pool[0].nvar >= nmin and pool[1].nvar >= nmin:
            a, b = pool
            # the noise-only variances (ga, aa) must differ, and so must the raw second-difference
            # powers (gA, aA; vibration sampled at different chip instants is not common, yet not a fault)
            ga, aa, gA, aA = a.pw
            gb, ab, gB, aB = b.pw
            # ... and the other IMU's must have stayed near its own slow baseline: vibration starting
            # (take-off) grows both, one chip sooner than the other; a noise blow-up grows one only
            kb = dt / p.noise_base_tau_s
            st = p.noise_other_stable
            bga, baa = a.Dbase
            bgb, bab = b.Dbase
            hit_a = (ga > nr * gb and gA > nr * gB and gB < st * bgb) or \
                (aa > nr * ab and aA > nr * aB and aB < st * bab)
            hit_b = (gb > nr * ga and gB > nr * gA and gA < st * bga) or \
                (ab > nr * aa and aB > nr * aA and aA < st * baa)
            # spectral floors: a white blow-up lifts every bin of one IMU, vibration lines only a few
            # (noisefloor.py). The other's floor must have stayed near its own baseline and this one's
            # must have risen above its own (a frozen partner is no evidence against a healthy IMU).
            # Being a median over spectra, the test persists by itself: noise_floor_persist_s.
            nfa, nfb = a.nf, b.nf
            fl_a = fl_b = False
            floors = nfa.n >= p.noise_floor_spectra and nfb.n >= p.noise_floor_spectra
            if floors:
                fr = p.noise_floor_ratio
                fa, fb = self._floors(a), self._floors(b)
                if a.Fbase is None or b.Fbase is None:
                    a.Fbase, b.Fbase = fa, fb
                Ba, Bb = a.Fbase, b.Fbase
                # ... and by its latest two disjoint blocks too (_floors_hi, at most its median floors:
                # asked only where the median has risen)
                fl_a = _floor_rose(fa, fb, Ba, Bb, fr, st) and _floor_rose(self._floors_hi(a), fb, Ba, Bb, fr, st)
                fl_b = _floor_rose(fb, fa, Bb, Ba, fr, st) and _floor_rose(self._floors_hi(b), fa, Bb, Ba, fr, st)
            a.noise_fl_s = a.noise_fl_s + dt if fl_a else 0.0
            b.noise_fl_s = b.noise_fl_s + dt if fl_b else 0.0
            a.noise_s = a.noise_s + dt if hit_a or fl_a else 0.0
            b.noise_s = b.noise_s + dt if hit_b or fl_b else 0.0
            if floors and not (a.noise_s or b.noise_s):
                a.Fbase = (Ba[0] + kb * (fa[0] - Ba[0]), Ba[1] + kb * (fa[1] - Ba[1]))
                b.Fbase = (Bb[0] + kb * (fb[0] - Bb[0]), Bb[1] + kb * (fb[1] - Bb[1]))
            if not (a.noise_s or b.noise_s):
                a.Dbase = (bga + kb * (gA - bga), baa + kb * (aA - baa))
                b.Dbase = (bgb + kb * (gB - bgb), bab + kb * (aB - bab))
        elif len(pool) >= 3 and all(im.nvar >= nmin for im in pool):
            fr = p.noise_floor_ratio
            floors = all(im.nf.n >= p.noise_floor_spectra for im in pool)
            for im in pool:
                fl = floors and self._floor_ratio(im, pool, fr) > fr
                im.noise_fl_s = im.noise_fl_s + dt if fl else 0.0
                im.noise_s = im.noise_s + dt if fl or self._noise_ratio(im, pool) > nr else 0.0
        if inuse:
            # an excluded IMU's noise evidence, against the IMUs in use: it must end when the blow-up
            # does (readmission needs noise_s == 0); raw second-difference powers and spectral floors
            fr = p.noise_floor_ratio
            floors = all(o.nf.n >= p.noise_floor_spectra for o in inuse)
            for im in imus:
                if im.state == EXCLUDED and im.present and im.nvar >= nmin and im not in pool:
                    fl = floors and im.nf.n >= p.noise_floor_spectra and self._floor_ratio(im, inuse + [im], fr) > fr
                    im.noise_fl_s = im.noise_fl_s + dt if fl else 0.0
                    hit = fl or im.pw[2] > nr * median([o.pw[2] for o in inuse]) or \
                        im.pw[3] > nr * median([o.pw[3] for o in inuse])
                    im.noise_s = im.noise_s + dt if hit else 0.0
        hp = 0.5 * p.persist_s
        smin = p.stuck_min_samples
        burst = p.i2c_burst
        chip = p.chip_err_samples
        for im in imus:
            if im.state == HEALTHY and not im.reasons and im.stuck_n < smin and not im.sat_s \
                    and im.i2c_bucket < burst and im.chip_n < chip and not im.calib_drop and not im.noise_s \
                    and im.S_g <= hp and im.S_a <= hp:
                continue  # nothing to look at (the common case)
            r = self._hard_reasons(im)
            soft = R_CALIBRATION if im.calib_drop else 0
            keep = im.reasons & (R_DISAGREE_GYR | R_DISAGREE_ACC | R_UNRESOLVED
                                 | R_REFERENCE | R_MAG_DISTURBED)
            if im.state in (HEALTHY, SUSPECT, READMITTING):
                if r:
                    if self._can_exclude(im, r):
                        self._exclude(im, t, r | soft)
                        self._restore_challenger(t, im)
                        continue
                    im.reasons = r | soft | keep
                    if im.state != SUSPECT:
                        why = ("silent, and no other usable IMU delivered meanwhile" if r == R_TIMEOUT
                               else "evidence, but no other IMU")
                        self._set_state(im, SUSPECT, t, im.reasons, why)
                    continue
                new_r = soft | keep | (im.reasons & R_TIMEOUT)
                suspicious = bool(soft) or im.S_g > 0.0 or im.S_a > 0.0 or im.noise_s > 0.0 or \
                    im.stuck_n >= p.stuck_min_samples or bool(keep & R_UNRESOLVED)
                im.reasons = new_r
                if im.state == HEALTHY and suspicious and (soft or im.S_g > 0.5 * p.persist_s
                                                                    or im.S_a > 0.5 * p.persist_s):
                    self._set_state(im, SUSPECT, t, im.reasons | self._gate_bits(im),
                                    "evidence accumulating")
                elif im.state == SUSPECT and not suspicious and not (im.reasons & HARD_REASONS):
                    self._set_state(im, HEALTHY, t, im.reasons, "evidence cleared")
            else:  # EXCLUDED: keep the live evidence for the re-admission test
                im.reasons = (im.excl_reasons & ~HARD_REASONS) | r | soft

    @staticmethod
    def _gate_bits(im: ImuState) -> int:
        r = 0
        if im.S_g > 0.0:
            r |= R_DISAGREE_GYR
        if im.S_a > 0.0:
            r |= R_DISAGREE_ACC
        return r

    def _can_exclude(self, im: ImuState, reasons: int) -> bool:
        """Never exclude the last IMU with data, except when it gives no data (I²C errors, or a timeout)
        or an IMU back from a timeout or I²C errors alone, with no evidence against it, can take over
        (``_challenger_for``).

        A timeout alone excludes an IMU only while another usable IMU delivered all along its silence:
        a silence the IMUs share is a board, bus or link outage, not a fault of one of them, and an IMU
        set aside for it would be lost for the whole re-admission period after the link came back."""
        if reasons & R_TIMEOUT and not reasons & (HARD_REASONS & ~R_TIMEOUT):
            return self._silent_alone(im)
        if reasons & (R_TIMEOUT | R_I2C_ERRORS):
            return True
        others = [o for o in self._imus if o is not im and o.state != EXCLUDED
                  and not (o.reasons & R_TIMEOUT)]
        return bool(others) or self._challenger_for(im) is not None

    def _silent_alone(self, im: ImuState) -> bool:
        """Another usable IMU has delivered for a whole timeout of ``im`` while ``im`` was silent."""
        t = self._t_last
        if t is None:
            return False
        lim = self._epochs.timeout_us(im.k)
        since = im.last_sample_t if im.last_sample_t is not None else self._epochs.first_t
        for o in self._imus:
            if o is im or o.state == EXCLUDED or not o.present or o.reasons & R_TIMEOUT:
                continue
            if t - max(o.run_t0, since if since is not None else o.run_t0) > lim:
                return True
        return False


    # ------------------------------------------------------------------ exclusion and re-admission

    def _silence_ended(self, im: ImuState, t: int, last: int, lost: int, per: float) -> None:
        """IMU ``im`` delivers at ``t`` after a silence since ``last`` that was a timeout; ``lost``: its frames
        lost in transit meanwhile (``seq``). Frames the board sent all along (the silence within 1.5 periods
        of the lost ones) make it the link's, not the IMU's: an exclusion for that silence alone is
        withdrawn, not counted for the re-admission backoff, and an excluded IMU keeps its clean time.
        Else (a dropout: the board had no reading to send) the clean time starts again."""
        if not (lost and per > 0.0 and t - last <= (lost + 1.5) * per):
            im.clean_s = 0.0
            return
        if im.state == EXCLUDED and im.excl_reasons == R_TIMEOUT and im.excl_t > last:
            im.n_excl -= 1
            self._restore(im, t, HEALTHY, 0, "its %.0f ms silence was the link's: %d of its frames lost in "
                          "transit" % ((t - last) * 1e-3, lost))

    def _exclude(self, im: ImuState, t: int, reasons: int) -> None:
        if im.state == EXCLUDED:
            return
        im.n_excl += 1
        im.excl_t = t
        im.excl_reasons = reasons
        im.reasons = reasons
        im.clean_s = 0.0
        im.weight = 0.0
        im.res_slow = math.inf
        self._set_state(im, EXCLUDED, t, reasons, "excluded")
        if self._held == im.k:
            self._held = None

    def _readmit_period(self, im: ImuState) -> float:
        p = self.params
        return min(p.readmit_max_s, p.readmit_s * p.readmit_backoff ** max(0, im.n_excl - 1))

    def _readmission(self, dt: float, t: int) -> None:
        p = self.params
        rf = p.readmit_frac
        rs = p.readmit_slow_frac
        for im in self._imus:
            if im.state == READMITTING:
                if im.reasons & HARD_REASONS or im.S_g > p.persist_s or im.S_a > p.persist_s:
                    self._exclude(im, t, (im.reasons & HARD_REASONS) | self._gate_bits_fired(im))
                elif (t - im.ramp_t0) * 1e-6 >= p.ramp_s:
                    im.healthy_since = t
                    self._set_state(im, HEALTHY, t, im.reasons, "re-admitted")
                continue
            if im.state != EXCLUDED:
                continue
            if im.excl_reasons & R_UNRESOLVED and self._held is None:
                # the held partner is gone: nothing left to compare with; treat as a normal exclusion
                im.excl_reasons &= ~R_UNRESOLVED
            if not im.present:
                # a skipped sample or a silence: the clean time holds (a silence that was no link loss
                # starts it again when the IMU is back, _silence_ended)
                continue
            clean = (im.present and not (im.reasons & HARD_REASONS) and im.stuck_n < max(1, p.stuck_min_samples // 2)
                     and im.noise_s == 0.0 and im.S_g == 0.0 and im.S_a == 0.0
                     and im.e_fast < 1.0 and im.e_slow < rs and im.e_a < rf)
            im.clean_s = im.clean_s + dt if clean else 0.0
            if im.clean_s >= self._readmit_period(im):
                if im.excl_reasons & R_UNRESOLVED:
                    # agreement is back after an unresolved split: average again
                    self._clear_unresolved(t, None)
                im.excl_reasons = 0
                im.reasons = 0
                im.ramp_t0 = t
                self._set_state(im, READMITTING, t, 0,
                                f"clean for {im.clean_s:.1f} s, weight ramping in")

    # ------------------------------------------------------------------ weighting, eqs. (9)-(10)

    def _combine(self, t: int, used: list[ImuState], t_out: int) -> VirtualImuSample:
        """Eqs. (9)–(10) per axis with the variance floor (already in ``var``) and the weight cap; the
        sample is stamped ``t_out`` (µs)."""
        p = self.params
        n = len(used)
        if n == 1:
            im = used[0]
            fused = list(im.y)
            fvar = list(im.var)     # (its slow share was measured against IMUs now out of use)
            ws = [1.0]
        elif n == 2 and not self._n_out:
            a, b = used
            cap = self._cap2
            lo = 1.0 - cap
            fused = []
            fvar = []
            wsum = 0.0
            for ya, yb, va, vb, sa, sb in zip(a.y, b.y, a.var, b.var, a.svar, b.svar):
                va += sa
                vb += sb
                wa = vb / (va + vb)          # (1/va) / (1/va + 1/vb)
                if wa > cap:
                    wa = cap
                elif wa < lo:
                    wa = lo
                wb = 1.0 - wa
                fused.append(wa * ya + wb * yb)
                fvar.append(wa * wa * va + wb * wb * vb)
                wsum += wa
            wsum *= 1.0 / 6.0
            ws = [wsum, 1.0 - wsum]
        else:
            ramp = []
            for im in used:
                r = 1.0
                if im.state == READMITTING:
                    r = (t - im.ramp_t0) * 1e-6 / p.ramp_s
                    r = 0.0 if r < 0.0 else (1.0 if r > 1.0 else r)
                ramp.append(r)
            n_eff = sum(1 for r in ramp if r > 0.0) or 1
            cap = min(1.0, p.weight_cap_factor / n_eff) if n_eff > 1 else 1.0
            fused = [0.0] * 6
            fvar = [0.0] * 6
            share = [0.0] * n
            tv = [[v + s_ for v, s_ in zip(im.var, im.svar)] for im in used]
            for c in range(6):
                inv = [ramp[i] / tv[i][c] for i in range(n)]
                G = sum(inv)
                if G <= 0.0:
                    inv = [1.0] * n
                    G = float(n)
                w = [x / G for x in inv]
                if max(w) > cap:
                    w = cap_weights(w, cap, ramp)
                fc = 0.0
                vc = 0.0
                for i in range(n):
                    wi = w[i]
                    fc += wi * used[i].y[c]
                    vc += wi * wi * tv[i][c]
                    share[i] += wi
                fused[c] = fc
                fvar[c] = vc
            ws = [x / 6.0 for x in share]
        if n != self.n:
            for im in self._imus:
                im.weight = 0.0
        for im, w in zip(used, ws):
            im.weight = w
        # relative offsets: learned while all used IMUs agree and are healthy (running mean first), then
        # every such epoch's residuals summed and applied every 8 of them (they are slow; _sum_offsets)
        if n >= 2 and self._held is None and all(im.state == HEALTHY and im.S_g == 0.0
                                                 and im.S_a == 0.0 for im in used):
            if self._n_off * self._dt < p.offset_learn_s:
                self._update_offsets(used, fused)
            else:
                self._sum_offsets(used)
        elif n == 1 and self._n_out and self._held is None and self._fallback is None and p.offset_release_s > 0.0:
            if self._off_n:
                self._drop_offset_sums()     # (the pair's last few epochs; the release moves the offsets now)
            self._release_offsets(used[0])
        self._f = fused
        self._track_alpha(fused)
        mag = self._fuse_mag(t) if self._any_mag_new else None
        # a split epoch (one IMU's sample skipped, _skipped) continues the window on the other gyro
        if (n >= 2 or n == 1 and self._skipped()) and self._held is None and not self._obs_on \
                and not self._n_out:
            self._mref.step(self._dt, fused[0], fused[1], fused[2], mag)
        else:
            self._mref.reset_window()
        if n != self._health_n:
            # an IMU dropped out of (or came back into) this epoch: the weights jumped, report them now
            self._health_n = n
            self._health_dirty = True
        self._refresh_health()
        if n == 1:
            temp = used[0].temp_c
            host = used[0].t_host_s
        elif n == 2:
            a, b = used
            temp = 0.5 * (a.temp_c + b.temp_c)
            host = a.t_host_s if b.t_host_s is None or (a.t_host_s is not None and a.t_host_s > b.t_host_s) \
                else b.t_host_s
        else:
            temp = sum(im.temp_c for im in used) / n
            hosts = [im.t_host_s for im in used if im.t_host_s is not None]
            host = max(hosts) if hosts else None
        return VirtualImuSample(
            t_out, (fused[3], fused[4], fused[5]), (fused[0], fused[1], fused[2]), mag,
            (fvar[3], fvar[4], fvar[5]), (fvar[0], fvar[1], fvar[2]), self._health,
            self._held is not None or self._wait_t0 is not None or self._fallback is not None, n, temp, host)

    def _track_alpha(self, f: list[float]) -> None:
        """The slow gate's allowances: LP(|ω|) and, per body axis, LP(|ω̇_c|) (low-pass ``tau_slow_s``) of
        the fused gyro low-passed at second order (``alpha_tau_s``), ω̇ its difference; and the smoothed
        epoch period T."""
        p = self.params
        dt = self._dt
        T = self._T
        T = self._T = dt if T is None else T + dt / (1.0 + dt) * (dt - T)     # τ 1 s
        c = self._wl_c
        if c is None or abs(T - self._wl_c_T) > 0.05 * self._wl_c_T:
            # a cut-off near Nyquist (telemetry at a few Hz, tlog replay) has no vibration left to remove:
            # the gyro is taken as it is
            fc = math.sqrt(2.0) / (2.0 * math.pi * p.alpha_tau_s)
            self._wl_c = c = butter2_coeffs(p.alpha_tau_s, T) if fc * T < 0.25 else (1.0, 0.0, 0.0, 0.0, 0.0)
            self._wl_c_T = T
        wl = lp2_vec(f[0:3], self._wl_st, c)
        prev = self._wl
        self._wl = wl
        ks = dt / (p.tau_slow_s + dt)
        self._w_lp += ks * (norm3(wl[0], wl[1], wl[2]) - self._w_lp)
        if prev is not None:
            al = self._alpha_lp
            for c in range(3):
                al[c] += ks * (abs(wl[c] - prev[c]) / dt - al[c])

    def _release_offsets(self, im: ImuState) -> None:
        """With one IMU left after an attributed exclusion, its gyro offset decays to zero (τ =
        ``offset_release_s``; bumpless, the estimator follows the reported bias shift) and its
        accelerometer offset over ``offset_release_acc_s`` (0: at once); then the virtual IMU is that
        IMU. The other IMUs' offsets move by the same amounts, so their residuals (re-admission) do not
        change."""
        p = self.params
        a = self._dt / p.offset_release_s
        b = 1.0 if p.offset_release_acc_s <= self._dt else self._dt / p.offset_release_acc_s
        o = im.o
        d = [a * o[0], a * o[1], a * o[2], b * o[3], b * o[4], b * o[5]]
        if not any(d):
            return
        for other in self._imus:
            o = other.o
            for c in range(6):
                o[c] -= d[c]
        sh = self._gyr_shift
        self._gyr_shift = (sh[0] + d[0], sh[1] + d[1], sh[2] + d[2])

    def _sum_offsets(self, used: list[ImuState]) -> None:
        """One epoch of the offsets' slow update (after ``offset_learn_s``): each used IMU's residual to
        the used IMUs' mean, y_k − ȳ (zero-sum), added to its sum; every 8 such epochs into the offsets
        (:meth:`_apply_offsets`).

        Every epoch counts. Updating on every 8th epoch alone sampled the skew residual of a vibration
        near the Nyquist frequency (two IMUs read 0.5 ms apart; 60 mrad/s at 48 Hz in simulated flight)
        at 12.5 Hz: a coherent alias that averaged out only while no epoch was missing. Frames lost at
        random broke its phase and made it noise: 10 % lost from 10 s on, flight seed 1, the gyro
        offsets 1.8 mrad/s off those of a sound link at 20 s (0.21 now; tests/test_lossy_link.py), which
        the slow gyro gate read as a disagreement (excluded at 26 s)."""
        n = len(used)
        sums = self._off_sum
        if n == 2:
            u, v = used
            su, sv = sums[u.k], sums[v.k]
            uy, vy = u.y, v.y
            for c in range(6):
                d = 0.5 * (uy[c] - vy[c])
                su[c] += d
                sv[c] -= d
        else:
            for c in range(6):
                m = sum(im.y[c] for im in used) / n
                for im in used:
                    sums[im.k][c] += im.y[c] - m
        self._off_n += 1
        if self._off_n == 8:
            self._apply_offsets()

    def _apply_offsets(self) -> None:
        """The summed residuals (:meth:`_sum_offsets`) into the offsets, each epoch's at dt / ``offset_tau_s``
        (clipped at ``offset_max_*``)."""
        a = self._dt / self.params.offset_tau_s
        lim = self._off_lim
        self._n_off += 8
        for im in self._imus:
            sm = self._off_sum[im.k]
            o = im.o
            for c in range(6):
                if sm[c]:
                    x = o[c] + a * sm[c]
                    L = lim[c]
                    o[c] = x if -L < x < L else (L if x > 0 else -L)
                    sm[c] = 0.0
        self._off_n = 0

    def _drop_offset_sums(self) -> None:
        for sm in self._off_sum:
            sm[:] = [0.0] * 6
        self._off_n = 0

    def _update_offsets(self, used: list[ImuState], fused: list[float]) -> None:
        """The offsets' running mean over the first ``offset_learn_s`` of agreement."""
        p = self.params
        n = len(used)
        self._n_off += 1
        a = max(self._dt / p.offset_tau_s, 1.0 / self._n_off)
        lim = self._off_lim
        if n == 2:
            # the general rule below for a pair, without the nested lists: each offset moves by its
            # increment a·(y − f) less the pair's mean increment (as sum()/2: 0.0 + x + y), clipped
            u, v = used
            uy, vy, uo, vo = u.y, v.y, u.o, v.o
            for c in range(6):
                f = fused[c]
                iu = a * (uy[c] - f)
                iv = a * (vy[c] - f)
                m = (0.0 + iu + iv) / n
                L = lim[c]
                x = uo[c] + iu - m
                uo[c] = x if -L < x < L else (L if x > 0 else -L)
                x = vo[c] + iv - m
                vo[c] = x if -L < x < L else (L if x > 0 else -L)
            return
        inc = [[a * (y - f) for y, f in zip(im.y, fused)] for im in used]
        mean_inc = [sum(x[c] for x in inc) / n for c in range(6)]
        for im, x in zip(used, inc):
            o = im.o
            for c in range(6):
                v = o[c] + x[c] - mean_inc[c]
                L = lim[c]
                o[c] = v if -L < v < L else (L if v > 0 else -L)

    # ------------------------------------------------------------------ states, events, health

    def _set_state(self, im: ImuState, new: Health, t: int, reasons: int, why: str) -> None:
        old = im.state
        im.state = new
        self._n_out = sum(1 for x in self._imus if x.state in (EXCLUDED, READMITTING))
        if new == HEALTHY and old != HEALTHY and old != SUSPECT:
            im.healthy_since = t
        self._emit(im, t, old, new, reasons, why)

    def _emit(self, im: ImuState, t: int, old: Health, new: Health, reasons: int, why: str) -> None:
        text = f"IMU{im.k + 1} {new.name}: {why} ({_reason_text(reasons)})"
        self.events.append(FusionEvent(t, im.k, old, new, FaultReason(reasons), text))
        self._health_dirty = True
        level = logging.WARNING if new == EXCLUDED or reasons & R_MAG_DISTURBED \
            else logging.INFO
        log.log(level, "t=%.3f s %s", t * 1e-6, text)
        self._health_key = None

    def _refresh_health(self) -> None:
        """Rebuild the ImuHealth tuple after a transition, and every 10th epoch when a reason bit or
        flag changed or a weight moved by more than 0.01 (the tuple is shared by the epochs between)."""
        self._hc += 1
        if not self._health_dirty and self._hc < 10:
            return
        self._hc = 0
        imus = self._imus
        key = tuple([(im.state, im.reasons, im.mag_excl) for im in imus])
        if self._health_dirty or key != self._health_key or \
                any(abs(im.weight - w) > 0.01 or abs(im.mag_weight - m) > 0.01
                    for im, (w, m) in zip(imus, self._w_rep)):
            self._health_dirty = False
            self._health_key = key
            self._w_rep = [(im.weight, im.mag_weight) for im in imus]
            self._health = self._build_health()

    def _build_health(self) -> tuple[ImuHealth, ...]:
        return tuple(ImuHealth(im.k, im.state, round(im.weight, 4), round(im.mag_weight, 4), FaultReason(im.reasons),
                               im.mag_excl) for im in self._imus)


def _bodies(bodies: list, raws: list) -> tuple[BodyImuSample | None, ...]:
    return tuple(None if b is None else BodyImuSample(r.imu, r.t_us, b[0], b[1], b[2])
                 for b, r in zip(bodies, raws))


