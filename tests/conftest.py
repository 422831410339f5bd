"""Test configuration shared by the whole suite."""
from __future__ import annotations

import os
import pathlib

# MAVLink 2 (ODOMETRY, HIGHRES_IMU.id) must be chosen before pymavlink is first imported.
os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"

# Deterministic property tests: the same examples on every run and every machine (CI never flakes on a
# new random example; a failure found locally is reproduced exactly).
settings.register_profile("ci", derandomize=True, deadline=None, max_examples=200,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", deadline=None, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def shared_dir() -> pathlib.Path:
    """``../shared`` (read-only project data); tests that need it skip when it is absent."""
    if not SHARED.is_dir():
        pytest.skip("../shared is not available on this machine")
    return SHARED


@pytest.fixture(scope="session")
def root_dir() -> pathlib.Path:
    return ROOT


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--update-golden", action="store_true", default=False,
                     help="rewrite tlogs/golden/ from the current code instead of comparing (on purpose only)")


@pytest.fixture(scope="session")
def update_golden(request: pytest.FixtureRequest) -> bool:
    return bool(request.config.getoption("--update-golden"))
