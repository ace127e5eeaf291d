"""Shared test set-up. With CI=true a skipped test is a failure: nothing the suite needs may be missing."""

import os

import pytest

IN_CI = os.environ.get("CI", "").lower() == "true"


def pytest_configure(config):
    """The fast lane (``-m "not slow"``): fewer hypothesis examples per property (``support.examples``)."""
    import support

    support.FAST_LANE = "not slow" in (config.getoption("markexpr") or "")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if IN_CI and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.longrepr = f"skipped under CI=true (a required piece is missing): {reason}"


@pytest.fixture(scope="module")
def ray_instance():
    """A real local Ray instance with 2 CPUs, started once per test module that asks for it (and shut down after
    it, unless one was already running)."""
    ray = pytest.importorskip("ray", reason="the test extra brings ray (whap-console[cluster])")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ray
    if started:
        ray.shutdown()
