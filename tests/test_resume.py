"""The resume state: the gyro biases a process restarted on the same board boot takes over (resume.py)."""
from __future__ import annotations

import logging
import math
import time

import numpy as np
import pytest

from vimu_mav import resume
from vimu_mav.config import load_config
from vimu_mav.pipeline import Pipeline, PipelineConfig
from vimu_mav.protocol import decode_all
from vimu_mav.resume import ResumeState
from vimu_mav.service import load_resume, save_resume
from vimu_mav.sim import BoardSim, SimConfig

from attitude_errors import angles_deg
from simmounts import sim_mounts


def _state(**kw) -> ResumeState:
    d = dict(boot_id=0xBEEF, mounts_crc=0x12345678, estimator_bias_rads=(0.007, -0.003, -0.005),
             bias_var_rad2s2=(1e-6, 2e-6, 3e-6), lane_bias_rads=((0.01, 0.0, -0.002), None, (0.0, 0.001, 0.0)))
    d.update(kw)
    return ResumeState(**d)


def test_the_state_round_trips_through_its_bytes_and_fits_a_tunnel():
    st = _state()
    b = st.to_bytes()
    assert len(b) <= 128
    back = ResumeState.from_bytes(b)
    assert back.boot_id == st.boot_id and back.mounts_crc == st.mounts_crc and back.lane_bias_rads[1] is None
    assert np.allclose(back.estimator_bias_rads, st.estimator_bias_rads, rtol=1e-6)
    assert np.allclose(back.lane_bias_rads[2], st.lane_bias_rads[2], rtol=1e-6, atol=1e-12)
    assert len(_state(lane_bias_rads=((0.0, 0.0, 0.0),) * resume.MAX_IMUS).to_bytes()) <= 128
    for bad, what in ((b"XXXX" + b[4:], "magic"), (b[:4] + bytes([9]) + b[5:], "version"), (b[:-1], "bytes"),
                      (b[:10], "head")):
        with pytest.raises(ValueError, match=what):
            ResumeState.from_bytes(bad)
    with pytest.raises(ValueError):
        _state(estimator_bias_rads=(math.nan, 0.0, 0.0))
    with pytest.raises(ValueError):
        _state(boot_id=70000)


def test_the_file_is_written_atomically_and_a_bad_or_old_one_is_not_resumed(tmp_path, caplog):
    path = tmp_path / "state" / "resume.bin"
    assert load_resume(path, 600.0) is None                     # none yet: nothing to say
    save_resume(path, _state())
    assert [p.name for p in path.parent.iterdir()] == ["resume.bin"]   # no temporary file left
    assert load_resume(path, 600.0) == ResumeState.from_bytes(_state().to_bytes())
    assert load_resume(path, 600.0, now_s=time.time() + 601.0) is None
    path.write_bytes(path.read_bytes()[:-3])                    # a truncated file (never from save)
    with caplog.at_level(logging.WARNING, logger="vimu_mav.service"):
        assert load_resume(path, 600.0) is None
    assert "not resumed" in caplog.text and str(path) in caplog.text


def _events(seed: int, scenario: str, duration_s: float):
    sim = BoardSim(SimConfig(scenario=scenario, duration_s=duration_s, seed=seed, n_imu=2))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    return sim, events


def test_the_biases_are_taken_over_only_on_the_boot_and_mountings_they_were_learned_under():
    sim, events = _events(1, "static", 4.0)
    mounts = sim_mounts(sim)
    old = Pipeline(PipelineConfig(mounts=mounts))
    for ev in events:
        old.step(ev)
    st = old.resume_state()
    assert st is not None and st.mounts_crc == resume.mounts_crc(mounts)
    old._gyr_shift = (0.002, 0.0, -0.001)          # as after an offset release: not in a new process's fusion
    b, b2 = old.estimator.gyr_bias_rads, old.resume_state().estimator_bias_rads
    assert b2 == pytest.approx((b[0] - 0.002, b[1], b[2] + 0.001), abs=1e-7)
    assert all(b is not None for b in st.lane_bias_rads) and max(map(abs, st.estimator_bias_rads)) > 1e-3
    cases = {"same": st, "reset": _state(boot_id=(st.boot_id + 1) & 0xFFFF, mounts_crc=st.mounts_crc,
                                          lane_bias_rads=(None, None)),
             "remounted": _state(boot_id=st.boot_id, lane_bias_rads=(None, None))}
    for name, s in cases.items():
        new = Pipeline(PipelineConfig(mounts=mounts))
        new.resume(s)
        for ev in events[:40]:                                 # before the rest alignment (1.5 s)
            new.step(ev)
        got = new.estimator.gyr_bias_rads
        if name == "same":
            assert got == pytest.approx(st.estimator_bias_rads, abs=1e-9)
            for e, b in zip(new.imu_estimators, st.lane_bias_rads):
                assert e.gyr_bias_rads == pytest.approx(b, abs=1e-9)
            # the variance came with them (then grown by the filter's random walk), not the start's
            assert new.estimator.s.p[0] == pytest.approx(max(st.bias_var_rad2s2[0],
                                                             new.estimator.params.bias_sigma_rest_rads ** 2), rel=0.1)
        else:
            assert got == (0.0, 0.0, 0.0), name


def test_a_process_restarted_in_a_hover_holds_the_inclination_with_the_resumed_biases():
    """The service restarted 12 s into a hover (systemd after a crash): with the biases the old process
    saved 10 s before, the inclination over 10-25 s after the start stays near that of the process that
    ran from the boot; without them the turn-on biases, learned again only through the inclination
    corrections, tilt it (measured: 0.23° resumed, 2.76° cold, 0.24° from boot)."""
    sim, events = _events(3, "hover", 37.0)
    truth = sim.truth()
    pc = PipelineConfig(mounts=sim_mounts(sim, truth), estimator_params=load_config(None).estimator.params)
    t0 = 12.0

    def run(start_s: float, state: ResumeState | None, save_s: float | None = None):
        p = Pipeline(pc)
        p.resume(state)
        ts, qs, saved = [], [], None
        for ev in events:
            if ev.t_us * 1e-6 < start_s:
                continue
            if save_s is not None and saved is None and ev.t_us * 1e-6 >= save_s:
                saved = p.resume_state()
            for e in p.step(ev):
                ts.append(e.t_us * 1e-6)
                qs.append(e.nav.q_nb)
        t, q = np.array(ts), np.array(qs)
        i = np.clip(np.searchsorted(truth["t_us"], t * 1e6, "right") - 1, 0, len(truth["t_us"]) - 1)
        inc = angles_deg(q, truth["q_nb"][i], inclination=True)
        m = (t >= t0 + 10.0) & (t < t0 + 25.0)
        return float(np.sqrt(np.mean(inc[m] ** 2))), saved

    boot, saved = run(0.0, None, save_s=t0 - 10.0)
    assert saved is not None
    cold, _ = run(t0, None)
    resumed, _ = run(t0, saved)
    assert resumed < 0.3 * cold and resumed < boot + 0.1, (resumed, cold, boot)
