"""Drive a real run and the Rerun web viewer in headless Chromium; save a screenshot.

Run inside a private network namespace (``unshare -n``), so the page can reach nothing but the
local server:  python tests/browser_driver.py OUT.png [--wait S] [--duration S]

Starts ``hil demo --lockstep --rerun serve``, opens the printed viewer URL in headless Chromium and
takes the screenshot through the DevTools protocol (``--screenshot`` returns before the viewer has
loaded). Prints one JSON line with what it did.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request

import websocket

URL_RE = re.compile(r"open (http://127\.0\.0\.1:\d+/\S*) in a browser")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def devtools(port: int, timeout: float = 30.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                pages = [t for t in json.load(r) if t.get("type") == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
        except OSError:
            pass
        time.sleep(0.2)
    raise SystemExit("chromium's DevTools endpoint did not come up")


def call(ws, ident: int, method: str, **params) -> dict:
    ws.send(json.dumps({"id": ident, "method": method, "params": params}))
    while True:
        msg = json.loads(ws.recv())
        if msg.get("id") == ident:
            if "error" in msg:
                raise SystemExit(f"{method}: {msg['error']}")
            return msg.get("result", {})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--wait", type=float, default=20.0, help="seconds to let the viewer load and draw")
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    env = dict(os.environ, CI="1")
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    # The bus: an interface-local multicast group needs a route, even on loopback.
    subprocess.run(["ip", "-6", "route", "add", "ff11::/16", "dev", "lo"], check=False)
    run = subprocess.Popen([sys.executable, "-m", "hil", "demo", "--lockstep", "--duration", str(args.duration),
                            "--rerun", "serve"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=env, start_new_session=True)
    lines: list[str] = []
    url = None
    deadline = time.monotonic() + 60
    while url is None and time.monotonic() < deadline:
        line = run.stderr.readline()
        if not line:
            break
        lines.append(line)
        m = URL_RE.search(line)
        if m:
            url = m.group(1)
    if url is None:
        run.kill()
        raise SystemExit("no viewer URL from hil demo:\n" + "".join(lines))
    threading.Thread(target=lambda: lines.extend(run.stderr), daemon=True).start()
    profile = tempfile.mkdtemp(prefix="hil-chromium-")
    port = free_port()
    chrome = subprocess.Popen([
        shutil.which("chromium") or "chromium", "--headless", "--no-sandbox", "--disable-gpu",
        "--enable-unsafe-swiftshader", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--disable-quic", f"--user-data-dir={profile}",
        f"--remote-debugging-port={port}", "--remote-allow-origins=*", "--window-size=1600,1000", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        ws = websocket.create_connection(devtools(port), timeout=60)
        call(ws, 1, "Page.enable")
        call(ws, 2, "Page.navigate", url=url)
        time.sleep(args.wait)
        shot = call(ws, 3, "Page.captureScreenshot", format="png")
        with open(args.out, "wb") as f:
            f.write(base64.b64decode(shot["data"]))
        ws.close()
    finally:
        os.killpg(chrome.pid, signal.SIGKILL)
        chrome.wait()
        shutil.rmtree(profile, ignore_errors=True)
        os.killpg(run.pid, signal.SIGINT)
        try:
            run.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
    print(json.dumps({"url": url, "screenshot": args.out, "demo_status": run.returncode,
                      "demo_stderr": "".join(lines)[-2000:]}))


if __name__ == "__main__":
    main()
