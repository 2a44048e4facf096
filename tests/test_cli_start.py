"""A command loads what it needs: `hil --help` and `hil simulate` without telemetry import neither
Rerun nor pyarrow nor the bus stack (start-up time is measured by tests/benchmarks/bench_cli_start.py)."""

from __future__ import annotations

import subprocess
import sys

import pytest


def imported(*args) -> set[str]:
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "hil", *args], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return {line.split("|")[-1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}


@pytest.mark.parametrize("args, absent", [
    (["--help"], ("rerun", "pyarrow", "can", "cantools", "pydantic", "numpy", "matplotlib")),
    (["simulate", "--duration", "0.01"], ("rerun", "pyarrow", "can", "cantools", "matplotlib", "numba")),
    (["sweep", "--help"], ("rerun", "pyarrow", "can", "cantools", "numba")),
])
def test_a_command_imports_only_what_it_needs(args, absent):
    mods = imported(*args)
    assert "hil.cli" in mods
    for name in absent:
        assert name not in mods, f"hil {' '.join(args)} imported {name}"
