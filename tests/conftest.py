"""Shared pytest fixtures and hooks.  Sections are owned by their authors; add yours below."""
from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from hypothesis import settings

# ---------------------------------------------------------------------------------------------
# bus section: python-can's environment variables never reach a test (nor its subprocesses)
# unless the test sets them itself; bridge/canbus.py ignores python-can's config files anyway.
# ---------------------------------------------------------------------------------------------

for _key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
    os.environ.pop(_key, None)

# ---------------------------------------------------------------------------------------------
# hypothesis section: no example has a deadline. A deadline is a timing assertion, and the
# `lockstep` tests run beside others (tools/run_tests.py), where an example may wait for a CPU.
# ---------------------------------------------------------------------------------------------

settings.register_profile("cdpr", deadline=None)
settings.load_profile("cdpr")

# ---------------------------------------------------------------------------------------------
# vcan section (tools/vcan owner): real SocketCAN on vcan0, natively or inside User-Mode Linux.
# Tests marked `vcan` take the `vcan_channel` fixture.  Outside vcan0 they skip; in CI (CI=true)
# a vcan test that does not run is a failure, not a skip.
# ---------------------------------------------------------------------------------------------


def _in_ci() -> bool:
    """True when running under CI (CI=true/1/yes), where skipped vcan tests count as failures."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def vcan_available(channel: str) -> bool:
    """`channel` exists here as an up SocketCAN device (the harness's own check)."""
    from tools.vcan.harness import is_can_up

    return is_can_up(channel)


@pytest.fixture(scope="session")
def vcan_channel() -> Iterator[str]:
    """The SocketCAN channel for vcan tests ($CDPR_CAN_CHANNEL, default vcan0); skips if absent."""
    channel = os.environ.get("CDPR_CAN_CHANNEL", "vcan0")
    if not vcan_available(channel):
        msg = f"{channel} is not an up SocketCAN device here: run `python tools/vcan/run.py`"
        if _in_ci():
            pytest.fail(f"CI: {msg}", pytrace=False)
        pytest.skip(msg)
    yield channel


@pytest.fixture(scope="session")
def vcan_second_channel(vcan_channel: str) -> Iterator[str]:
    """The second SocketCAN channel of the two-bus tests ($CDPR_CAN_CHANNEL2, default vcan1); skips if absent."""
    channel = os.environ.get("CDPR_CAN_CHANNEL2", "vcan1")
    if not vcan_available(channel):
        msg = f"{channel} is not an up SocketCAN device here: run `python tools/vcan/run.py`"
        if _in_ci():
            pytest.fail(f"CI: {msg}", pytrace=False)
        pytest.skip(msg)
    yield channel


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    """In CI, a skipped `vcan` test is turned into a failure (it did not run, so it proved nothing)."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and _in_ci() and item.get_closest_marker("vcan") is not None and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        reason = reason.removeprefix("Skipped: ")
        report.longrepr = f"CI: vcan test skipped, counted as failure: {reason}"

# ---------------------------------------------------------------------------------------------
# end of vcan section
# ---------------------------------------------------------------------------------------------
