import os

# Rerun's analytics stay off in every test; nothing reaches the internet.
os.environ.setdefault("CI", "1")
os.environ.setdefault("RERUN_ANALYTICS", "0")

import pytest  # noqa: E402

REFERENCE_S = 20.0  # the lockstep reference real-time runs are compared with


@pytest.fixture(scope="session")
def lockstep_reference(tmp_path_factory):
    """A 20 s lockstep demo's export (one row per control period): real-time runs track within a few
    percent of it over 5 to 20 s."""
    from helpers_hil import RERUN_OFF, read_csv, run_hil

    d = tmp_path_factory.mktemp("lockstep20")
    run = run_hil(["demo", "--lockstep", "--duration", REFERENCE_S, "--export", d / "ref.csv", *RERUN_OFF], timeout=180)
    assert run.returncode == 0, run
    return read_csv(d / "ref.csv")


# In CI (HIL_NO_SKIPS=1, set by .ci/run) every test must run: the machine has root, chromium and
# iproute2, so a skip there means an environment that broke, and fails the run.
_skipped: list[str] = []


def pytest_runtest_logreport(report):
    if report.skipped:
        _skipped.append(f"{report.nodeid}: {report.longrepr[-1] if isinstance(report.longrepr, tuple) else ''}")


def pytest_sessionfinish(session, exitstatus):
    if os.environ.get("HIL_NO_SKIPS") == "1" and _skipped:
        print("\nHIL_NO_SKIPS: these tests were skipped, which CI does not allow:\n  " + "\n  ".join(_skipped))
        session.exitstatus = 1
