"""Fuzzing a running plant and a running controller: 100 000 random and mutated frames.

Random standard and extended IDs with DLC 0 to 8, remote frames, error frames, CAN FD frames,
the DBC's IDs with random payloads and lengths, and real frames with one bit flipped, at about
4 000 a second into a real-time ``hil demo``. Both nodes must run to their end with no uncaught
exception, and count every frame once: accepted, their own echo, or under exactly one reason.
The reasons that do not depend on the sequence are checked one by one against what was sent.
"""

from __future__ import annotations

import random
import time

import can
import pytest
from helpers_hil import RERUN_OFF, bus_args, bus_config, fresh_port, kill_group, load_summaries, open_bus, start_hil

from hil.bus.codec import Codec

pytestmark = pytest.mark.bus

N_FRAMES = 100_000
RATE = 4000.0  # frames per second
PLANT, CONTROLLER = Codec("Plant"), Codec("Controller")
DBC_IDS = sorted({PLANT.frame_id(n) for n in (*PLANT.tx_names, *PLANT.rx_names)})
OWNER = {PLANT.frame_id(n): "plant" for n in PLANT.tx_names} | {CONTROLLER.frame_id(n): "controller"
                                                                 for n in CONTROLLER.tx_names}
FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)


def _frame(rng: random.Random, genuine: list[can.Message]) -> can.Message:
    kind = rng.randrange(8)
    if kind == 0:  # a random standard ID
        n = rng.randrange(9)
        return can.Message(arbitration_id=rng.randrange(0x800), is_extended_id=False, data=rng.randbytes(n), dlc=n)
    if kind == 1:  # a random extended ID
        n = rng.randrange(9)
        return can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True, data=rng.randbytes(n), dlc=n)
    if kind == 2:  # a remote frame
        return can.Message(arbitration_id=rng.randrange(0x800), is_extended_id=False, is_remote_frame=True,
                           dlc=rng.randrange(9))
    if kind == 3:  # an error frame
        return can.Message(is_error_frame=True, arbitration_id=0, data=b"", dlc=0)
    if kind == 4:  # CAN FD
        n = rng.choice(FD_LENGTHS)
        return can.Message(arbitration_id=rng.randrange(0x800), is_extended_id=False, is_fd=True,
                           bitrate_switch=rng.random() < 0.5, data=rng.randbytes(n))
    if kind in (5, 6):  # a DBC ID, a random payload of 8 bytes or of any length
        n = 8 if kind == 5 else rng.randrange(9)
        return can.Message(arbitration_id=rng.choice(DBC_IDS), is_extended_id=False, data=rng.randbytes(n), dlc=n)
    base = rng.choice(genuine)  # a real frame with one bit flipped
    data = bytearray(base.data)
    bit = rng.randrange(8 * len(data))
    data[bit // 8] ^= 1 << (bit % 8)
    return can.Message(arbitration_id=base.arbitration_id, is_extended_id=False, data=bytes(data), dlc=len(data))


def _reason(msg: can.Message, node: str) -> str | None:
    """The reason a node rejects the frame whatever came before it; None: it depends on the sequence."""
    if msg.is_error_frame:
        return "error_frame"
    if msg.is_remote_frame:
        return "remote_frame"
    if msg.is_extended_id:
        return "extended_id"
    if msg.is_fd:
        return "fd_frame"
    if msg.arbitration_id not in OWNER:
        return "unknown_id"
    if OWNER[msg.arbitration_id] == node:
        return "foreign_sender"
    return None


def test_100000_fuzzed_frames_are_each_counted_once_and_the_loops_run_on(tmp_path):
    port = fresh_port()
    duration = 6.0 + N_FRAMES / RATE
    run_dir = tmp_path / "summaries"
    with open(tmp_path / "out", "w") as out, open(tmp_path / "err", "w") as err:
        demo = start_hil(["demo", "--duration", duration, *bus_args(port), "--summary-dir", run_dir, *RERUN_OFF],
                         out, err)
    bus = open_bus(bus_config(port))
    rng = random.Random(11)
    expected = {node: {} for node in ("plant", "controller")}
    try:
        genuine: list[can.Message] = []
        deadline = time.monotonic() + 60
        while len(genuine) < 200:  # real frames of both nodes, to mutate
            assert time.monotonic() < deadline and demo.poll() is None, (tmp_path / "err").read_text()
            m = bus.recv(0.1)
            if m is not None and m.arbitration_id in OWNER and len(m.data) == 8:
                genuine.append(m)
        t0 = time.perf_counter()
        for i in range(N_FRAMES):
            msg = _frame(rng, genuine)
            bus.send(msg)
            for node in expected:
                r = _reason(msg, node) or "sequence"
                expected[node][r] = expected[node].get(r, 0) + 1
            while time.perf_counter() < t0 + (i + 1) / RATE:
                bus.recv(0.0005)  # keep this socket's queue short, at the pace
        demo.wait(duration + 60)
    finally:
        kill_group(demo)
        bus.shutdown()
    stderr = (tmp_path / "err").read_text()
    assert demo.returncode == 0, (tmp_path / "out").read_text() + stderr
    assert "Traceback" not in stderr
    summaries = load_summaries(run_dir)
    print({node: exp for node, exp in expected.items()})
    for node, rep in summaries.items():
        other = summaries["controller" if node == "plant" else "plant"]
        codec = rep["bus"]["codec"]
        print(node, {k: v for k, v in codec.items() if v})
        assert codec["decode_error"] == 0  # nothing got past the checks and failed in cantools
        # the reasons that depend on nothing before the frame: exactly as many as were sent
        for reason in ("error_frame", "remote_frame", "extended_id", "fd_frame", "unknown_id", "foreign_sender"):
            assert codec[reason] == expected[node].get(reason, 0), (node, reason)
        # every frame counted once: accepted, an own echo, or rejected for one reason
        polled = codec["rx_accepted"] + codec["own_frame"] + codec["rejected"]
        arrived = N_FRAMES + other["bus"]["sent_total"] + rep["bus"]["sent_total"]
        assert 0 <= arrived - polled <= 6, (node, arrived, polled)  # the last few, sent as the nodes stopped
        assert 0 <= rep["bus"]["sent_total"] - codec["own_frame"] <= 3  # its echoes, none taken for foreign
    p, c = summaries["plant"], summaries["controller"]
    assert p["steps"] == round(duration / 1.25e-3) and p["exit_status"] == 0 and c["exit_status"] == 0
    assert c["steps"] + c["skipped_periods"] >= 0.99 * duration / 2.5e-3
