"""The step test of a split's hold (vimu_mav.stepcheck): which IMU's own series stepped, on synthetic
series of two IMUs on one rigid board (a common manoeuvre, motor vibration aliased by 100 Hz sampling,
each IMU's own noise, readings quantised to the BNO055's 0.01 m/s²)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu_mav import stepcheck
from vimu_mav.stepcheck import StepHistory

RATE_HZ = 100.0
ACC = slice(3, 6)
FLOOR = 0.01 ** 2 / 12.0


def board(seconds: float, bias_a=None, bias_b=None, seed: int = 0) -> list[tuple[int, list, list]]:
    """Epochs (µs, IMU a's sample, IMU b's sample): [gx, gy, gz, ax, ay, az]; ``bias_*(t)`` (m/s², 3)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * RATE_HZ)) / RATE_HZ
    # a landing-like vertical deceleration and a sideways manoeuvre, smooth at the sample scale; 0.4 m/s²
    # of vibration at 85 Hz along z, which 100 Hz sampling aliases to 15 Hz
    common = np.column_stack([0.8 * np.sin(2 * np.pi * 0.3 * t), 0.5 * np.cos(2 * np.pi * 0.2 * t),
                              -9.81 + 1.4 * np.sin(2 * np.pi * 0.12 * t) + 0.4 * np.sin(2 * np.pi * 85.0 * t)])
    out = []
    for i, ti in enumerate(t):
        ys = []
        for bias in (bias_a, bias_b):
            a = common[i] + rng.normal(0.0, 0.015, 3)
            if bias is not None:
                a = a + bias(ti)
            a = np.round(a / 0.01) * 0.01
            ys.append([0.0, 0.0, 0.0, *a.tolist()])
        out.append((int(round(ti * 1e6)), ys[0], ys[1]))
    return out


def history(rows, upto_s: float) -> StepHistory:
    h = StepHistory(2.4)
    for t, ya, yb in rows:
        if t > upto_s * 1e6:
            break
        h.push(t, [ya, yb])
    return h


def step_at(t0: float, size: float = 1.0 / np.sqrt(3.0)):
    return lambda t: np.full(3, size if t >= t0 else 0.0)


@pytest.mark.parametrize("faulty", [0, 1])
def test_the_imu_whose_own_series_stepped_scores_far_above_the_other(faulty):
    bias = step_at(1.5)
    rows = board(2.5, bias if faulty == 0 else None, bias if faulty == 1 else None)
    r = history(rows, 1.9).scores(0, 1, ACC, 0.8, 1.5, 4, FLOOR)
    assert r is not None
    assert abs(r.t_step_us - 1_500_000) <= 10_000
    hi, lo = r.scores[faulty], r.scores[1 - faulty]
    # healthy: about chi-square with 6 degrees of freedom; faulty: (0.58 m/s² / σ)² per channel
    assert lo < 40.0 and hi > 200.0 and hi > 20.0 * lo, r


@pytest.mark.parametrize("start_s", [0.3, 1.2])
def test_a_ramp_is_no_step_for_either(start_s):
    """A drift has no epoch where one series jumps: its disagreement splits best where the window lets
    it begin (no test), or where it began, and neither score stands out there."""
    rows = board(2.5, lambda t: np.full(3, max(0.0, t - start_s) * 0.6), None, seed=3)
    r = history(rows, 2.0).scores(0, 1, ACC, 0.8, 1.5, 4, FLOOR)
    assert r is None or max(r.scores) < 50.0, r


def test_none_without_a_fit_before_the_step_and_after_the_clock_goes_back():
    rows = board(2.5, step_at(1.5), None)
    assert history(rows, 0.5).scores(0, 1, ACC, 0.8, 1.5, 4, FLOOR) is None
    h = history(rows, 1.9)
    assert h.scores(0, 1, ACC, 0.8, 1.5, 4, FLOOR) is not None
    for t, ya, yb in rows[:20]:          # a board reset: the epoch clock starts again
        h.push(t, [ya, yb])
    assert h.scores(0, 1, ACC, 0.8, 1.5, 4, FLOOR) is None


def test_epochs_where_either_imu_is_missing_are_left_out():
    """Every tenth epoch without IMU b's sample: the test runs on the epochs that have both."""
    rows = board(2.5, None, step_at(1.5))
    h = StepHistory(2.4)
    for i, (t, ya, yb) in enumerate(rows):
        if t > 1.9e6:
            break
        h.push(t, [ya, None if i % 10 == 3 else yb])
    r = h.scores(0, 1, ACC, 0.8, 1.5, 4, FLOOR)
    assert r is not None and r.scores[1] > 20.0 * r.scores[0], r


def test_the_history_keeps_only_its_span():
    h = StepHistory(1.0)
    y = [0.0] * 6
    for i in range(300):
        h.push(i * 10_000, [y, y])
    assert len(h._rows) == 101


def test_a_jump_at_the_step_that_is_not_the_step_leaves_the_test_out(monkeypatch):
    """IMU a steps by 0.58 m/s² per axis while IMU b's own reading at that epoch jumps by 4 m/s² for one
    epoch (a chip sample skipped unseen turns a vibration's phase): b would score 8× higher than a,
    naming the healthy IMU. The two innovations there do not differ by the disagreement's step in the
    mean: no test."""
    rows = board(2.5, step_at(1.5), None)
    i = next(j for j, r in enumerate(rows) if r[0] >= 1_500_000)
    rows[i][2][3] += 4.0
    rows[i][2][4] -= 4.0
    h = history(rows, 1.9)
    assert h.scores(0, 1, ACC, 0.8, 1.5, 4, FLOOR) is None
    assert h.consistency > 25.0
    monkeypatch.setattr(stepcheck, "CONSISTENCY_MAX", math.inf)
    r = h.scores(0, 1, ACC, 0.8, 1.5, 4, FLOOR)
    assert r is not None and r.scores[1] > 8.0 * r.scores[0], r
