"""The soak's checks, for 60 s: a real-time demo with a CAN log and telemetry (tests/benchmarks/soak.py).

Nothing the nodes sent is missing from the CAN log, the recording and the records are written,
memory does not grow between the first and the last seconds, and no watchdog trip or fail-safe
happens that a stall does not explain.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))

from soak import soak  # noqa: E402

pytestmark = pytest.mark.bus


def test_a_60_s_soak(tmp_path):
    r = soak(60.0, tmp_path)
    print(r)
    assert r["demo_exit"] == 0
    assert r["missing_from_log"] == {n: 0 for n in r["sent"]}
    assert set(r["logged"]) == set(r["sent"])  # no frame of another sender on this bus
    assert r["file_bytes"]["soak.rrd"] > 1_000_000 and r["file_bytes"]["soak.blf"] > 100_000  # BLF compresses
    for kind, rss in r["rss_mb"].items():
        # from 30 s to 55 s the plant's record grows by 1.8 MB (11 floats a step), the controller's by
        # 1.1 MB; telemetry's buffers are bounded. More would be a leak.
        assert rss["near_end"] - rss["at_1_min"] < 5.0, (kind, rss)
    assert r["watchdog_trips_outside_stalls"] == []
    assert r["controller_failsafes_outside_stalls"] == []
    assert r["rejected"] == {"plant": 0, "controller": 0}
