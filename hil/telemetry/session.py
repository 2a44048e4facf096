"""One recording from several processes: the parent's side (:class:`TelemetrySession`).

Every process logs with application id ``ehs_hil`` and the same recording id; Rerun merges
streams that share both into one recording. ``hil demo`` creates a :class:`TelemetrySession`,
which picks the recording id, starts what has to live in the parent and gives each child the
command-line arguments (:meth:`TelemetrySession.child_args`) that make it join:

``spawn``
    the parent starts the native viewer (``rerun --port 9876 --bind 127.0.0.1``, detached; an
    already running viewer on that port is reused) and the children get ``connect=`` to it.
``connect=URL``
    the children get the same ``connect=URL``.
``serve``
    the parent starts ``rerun --serve-web --bind 127.0.0.1 --port G --web-viewer-port W`` in a
    process group of its own and prints the browser URL; the children get ``connect=`` to its
    gRPC port. (``rr.serve_web_viewer`` of rerun-sdk 0.41 binds 0.0.0.0, hence the CLI with
    ``--bind``.) The server buffers the run for browsers that connect late and is stopped, as a
    process group, by :meth:`TelemetrySession.finish`.
``save=PATH.rrd``
    two processes cannot append to one file. The parent creates a part directory next to PATH;
    each child writes its own part file there (``part=DIR``), the parent writes a part holding
    the default blueprint and the recording name, and :meth:`TelemetrySession.finish` merges all
    parts into PATH (:func:`~hil.telemetry.merge.merge_recordings`). The result holds one
    recording store (one recording id, both nodes) and one blueprint store.

In every case the blueprint is sent once, by the parent; the children get
``--rerun-no-blueprint``.
"""

from __future__ import annotations

import shutil
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import HilError
from ..lazy import lazy_import
from .blueprint import APP_ID, default_blueprint
from .groups import NullTelemetry
from .merge import merge_recordings
from .sinks import DEFAULT_GRPC_PORT, SinkSpec
from .streams import _new_stream, _recording_name, _resolve, open_telemetry
from .telemetry import DEFAULT_CLOSE_TIMEOUT_S, Notify, Telemetry, _stderr
from .viewer import HelperProcess, serve_argv, start_server, start_viewer, url_is_listening, viewer_argv

rr = lazy_import("rerun")  # imported when telemetry is first used, not with this module


@dataclass
class _ParentStream:
    label: str
    rec: rr.RecordingStream


class TelemetrySession:
    """The parent's side of one recording shared by several processes (see the module docstring).

    ``TelemetrySession(specs)`` starts what must live in the parent (viewer, server,
    part directory), :meth:`child_args` are the arguments that make a child join, :meth:`open`
    gives in-process telemetry that joins too, :meth:`finish` closes everything (merging part
    files into the ``save=`` file, stopping servers). Use it as a context manager.
    """

    def __init__(self, specs: Iterable[str | SinkSpec] | None, recording_id: str | None = None,
                 app_id: str = APP_ID, *, notify: Notify | None = None,
                 viewer_argv: Callable[[str, int], list[str]] = viewer_argv,
                 serve_argv: Callable[..., list[str]] = serve_argv,
                 viewer_port: int = DEFAULT_GRPC_PORT) -> None:
        self.notify = notify or _stderr
        self.specs = _resolve(specs, self.notify)
        self.recording_id = recording_id or str(uuid.uuid4())
        self.app_id = app_id
        self.viewer_argv = viewer_argv
        self.serve_argv = serve_argv
        self.viewer_port = viewer_port
        self.web_url: str | None = None
        self.grpc_urls: list[str] = []
        self.save_paths: list[Path] = []
        self.part_dir: Path | None = None
        self.viewer_process: HelperProcess | None = None
        self.servers: list[HelperProcess] = []
        self._child_specs: list[SinkSpec] = []
        self._parent_streams: list[_ParentStream] = []
        self._opened: list[Telemetry] = []
        self._finished = False
        try:
            self._start()
        except BaseException:
            self._stop_helpers()
            raise

    # -- setup ------------------------------------------------------------------------------
    def _start(self) -> None:
        urls: list[str] = []
        parts: list[Path] = []
        for spec in self.specs:
            if spec.kind == "spawn":
                url, proc = start_viewer(self.viewer_port, argv_factory=self.viewer_argv)
                if proc is None:
                    self.notify(f"telemetry: using the Rerun viewer already listening at {url}")
                else:
                    self.viewer_process = proc
                    self.notify(f"telemetry: started the Rerun viewer at {url} (pid {proc.pid}); "
                                "it stays open after the run")
                urls.append(url)
            elif spec.kind == "serve":
                url, web, proc = start_server(argv_factory=self.serve_argv)
                self.servers.append(proc)
                self.web_url = web
                urls.append(url)
                self.notify(f"telemetry: open {web} in a browser (gRPC at {url})")
            elif spec.kind == "connect":
                urls.append(spec.url)  # type: ignore[arg-type]
            elif spec.kind == "save":
                self.save_paths.append(spec.path)  # type: ignore[arg-type]
            elif spec.kind == "part":
                parts.append(spec.path)  # type: ignore[arg-type]
        self.grpc_urls = list(dict.fromkeys(urls))
        if self.save_paths:
            first = self.save_paths[0]
            # absolute: a child may run in another working directory
            self.part_dir = (first.parent / f".{first.stem}.parts-{self.recording_id[:8]}").resolve()
            try:
                self.part_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise HilError(f"cannot create {self.part_dir}: {exc.strerror or exc}") from None
            parts.insert(0, self.part_dir)
        self._child_specs = [SinkSpec("connect", url=u) for u in self.grpc_urls]
        self._child_specs += [SinkSpec("part", path=p) for p in dict.fromkeys(parts)]
        if not self._child_specs:
            self._child_specs = [SinkSpec("off")]
            return
        # the parent's own streams carry the blueprint and the recording name
        blueprint = default_blueprint()
        targets: list[tuple[str, Any]] = []
        for u in self.grpc_urls:
            if url_is_listening(u):
                targets.append((f"connect={u}", rr.GrpcSink(u)))
            else:  # the children connect once it listens; the blueprint cannot wait for it
                self.notify(f"telemetry: nothing listens at {u} (start a viewer with: rerun); "
                            "its telemetry is dropped until one does")
        if self.part_dir is not None:
            targets.append((f"part={self.part_dir}", rr.FileSink(self.part_dir / "_session.rrd")))
        name = _recording_name()
        for label, sink in targets:
            rec = _new_stream(self.app_id, self.recording_id)
            rec.set_sinks(sink, default_blueprint=blueprint)
            rec.send_recording_name(name)
            self._parent_streams.append(_ParentStream(label, rec))

    # -- API -------------------------------------------------------------------------------
    def child_args(self) -> list[str]:
        """Command-line arguments that make a child process join this recording."""
        args: list[str] = []
        for spec in self._child_specs:
            args += ["--rerun", spec.to_arg()]
        args += ["--rerun-recording-id", self.recording_id, "--rerun-app-id", self.app_id,
                 "--rerun-no-blueprint"]
        return args

    def open(self, node: str, **options: Any) -> Telemetry | NullTelemetry:
        """Telemetry in this process that joins the recording like a child would."""
        if self._finished:
            raise HilError("telemetry session is finished")
        tel = open_telemetry(node, self._child_specs, self.recording_id, self.app_id,
                             send_blueprint=False, notify=self.notify, **options)
        if isinstance(tel, Telemetry):
            self._opened.append(tel)
        return tel

    def hold(self, poll_s: float = 0.5) -> None:
        """While ``serve`` is active: keep serving until Ctrl-C (or the server exits)."""
        if not self.servers:
            return
        self.notify(f"telemetry: still serving {self.web_url}; press Ctrl-C to stop")
        try:
            while all(p.alive() for p in self.servers):
                time.sleep(poll_s)
        except KeyboardInterrupt:
            pass

    def finish(self, timeout: float = DEFAULT_CLOSE_TIMEOUT_S) -> list[Path]:
        """Close in-process telemetry, the parent's streams, merge part files, stop servers.

        Call it after the children have exited. Returns the ``.rrd`` files written. Idempotent.
        """
        if self._finished:
            return list(self.save_paths)
        self._finished = True
        try:
            for tel in self._opened:
                tel.close()
            for ps in self._parent_streams:
                try:
                    ps.rec.flush(timeout_sec=timeout)
                except Exception as exc:
                    self.notify(f"telemetry: {ps.label}: {exc}")
            _disconnect_all([ps.rec for ps in self._parent_streams], timeout)
            self._parent_streams.clear()
            if self.part_dir is not None:
                self._merge_parts()
        finally:
            self._stop_helpers()
        return list(self.save_paths)

    def __enter__(self) -> TelemetrySession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    # -- internals ---------------------------------------------------------------------------
    def _merge_parts(self) -> None:
        assert self.part_dir is not None
        parts = sorted(self.part_dir.glob("*.rrd"))
        out = self.save_paths[0]
        merge_recordings(parts, out)
        for extra in self.save_paths[1:]:
            try:
                shutil.copyfile(out, extra)
            except OSError as exc:
                raise HilError(f"cannot write {extra}: {exc.strerror or exc}") from None
        shutil.rmtree(self.part_dir, ignore_errors=True)
        for p in self.save_paths:
            self.notify(f"telemetry saved to {p}; open it with: rerun {p}")

    def _stop_helpers(self) -> None:
        for proc in self.servers:
            proc.stop()
        # the spawned native viewer is the user's window: it stays open


def _disconnect_all(recs: Sequence[rr.RecordingStream], timeout: float) -> None:
    """Disconnect streams; one whose gRPC server is gone may take seconds, so bound the wait."""
    threads = [threading.Thread(target=r.disconnect, daemon=True) for r in recs]
    for t in threads:
        t.start()
    deadline = time.monotonic() + timeout
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
