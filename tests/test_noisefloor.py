"""The spectral noise floor: a white-noise variance that narrowband vibration and a lost chip sample do
not reach, while a noise blow-up lifts it in proportion."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu_mav.noisefloor import NoiseFloor, NoiseFloorParams

FS = 100.0
SIG_G = 0.0017      # BNO055 gyro noise per sample at 100 Hz, rad/s
SIG_A = 0.0104      # accel, m/s²


def _stream(n: int, seed: int, gyr_mult: float = 1.0, vib: bool = True, motion: bool = True) -> np.ndarray:
    """(n, 6) gyro + accel at 100 Hz: white noise, motor vibration aliased near Nyquist (45 and 48 Hz,
    about 6 °/s, 60 dB above the gyro's noise per bin; 0.4 m/s² at 15 Hz) and a slow manoeuvre."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    x = np.zeros((n, 6))
    if vib:
        x[:, 0] += math.radians(5.65) * np.sin(2 * math.pi * 45.0 * t)
        x[:, 1] += math.radians(6.5) * np.sin(2 * math.pi * 48.0 * t + 1.0)
        x[:, 5] += 0.4 * np.sin(2 * math.pi * 15.0 * t)
    if motion:
        x[:, 2] += 1.0 * np.sin(2 * math.pi * 0.4 * t)            # a yaw manoeuvre, 1 rad/s
        x[:, 3] += 3.0 * np.sin(2 * math.pi * 0.3 * t)
    x[:, :3] += rng.standard_normal((n, 3)) * SIG_G * gyr_mult
    x[:, 3:] += rng.standard_normal((n, 3)) * SIG_A
    return x


def _floors(x: np.ndarray, params: NoiseFloorParams = NoiseFloorParams()) -> np.ndarray:
    nf = NoiseFloor(params)
    out = []
    for v in x:
        if nf.update(v.tolist()):
            out.append(nf.floors)
    return np.array(out)


def test_white_noise_gives_its_variance_low_biased():
    f = _floors(_stream(3000, 1, vib=False, motion=False))[5:]
    for g, sig in ((0, SIG_G), (1, SIG_A)):
        r = f[:, g] / (3 * sig ** 2)
        assert 0.5 < np.median(r) < 1.1, np.median(r)


def test_vibration_lines_and_manoeuvres_do_not_reach_the_floor():
    quiet = _floors(_stream(3000, 2, vib=False, motion=False))[5:]
    loud = _floors(_stream(3000, 2))[5:]
    x = _stream(3000, 2)
    assert np.sum(np.var(x[:, :3], axis=0)) > 1e4 * 3 * SIG_G ** 2    # what a plain variance sees
    ratio = np.median(loud, axis=0) / np.median(quiet, axis=0)
    assert np.all(ratio < 1.5) and np.all(ratio > 0.67), ratio
    assert loud[:, 0].max() < 2.0 * quiet[:, 0].max()


def test_a_noise_blow_up_under_vibration_lifts_the_floor_by_its_power():
    nominal = np.median(_floors(_stream(3000, 3))[5:, 0])
    blown = np.median(_floors(_stream(3000, 3, gyr_mult=10.0))[5:, 0])
    assert 50.0 < blown / nominal < 150.0, blown / nominal


def _lose_samples(x: np.ndarray, every: int) -> np.ndarray:
    """A chip faster than the poll: one sample in ``every`` never read (the host cannot see it)."""
    keep = np.ones(len(x), bool)
    keep[every // 2::every] = False
    return x[keep]


def test_a_lost_chip_sample_does_not_lift_the_floor_but_would_without_the_median():
    x = _stream(4000, 4)
    clean = _floors(x)[5:, 0]
    lossy = _floors(_lose_samples(x, 150))[5:, 0]
    assert lossy.max() < 2.0 * clean.max(), (lossy.max(), clean.max())
    # the same stream with one spectrum instead of the median of five: the phase jump of the
    # vibration lines leaks into every bin of the blocks around each lost sample
    single = _floors(_lose_samples(x, 150), NoiseFloorParams(spectra=1))[5:, 0]
    assert single.max() > 10.0 * clean.max(), (single.max(), clean.max())


def _floors_recent(x: np.ndarray) -> np.ndarray:
    """(spectra, 2): each spectrum's gyro floor (the median of five) and ``recent`` gyro floor."""
    nf = NoiseFloor()
    return np.array([(nf.floors[0], nf.recent[0]) for v in x if nf.update(v.tolist())])


def test_a_bias_step_after_a_lost_sample_lifts_the_median_but_not_the_recent_floor():
    """Flight seed 1 had it: a lost chip sample disturbed two overlapping blocks, a 5 °/s gyro step one
    block later the next two, four of the five in the median, which rose ×15 and excluded the IMU as
    noisy. ``recent`` (the newest block and the one two before it, which do not overlap) stays at the
    floor; a white blow-up lifts both alike."""
    k = 60
    x = np.delete(_stream(1200, 7), 12 * k + 6, axis=0)      # the lost sample: in spectra k and k + 1
    x[12 * (k + 4) + 6:, :3] += 0.05                          # a 2.9 °/s step per axis: spectra k + 4, k + 5
    f = _floors_recent(x)
    nominal = np.median(f[5:k - 2, 0])
    assert f[:, 0].max() > 10.0 * nominal                    # what the median of five alone saw
    assert f[5:, 1].max() < 3.0 * nominal, f[5:, 1].max() / nominal
    y = _stream(1200, 7)
    y[600:, :3] += np.random.default_rng(8).standard_normal((600, 3)) * SIG_G * 10.0
    g = _floors_recent(y)
    up_median = int(np.argmax(g[:, 0] > 10.0 * nominal))
    up_recent = int(np.argmax(g[:, 1] > 10.0 * nominal))
    assert 0 < up_median and up_recent <= up_median, (up_median, up_recent)
    assert np.all(g[up_median:, 1] > 10.0 * nominal)


def test_reset_starts_a_new_block_and_keeps_the_spectra():
    p = NoiseFloorParams(block=32)
    nf = NoiseFloor(p)
    x = _stream(200, 5)
    n_new = sum(nf.update(v.tolist()) for v in x[:64])
    assert n_new == 3 and nf.n == 3          # at samples 32, 48 and 64
    before = nf.floors
    nf.reset()
    assert nf.floors == before
    assert not any(nf.update(v.tolist()) for v in x[64:95])    # 31 samples: no full block yet
    assert nf.update(x[95].tolist()) and nf.n == 4


def test_floors_are_nan_before_the_first_spectrum():
    nf = NoiseFloor()
    assert all(math.isnan(f) for f in nf.floors) and nf.n == 0
    assert all(math.isnan(f) for f in nf.recent)


@pytest.mark.parametrize("kw", [dict(block=15), dict(block=8), dict(spectra=0), dict(quantile=1.5)])
def test_bad_parameters_name_themselves(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        NoiseFloorParams(**kw)
