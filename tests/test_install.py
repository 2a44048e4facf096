"""The package installed as a user installs it, not from the clone: `pip install .` (a wheel, not
editable) into a fresh environment, and `hil demo` run from another directory finds its DBC,
scenarios and sweeps as package data."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    base = tmp_path_factory.mktemp("install")
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # the dependencies from this environment (a path, so none of its .pth files, e.g. the editable
    # install of the clone, apply); the package itself is built and installed as a wheel
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    build = base / "src"
    shutil.copytree(ROOT, build, ignore=shutil.ignore_patterns(".venv", ".git", "__pycache__", "*.egg-info",
                                                               "build", "runs", "sweep-*"), symlinks=True)
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps", str(build)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    shutil.rmtree(build)  # nothing may come from the sources any more
    return venv


def run(venv, *args, cwd):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([venv / "bin" / "hil", *args], capture_output=True, text=True, cwd=cwd, timeout=300,
                          env={**env, "CI": "1"})


def test_the_installed_package_is_not_the_clone(installed, tmp_path):
    r = subprocess.run([installed / "bin" / "python", "-c", "import hil, hil.bus.codec as c; "
                        "print(hil.__file__); print(c.DEFAULT_DBC_PATH)"],
                       capture_output=True, text=True, cwd=tmp_path, check=True)
    module, dbc = r.stdout.split()
    assert str(installed) in module and str(installed) in dbc and Path(dbc).is_file()


def test_hil_demo_runs_from_another_directory(installed, tmp_path):
    r = run(installed, "demo", "--lockstep", "--duration", "5", "--rerun", "off", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "tracking error: RMS 6.598 mm, max 12.320 mm over 2000 control periods" in r.stdout  # as hil simulate


def test_the_installed_package_writes_the_firmware_c(installed, tmp_path):
    r = run(installed, "codegen", "fw", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for name in ("ehs_hil.h", "ehs_hil.c", "ehs_hil.dbc"):
        assert (tmp_path / "fw" / name).is_file(), name
    for name in ("e2e_profile2.h", "e2e_profile2.c"):
        assert (tmp_path / "fw" / name).read_bytes() == (ROOT / "firmware_sim" / "c" / name).read_bytes()


def test_shipped_sweeps_and_a_teams_own_dbc(installed, tmp_path):
    r = run(installed, "sweep", "sensor-noise", "--out", str(tmp_path / "s"), "--no-plots", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    own = tmp_path / "team.dbc"
    shutil.copy(ROOT / "dbc" / "ehs_hil.dbc", own)
    r = run(installed, "demo", "--lockstep", "--duration", "1", "--rerun", "off", "--dbc", str(own), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run(installed, "demo", "--lockstep", "--duration", "1", "--rerun", "off", "--dbc", "missing.dbc",
            cwd=tmp_path)
    assert r.returncode == 1 and r.stderr.startswith("error: ") and "missing.dbc" in r.stderr
