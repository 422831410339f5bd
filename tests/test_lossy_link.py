"""A link that loses frames in transit: no IMU is at fault, so none may be set aside for it.

Frames lost on the wire leave gaps in an IMU's ``seq``; a board-side dropout does not (protocol.md). The
aligner measures the loss and lengthens the timeout (align.py, 4.), a timeout the link caused is withdrawn
once the IMU's ``seq`` shows it (fusion.VirtualImu._silence_ended), and the consistency gates and the
offsets do not read the vibration through the random gaps (VirtualImu._two_tap, _sum_offsets); a lane
steps on the virtual IMU over the samples it lost (Pipeline._fill). ``python bench/lossy_link.py`` prints
the figures over boards and loss rates."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest

from test_align import sample
from simmounts import run_pipeline
from vimu_mav.align import EpochAligner
from vimu_mav.fusion import FusionParams
from vimu_mav.protocol import decode_all
from vimu_mav.samples import Health, ImuSample
from vimu_mav.sim import BoardSim, SimConfig


def _run(faults=(), seed=0, scenario="flight", duration_s=30.0, drop=None, on_epoch=None):
    """A simulated session through the service's pipeline; ``drop(sample)`` removes decoded samples as a
    link would (their ``seq`` numbers stay used). Returns the pipeline, its epochs and its fusion events."""
    sim = BoardSim(SimConfig(scenario=scenario, duration_s=duration_s, seed=seed, faults=tuple(faults)))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    if drop is not None:
        events = [e for e in events if not (isinstance(e, ImuSample) and drop(e))]
    return run_pipeline(sim, events, on_epoch=on_epoch)


def _feed(ea: EpochAligner, t0_s: float, t1_s: float, loss: float, rng: random.Random, seq: list[int]) -> None:
    """Two IMUs at 100 Hz, read 0.5 ms apart, each frame lost with probability ``loss`` (its seq used)."""
    for n in range(int(round(t0_s * 100)), int(round(t1_s * 100))):
        for k in (0, 1):
            seq[k] = (seq[k] + 1) & 0xFFFF
            if rng.random() >= loss:
                ea.push(sample(k, n * 10_000 + 500 * k, seq=seq[k]), None)


def test_the_timeout_grows_with_the_frames_lost_in_transit_and_comes_back_on_a_sound_link():
    """3 periods on a sound link; 20 % of the frames lost for 10 s: the measured rate near 0.2 and the n
    periods with pⁿ = 1e-6; 20 s of a sound link after it: 3 periods again."""
    ea = EpochAligner(2, timeout_periods=3.0, loss_risk=1e-6, loss_max_periods=20.0)
    rng = random.Random(1)
    seq = [0, 0]
    _feed(ea, 0.0, 5.0, 0.0, rng, seq)
    assert ea.loss_rate == 0.0 and ea.timeout_periods_now == 3.0
    assert ea.timeout_us(0) == pytest.approx(30_000.0, rel=0.01)
    _feed(ea, 5.0, 15.0, 0.2, rng, seq)
    p = ea.loss_rate
    assert 0.15 < p < 0.26, p
    # a silence of n periods is the loss alone with a chance of p^n: n for p^n = 1e-6 (the rate of the
    # last decay step, at most 10 ms old)
    assert ea.timeout_periods_now == pytest.approx(math.log(1e-6) / math.log(p), rel=0.02)
    assert 7.0 < ea.timeout_periods_now < 10.5
    _feed(ea, 15.0, 35.0, 0.0, rng, seq)
    assert ea.loss_rate < 0.002 and ea.timeout_periods_now == 3.0


def test_a_seq_gap_counts_as_frames_lost_only_as_far_as_the_time_between_allows():
    ea = EpochAligner(2)
    for n in range(50):                                   # a period is known
        ea.push(sample(0, n * 10_000, seq=n), None)
    t = 49 * 10_000
    assert ea.lost_frames(0, 50, t + 10_000) == 0         # the next frame
    assert ea.lost_frames(0, 54, t + 50_000) == 4         # four lost
    assert ea.lost_frames(0, 49, t + 10_000) == 0         # a duplicate
    assert ea.lost_frames(0, 40, t + 10_000) == 0         # a reorder (d > 32768)
    # a new sequence after a board reset that happens to land ahead: more frames than the time allows
    assert ea.lost_frames(0, 3000, t + 50_000) == 0
    assert ea.lost_frames(1, 5, t) == 0                   # an IMU never heard


@pytest.mark.parametrize("seed,scenario", [(3, "hover"), (3, "flight"), (1, "flight")])
def test_a_link_that_loses_a_fifth_of_its_frames_excludes_no_imu(seed, scenario):
    """20 % of the frames lost from 10 s to the end. Before the loss-aware timeout, the every-epoch offsets
    and the gates' two-tap mean: seed 1 flight timed IMU2 out at 18.2 s (a 70 ms silence) and kept it out;
    seed 3 put the fast gyro gate at 2.1 × its threshold and excluded IMU1 at 11.5 s (hover and flight).
    The gate's peak is now 1.23 × (seed 3) and 1.03 × (seed 1), against 0.53-0.70 × on a sound link: a
    few epochs above the threshold, far from the persistence that excludes."""
    peak = [0.0]

    def on_epoch(p, e):
        if e.t_us >= 10_000_000:
            peak[0] = max(peak[0], *(p.fusion.gate_statistics(k)[0] for k in (0, 1)))

    p, eps, log = _run(["link:drop:10:30:0.2"], seed=seed, scenario=scenario, on_epoch=on_epoch)
    out = [ev for ev in log if ev.new == Health.EXCLUDED]
    assert not out, [ev.text for ev in out]
    assert peak[0] < 1.5, peak[0]
    assert all(h.state == Health.HEALTHY for h in eps[-1].virtual.health)
    assert p.fusion.params.timeout_periods < p.fusion._epochs.timeout_periods_now < 10.5


def _imu2_events(log):
    return [(ev.t_us * 1e-6, ev.new, ev.text) for ev in log if ev.imu == 1]


def test_a_timeout_the_link_caused_is_withdrawn_when_the_imus_seq_shows_it():
    """IMU2's frames lost on the wire over 10.00–10.08 s (its seq goes on): timed out after three periods
    on a link that had lost nothing, and back in use at its first frame after the gap. The same silence
    from the board (a dropout: its seq stops) keeps the exclusion for the re-admission period."""
    p, eps, log = _run(seed=0, duration_s=20.0, drop=lambda s: s.imu == 1 and 10.0 <= s.t_us * 1e-6 < 10.08)
    ev = _imu2_events(log)
    assert [e[1] for e in ev] == [Health.EXCLUDED, Health.HEALTHY], ev
    assert 10.02 < ev[0][0] < 10.05 and 10.08 <= ev[1][0] < 10.09
    assert "silence was the link's: 8 of its frames lost in transit" in ev[1][2], ev[1][2]
    assert p.fusion.health[1].state == Health.HEALTHY
    assert p.fusion._imus[1].n_excl == 0                 # not counted for the re-admission backoff

    p, eps, log = _run(["1:dropout:10:10.08"], seed=0, duration_s=20.0)
    ev = _imu2_events(log)
    assert ev[0][1] == Health.EXCLUDED and 10.02 < ev[0][0] < 10.05
    assert all(t > 19.0 for t, new, _ in ev[1:]), ev     # re-admitted after its healthy period only
    assert p.fusion._imus[1].n_excl == 1


def _readmitted_at(log) -> float:
    return next(t for t, new, _ in _imu2_events(log) if new == Health.READMITTING)


def test_an_excluded_imu_keeps_its_clean_time_over_a_silence_the_link_caused():
    """IMU2 noisy over 4–6 s: excluded, re-admitted 10 s after it is clean. A 0.1 s loss of its frames on the
    wire during that time leaves the re-admission where it was; the same silence from the board starts
    the clean time again."""
    base = _readmitted_at(_run(["1:noise:4:6:20"], seed=0, duration_s=25.0)[2])
    assert 15.0 < base < 18.0
    link = _readmitted_at(_run(["1:noise:4:6:20"], seed=0, duration_s=25.0,
                               drop=lambda s: s.imu == 1 and 10.0 <= s.t_us * 1e-6 < 10.1)[2])
    assert abs(link - base) < 0.2, (base, link)
    board = _readmitted_at(_run(["1:noise:4:6:20", "1:dropout:10:10.1"], seed=0, duration_s=25.0)[2])
    assert board > base + 3.0, (base, board)


def test_the_offsets_learn_from_every_epoch_not_from_an_alias_of_the_vibration():
    """The gyro offsets learned with 10 % of the frames lost from 10 s on stay close to those learned on a
    sound link (flight seed 1, at 20 s): 0.21 mrad/s apart at most. Learned from every 8th epoch alone they
    were 1.8 mrad/s apart, which the slow gyro gate then read as a disagreement (excluded at 26 s)."""
    def offsets(faults):
        got = {}

        def on_epoch(p, e):
            if "o" not in got and e.t_us >= 20_000_000:
                got["o"] = np.array(p.fusion.gyr_offset_rads(0))

        _run(faults, seed=1, duration_s=21.0, on_epoch=on_epoch)
        return got["o"]

    d = np.abs(offsets(["link:drop:10:30:0.1"]) - offsets([]))
    assert d.max() < 0.6e-3, d


def test_a_lane_integrates_the_virtual_imu_over_the_samples_it_lost():
    """With 10 % of the frames lost (hover seed 1, from 10 s), IMU1's lane stays close to where it is on a
    sound link: its attitude error against truth over 10–30 s 0.50° (0.34° on a sound link) against 0.82°
    when it skipped the epochs without its sample."""
    truth = BoardSim(SimConfig(scenario="hover", duration_s=30.0, seed=1)).truth()
    m = truth["mag_earth_ned_ut"]
    d = math.atan2(m[1], m[0])
    cd, sd = math.cos(d / 2), math.sin(d / 2)
    errs = []

    def on_epoch(p, e):
        if e.t_us < 10_000_000:
            return
        i = int(np.clip(np.searchsorted(truth["t_us"], e.t_us, "right") - 1, 0, len(truth["t_us"]) - 1))
        w, x, y, z = p._lane_quats_now()[0]
        q = np.array([cd * w - sd * z, cd * x - sd * y, cd * y + sd * x, cd * z + sd * w])
        errs.append(math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q, truth["q_nb"][i])))))))

    _run(["link:drop:10:30:0.1"], seed=1, scenario="hover", on_epoch=on_epoch)
    rmse = math.sqrt(float(np.mean(np.square(errs))))
    assert rmse < 0.65, rmse


def test_fusion_params_check_the_loss_settings():
    with pytest.raises(ValueError, match="timeout_loss_risk"):
        FusionParams(timeout_loss_risk=0.0)
    with pytest.raises(ValueError, match="timeout_max_periods"):
        FusionParams(timeout_periods=5.0, timeout_max_periods=4.0)


def test_a_dropout_is_filled_for_its_timeout_only_and_its_lane_resyncs_on_its_return():
    """IMU1 silent (its seq stopped) over 10.0–10.4 s, hover seed 0: its lane steps on the virtual IMU for
    the three periods until its timeout (the silence by its own samples, and the exclusion, stop the fills),
    then waits, and resyncs to the virtual IMU's attitude when IMU1 is back (Pipeline._resync_lane). A
    first version measured the silence from the lane's last step, which a fill had made, and filled the
    whole dropout."""
    last = []

    def on_epoch(p, e):
        if 10.1 <= e.t_us * 1e-6 < 10.39:
            last.append(p._imu_period[0].last_us)

    _run(["0:dropout:10:10.4"], seed=0, scenario="hover", duration_s=20.0, on_epoch=on_epoch)
    assert last and max(last) < 10_040_000, max(last)


@pytest.mark.parametrize("rate_hz, loss, oversampled", [(100.0, 0.47, False), (400.0, 0.0, True),
                                                        (400.0, 0.47, True)])
def test_a_lossy_link_is_no_chip_slower_than_its_poll(rate_hz, loss, oversampled):
    """Whether an IMU is polled faster than its chip's ODR (``ImuState.oversampled``: 100 Hz chips read
    at 400 Hz repeat three reads in four) comes from the share of its received reads that are fresh,
    which a link losing frames leaves alone. Taken from the gaps between fresh samples, it was: at 47 % lost, IMUs
    polled at their ODR looked oversampled, their noise floors and frozen-reading counts followed the
    rules of a faster poll, and bench/lossy_link.py --loss 0.47 had 10 exclusions where it had 4 (RMSE
    1.48 → 2.00° in flight)."""
    cfg = SimConfig(scenario="flight", duration_s=20.0, seed=1, rate_hz=rate_hz,
                    faults=(f"link:drop:2:20:{loss:g}",) if loss else ())
    assert BoardSim(cfg).cfg.chip_odr_hz == 100.0
    sim = BoardSim(cfg)
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    seen: set[bool] = set()
    share: list[float] = []

    def on_epoch(p, e):
        if e.t_us > 5_000_000:
            for im in p.fusion._imus:
                seen.add(im.oversampled)
                share.append(im.fresh_share)

    run_pipeline(sim, events, on_epoch=on_epoch)
    lo, hi = min(share), max(share)
    assert seen == {oversampled}, (lo, hi)
    assert (0.15 <= lo and hi <= 0.4) if oversampled else lo > 0.85, (lo, hi)
