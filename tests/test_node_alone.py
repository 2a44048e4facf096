"""A node run alone, as on real hardware: it talks to the person running it (a live status line
on a terminal, the summary at exit) and a plant that never heard a controller says so and fails."""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios

import pytest
from helpers_hil import RERUN_OFF, bus_args, fresh_port

pytestmark = pytest.mark.bus


def test_a_plant_alone_shows_its_status_and_fails_without_a_controller(tmp_path):
    # stderr is a terminal: the status line is drawn
    status, text, stdout = _run_on_a_terminal(["plant", "--duration", "1.5", *bus_args(fresh_port()), *RERUN_OFF])
    assert status == 1
    assert "error: plant: never heard a controller: no ValveCommand and no ControllerHeartbeat in 1.5 s" in text
    assert "\rplant Booting" in text and "latency p50/p99" in text and "rx" in text  # the live line
    assert stdout.startswith("hil plant: realtime, state Stopped, exit 1")  # the summary at exit
    assert "deadline misses:" in stdout


def test_a_node_started_by_a_parent_prints_no_summary(tmp_path):
    # under hil demo (--sync-stdin) the parent prints the summary; the node's stdout stays the handshake's
    r = subprocess.run([sys.executable, "-m", "hil", "demo", "--lockstep", "--duration", "1", *RERUN_OFF],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "hil plant:" not in r.stdout and "hil controller:" not in r.stdout and r.stdout.startswith("hil demo:")


def _run_on_a_terminal(args) -> tuple[int, str, str]:
    """Run `hil ARGS` with stderr on a pseudo-terminal of 100 columns; (exit status, stderr, stdout)."""
    main, tty = pty.openpty()
    fcntl.ioctl(tty, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", "hil", *args], stdout=subprocess.PIPE, stderr=tty, text=True,
                            env={**os.environ, "CI": "1"})
    os.close(tty)
    err = b""
    try:
        while True:
            try:
                chunk = os.read(main, 65536)
            except OSError:
                break
            if not chunk:
                break
            err += chunk
    finally:
        os.close(main)
    stdout = proc.stdout.read()
    return proc.wait(timeout=60), err.decode(errors="replace"), stdout


def test_hil_demo_shows_its_progress_on_a_terminal():
    status, err, _ = _run_on_a_terminal(["demo", "--duration", "2", *RERUN_OFF])
    assert status == 0, err
    frames = [f for f in err.split("\r") if f.startswith("hil demo:")]
    assert any("%|" in f for f in frames) and any("/2.0 s" in f for f in frames), err[-500:]
