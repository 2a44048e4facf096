"""Property-based tests of the codec (hypothesis): every message round-trips within one scaling
step of each signal, and decoding anything at all never raises and counts the frame exactly once."""

from __future__ import annotations

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.bus.codec import REJECTION_REASONS, Codec, load_database

DB = load_database()
E2E = ("E2E_CRC", "E2E_Counter")
SENDER = {m.name: m.senders[0] for m in DB.messages}
RECEIVER = {"Plant": "Controller", "Controller": "Plant"}


def _signal_values(message) -> st.SearchStrategy[dict]:
    fields = {}
    for s in message.signals:
        if s.name in E2E:
            continue
        if s.choices or s.scale == 1 and s.offset == 0:  # states, flags, counters: whole numbers
            fields[s.name] = st.integers(int(s.minimum), int(s.maximum)).map(float)
        else:
            fields[s.name] = st.floats(s.minimum, s.maximum, allow_nan=False, allow_infinity=False)
    return st.fixed_dictionaries(fields)


MESSAGES = st.sampled_from(DB.messages).flatmap(lambda m: st.tuples(st.just(m), _signal_values(m)))


@settings(max_examples=600, deadline=None)
@given(MESSAGES)
def test_every_message_round_trips_within_one_scaling_step(case):
    message, values = case
    sender = Codec(SENDER[message.name], db=DB)
    receiver = Codec(RECEIVER[SENDER[message.name]], db=DB)
    frame = sender.encode(message.name, values)
    assert frame is not None and len(frame.data) == message.length
    name, decoded = receiver.decode(frame)
    assert name == message.name
    for s in message.signals:
        if s.name not in E2E:
            assert abs(decoded[s.name] - values[s.name]) <= s.scale * (1 + 1e-9), s.name


FRAMES = st.builds(
    lambda fd, ext, rtr, err, frame_id, data: can.Message(
        arbitration_id=frame_id & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext, is_fd=fd and not rtr,
        is_remote_frame=rtr, is_error_frame=err, data=b"" if rtr else data[: 64 if fd else 8],
        dlc=len(data[: 64 if fd else 8]) if not rtr else min(len(data), 8)),
    st.booleans(), st.booleans(), st.booleans(), st.booleans(),
    st.one_of(st.sampled_from([m.frame_id for m in DB.messages]), st.integers(0, (1 << 29) - 1)),
    st.binary(max_size=64))


@settings(max_examples=2000, deadline=None)
@given(st.lists(FRAMES, max_size=20), st.sampled_from(["Plant", "Controller"]))
def test_decode_never_raises_and_counts_each_frame_once(frames, node):
    codec = Codec(node, db=DB)
    for msg in frames:
        before = codec.stats.as_dict()
        result = codec.decode(msg)
        after = codec.stats.as_dict()
        changed = {k for k in after if k != "rejected" and after[k] != before[k]}
        assert len(changed) == 1, (msg, changed)
        (what,) = changed
        assert what in (*REJECTION_REASONS, "rx_accepted", "own_frame")
        assert (result is not None) == (what == "rx_accepted")
