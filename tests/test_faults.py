"""The fault-injecting bus layer: every kind does what it says to the frames a node sends, is
counted, and a receiving codec sees it under the reason it should. Bad specs are clear errors.

In process, on python-can's ``virtual`` bus (no sockets, no other process).
"""

from __future__ import annotations

import itertools
import math
import time

import can
import pytest

from hil.bus.codec import Codec, load_database
from hil.bus.faults import FaultyBus, parse_fault
from hil.errors import HilError
from hil.fault_matrix import cases

DB = load_database()
_channels = itertools.count()


@pytest.fixture
def pair():
    """A plant-side and a controller-side bus on one virtual channel."""
    channel = f"faults-{next(_channels)}"
    a, b = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    yield a, b
    a.shutdown()
    b.shutdown()


def _faulty(bus, node: str, *texts: str, t: float = 1.0) -> FaultyBus:
    codec = Codec(node, db=DB)
    fb = FaultyBus(bus, [parse_fault(x, DB) for x in texts], codec)
    fb.sim_time = lambda: t
    return fb


def _send_commands(fb: FaultyBus, n: int, volts: float = 1.0) -> list[can.Message]:
    codec = fb.codec
    sent = []
    for i in range(n):
        msg = codec.encode("ValveCommand", {"ValveVoltage": volts, "SensorCounter": i % 16})
        fb.send(msg)
        sent.append(msg)
    return sent


def _received(bus, timeout: float = 0.05) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout)) is not None:
        out.append(m)
    return out


def _decode_all(frames, node: str = "Plant") -> Codec:
    codec = Codec(node, db=DB)
    for m in frames:
        codec.decode(m)
    return codec


# ------------------------------------------------------------------------------------ parsing


@pytest.mark.parametrize("text, kind, target, sender, window", [
    ("drop:ValveCommand:p=0.5@2-3", "drop", "ValveCommand", "Controller", (2.0, 3.0)),
    ("burst-drop:PlantSensors:k=4@2", "burst-drop", "PlantSensors", "Plant", (2.0, math.inf)),
    ("stuck:Position@4-5", "stuck", "Position", "Plant", (4.0, 5.0)),
    ("flood:id=0x050,rate=500,node=controller", "flood", None, "Controller", (0.0, math.inf)),
    ("stop:plant@3:100", "stop", "plant", None, (3.0, math.inf)),
])
def test_specs_parse(text, kind, target, sender, window):
    spec = parse_fault(text, DB)
    assert (spec.kind, spec.target, spec.sender, (spec.t0, spec.t1)) == (kind, target, sender, window)


@pytest.mark.parametrize("text, words", [
    ("nuke:ValveCommand", "unknown kind 'nuke'"),
    ("drop:Nothing", "'Nothing' is not a DBC message"),
    ("drop:ValveCommand:q=1", "drop takes p, every"),
    ("drop:ValveCommand:p=2", "p must be in (0, 1]"),
    ("drop:ValveCommand@3-2", "must end after it starts"),
    ("stuck:Nothing", "not a signal of the DBC"),
    ("bad-dlc:ValveCommand:dlc=9", "dlc must be 0 to 7"),
    ("stop:plant@2", "give how long"),
    ("kill:valve@2", "names a node"),
    ("delay:ValveCommand:ms=x", "ms must be a number"),
])
def test_bad_specs_are_clear_errors(text, words):
    with pytest.raises(HilError) as err:
        parse_fault(text, DB)
    assert str(err.value).startswith(f"--fault {text!r}: ") and words in str(err.value), str(err.value)


# ------------------------------------------------------------------------------------ kinds


def test_drop_by_probability_every_nth_and_burst(pair):
    a, b = pair
    fb = _faulty(a, "Controller", "drop:ValveCommand:every=4", "burst-drop:ValveCommand:k=3")
    _send_commands(fb, 20)
    got = _received(b)
    # the burst takes frames 1-3, every 4th of all takes 4, 8, ..., 20: 3 + 5 = 8 gone
    assert len(got) == 20 - 8 and fb.injected == [5, 3]
    fb = _faulty(a, "Controller", "drop:ValveCommand:p=0.25")
    _send_commands(fb, 400)
    assert len(_received(b)) == 400 - fb.injected[0] and 70 <= fb.injected[0] <= 130


def test_a_fault_acts_only_in_its_window(pair):
    a, b = pair
    fb = _faulty(a, "Controller", "drop:ValveCommand@2-3", t=1.0)
    _send_commands(fb, 5)
    fb.sim_time = lambda: 2.5
    _send_commands(fb, 5)
    fb.sim_time = lambda: 3.0
    _send_commands(fb, 5)
    assert len(_received(b)) == 10 and fb.injected == [5]


def test_corrupt_flips_a_payload_bit_so_the_crc_fails(pair):
    a, b = pair
    fb = _faulty(a, "Controller", "corrupt:ValveCommand")
    sent = _send_commands(fb, 50)
    got = _received(b)
    assert all(bin(int.from_bytes(bytes(x ^ y for x, y in zip(s.data, g.data, strict=True)), "big")).count("1") == 1
               and s.data[0] == g.data[0] for s, g in zip(sent, got, strict=True))
    assert _decode_all(got).stats.bad_crc == 50


def test_repeat_counter_and_duplicate_are_counter_repeats(pair):
    a, b = pair
    fb = _faulty(a, "Controller", "repeat-counter:ValveCommand")
    _send_commands(fb, 10)
    codec = _decode_all(_received(b))
    assert codec.stats.counter_repeat == 9 and codec.stats.bad_crc == 0  # the first has no previous counter
    fb = _faulty(a, "Controller", "duplicate:ValveCommand")
    _send_commands(fb, 10)
    got = _received(b)
    assert len(got) == 20 and _decode_all(got).stats.counter_repeat == 10


def test_bad_dlc_cuts_the_frame(pair):
    a, b = pair
    fb = _faulty(a, "Controller", "bad-dlc:ValveCommand:dlc=3")
    _send_commands(fb, 4)
    got = _received(b)
    assert [len(m.data) for m in got] == [3] * 4 and _decode_all(got).stats.bad_length == 4


def test_stuck_and_offset_keep_the_frame_valid_and_change_only_their_signal(pair):
    a, b = pair
    codec = Codec("Plant", db=DB)
    fb = FaultyBus(a, [parse_fault("stuck:Position", DB), parse_fault("offset:Velocity:by=0.01", DB)], codec)
    for i in range(6):
        fb.send(codec.encode("PlantSensors", {"Position": 0.1 + 0.01 * i, "Velocity": 0.02, "Acceleration": 0.5}))
    controller = Codec("Controller", db=DB)
    values = [controller.decode(m)[1] for m in _received(b)]
    assert controller.stats.rejected == 0  # CRC and counters valid: E2E cannot tell
    assert [v["Position"] for v in values] == pytest.approx([0.1] * 6, abs=2e-6)
    assert [v["Velocity"] for v in values] == pytest.approx([0.03] * 6, abs=2e-5)
    assert [v["Acceleration"] for v in values] == pytest.approx([0.5] * 6, abs=3e-4)
    assert [v["E2E_Counter"] for v in values] == list(range(6))


def test_reorder_swaps_pairs(pair):
    a, b = pair
    fb = _faulty(a, "Controller", "reorder:ValveCommand")
    _send_commands(fb, 6)
    assert [m.data[1] & 0x0F for m in _received(b)] == [1, 0, 3, 2, 5, 4]


def test_delay_sends_later(pair):
    a, b = pair
    fb = _faulty(a, "Controller", "delay:ValveCommand:ms=30")
    t0 = time.perf_counter()
    _send_commands(fb, 1)
    assert b.recv(0.01) is None
    assert b.recv(1.0) is not None and time.perf_counter() - t0 >= 0.029
    fb.shutdown()


def test_flood_sends_its_id_at_its_rate(pair):
    a, b = pair
    fb = _faulty(a, "Plant", "flood:id=0x005,rate=1000")
    time.sleep(0.3)
    fb.shutdown()
    got = [m for m in _received(b, 0.01) if m.arbitration_id == 0x005]
    assert 200 <= len(got) <= 320 and fb.injected[0] == len(got)
    assert _decode_all(got, "Controller").stats.unknown_id == len(got)


def test_what_goes_on_the_wire_is_what_the_port_counts_as_echoes(pair):
    """A changed frame still comes back as the node's own echo, not as a foreign sender."""
    a, b = pair
    fb = _faulty(a, "Controller", "corrupt:ValveCommand")
    wire = []
    fb.on_wire = wire.append
    sent = _send_commands(fb, 3)
    assert [bytes(m.data) for m in wire] != [bytes(m.data) for m in sent] and len(wire) == 3


# ------------------------------------------------------------------------------------ the matrix


def test_the_matrix_covers_every_kind_and_each_direction():
    specs = [parse_fault(f, DB) for c in cases() for f in c.faults]
    kinds = {s.kind for s in specs}
    assert kinds >= {"drop", "burst-drop", "delay", "reorder", "duplicate", "repeat-counter", "corrupt", "bad-dlc",
                     "stuck", "offset", "flood", "kill", "stop", "restart"}
    for kind in ("drop", "corrupt", "burst-drop", "kill", "stop", "restart"):
        assert {s.sender or s.target.capitalize() for s in specs if s.kind == kind} == {"Plant", "Controller"}, kind
    assert 20 <= len(cases()) <= 24
