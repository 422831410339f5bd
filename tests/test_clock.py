"""Board → host time estimator against synthetic truth: drift, jittery one-sided delays, resets, steps."""
from __future__ import annotations

import math
import random
from dataclasses import dataclass

import pytest

from vimu_mav.clock import ClockEstimator, ClockParams, envelope_slope


@dataclass
class Link:
    """Synthetic board link: board µs → true host s, plus a positive, heavy-tailed receive delay."""

    ppm: float
    seed: int
    h0: float = 4321.123456          # host monotonic time of board time 0
    rate_hz: float = 200.0           # 2 IMUs × 100 Hz
    jitter_us: int = 300             # board poll jitter (I²C clock stretching)
    usb_frame_s: float = 0.0         # > 0: arrivals quantised to USB frames of the host's clock
    mean_delay_s: float = 0.0005
    tail_prob: float = 0.03

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def true_host(self, t_board_us: int) -> float:
        return self.h0 + (1.0 + self.ppm * 1e-6) * t_board_us * 1e-6

    def rx(self, t_board_us: int) -> float:
        r = self.rng
        d = r.expovariate(1.0 / self.mean_delay_s)
        if r.random() < self.tail_prob:
            d += 0.002 * r.paretovariate(1.2)            # scheduling tails, unbounded variance
        t = self.true_host(t_board_us) + d
        if self.usb_frame_s:
            t = math.ceil(t / self.usb_frame_s) * self.usb_frame_s + r.expovariate(1 / 0.0001)
        return t

    def board_times(self, t0_s: float, t1_s: float, t0_us: int = 0):
        n0, n1 = int(t0_s * self.rate_hz), int(t1_s * self.rate_hz)
        for i in range(n0, n1):
            yield t0_us + int(i * 1e6 / self.rate_hz) + self.rng.randint(0, self.jitter_us)


def run(link: Link, dur_s: float, est: ClockEstimator | None = None) -> tuple[ClockEstimator, list]:
    """Feed ``dur_s`` of samples; returns (estimator, [(board s, error s, output)])."""
    est = est or ClockEstimator()
    rows = []
    for tb in link.board_times(0.0, dur_s):
        out = est.map(tb, link.rx(tb))
        rows.append((tb * 1e-6, out - link.true_host(tb), out))
    return est, rows


def assert_monotonic(rows) -> None:
    outs = [r[2] for r in rows]
    assert all(b >= a for a, b in zip(outs, outs[1:]))


@pytest.mark.parametrize("ppm", [-50.0, -12.5, 0.0, 30.0, 50.0])
@pytest.mark.parametrize("seed", [1, 2])
def test_error_under_0p3_ms_after_5_s(ppm: float, seed: int):
    est, rows = run(Link(ppm, seed), 40.0)
    late = [abs(e) for t, e, _ in rows if t >= 5.0]
    assert max(late) < 0.3e-3
    assert sum(late) / len(late) < 0.1e-3
    assert_monotonic(rows)
    assert est.skew_ppm == pytest.approx(ppm, abs=3.0)
    assert est.resets == 0


def test_never_ahead_of_the_first_arrival_by_much():
    """The envelope lies under the observations: mapped time ≤ receive time (+ a tiny estimation error)."""
    link = Link(40.0, 3)
    est = ClockEstimator()
    worst = -math.inf
    for tb in link.board_times(0.0, 20.0):
        rx = link.rx(tb)
        worst = max(worst, est.map(tb, rx) - rx)
    assert worst < 0.1e-3


def test_usb_frame_quantisation_stays_within_one_frame_and_finds_the_skew():
    """USB CDC delivers in 1 ms frames: the envelope becomes a sawtooth; error stays below one frame."""
    link = Link(50.0, 4, usb_frame_s=0.001)
    est, rows = run(link, 120.0)
    late = [e for t, e, _ in rows if t >= 5.0]
    assert max(late) < 1.0e-3 and min(late) > -0.1e-3
    assert sum(abs(e) for e in late) / len(late) < 0.3e-3
    assert est.skew_ppm == pytest.approx(50.0, abs=5.0)
    assert_monotonic(rows)


def test_os_stall_does_not_restart_and_recovers():
    """0.6 s without reception, then everything at once (process descheduled): no reset, back on track."""
    link = Link(-30.0, 5)
    est = ClockEstimator()
    rows = []
    for tb in link.board_times(0.0, 30.0):
        rx = link.rx(tb)
        if 15.0 <= tb * 1e-6 < 15.6:
            rx = max(rx, link.true_host(15_600_000))
        out = est.map(tb, rx)
        rows.append((tb * 1e-6, out - link.true_host(tb), out))
    assert est.resets == 0
    assert max(abs(e) for t, e, _ in rows if t >= 16.0) < 0.3e-3
    assert_monotonic(rows)


def test_board_reset_rebase_keeps_output_monotonic_and_reconverges():
    """Board reboot: the decoder continues t_us 1 µs after the last time, the host clock ran on for 2.5 s."""
    link = Link(20.0, 6)
    est, rows = run(link, 20.0)
    last_tb = max(int(t * 1e6) for t, _, _ in rows)
    # the new boot: its board time 0 is at host time h1; the decoder maps it to last_tb + 1 + raw
    h1 = link.true_host(last_tb) + 2.5
    new = Link(-35.0, 7, h0=h1 - (last_tb + 1) * 1e-6 * (1 - 35e-6))
    est.rebase()
    after = []
    for tb in new.board_times(0.0, 20.0, t0_us=last_tb + 1):
        out = est.map(tb, new.rx(tb))
        after.append(((tb - last_tb) * 1e-6, out - new.true_host(tb), out))
    assert_monotonic(rows + after)
    assert max(abs(e) for t, e, _ in after if t >= 5.0) < 0.3e-3
    assert est.skew_ppm == pytest.approx(-35.0, abs=5.0)
    assert est.rebases == 1


def test_board_reset_without_rebase_is_detected():
    """A missed rebase (receive times jump forward by the reboot gap) is detected within a few seconds."""
    link = Link(10.0, 8)
    est, rows = run(link, 20.0)
    last_tb = max(int(t * 1e6) for t, _, _ in rows)
    h1 = link.true_host(last_tb) + 3.0
    new = Link(10.0, 9, h0=h1 - (last_tb + 1) * 1e-6 * (1 + 10e-6))
    after = []
    for tb in new.board_times(0.0, 15.0, t0_us=last_tb + 1):
        out = est.map(tb, new.rx(tb))
        after.append(((tb - last_tb) * 1e-6, out - new.true_host(tb), out))
    assert est.resets == 1
    assert max(abs(e) for t, e, _ in after if t >= 6.0) < 0.3e-3
    assert_monotonic(rows + after)


@pytest.mark.parametrize("step_s", [-5.0, +5.0, -0.2])
def test_host_clock_step_restarts_and_reconverges(step_s: float):
    link = Link(25.0, 10)
    est = ClockEstimator()
    rows = []
    for tb in link.board_times(0.0, 40.0):
        stepped = tb * 1e-6 >= 20.0
        truth = link.true_host(tb) + (step_s if stepped else 0.0)
        rx = link.rx(tb) + (step_s if stepped else 0.0)
        rows.append((tb * 1e-6, est.map(tb, rx) - truth))
    assert est.resets == 1
    assert max(abs(e) for t, e in rows if 5.0 <= t < 20.0) < 0.3e-3
    assert max(abs(e) for t, e in rows if t >= 26.0) < 0.3e-3


def test_deterministic_and_pure():
    a = run(Link(33.0, 11), 10.0)[1]
    b = run(Link(33.0, 11), 10.0)[1]
    assert a == b


def test_before_any_observation_and_without_receive_times():
    est = ClockEstimator()
    assert est.host_s(123) is None and est.map(123, None) is None
    est.observe(1_000_000, 50.0)
    assert est.host_s(1_000_000) == pytest.approx(50.0)
    assert est.host_s(2_000_000) == pytest.approx(51.0)        # nominal rate until the skew is known


def test_out_of_order_queries_do_not_break_the_guard():
    est = ClockEstimator()
    est.observe(1_000_000, 10.0)
    a = est.host_s(1_000_000)
    b = est.host_s(999_500)            # the other IMU, polled 0.5 ms earlier, decoded later
    c = est.host_s(1_010_000)
    assert b <= a <= c


def test_latency_param_shifts_the_envelope():
    link = Link(0.0, 12)
    p = ClockParams(latency_s=0.0002)
    est, rows = run(link, 10.0, ClockEstimator(p))
    late = [e for t, e, _ in rows if t >= 5.0]
    assert sum(late) / len(late) == pytest.approx(-0.0002, abs=0.05e-3)


def test_envelope_slope_ignores_points_above():
    pts = [(float(x), 1e-5 * x + (0.0 if x % 3 == 0 else 0.01 * (x % 7))) for x in range(60)]
    assert envelope_slope(pts) == pytest.approx(1e-5)
    assert envelope_slope([(0.0, 1.0)]) == 0.0


@pytest.mark.parametrize("drift_ppm", [-45.0, 20.0])
def test_simulated_board_through_the_source_against_truth(drift_ppm: float):
    """End to end: sim:// (receive time = true time a frame left the UART) → decoder → clock mapping.

    The sim's board clock runs ``drift_ppm`` fast: true time = board time / (1 + drift). The mapped time
    sits a constant latency (I²C burst + UART transmission, ≈ 0.9 ms) after the truth; its variation is
    what the estimator controls.
    """
    pytest.importorskip("vimu_mav.sim")
    from vimu_mav.samples import ImuSample
    from vimu_mav.sources import open_source
    with open_source(f"sim://flight?seed=5&duration=25&realtime=0&drift_ppm={drift_ppm}") as src:
        ss = [e for e in src if isinstance(e, ImuSample)]
    k = 1.0 + drift_ppm * 1e-6
    err = [s.t_host_s - s.t_us * 1e-6 / k for s in ss if s.t_us >= 5_000_000]
    assert 0.0 < min(err) and max(err) < 1.5e-3                  # after the truth, by the latency only
    assert max(err) - min(err) < 0.1e-3
    assert src.clock.skew_ppm == pytest.approx(-drift_ppm, abs=1.0)
