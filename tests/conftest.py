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


@pytest.fixture(scope="session", autouse=True)
def compiled_and_cached():
    """Once per test process (each xdist worker), before its first test: the default simulation built and
    stepped — the compiled kernels compiled (a clean clone has no numba cache: about a minute on 2 cores, with
    the GIL held for seconds at a time) or loaded, and the default skin's edge guard built into the disk cache.
    Without it, whichever test came first paid that inside its own deadlines (a clean-clone CI run: the first
    console test's keyboard driver "did not move the arm" in 60 s)."""
    from whap_console.sim.simulation import Simulation

    Simulation.default().step([0.0, 0.0, -0.1, 0.0, 0.0, 0.0])
    yield
