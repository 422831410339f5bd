"""Golden replays: the recorded sessions of tlogs/ replayed on every CI run, compared byte for byte.

A difference means the code now computes something else from the same input. If that is intended (a
better filter), refresh on purpose with ``pytest tests/test_golden.py --update-golden`` and say why in the
commit; tlogs/README.md says how each session was recorded.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from vimu_mav.replay import replay  # noqa: E402
from vimu_mav.tlog import TlogReader  # noqa: E402

TLOGS = Path(__file__).resolve().parent.parent / "tlogs"
SESSIONS = sorted(p.stem for p in TLOGS.glob("*.tlog"))


def test_there_are_golden_sessions():
    assert len(SESSIONS) >= 3
    for name in SESSIONS:
        assert (TLOGS / "golden" / f"{name}.replay.tlog").exists(), name


def _first_difference(a: Path, b: Path) -> str:
    ma = [(t, m) for t, m in TlogReader(a)]
    mb = [(t, m) for t, m in TlogReader(b)]
    for i, (x, y) in enumerate(zip(ma, mb)):
        if x[0] != y[0] or bytes(x[1].get_msgbuf()) != bytes(y[1].get_msgbuf()):
            return f"message {i}: golden {x[0]} {x[1]}\n            now    {y[0]} {y[1]}"
    return f"lengths differ: golden {len(ma)} messages, now {len(mb)}"


@pytest.mark.parametrize("name", SESSIONS)
def test_golden_replay(name, tmp_path, update_golden):
    golden = TLOGS / "golden" / f"{name}.replay.tlog"
    out = tmp_path / f"{name}.replay.tlog"
    st = replay(TLOGS / f"{name}.tlog", out)
    assert st.kind == "vimu" and st.samples > 500 and st.epochs > 250
    if update_golden:
        shutil.copyfile(out, golden)
        pytest.skip(f"golden {golden.name} rewritten")
    if out.read_bytes() != golden.read_bytes():
        pytest.fail(f"{name}: replay differs from tlogs/golden\n  {_first_difference(golden, out)}")


@pytest.mark.parametrize("name", SESSIONS)
def test_golden_session_has_what_the_tests_need(name):
    """The recorded session itself: raw board records, our outputs, nothing damaged."""
    r = TlogReader(TLOGS / f"{name}.tlog")
    types = {m.get_type() for _, m in r}
    assert r.counters.bad == 0
    assert {"TUNNEL", "HEARTBEAT", "ATTITUDE", "HIGHRES_IMU", "ODOMETRY", "SYS_STATUS"} <= types
