"""A node's live status line on a terminal: ``hil plant`` or ``hil controller`` run alone.

A daemon thread rewrites one line of stderr twice a second from the node's own counters (its
``status_text()``) and the frames it received per second. It reads, never writes, the node's
state, so the loop is not held up beyond the GIL for a few microseconds.
"""

from __future__ import annotations

import threading
import time


class StatusLine:
    def __init__(self, node, stream, period_s: float = 0.5) -> None:
        self.node = node
        self.stream = stream
        self.period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status-line", daemon=True)
        self._shown = 0

    def start(self) -> StatusLine:
        self._thread.start()
        return self

    def _run(self) -> None:
        last_t, last_rx = time.monotonic(), self.node.port.codec.stats.rx_accepted
        while not self._stop.wait(self.period_s):
            now, rx = time.monotonic(), self.node.port.codec.stats.rx_accepted
            fps = (rx - last_rx) / (now - last_t) if now > last_t else 0.0
            last_t, last_rx = now, rx
            try:
                text = f"{self.node.status_text()}  rx {fps:5.0f}/s"
            except Exception as exc:  # noqa: BLE001 - a status line must never stop the node
                text = f"(status unavailable: {type(exc).__name__})"
            pad = max(0, self._shown - len(text))
            self.stream.write("\r" + text + " " * pad)
            self.stream.flush()
            self._shown = len(text)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self._shown:
            self.stream.write("\n")
            self.stream.flush()
