"""Telemetry sink specifications (``--rerun``); the Rerun processes behind them are in
:mod:`hil.telemetry.viewer`.

A sink spec says where telemetry goes. The ``--rerun`` option takes one per use and may be
repeated (``--rerun serve --rerun save=run.rrd``):

``spawn``
    start the native Rerun viewer (or reuse one already listening on 127.0.0.1:9876) and stream
    to it. The viewer is started detached and outlives the run: it is the user's window.
``connect[=URL]``
    stream to a running viewer or gRPC server; default ``rerun+http://127.0.0.1:9876/proxy``.
    A bare port (``connect=9877``) means that port on 127.0.0.1.
``serve``
    host a gRPC server and the web viewer on 127.0.0.1 for the duration of the run and print the
    URL to open in a browser.
``save=PATH.rrd``
    write a Rerun recording file (parent directories are created).
``off``
    log nothing.

Without ``--rerun``, :func:`default_sink_specs` picks ``spawn`` when a display exists
(``DISPLAY`` or ``WAYLAND_DISPLAY`` is set) and a viewer binary is available, and otherwise
``save=runs/<timestamp>.rrd``.

``part=DIR`` is internal: ``hil demo`` passes it to its children so that each writes its own
part file into ``DIR``, which the parent merges into the final ``.rrd`` (see
:mod:`hil.telemetry.session`).

"""

from __future__ import annotations

import argparse
import os
import urllib.parse
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from ..errors import HilError
from .blueprint import APP_ID

LOCALHOST = "127.0.0.1"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
DEFAULT_RUNS_DIR = Path("runs")

KINDS = ("spawn", "connect", "serve", "save", "off")
_INTERNAL_KINDS = ("part",)
_URL_SCHEMES = ("rerun", "rerun+http", "rerun+https")

RERUN_HELP = (
    "where telemetry goes; repeat for several: "
    "'spawn' (native viewer), "
    "'connect[=URL]' (a running viewer, default rerun+http://127.0.0.1:9876/proxy), "
    "'serve' (gRPC + web viewer on 127.0.0.1, prints the URL), "
    "'save=PATH.rrd' (a recording file), "
    "'off'."
)
RERUN_DEFAULT_HELP = " Default: spawn when a display exists, else save=runs/<timestamp>.rrd"


def grpc_url(port: int, host: str = LOCALHOST) -> str:
    return f"rerun+http://{host}:{port}/proxy"


DEFAULT_CONNECT_URL = grpc_url(DEFAULT_GRPC_PORT)


@dataclass(frozen=True)
class SinkSpec:
    """One parsed ``--rerun`` value."""

    kind: str
    url: str | None = None  # connect
    path: Path | None = None  # save (a .rrd file), part (a directory)

    def to_arg(self) -> str:
        """The ``--rerun`` value that parses back to this spec."""
        if self.kind == "connect":
            return f"connect={self.url}"
        if self.kind in ("save", "part"):
            return f"{self.kind}={self.path}"
        return self.kind

    def __str__(self) -> str:
        return self.to_arg()


# =============================================================================================
# parsing
# =============================================================================================


def parse_sink_specs(specs: Iterable[str | SinkSpec] | None) -> list[SinkSpec]:
    """Parse ``--rerun`` values. An empty or missing list stays empty (see :func:`resolve_sink_specs`).

    Raises :class:`HilError` with a message naming the bad value.
    """
    out: list[SinkSpec] = []
    for raw in specs or ():
        spec = raw if isinstance(raw, SinkSpec) else _parse_one(raw)
        if spec not in out:
            out.append(spec)
    if any(s.kind == "off" for s in out) and len(out) > 1:
        others = ", ".join(s.to_arg() for s in out if s.kind != "off")
        raise HilError(f"--rerun off cannot be combined with other sinks ({others})")
    return out


def _parse_one(raw: str) -> SinkSpec:
    if not isinstance(raw, str):
        raise HilError(f"--rerun expects a string, got {raw!r}")
    text = raw.strip()
    kind, sep, value = text.partition("=")
    kind = kind.strip().lower()
    value = value.strip()
    expected = "expected one of: spawn, connect[=URL], serve, save=PATH.rrd, off"
    if kind not in KINDS and kind not in _INTERNAL_KINDS:
        raise HilError(f"unknown --rerun sink {raw!r}; {expected}")
    if kind in ("spawn", "serve", "off"):
        if sep:
            raise HilError(f"--rerun {kind} takes no value (got {raw!r})")
        return SinkSpec(kind)
    if kind == "connect":
        return SinkSpec("connect", url=_parse_url(value) if sep else DEFAULT_CONNECT_URL)
    if not sep or not value:
        what = "PATH.rrd" if kind == "save" else "DIR"
        raise HilError(f"--rerun {kind} needs a path: {kind}={what}")
    if kind == "save":
        return SinkSpec("save", path=_check_save_path(Path(value).expanduser()))
    return SinkSpec("part", path=_check_part_dir(Path(value).expanduser()))


def _parse_url(value: str) -> str:
    if not value:
        raise HilError("--rerun connect= needs a URL, e.g. connect=rerun+http://127.0.0.1:9876/proxy")
    if value.isdigit():
        port = int(value)
        if not 0 < port < 65536:
            raise HilError(f"--rerun connect: port out of range: {value}")
        return grpc_url(port)
    parsed = urllib.parse.urlsplit(value)
    if parsed.scheme not in _URL_SCHEMES or not parsed.hostname:
        raise HilError(
            f"--rerun connect: bad URL {value!r}; expected rerun+http://HOST:PORT/proxy "
            "(scheme rerun://, rerun+http:// or rerun+https://) or a port number"
        )
    try:
        _ = parsed.port
    except ValueError:
        raise HilError(f"--rerun connect: bad port in {value!r}") from None
    if parsed.path in ("", "/"):
        value = urllib.parse.urlunsplit(parsed._replace(path="/proxy"))
    elif parsed.path != "/proxy":
        raise HilError(f"--rerun connect: the URL path must be /proxy, got {value!r}")
    return value


def _check_save_path(path: Path) -> Path:
    if path.suffix.lower() != ".rrd":
        raise HilError(f"--rerun save: the file name must end in .rrd, got {str(path)!r}")
    if path.is_dir():
        raise HilError(f"--rerun save: {path} is a directory; give a file name ending in .rrd")
    _ensure_writable_dir(path.parent, f"--rerun save={path}")
    return path


def _check_part_dir(path: Path) -> Path:
    _ensure_writable_dir(path, f"--rerun part={path}")
    return path


def _ensure_writable_dir(directory: Path, what: str) -> None:
    directory = directory if str(directory) else Path(".")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HilError(f"{what}: cannot create directory {directory}: {exc.strerror or exc}") from None
    if not directory.is_dir():
        raise HilError(f"{what}: {directory} is not a directory")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise HilError(f"{what}: directory {directory} is not writable")


# =============================================================================================
# default rule
# =============================================================================================


def has_display(env: Mapping[str, str] | None = None) -> bool:
    env = os.environ if env is None else env
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def default_save_path(runs_dir: Path = DEFAULT_RUNS_DIR, now: datetime | None = None) -> Path:
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    path = runs_dir / f"{stamp}.rrd"
    n = 1
    while path.exists():
        n += 1
        path = runs_dir / f"{stamp}-{n}.rrd"
    return path


def default_sink_specs(env: Mapping[str, str] | None = None, runs_dir: Path = DEFAULT_RUNS_DIR,
                       now: datetime | None = None) -> list[SinkSpec]:
    """``spawn`` when a display and a viewer binary exist, else ``save=runs/<timestamp>.rrd``."""
    from .viewer import find_rerun_binary  # the viewer module builds on this one

    if has_display(env) and find_rerun_binary() is not None:
        return [SinkSpec("spawn")]
    return [SinkSpec("save", path=_check_save_path(default_save_path(runs_dir, now)))]


def resolve_sink_specs(specs: Iterable[str | SinkSpec] | None) -> list[SinkSpec]:
    """Parse, and apply the default rule when no spec was given."""
    parsed = parse_sink_specs(specs)
    return parsed or default_sink_specs()


# =============================================================================================
# argparse
# =============================================================================================


@dataclass(frozen=True)
class TelemetryOptions:
    """What :func:`add_telemetry_arguments` put on the namespace."""

    specs: list[str]
    recording_id: str | None
    app_id: str
    send_blueprint: bool


def add_telemetry_arguments(parser: argparse.ArgumentParser, *, default_off: bool = False) -> None:
    """Add ``--rerun`` and the hidden options a parent uses to make its children join its recording.
    ``default_off``: the command logs nothing unless asked (``hil simulate``)."""
    parser.add_argument("--rerun", action="append", metavar="SINK", default=None,
                        help=RERUN_HELP + (" Default: off." if default_off else RERUN_DEFAULT_HELP))
    parser.add_argument("--rerun-recording-id", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--rerun-app-id", default=APP_ID, help=argparse.SUPPRESS)
    parser.add_argument("--rerun-no-blueprint", action="store_true", default=False, help=argparse.SUPPRESS)


def telemetry_options(args: argparse.Namespace) -> TelemetryOptions:
    return TelemetryOptions(
        specs=list(getattr(args, "rerun", None) or []),
        recording_id=getattr(args, "rerun_recording_id", None),
        app_id=getattr(args, "rerun_app_id", None) or APP_ID,
        send_blueprint=not getattr(args, "rerun_no_blueprint", False),
    )
