"""The Rerun processes behind the sinks: the viewer (``spawn``), the gRPC and web server
(``serve``), and finding the ``rerun`` binary.

Every server this module starts binds 127.0.0.1 only. Helper processes run the real ``rerun``
binary shipped in the rerun-sdk wheel (not the ``venv/bin/rerun`` Python wrapper) in a session of
their own, so they are stopped by signalling their whole process group.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from collections.abc import Sequence
from pathlib import Path

from ..errors import HilError
from .sinks import DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT, LOCALHOST, grpc_url

# =============================================================================================
# the rerun binary and helper processes
# =============================================================================================


def find_rerun_binary() -> str | None:
    """The real ``rerun`` executable: the one bundled with rerun-sdk, else ``rerun`` on PATH."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override if os.access(override, os.X_OK) else None
    try:
        spec = importlib.util.find_spec("rerun_cli")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        candidate = Path(spec.origin).with_name("rerun")
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate)
    return shutil.which("rerun")


def require_rerun_binary(what: str) -> str:
    binary = find_rerun_binary()
    if binary is None:
        raise HilError(f"{what} needs the 'rerun' executable (from rerun-sdk), which was not found")
    return binary


def port_is_listening(port: int, host: str = LOCALHOST, timeout: float = 0.2) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def url_is_listening(url: str, timeout: float = 0.2) -> bool:
    """Whether something accepts TCP connections at the host and port of a ``rerun+http://`` URL."""
    parsed = urllib.parse.urlsplit(url)
    try:
        port = parsed.port or (80 if parsed.scheme == "rerun+http" else 443)
    except ValueError:
        return False
    return port_is_listening(port, parsed.hostname or LOCALHOST, timeout)


def free_port(host: str = LOCALHOST) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def pick_port(preferred: int, host: str = LOCALHOST) -> int:
    """``preferred`` if nothing listens there and it can be bound, else a free port."""
    if not port_is_listening(preferred, host):
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind((host, preferred))
            return preferred
        except OSError:
            pass
    return free_port(host)


def _in_background(argv: Sequence[str]) -> list[str]:
    """``argv`` under SCHED_IDLE (``chrt --idle``, which execs it), where that exists.

    The viewer and the server share the host with the real-time loops: they should take only the
    CPU the loops leave. Measured with a server that no browser watches, it made no difference
    that could be told apart (3 alternating 60 s runs each way of ``bench_hil.py --telemetry
    --sink serve``: the plant's added work p50 0.0 % to +3.5 % under SCHED_IDLE, -3.4 % to +3.5 %
    at normal priority); a viewer that renders, or a browser on the server, costs more CPU.
    """
    chrt = shutil.which("chrt") if sys.platform.startswith("linux") else None
    return [chrt, "--idle", "0", *argv] if chrt else list(argv)


class HelperProcess:
    """A ``rerun`` helper process in a session of its own, stopped by signalling its group.

    It runs under SCHED_IDLE where ``chrt`` exists (``background=False`` for normal priority).
    """

    def __init__(self, argv: Sequence[str], name: str, log_path: Path | None = None, *,
                 background: bool = True) -> None:
        self.name = name
        self.argv = list(argv)
        if not self.argv or shutil.which(self.argv[0]) is None:
            raise HilError(f"cannot start {name} ({self.argv[0] if self.argv else 'no command'}): "
                           "not found or not executable")
        if log_path is None:
            fd, tmp = tempfile.mkstemp(prefix=f"hil-{name}-", suffix=".log")
            os.close(fd)
            log_path = Path(tmp)
        self.log_path = log_path
        with open(self.log_path, "ab") as log:
            try:
                self.proc = subprocess.Popen(_in_background(self.argv) if background else self.argv,
                                             stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                             start_new_session=True)
            except OSError as exc:
                raise HilError(f"cannot start {name} ({self.argv[0]}): {exc.strerror or exc}") from None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_tail(self, limit: int = 1500) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return text[-limit:].strip()

    def wait_listening(self, port: int, timeout: float = 15.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not self.alive():
                raise HilError(f"{self.name} exited with status {self.proc.returncode} before listening "
                               f"on {LOCALHOST}:{port}:\n{self.log_tail()}")
            if port_is_listening(port):
                return
            time.sleep(0.05)
        self.stop()
        raise HilError(f"{self.name} did not listen on {LOCALHOST}:{port} within {timeout:.0f} s:\n"
                       f"{self.log_tail()}")

    def stop(self, timeout: float = 5.0, remove_log: bool = True) -> None:
        """SIGTERM the process group, SIGKILL it if it is still there after ``timeout``."""
        try:
            if self.proc.poll() is not None:
                return
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(self.proc.pid, sig)
                except ProcessLookupError:
                    return
                try:
                    self.proc.wait(timeout)
                    return
                except subprocess.TimeoutExpired:
                    continue
        finally:
            if remove_log and self.proc.poll() is not None:
                self.log_path.unlink(missing_ok=True)


def viewer_argv(binary: str, port: int) -> list[str]:
    """Command line of the native viewer started by ``spawn``."""
    return [binary, "--port", str(port), "--bind", LOCALHOST, "--expect-data-soon"]


def serve_argv(binary: str, grpc_port: int, web_port: int, server_memory_limit: str = "1GiB") -> list[str]:
    """Command line of the gRPC + web viewer server started by ``serve``."""
    return [binary, "--serve-web", "--bind", LOCALHOST, "--port", str(grpc_port),
            "--web-viewer-port", str(web_port), "--server-memory-limit", server_memory_limit]


def web_viewer_url(web_port: int, grpc_port: int) -> str:
    return f"http://{LOCALHOST}:{web_port}/?url={urllib.parse.quote(grpc_url(grpc_port), safe='')}"


def start_viewer(port: int = DEFAULT_GRPC_PORT, argv_factory=viewer_argv) -> tuple[str, HelperProcess | None]:
    """Start the native viewer on ``port`` unless something already listens there.

    Returns the gRPC URL to stream to and the process (``None`` when an existing viewer is reused).
    The viewer is left running when the run ends.
    """
    url = grpc_url(port)
    if port_is_listening(port):
        return url, None
    binary = require_rerun_binary("--rerun spawn")
    proc = HelperProcess(argv_factory(binary, port), "rerun-viewer")
    proc.wait_listening(port)
    return url, proc


def start_server(grpc_port: int | None = None, web_port: int | None = None,
                 argv_factory=serve_argv) -> tuple[str, str, HelperProcess]:
    """Start a gRPC server plus the web viewer on 127.0.0.1. Returns (gRPC URL, browser URL, process)."""
    binary = require_rerun_binary("--rerun serve")
    grpc_port = grpc_port or pick_port(DEFAULT_GRPC_PORT)
    web_port = web_port or pick_port(DEFAULT_WEB_PORT)
    if web_port == grpc_port:
        web_port = free_port()
    proc = HelperProcess(argv_factory(binary, grpc_port, web_port), "rerun-server")
    proc.wait_listening(grpc_port)
    proc.wait_listening(web_port)
    return grpc_url(grpc_port), web_viewer_url(web_port, grpc_port), proc
