"""Telemetry: sink specs, exact round trip through a .rrd, one recording from two processes, the
non-blocking hot path."""

import os

os.environ["CI"] = "1"  # Rerun analytics off, in this process and in every child

import argparse
import json
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import numpy as np
import psutil
import pytest

from hil.errors import HilError
from hil.telemetry import (
    APP_ID,
    NullTelemetry,
    SinkSpec,
    Telemetry,
    TelemetrySession,
    add_telemetry_arguments,
    default_sink_specs,
    open_telemetry,
    parse_sink_specs,
    read_recording,
    telemetry_options,
    viewer,
)
from hil.telemetry import blueprint as bp
from hil.telemetry.sinks import grpc_url
from hil.telemetry.viewer import HelperProcess, find_rerun_binary, free_port

REPO = Path(__file__).resolve().parents[1]
PAPER_PANELS = ("Tracking: x and x_d [m]", "Control voltage u [V]", "Tracking error x - x_d [m]",
                "Dead zone: d_hat vs d(u) [V]")


def child_env():
    env = dict(os.environ, CI="1", PYTHONPATH=str(REPO))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


# A node process as `hil demo` would start it: parses the telemetry options it was handed.
CHILD = textwrap.dedent(r"""
    import argparse
    from hil.telemetry import add_telemetry_arguments, telemetry_from_args
    p = argparse.ArgumentParser()
    p.add_argument("node")
    p.add_argument("--rows", type=int, default=400)
    add_telemetry_arguments(p)
    a = p.parse_args()
    tel = telemetry_from_args(a.node, a)
    if a.node == "plant":
        signals, period = ("position/x", "valve/d_true"), 1_250_000
    else:
        signals, period = ("reference/x_d", "estimate/d_hat"), 2_500_000
    g = tel.group(a.node, signals)
    tel.state(a.node, 0, "Running")
    for i in range(a.rows):
        g.append(i * period + 7, (i * 1e-3, -i * 1e-3))
    tel.state(a.node, a.rows * period, "Stopped")
    tel.close()
""")


def run_children(session, rows=400, nodes=("plant", "controller")):
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, node, "--rows", str(rows), *session.child_args()],
                              cwd=REPO, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
             for node in nodes]
    for p in procs:
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err


def check_two_nodes(rec, recording_id, rows=400):
    assert rec.recording_ids == [recording_id]
    assert rec.application_id == APP_ID
    assert rec.entities() == ["/controller/estimate/d_hat", "/controller/reference/x_d",
                              "/plant/position/x", "/plant/valve/d_true"]
    t, v = rec["/plant/position/x"]
    assert np.array_equal(t, np.arange(rows, dtype=np.int64) * 1_250_000 + 7)
    assert np.array_equal(v, np.arange(rows) * 1e-3)
    t, v = rec["/controller/estimate/d_hat"]
    assert np.array_equal(t, np.arange(rows, dtype=np.int64) * 2_500_000 + 7)
    assert np.array_equal(v, -np.arange(rows) * 1e-3)
    assert [s for _, s in rec.texts["/plant/state"]] == ["Running", "Stopped"]
    assert [s for _, s in rec.texts["/controller/state"]] == ["Running", "Stopped"]


def check_blueprint(rec):
    assert rec.has_blueprint
    assert len(rec.blueprint_ids) == 1, "the blueprint is sent once, by the parent"
    for name in PAPER_PANELS:
        assert name in rec.view_names
    for ent in (bp.PLANT_X, bp.CONTROLLER_X_D, bp.CONTROLLER_U, bp.PLANT_U_APPLIED, bp.CONTROLLER_TRACKING,
                bp.CONTROLLER_D_HAT, bp.PLANT_D_TRUE, bp.PLANT_STATE, bp.CONTROLLER_STATE):
        assert ent in rec.view_queries


# =============================================================================================
# spec parsing
# =============================================================================================


def test_parse_every_kind(tmp_path):
    save = tmp_path / "new" / "dir" / "run.rrd"
    specs = parse_sink_specs(["spawn", "connect", "connect=rerun+http://127.0.0.1:9877/proxy", "connect=9878",
                              "serve", f"save={save}", "spawn"])
    assert specs == [
        SinkSpec("spawn"),
        SinkSpec("connect", url="rerun+http://127.0.0.1:9876/proxy"),
        SinkSpec("connect", url="rerun+http://127.0.0.1:9877/proxy"),
        SinkSpec("connect", url="rerun+http://127.0.0.1:9878/proxy"),
        SinkSpec("serve"),
        SinkSpec("save", path=save),
    ]
    assert save.parent.is_dir(), "missing parent directories are created"
    assert parse_sink_specs(["off"]) == [SinkSpec("off")]
    assert parse_sink_specs([]) == [] and parse_sink_specs(None) == []
    assert parse_sink_specs(["connect=rerun+http://localhost:9000"])[0].url == "rerun+http://localhost:9000/proxy"
    for spec in specs:
        assert parse_sink_specs([spec.to_arg()]) == [spec]


@pytest.mark.parametrize("raw, message", [
    ("fly", "unknown --rerun sink 'fly'"),
    ("save", "needs a path: save=PATH.rrd"),
    ("save=", "needs a path"),
    ("save=run.txt", "must end in .rrd"),
    ("spawn=now", "takes no value"),
    ("serve=9090", "takes no value"),
    ("connect=http://127.0.0.1:9876/proxy", "bad URL"),
    ("connect=rerun+http://127.0.0.1:9876/other", "path must be /proxy"),
    ("connect=rerun+http://127.0.0.1:99999/proxy", "bad port"),
    ("connect=0", "port out of range"),
])
def test_parse_errors(raw, message):
    with pytest.raises(HilError, match=message.replace("(", r"\(").replace("[", r"\[")):
        parse_sink_specs([raw])


def test_parse_unwritable_and_directory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(HilError, match="cannot create directory"):
        parse_sink_specs([f"save={blocker}/sub/run.rrd"])
    (tmp_path / "d.rrd").mkdir()
    with pytest.raises(HilError, match="is a directory"):
        parse_sink_specs([f"save={tmp_path / 'd.rrd'}"])
    with pytest.raises(HilError, match="cannot be combined"):
        parse_sink_specs(["off", "spawn"])


def test_default_rule(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(viewer, "find_rerun_binary", lambda: "/usr/bin/rerun")
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert default_sink_specs() == [SinkSpec("spawn")]
    monkeypatch.delenv("DISPLAY")
    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    assert default_sink_specs() == [SinkSpec("spawn")]
    monkeypatch.delenv("WAYLAND_DISPLAY")
    (spec,) = default_sink_specs()
    assert spec.kind == "save" and spec.path.parent == Path("runs") and spec.path.suffix == ".rrd"
    assert (tmp_path / "runs").is_dir()
    # a display but no viewer binary: save as well
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(viewer, "find_rerun_binary", lambda: None)
    assert default_sink_specs()[0].kind == "save"


def test_arguments_and_child_args_round_trip(tmp_path):
    parser = argparse.ArgumentParser()
    add_telemetry_arguments(parser)
    help_text = parser.format_help()
    for kind in ("spawn", "connect", "serve", "save=PATH.rrd", "off"):
        assert kind in help_text
    assert "--rerun-recording-id" not in help_text
    args = parser.parse_args(["--rerun", "connect=9000", "--rerun", f"save={tmp_path / 'a.rrd'}"])
    opts = telemetry_options(args)
    assert opts.specs == ["connect=9000", f"save={tmp_path / 'a.rrd'}"] and opts.recording_id is None
    assert opts.app_id == APP_ID and opts.send_blueprint
    assert telemetry_options(parser.parse_args([])).specs == []

    with TelemetrySession([f"save={tmp_path / 'run.rrd'}"], notify=lambda m: None) as session:
        opts = telemetry_options(parser.parse_args(session.child_args()))
        assert opts.recording_id == session.recording_id and opts.app_id == APP_ID
        assert not opts.send_blueprint
        assert parse_sink_specs(opts.specs) == [SinkSpec("part", path=session.part_dir)]
    off = TelemetrySession(["off"])
    assert off.child_args()[:2] == ["--rerun", "off"]
    off.finish()


# =============================================================================================
# one process
# =============================================================================================


def test_single_process_save_round_trip_is_exact(tmp_path):
    path = tmp_path / "out" / "single.rrd"
    tel = open_telemetry("plant", [f"save={path}"], recording_id="rec-single", notify=lambda m: None)
    assert isinstance(tel, Telemetry)
    fast = tel.group("plant", ["position/x", "valve/d_true", "supply/P_s"])
    slow = tel.group("controller", ["timing/overruns"])
    times = [0, 1, 1_234_567_891, 2_500_000_000, 999, 10**15 + 3]  # not in order on purpose
    rows = [(0.1, -1.1, 7e6), (1e-300, 0.0, -0.0), (np.pi, np.e, 1e300), (-5.5, 0.9, 1.0), (2.0, 3.0, 4.0),
            (1 / 3, 2 / 3, 6.02214076e23)]
    for t, row in zip(times, rows, strict=True):
        fast.append(t, row)
    for k in range(5):
        slow.append(k * 2_500_000, (float(k),))
    tel.state("plant", 1_234_567_891, "Running")
    tel.state("controller", 5, "Fault", level="ERROR")
    tel.close()
    after = time.time_ns()
    st = tel.stats()
    assert st["rows_appended"] == 11 and st["rows_dropped"] == 0
    assert st["sinks"][f"save={path}"]["sent_rows"] == 11

    rec = read_recording(path)
    assert rec.recording_id == "rec-single" and rec.application_id == APP_ID
    assert rec.entities() == ["/controller/timing/overruns", "/plant/position/x", "/plant/supply/P_s",
                              "/plant/valve/d_true"]
    order = np.argsort(times, kind="stable")
    for j, ent in enumerate(["/plant/position/x", "/plant/valve/d_true", "/plant/supply/P_s"]):
        t, v = rec[ent]
        assert t.dtype == np.int64
        assert t.tolist() == [times[i] for i in order]
        assert v.tolist() == [rows[i][j] for i in order]
        assert (rec.wall_ns[ent] <= after).all()
    t, v = rec["/controller/timing/overruns"]
    assert t.tolist() == [0, 2_500_000, 5_000_000, 7_500_000, 10_000_000] and v.tolist() == [0, 1, 2, 3, 4]
    assert rec.texts == {"/controller/state": [(5, "Fault")], "/plant/state": [(1_234_567_891, "Running")]}
    check_blueprint(rec)


def test_full_buffer_drops_oldest_and_counts(tmp_path):
    path = tmp_path / "drops.rrd"
    tel = open_telemetry("plant", [f"save={path}"], notify=lambda m: None, period=3600, max_buffered_rows=100)
    g = tel.group("plant", ["position/x"])
    for i in range(300):
        g.append(i, (float(i),))
    g.append(300, ("not a number",))
    g.append(301, (1.0, 2.0))
    tel.close()
    st = tel.stats()
    assert st["rows_appended"] == 302 and st["rows_dropped"] == 202 and st["rows_bad"] == 2
    assert st["buffer_overflows"] == 0
    t, v = read_recording(path)["/plant/position/x"]
    assert t.tolist() == list(range(202, 300)) and v.tolist() == [float(i) for i in range(202, 300)]
    g.append(999, (1.0,))  # after close: discarded, nothing grows
    assert st["rows_buffered"] == 0 and len(g._dq) == 0


def test_hard_bound_when_the_flusher_falls_far_behind(tmp_path):
    tel = open_telemetry("plant", [f"save={tmp_path / 'hard.rrd'}"], notify=lambda m: None, period=3600,
                         max_buffered_rows=100)
    g = tel.group("plant", ["position/x"])
    for i in range(10_000):
        g.append(i, (float(i),))
    assert tel.stats()["rows_buffered"] == 400, "memory stays bounded without the flusher"
    tel.close()
    st = tel.stats()
    assert st["buffer_overflows"] == 1 and st["rows_dropped"] == 300
    t, _ = read_recording(tmp_path / "hard.rrd")["/plant/position/x"]
    assert t.tolist() == list(range(9_900, 10_000))


def test_wall_time(tmp_path):
    path = tmp_path / "wall.rrd"
    tel = open_telemetry("plant", [f"save={path}"], notify=lambda m: None)
    est = tel.group("plant", ["position/x"])
    exact = tel.group("controller", ["command/u"], wall_clock=True)
    before = time.time_ns()
    stamps = []
    for k in range(200):
        est.append(k * 2_500_000, (0.0,))
        stamps.append(time.time_ns())
        exact.append(k * 2_500_000, (0.0,))
        time.sleep(0.0025)
    tel.close()
    after = time.time_ns()
    rec = read_recording(path)
    w = rec.wall_ns["/controller/command/u"]
    assert (w >= np.array(stamps)).all() and (w <= after).all()
    w = rec.wall_ns["/plant/position/x"]
    assert (np.diff(w) >= 0).all() and w[0] >= before - 10**9 and w[-1] <= after
    # the estimate of a paced loop is within a flusher period or so of the clock read per row
    assert np.abs(w - rec.wall_ns["/controller/command/u"]).max() < 0.3e9


def test_group_rules(tmp_path):
    tel = open_telemetry("plant", [f"save={tmp_path / 'g.rrd'}"], notify=lambda m: None)
    grp = tel.group("plant", bp.PLANT_SIGNALS)
    assert grp.entities == bp.PLANT_ENTITIES
    with pytest.raises(HilError, match="two groups"):
        tel.group("plant", ["position/x"])
    with pytest.raises(HilError, match="at least one"):
        tel.group("plant", [])
    tel.close()
    tel.close()  # idempotent
    with pytest.raises(HilError, match="closed"):
        tel.group("plant", ["other/y"])


def test_null_telemetry_does_nothing_and_is_cheap(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    threads = {t.ident for t in __import__("threading").enumerate()}
    tel = open_telemetry("plant", ["off"])
    assert isinstance(tel, NullTelemetry) and not tel.enabled
    grp = tel.group("plant", ["position/x", "velocity/x_dot"])
    assert grp.entities == ("/plant/position/x", "/plant/velocity/x_dot")
    t0 = time.perf_counter()
    for i in range(100_000):
        grp.append(i, (1.0, 2.0))
    elapsed = time.perf_counter() - t0
    tel.state("plant", 0, "Running")
    tel.close()
    assert elapsed < 2.0  # ~10 ms expected; only a gross regression fails
    assert {t.ident for t in __import__("threading").enumerate()} == threads
    assert list(tmp_path.iterdir()) == []


def _append_rounds(tel, rounds, n, pause):
    g = tel.group("plant", ["position/x", "velocity/x_dot", "valve/u_applied"])
    spent = 0.0
    for rnd in range(rounds):
        t0 = time.perf_counter()
        for i in range(n):
            g.append((rnd * n + i) * 1_250_000, (1.0, 2.0, 3.0))
        spent += time.perf_counter() - t0
        time.sleep(pause)  # let the flusher run
    return spent


def test_absent_viewer_costs_the_loop_nothing_and_is_picked_up_later(tmp_path):
    """Nothing listens at the connect URL: rows are dropped and counted, appends stay as cheap as
    the null ones; when a server starts listening the sink connects and gets the rest."""
    port = free_port()
    url = grpc_url(port)
    messages = []
    null_s = _append_rounds(open_telemetry("plant", ["off"]), 2, 100_000, 0.0)
    tel = open_telemetry("plant", [f"connect={port}"], notify=messages.append, max_buffered_rows=50_000,
                         period=0.15)  # a drain between the two rounds of appends
    real_s = _append_rounds(tel, 2, 100_000, 0.4)
    assert real_s < 20 * null_s + 1.0, (real_s, null_s)  # generous: only a blocked loop fails
    st = tel.stats()
    assert st["rows_buffered"] <= 50_000 and st["buffer_overflows"] == 0
    (sink,) = st["sinks"].values()
    assert not sink["healthy"] and sink["sent_rows"] == 0
    assert sink["dropped_rows"] + st["rows_dropped"] + st["rows_buffered"] == 200_000
    assert any("nothing listens" in m for m in messages)

    received = tmp_path / "late.rrd"
    server = HelperProcess([find_rerun_binary(), "--serve-grpc", "--port", str(port), "--bind", "127.0.0.1",
                            "--save", str(received)], "late-server")
    try:
        server.wait_listening(port)
        deadline = time.monotonic() + 10
        while not tel.stats()["sinks"][f"connect={url}"]["healthy"] and time.monotonic() < deadline:
            time.sleep(0.1)
        g = tel.group("plant", ["position/late"])
        for i in range(100):
            g.append(i, (float(i),))
        tel.close(timeout=20)
        (sink,) = tel.stats()["sinks"].values()
        assert sink["healthy"] and sink["sent_rows"] == 100
        rec = _wait_for(received, ["/plant/position/late"])
    finally:
        server.stop()
    assert rec["/plant/position/late"][1].tolist() == [float(i) for i in range(100)]
    assert rec.has_blueprint


# The server accepts TCP connections and never answers, like a hung viewer. Runs in a child: at
# exit Rerun waits several seconds for it, so the child leaves with os._exit once it reported.
HUNG = textwrap.dedent(r"""
    import json, os, socket, threading, time
    from hil.telemetry import open_telemetry
    srv = socket.socket(); srv.bind(("127.0.0.1", 0)); srv.listen(16); port = srv.getsockname()[1]
    held = []
    threading.Thread(target=lambda: [held.append(srv.accept()) for _ in range(100)], daemon=True).start()
    N, CAP = 100_000, 50_000
    tel = open_telemetry("plant", [f"connect={port}"], notify=lambda m: None, max_buffered_rows=CAP,
                         flush_timeout=0.3, close_timeout=0.5)
    g = tel.group("plant", ["position/x", "velocity/x_dot", "valve/u_applied"])
    worst = 0.0
    for rnd in range(3):
        for i in range(N):
            a = time.perf_counter()
            g.append((rnd * N + i) * 1_250_000, (1.0, 2.0, 3.0))
            worst = max(worst, time.perf_counter() - a)
        time.sleep(0.8)
    mid = tel.stats()
    a = time.perf_counter(); tel.close(timeout=2.0); close_s = time.perf_counter() - a
    print(json.dumps({"mid": mid, "end": tel.stats(), "close_s": close_s, "N": N, "CAP": CAP}), flush=True)
    os._exit(0)
""")


def test_hung_viewer_is_dropped_and_counted_not_waited_for():
    r = subprocess.run([sys.executable, "-c", HUNG], cwd=REPO, env=child_env(), capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    n_total = 3 * res["N"]
    mid, end = res["mid"], res["end"]
    assert mid["rows_buffered"] <= res["CAP"] and end["buffer_overflows"] == 0
    (sink,) = end["sinks"].values()
    assert not sink["healthy"] and "timed out" in sink["last_error"]
    assert sink["dropped_rows"] > 0
    # every row is accounted for: sent (into Rerun's queue before the sink was found stuck),
    # dropped for the sink, or dropped from a full buffer
    assert sink["sent_rows"] + sink["dropped_rows"] + end["rows_dropped"] == n_total == end["rows_appended"]
    assert sink["sent_rows"] <= n_total / 2, "Rerun's queue towards a stuck sink stays bounded"
    assert res["close_s"] < 10


# =============================================================================================
# two processes, one recording
# =============================================================================================


def test_two_children_save_one_file(tmp_path):
    out = tmp_path / "runs" / "demo.rrd"
    copy = tmp_path / "copy.rrd"
    messages = []
    with TelemetrySession([f"save={out}", f"save={copy}"], notify=messages.append) as session:
        assert session.part_dir.is_dir()
        run_children(session)
    assert out.is_file() and copy.is_file()
    assert not session.part_dir.exists(), "part files are removed after the merge"
    assert sorted(p.name for p in out.parent.iterdir()) == ["demo.rrd"]
    for path in (out, copy):
        rec = read_recording(path)
        check_two_nodes(rec, session.recording_id)
        check_blueprint(rec)
    assert any(f"rerun {out}" in m for m in messages)


def test_merge_with_in_process_nodes(tmp_path):
    out = tmp_path / "mixed.rrd"
    with TelemetrySession([f"save={out}"], notify=lambda m: None) as session:
        run_children(session, rows=50, nodes=("plant",))
        tel = session.open("controller")  # a node in the parent process, as in `hil simulate`
        g = tel.group("controller", ["reference/x_d", "estimate/d_hat"])
        tel.state("controller", 0, "Running")
        for i in range(50):
            g.append(i * 2_500_000 + 7, (i * 1e-3, -i * 1e-3))
        tel.state("controller", 50 * 2_500_000, "Stopped")
    rec = read_recording(out)
    check_two_nodes(rec, session.recording_id, rows=50)
    check_blueprint(rec)


def _listening(pid):
    return {(c.laddr.ip, c.laddr.port) for c in psutil.Process(pid).net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN}


def _sniffer(url, path):
    """A Rerun gRPC client that saves everything the server at ``url`` holds into ``path``."""
    return HelperProcess([find_rerun_binary(), "--connect", url, "--save", str(path), "--bind", "127.0.0.1",
                          "--port", str(free_port())], "sniffer")


def _wait_for(path, entities, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file():
            try:
                rec = read_recording(path)
                if set(entities) <= set(rec):
                    return rec
            except HilError:
                pass
        time.sleep(0.3)
    raise AssertionError(f"{path} never got {entities}")


ALL_ENTITIES = ("/plant/position/x", "/plant/valve/d_true", "/controller/reference/x_d",
                "/controller/estimate/d_hat")


@pytest.mark.skipif(find_rerun_binary() is None, reason="needs the rerun CLI")
def test_serve_two_children_one_recording_and_a_file(tmp_path):
    out = tmp_path / "served.rrd"
    session = TelemetrySession(["serve", f"save={out}"], notify=lambda m: None)
    try:
        (server,) = session.servers
        assert all(ip == "127.0.0.1" for ip, _ in _listening(server.pid)), _listening(server.pid)
        assert len(_listening(server.pid)) == 2  # gRPC and the web viewer
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(session.web_url, timeout=10) as resp:
            assert resp.status == 200 and b"<html" in resp.read(2000).lower()
        run_children(session)
        sniffer = _sniffer(session.grpc_urls[0], tmp_path / "sniffed.rrd")
        try:
            seen = _wait_for(tmp_path / "sniffed.rrd", ALL_ENTITIES)
        finally:
            sniffer.stop()
    finally:
        session.finish()
    assert not server.alive()
    check_two_nodes(seen, session.recording_id)
    check_blueprint(seen)
    check_two_nodes(read_recording(out), session.recording_id)


@pytest.mark.skipif(find_rerun_binary() is None, reason="needs the rerun CLI")
def test_spawn_children_connect_to_the_started_viewer(tmp_path):
    """No display here, so the native viewer is replaced by a headless gRPC server that saves what it
    receives; the rest of the spawn path (start, wait for the port, children connect) is real."""
    received = tmp_path / "viewer.rrd"
    port = free_port()

    def stand_in(binary, port):
        return [binary, "--serve-grpc", "--port", str(port), "--bind", "127.0.0.1", "--save", str(received)]

    session = TelemetrySession(["spawn"], viewer_argv=stand_in, viewer_port=port,
                                          notify=lambda m: None)
    viewer = session.viewer_process
    try:
        assert session.child_args()[:2] == ["--rerun", f"connect={grpc_url(port)}"]
        run_children(session)
        session.finish()
        assert viewer.alive(), "the spawned viewer outlives the run"
        rec = _wait_for(received, ALL_ENTITIES)
    finally:
        viewer.stop()
    check_two_nodes(rec, session.recording_id)
    check_blueprint(rec)


KILLED = textwrap.dedent(r"""
    import sys, time
    from hil.telemetry import open_telemetry
    tel = open_telemetry("plant", [sys.argv[1]], recording_id=sys.argv[2], send_blueprint=False)
    g = tel.group("plant", ["position/x"])
    k = 0
    while True:
        g.append(k * 1_250_000, (float(k),))
        k += 1
        if k == 400:
            print("running", flush=True)
        time.sleep(0.001)
""")


def test_killed_child_keeps_what_it_flushed(tmp_path):
    out = tmp_path / "killed.rrd"
    with TelemetrySession([f"save={out}"], notify=lambda m: None) as session:
        part = [a for a in session.child_args() if a.startswith("part=")][0]
        p = subprocess.Popen([sys.executable, "-c", KILLED, part, session.recording_id], cwd=REPO, env=child_env(),
                             stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "running"
        time.sleep(0.5)  # a few flushes
        p.kill()
        p.wait()
    rec = read_recording(out)
    assert rec.recording_ids == [session.recording_id] and rec.has_blueprint
    t, v = rec["/plant/position/x"]
    assert len(t) >= 300
    assert np.array_equal(t, np.arange(len(t)) * 1_250_000) and np.array_equal(v, np.arange(len(t), dtype=float))


def test_default_without_display_saves_under_runs_and_says_how_to_open(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    messages = []
    tel = open_telemetry("plant", [], notify=messages.append)
    tel.group("plant", ["position/x"]).append(5, (1.5,))
    tel.close()
    (path,) = (tmp_path / "runs").glob("*.rrd")
    assert read_recording(path)["/plant/position/x"][1].tolist() == [1.5]
    rel = path.relative_to(tmp_path)
    assert any(f"no display: saving to {rel}" in m for m in messages)
    assert any(f"open it with: rerun {rel}" in m for m in messages)


@pytest.mark.skipif(find_rerun_binary() is None, reason="needs the rerun CLI")
def test_connect_two_children_to_a_running_viewer(tmp_path):
    """A viewer the user started (stood in for by a gRPC server that saves what it receives)."""
    received = tmp_path / "viewer.rrd"
    port = free_port()
    viewer = HelperProcess([find_rerun_binary(), "--serve-grpc", "--port", str(port), "--bind", "127.0.0.1",
                            "--save", str(received)], "running-viewer")
    try:
        viewer.wait_listening(port)
        with TelemetrySession([f"connect={port}"], notify=lambda m: None) as session:
            assert session.viewer_process is None and not session.servers
            run_children(session)
        assert viewer.alive(), "a viewer the session did not start is left alone"
        rec = _wait_for(received, ALL_ENTITIES)
    finally:
        viewer.stop()
    check_two_nodes(rec, session.recording_id)
    check_blueprint(rec)


def test_relative_save_path_and_children_elsewhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "elsewhere").mkdir()
    with TelemetrySession(["save=rel/run.rrd"], notify=lambda m: None) as session:
        assert session.part_dir.is_absolute()
        procs = [subprocess.Popen([sys.executable, "-c", CHILD, node, "--rows", "50", *session.child_args()],
                                  cwd=tmp_path / "elsewhere", env=child_env()) for node in ("plant", "controller")]
        for p in procs:
            assert p.wait(60) == 0
    check_two_nodes(read_recording(tmp_path / "rel" / "run.rrd"), session.recording_id, rows=50)


def test_paced_flusher_works_only_while_the_loop_sleeps(tmp_path):
    """With pace_with, every conversion and send starts inside an idle window of the loop, and
    every row still reaches the file."""
    import threading

    from hil.timing import IdleWindow

    path = tmp_path / "paced.rrd"
    tel = open_telemetry("plant", [f"save={path}"], notify=lambda m: None, period=0.02)
    idle = IdleWindow()
    tel.pace_with(idle)
    rec = tel._streams[0].rec
    starts: list[tuple[bool, bool]] = []  # (window open, closing) at each send
    real_send = rec.send_columns
    lock = threading.Lock()

    def send_columns(*args, **kwargs):
        with lock:
            starts.append((idle._open.is_set(), tel._stop.is_set()))
        return real_send(*args, **kwargs)

    rec.send_columns = send_columns
    grp = tel.group("plant", ["position/x", "position/x_dot"])
    n = 0
    t_end = time.perf_counter() + 1.0
    while time.perf_counter() < t_end:  # a loop: 2 ms busy (window closed), 2 ms asleep (open)
        busy_until = time.perf_counter() + 2e-3
        while time.perf_counter() < busy_until:
            grp.append(n * 1_250_000, (float(n), -float(n)))
            n += 1
            x = 0
            for i in range(200):
                x += i
        idle.open(time.perf_counter() + 2e-3)
        time.sleep(2e-3)
        idle.close()
    tel.close()
    st = tel.stats()
    assert len(starts) >= 10 and st["idle_waits"] >= len(starts)
    during_run = [open_ for open_, closing in starts if not closing]  # the final flush does not wait
    assert len(during_run) >= 10
    assert sum(during_run) >= len(during_run) - st["idle_timeouts"], starts
    assert st["sinks"][f"save={path}"]["sent_rows"] == n and st["rows_dropped"] == 0
    t, v = read_recording(path)["/plant/position/x"]
    assert len(t) == n and v[-1] == n - 1


def test_helper_processes_run_in_the_background_of_the_loops(tmp_path):
    """A viewer or server takes only the CPU the real-time loops leave (SCHED_IDLE, via chrt)."""
    if not hasattr(os, "sched_getscheduler") or not viewer.shutil.which("chrt"):
        pytest.skip("no SCHED_IDLE here")
    helper = HelperProcess([sys.executable, "-c", "import time; time.sleep(30)"], "sleeper",
                           log_path=tmp_path / "sleeper.log")
    normal = HelperProcess([sys.executable, "-c", "import time; time.sleep(30)"], "sleeper",
                           log_path=tmp_path / "normal.log", background=False)
    try:
        def argv0() -> bytes:
            return Path(f"/proc/{helper.pid}/cmdline").read_bytes().split(b"\0")[0]

        deadline = time.monotonic() + 10
        # until chrt has set the policy and exec'd the command (same pid; empty while it execs)
        while argv0() != sys.executable.encode() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert argv0() == sys.executable.encode()
        assert os.sched_getscheduler(helper.pid) == os.SCHED_IDLE
        assert os.sched_getscheduler(normal.pid) == os.SCHED_OTHER
        assert helper.alive()
    finally:
        helper.stop()
        normal.stop()
    assert not helper.alive()
    with pytest.raises(HilError, match="cannot start rerun-viewer .*not found or not executable"):
        HelperProcess([str(tmp_path / "no-such-rerun")], "rerun-viewer")
