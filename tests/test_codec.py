"""The DBC codec: round trips, E2E counters and CRC, every rejection reason, clamping, fuzzing."""

from __future__ import annotations

import dataclasses
import logging
import math
import random

import can
import pytest
from cantools.autosar.end_to_end import check_profile2_crc, compute_profile2_crc

from hil.bus.codec import (
    DEFAULT_DBC_PATH,
    REJECTION_REASONS,
    Codec,
    CodecStats,
    crc8_profile2,
    load_database,
)
from hil.errors import HilError

COUNT_FIELDS = [f.name for f in dataclasses.fields(CodecStats)]

# Mid-range payload values per message.
SAMPLES = {
    "PlantSensors": {"Position": 0.123456, "Velocity": -0.2345, "Acceleration": 3.21},
    "ValveCommand": {"SensorCounter": 7, "ValveVoltage": -4.321},
    "ControllerStatus": {"EquivalentControl": 5.5, "DeadZoneEstimate": -1.234,
                         "CombinedError": 12.34, "LoopOverruns": 17},
    "PlantStatus": {"AppliedVoltage": -7.77, "DeadZoneTrue": 0.765,
                    "SupplyPressure": 7.0e6, "LoadPressure": -1.234e6},
    "ControllerHeartbeat": {"NodeState": 1, "StaleSensorFault": 0, "CommandTimeoutFault": 1,
                            "DeadlineMisses": 12, "RejectedFrames": 345},
    "PlantHeartbeat": {"NodeState": 3, "StaleSensorFault": 1, "CommandTimeoutFault": 0,
                       "DeadlineMisses": 65535, "RejectedFrames": 0},
}
SENDER = {"PlantSensors": "Plant", "PlantStatus": "Plant", "PlantHeartbeat": "Plant",
          "ValveCommand": "Controller", "ControllerStatus": "Controller",
          "ControllerHeartbeat": "Controller"}


@pytest.fixture(scope="module")
def db():
    return load_database()


@pytest.fixture
def plant(db):
    return Codec("Plant", db=db)


@pytest.fixture
def controller(db):
    return Codec("Controller", db=db)


@pytest.fixture
def codecs(plant, controller):
    return {"Plant": plant, "Controller": controller}


def _pair(codecs, name):
    tx = codecs[SENDER[name]]
    rx = codecs["Controller" if SENDER[name] == "Plant" else "Plant"]
    return tx, rx


def _delta(before: CodecStats, after: CodecStats) -> dict[str, int]:
    b, a = dataclasses.asdict(before), dataclasses.asdict(after)
    return {k: a[k] - b[k] for k in a if a[k] != b[k]}


def _expect(codec: Codec, msg: can.Message, reason: str) -> None:
    before = dataclasses.replace(codec.stats)
    assert codec.decode(msg) is None
    assert _delta(before, codec.stats) == {reason: 1}


def _frame(msg: can.Message, **changes) -> can.Message:
    fields = dict(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=False,
                  is_fd=False, dlc=msg.dlc)
    fields.update(changes)
    if "data" in changes and "dlc" not in changes:
        fields["dlc"] = len(fields["data"])
    return can.Message(**fields)


def _step(codec: Codec, name: str, sig: str) -> float:
    return codec.message(name).get_signal_by_name(sig).conversion.scale


# ------------------------------------------------------------------------------- basics

def test_node_must_exist(db):
    with pytest.raises(HilError, match="not in the DBC"):
        Codec("Monitor", db=db)


def test_default_path_and_loading():
    assert DEFAULT_DBC_PATH.name == "ehs_hil.dbc"
    assert DEFAULT_DBC_PATH.is_file()
    codec = Codec("Plant")
    assert codec.tx_names == ("PlantSensors", "PlantStatus", "PlantHeartbeat")
    with pytest.raises(HilError):
        Codec("Plant", dbc_path=DEFAULT_DBC_PATH.with_name("nope.dbc"))


def test_attributes_from_dbc(plant):
    assert plant.bitrate == 1_000_000
    assert plant.cycle_time_s("PlantSensors") == pytest.approx(0.00125)
    assert plant.cycle_time_s("ValveCommand") == pytest.approx(0.0025)
    assert plant.cycle_time_s("PlantStatus") == pytest.approx(0.010)
    assert plant.cycle_time_s("ControllerHeartbeat") == pytest.approx(0.100)
    assert plant.frame_id("ValveCommand") == 0x100
    assert plant.frame_id("PlantSensors") == 0x110
    assert plant.name_of(0x110) == "PlantSensors"
    assert plant.name_of(0x555) is None
    assert plant.tx_ids == {0x110, 0x310, 0x710}
    assert len({plant.data_id(n) for n in SAMPLES}) == len(SAMPLES)
    with pytest.raises(KeyError):
        plant.cycle_time_s("NoSuchMessage")


def test_frame_bits_and_bus_load(plant):
    std8 = can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False)
    ext8 = can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=True)
    std0 = can.Message(arbitration_id=0x110, data=b"", is_extended_id=False)
    rtr = can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False)
    assert Codec.frame_bits(std8) == 135
    assert Codec.frame_bits(ext8) == 160
    assert Codec.frame_bits(std0) == 55
    assert Codec.frame_bits(rtr) == 55
    load = sum(Codec.frame_bits(std8) / plant.cycle_time_s(n) for n in SAMPLES) / plant.bitrate
    assert 0.15 < load < 0.25


# ------------------------------------------------------------------------------- round trips

@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(codecs, name):
    tx, rx = _pair(codecs, name)
    msg = tx.encode(name, SAMPLES[name])
    assert isinstance(msg, can.Message)
    assert msg.arbitration_id == tx.frame_id(name)
    assert msg.is_extended_id is False
    assert msg.is_fd is False
    assert msg.dlc == 8 and len(msg.data) == 8
    assert check_profile2_crc(bytes(msg.data), tx.data_id(name)) is True
    result = rx.decode(msg)
    assert result is not None
    got_name, values = result
    assert got_name == name
    assert set(values) == set(SAMPLES[name]) | {"E2E_Counter"}
    assert values["E2E_Counter"] == 0
    for sig, value in SAMPLES[name].items():
        assert abs(values[sig] - value) <= _step(tx, name, sig) / 2 + 1e-12, sig
    assert rx.stats.rx_accepted == 1 and rx.stats.rejected == 0
    assert tx.stats.tx_sent == 1


def test_integer_signals_decode_as_int(plant, controller):
    _, values = plant.decode(controller.encode("ControllerHeartbeat", SAMPLES["ControllerHeartbeat"]))
    assert values["NodeState"] == 1 and isinstance(values["NodeState"], int)
    assert isinstance(values["E2E_Counter"], int)
    _, values = controller.decode(plant.encode("PlantSensors", SAMPLES["PlantSensors"]))
    assert isinstance(values["Position"], float)


def test_counter_increments_and_wraps(plant, controller):
    counters = []
    for _ in range(40):
        result = controller.decode(plant.encode("PlantSensors", SAMPLES["PlantSensors"]))
        assert result is not None
        counters.append(result[1]["E2E_Counter"])
    assert counters == [i % 16 for i in range(40)]
    assert controller.stats.rx_accepted == 40 and controller.stats.rejected == 0


def test_counters_are_per_message(plant):
    for _ in range(3):
        plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    status = plant.encode("PlantStatus", SAMPLES["PlantStatus"])
    sensors = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    assert status.data[1] & 0x0F == 0
    assert sensors.data[1] & 0x0F == 3


def test_sensor_counter_shares_byte_1_with_e2e_counter(controller, plant):
    msg = controller.encode("ValveCommand", {"SensorCounter": 0xA, "ValveVoltage": 1.0})
    assert msg.data[1] == 0xA0
    _, values = plant.decode(msg)
    assert values["SensorCounter"] == 0xA and values["E2E_Counter"] == 0


def test_first_frame_accepted_whatever_counter(plant, controller):
    frames = [plant.encode("PlantSensors", SAMPLES["PlantSensors"]) for _ in range(7)]
    assert controller.decode(frames[6]) is not None  # counter 6 first
    _expect(controller, frames[3], "counter_gap")  # 3 after 6 is 13 ahead
    frames += [plant.encode("PlantSensors", SAMPLES["PlantSensors"]) for _ in range(3)]
    _expect(controller, frames[9], "counter_gap")  # 9 continues neither 6 (3 ahead) nor the stray 3


def test_crc_matches_cantools_reference():
    rng = random.Random(7)
    for _ in range(3000):
        payload = bytes(rng.randrange(256) for _ in range(8))
        data_id = rng.randrange(256)
        assert crc8_profile2(payload, data_id) == compute_profile2_crc(payload, data_id)


# ------------------------------------------------------------------------------- rejections

def test_bad_crc_payload_bit(plant, controller):
    for bit in range(8, 64):
        codec = Codec("Controller", db=controller.db)
        msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
        data = bytearray(msg.data)
        data[bit // 8] ^= 1 << (bit % 8)
        _expect(codec, _frame(msg, data=bytes(data)), "bad_crc")


def test_bad_crc_byte(plant, controller):
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    data = bytearray(msg.data)
    data[0] ^= 0x80
    _expect(controller, _frame(msg, data=bytes(data)), "bad_crc")
    assert controller.decode(msg) is not None  # the intact frame is still first and accepted


def test_wrong_data_id_is_bad_crc(controller, db):
    """A ControllerHeartbeat payload (same layout) under the PlantHeartbeat ID fails the CRC."""
    other_controller = Codec("Controller", db=db)
    msg = other_controller.encode("ControllerHeartbeat", SAMPLES["ControllerHeartbeat"])
    _expect(controller, _frame(msg, arbitration_id=controller.frame_id("PlantHeartbeat")), "bad_crc")


def test_counter_repeat(plant, controller):
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    assert controller.decode(msg) is not None
    _expect(controller, msg, "counter_repeat")
    _expect(controller, msg, "counter_repeat")
    assert controller.decode(plant.encode("PlantSensors", SAMPLES["PlantSensors"])) is not None


def test_one_lost_control_frame_costs_only_itself(plant, controller):
    """E2E_MaxDeltaCounter is 2 for the control frames: the frame after a loss is taken."""
    f0, _, f2 = (plant.encode("PlantSensors", SAMPLES["PlantSensors"]) for _ in range(3))
    assert controller.decode(f0) is not None
    assert controller.decode(f2) is not None  # f1 lost
    assert controller.stats.counter_gap == 0


def test_counter_gap_and_resync(plant, controller):
    f0, _, _, f3, f4 = (plant.encode("PlantSensors", SAMPLES["PlantSensors"]) for _ in range(5))
    assert controller.decode(f0) is not None
    _expect(controller, f3, "counter_gap")  # f1 and f2 lost: 3 ahead
    assert controller.decode(f4) is not None  # re-synchronised on f3
    assert controller.stats.rx_accepted == 2


def test_stray_frame_does_not_break_the_sequence(plant, controller, db):
    f0, f1 = (plant.encode("PlantSensors", SAMPLES["PlantSensors"]) for _ in range(2))
    stray_source = Codec("Plant", db=db)
    for _ in range(9):
        stray = stray_source.encode("PlantSensors", SAMPLES["PlantSensors"])  # valid CRC, counter 8
    assert controller.decode(f0) is not None
    _expect(controller, stray, "counter_gap")
    assert controller.decode(f1) is not None  # the real sequence goes on
    _expect(controller, f0, "counter_gap")  # an old frame replayed later is foreign too


def test_out_of_range_frame_does_not_move_the_sequence(plant, controller):
    f0, f1 = (plant.encode("PlantSensors", SAMPLES["PlantSensors"]) for _ in range(2))
    assert controller.decode(f0) is not None
    forged = _patch_raw(f1, plant.data_id("PlantSensors"), 12, 20, 524287)  # counter 1, out of range
    _expect(controller, forged, "out_of_range")
    assert controller.decode(f1) is not None  # the real frame with that counter is not a repeat


def test_counter_wrap_is_in_sequence(plant, controller):
    frames = [plant.encode("PlantSensors", SAMPLES["PlantSensors"]) for _ in range(17)]
    assert frames[15].data[1] & 0x0F == 15 and frames[16].data[1] & 0x0F == 0
    assert controller.decode(frames[15]) is not None
    assert controller.decode(frames[16]) is not None


def test_max_delta_counter_attribute(tmp_path):
    text = DEFAULT_DBC_PATH.read_text()
    assert 'BA_ "E2E_MaxDeltaCounter" BO_ 272 2;' in text
    text = text.replace('BA_ "E2E_MaxDeltaCounter" BO_ 272 2;', 'BA_ "E2E_MaxDeltaCounter" BO_ 272 3;')
    path = tmp_path / "delta.dbc"
    path.write_text(text)
    plant, controller = Codec("Plant", dbc_path=path), Codec("Controller", dbc_path=path)
    frames = [plant.encode("PlantSensors", SAMPLES["PlantSensors"]) for _ in range(12)]
    assert controller.decode(frames[0]) is not None
    assert controller.decode(frames[3]) is not None  # 3 ahead: tolerated
    _expect(controller, frames[7], "counter_gap")  # 4 ahead
    assert controller.decode(frames[8]) is not None


@pytest.mark.parametrize("length", [0, 1, 7, 9, 12])
def test_bad_length(plant, controller, length):
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    data = (bytes(msg.data) + bytes(8))[:length]
    _expect(controller, _frame(msg, data=data), "bad_length")


def test_dlc_disagreeing_with_data_is_bad_length(plant, controller):
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    _expect(controller, _frame(msg, dlc=7), "bad_length")


def test_unknown_id(controller):
    _expect(controller, can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False),
            "unknown_id")
    assert controller.stats.rejected == 1


def _patch_raw(msg: can.Message, data_id: int, start: int, length: int, raw: int) -> can.Message:
    """Write a raw little-endian field by hand and recompute the CRC with cantools."""
    value = int.from_bytes(bytes(msg.data), "little")
    mask = ((1 << length) - 1) << start
    value = (value & ~mask) | ((raw & ((1 << length) - 1)) << start)
    data = bytearray(value.to_bytes(8, "little"))
    data[0] = compute_profile2_crc(bytes(data), data_id)
    return _frame(msg, data=bytes(data))


@pytest.mark.parametrize("raw", [500001, 524287, -500001, -524288])
def test_out_of_range_position(plant, controller, raw):
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    bad = _patch_raw(msg, plant.data_id("PlantSensors"), 12, 20, raw)
    _expect(controller, bad, "out_of_range")
    # The frame passed E2E: the next in-sequence frame is accepted.
    assert controller.decode(plant.encode("PlantSensors", SAMPLES["PlantSensors"])) is not None


def test_range_edge_is_accepted(plant, controller):
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    edge = _patch_raw(msg, plant.data_id("PlantSensors"), 12, 20, 500000)
    _, values = controller.decode(edge)
    assert values["Position"] == pytest.approx(1.0)


@pytest.mark.parametrize("state", [5, 6, 7])
def test_out_of_range_node_state(plant, controller, state):
    msg = controller.encode("ControllerHeartbeat", SAMPLES["ControllerHeartbeat"])
    _expect(plant, _patch_raw(msg, controller.data_id("ControllerHeartbeat"), 12, 3, state),
            "out_of_range")


def test_out_of_range_supply_pressure(plant, controller):
    msg = plant.encode("PlantStatus", SAMPLES["PlantStatus"])
    _expect(controller, _patch_raw(msg, plant.data_id("PlantStatus"), 38, 10, 1017), "out_of_range")


def test_error_frame(controller):
    _expect(controller, can.Message(is_error_frame=True, arbitration_id=0x110, data=bytes(8),
                                    is_extended_id=False), "error_frame")


def test_remote_frame(controller):
    _expect(controller, can.Message(is_remote_frame=True, arbitration_id=0x110, dlc=8,
                                    is_extended_id=False), "remote_frame")


def test_extended_id(plant, controller):
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    _expect(controller, _frame(msg, is_extended_id=True), "extended_id")


def test_fd_frame(plant, controller):
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    _expect(controller, _frame(msg, is_fd=True), "fd_frame")


def test_own_frame_is_ignored_not_rejected(plant):
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    _expect(plant, msg, "own_frame")
    assert plant.stats.rejected == 0


def test_stats_dict(plant, controller):
    controller.decode(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
    controller.decode(controller.encode("ValveCommand", SAMPLES["ValveCommand"]))
    stats = controller.stats.as_dict()
    assert set(stats) == set(COUNT_FIELDS) | {"rejected"}
    assert stats["rejected"] == 1 and stats["own_frame"] == 1 and stats["tx_sent"] == 1
    assert set(REJECTION_REASONS) <= set(COUNT_FIELDS)
    assert "own_frame" not in REJECTION_REASONS


# ------------------------------------------------------------------------------- encode edge cases

def test_clamp_on_encode(controller, plant):
    msg = controller.encode("ValveCommand", {"SensorCounter": 3, "ValveVoltage": 15.0})
    assert controller.stats.tx_clamped == 1
    _, values = plant.decode(msg)
    assert values["ValveVoltage"] == pytest.approx(10.0)
    msg = controller.encode("ValveCommand", {"SensorCounter": 99, "ValveVoltage": -1e12})
    assert controller.stats.tx_clamped == 3
    _, values = plant.decode(msg)
    assert values["ValveVoltage"] == pytest.approx(-10.0)
    assert values["SensorCounter"] == 15
    assert plant.stats.rejected == 0


def test_clamp_position_and_pressure(plant, controller):
    _, v = controller.decode(plant.encode("PlantSensors", {"Position": 2.0, "Velocity": -0.6,
                                                           "Acceleration": 100.0}))
    assert (v["Position"], v["Velocity"], v["Acceleration"]) == pytest.approx((1.0, -0.5, 8.0))
    _, v = controller.decode(plant.encode("PlantStatus", dict(SAMPLES["PlantStatus"],
                                                              SupplyPressure=20e6)))
    assert v["SupplyPressure"] == pytest.approx(12.7e6)
    assert plant.stats.tx_clamped == 4


def test_in_range_value_not_counted_as_clamped(plant):
    plant.encode("PlantSensors", {"Position": 1.0, "Velocity": 0.5, "Acceleration": -8.0})
    assert plant.stats.tx_clamped == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, None, "1.0"])
def test_invalid_value_returns_none(plant, controller, bad):
    assert plant.encode("PlantSensors", dict(SAMPLES["PlantSensors"], Velocity=bad)) is None
    assert plant.stats.tx_invalid == 1 and plant.stats.tx_sent == 0
    # The alive counter did not advance: the next frame is counter 0.
    msg = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    assert msg.data[1] & 0x0F == 0


def test_missing_signal_and_unknown_message(plant):
    assert plant.encode("PlantSensors", {"Position": 0.1, "Velocity": 0.0}) is None
    assert plant.encode("NoSuchMessage", {}) is None
    assert plant.stats.tx_invalid == 2


def test_invalid_logged_once_per_message(plant, caplog):
    with caplog.at_level(logging.WARNING, logger="hil.bus.codec"):
        for _ in range(5):
            plant.encode("PlantSensors", dict(SAMPLES["PlantSensors"], Position=math.nan))
            plant.encode("PlantStatus", {})
    records = [r for r in caplog.records if r.name == "hil.bus.codec"]
    assert len(records) == 2
    assert plant.stats.tx_invalid == 10


def test_rejection_log_is_rate_limited(controller, caplog):
    with caplog.at_level(logging.DEBUG, logger="hil.bus.codec"):
        for _ in range(50):
            controller.decode(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
    assert controller.stats.unknown_id == 50
    assert 1 <= len([r for r in caplog.records if "unknown_id" in r.getMessage()]) <= 2


def test_extra_keys_and_e2e_fields_from_caller_are_ignored(plant, controller):
    msg = plant.encode("PlantSensors", dict(SAMPLES["PlantSensors"], E2E_Counter=9, E2E_CRC=1, Foo=3))
    assert msg.data[1] & 0x0F == 0
    assert controller.decode(msg) is not None


# ------------------------------------------------------------------------------- DBC validation

def _variant(tmp_path, old, new):
    text = DEFAULT_DBC_PATH.read_text()
    assert old in text
    path = tmp_path / "variant.dbc"
    path.write_text(text.replace(old, new))
    return path


def test_missing_data_id_is_refused(tmp_path):
    path = _variant(tmp_path, 'BA_ "E2E_DataID" BO_ 784 50;\n', "")
    with pytest.raises(HilError, match="E2E_DataID"):
        Codec("Plant", dbc_path=path)


def test_duplicate_data_id_is_refused(tmp_path):
    path = _variant(tmp_path, 'BA_ "E2E_DataID" BO_ 784 50;', 'BA_ "E2E_DataID" BO_ 784 49;')
    with pytest.raises(HilError, match="share"):
        Codec("Plant", dbc_path=path)


def test_missing_cycle_time_is_refused(tmp_path):
    path = _variant(tmp_path, 'BA_ "GenMsgCycleTime" BO_ 784 10;\n', "")
    with pytest.raises(HilError, match="GenMsgCycleTime"):
        Codec("Plant", dbc_path=path)


# ------------------------------------------------------------------------------- fuzzing

def test_fuzz_decode_never_raises(db, plant):
    rng = random.Random(20240611)
    controller = Codec("Controller", db=db)
    senders = {"Plant": plant, "Controller": Codec("Controller", db=db)}
    dbc_ids = [m.frame_id for m in db.messages]
    n = 5000
    accepted = 0
    for _ in range(n):
        kind = rng.random()
        if kind < 0.3:
            # A valid frame, possibly corrupted.
            name = rng.choice(sorted(SAMPLES))
            msg = senders[SENDER[name]].encode(name, SAMPLES[name])
            data = bytearray(msg.data)
            if rng.random() < 0.5:
                data[rng.randrange(8)] ^= 1 << rng.randrange(8)
            msg = _frame(msg, data=bytes(data))
        else:
            length = rng.choice([0, 1, 2, 7, 8, 8, 8, 8, 9, 16, 64])
            msg = can.Message(
                arbitration_id=rng.choice(dbc_ids + [rng.randrange(0x800), rng.randrange(1 << 29)]),
                data=bytes(rng.randrange(256) for _ in range(length)),
                is_extended_id=rng.random() < 0.1,
                is_remote_frame=rng.random() < 0.05,
                is_error_frame=rng.random() < 0.05,
                is_fd=rng.random() < 0.05,
            )
            if msg.is_extended_id is False:
                msg.arbitration_id &= 0x7FF
            if rng.random() < 0.05:
                msg.dlc = rng.randrange(16)
        result = controller.decode(msg)
        if result is not None:
            accepted += 1
            name, values = result
            for sig in controller.message(name).signals:
                if sig.name != "E2E_CRC":
                    assert sig.minimum - 1e-9 <= values[sig.name] <= sig.maximum + 1e-9
    stats = controller.stats
    # Every frame is classified exactly once.
    assert stats.rx_accepted + stats.own_frame + stats.rejected == n
    assert stats.rx_accepted == accepted
    assert stats.decode_error == 0
    assert accepted > 0 and stats.bad_crc > 0 and stats.bad_length > 0


def test_fuzz_encode_never_raises(db):
    rng = random.Random(99)
    codec = Codec("Plant", db=db)
    specials = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0, -0.0, None, "x", 2**70]
    for _ in range(3000):
        name = rng.choice(sorted(SAMPLES) + ["Bogus"])
        signals = {}
        for sig in SAMPLES.get(name, {}):
            r = rng.random()
            if r < 0.05:
                continue
            signals[sig] = rng.choice(specials) if r < 0.2 else rng.uniform(-1e7, 1e7)
        msg = codec.encode(name, signals)
        assert msg is None or (len(msg.data) == 8 and msg.dlc == 8)
    s = codec.stats
    assert s.tx_sent + s.tx_invalid == 3000
    assert s.tx_sent > 0 and s.tx_invalid > 0 and s.tx_clamped > 0


def test_table_crc_is_in_use():
    """The table CRC agreed with cantools at import (otherwise the slow fallback is used)."""
    from hil.bus import codec, e2e

    assert codec.crc8_profile2 is e2e.crc8_profile2 is e2e._crc8_fast
    assert e2e._crc8_cantools(bytes(range(8)), 0x22) == e2e._crc8_fast(bytes(range(8)), 0x22)


# ------------------------------------------------------------------------------- fast packing

def _random_raw(message, rng):
    from hil.bus.dbc import _bit_limits

    return {sig.name: rng.randint(*_bit_limits(sig)) for sig in message.signals}


def _assert_layout_matches_cantools(message, pack, unpack, n=500):
    rng = random.Random(message.frame_id)
    for _ in range(n):
        raw = _random_raw(message, rng)
        data = pack(raw)
        assert data == message.encode(raw, scaling=False, padding=False, strict=False)
        assert unpack(bytearray(data)) == message.decode(data, decode_choices=False, scaling=False)


def test_fast_packing_is_in_use_and_matches_cantools(db, plant):
    """Every message of the DBC packs through the compiled formats, bit for bit as cantools does."""
    for message in db.messages:
        spec = plant._by_name[message.name]
        assert spec.pack.__name__ == "pack" and spec.unpack.__name__ == "unpack"
        _assert_layout_matches_cantools(message, spec.pack, spec.unpack)


def test_fast_packing_of_big_endian_signals():
    """Motorola (big-endian) signals, mixed with Intel ones, pack as cantools packs them."""
    from cantools.database.can import Message, Signal

    from hil.bus.dbc import _layout

    message = Message(frame_id=0x123, name="Mixed", length=8, signals=[
        Signal("A", start=7, length=12, byte_order="big_endian", is_signed=True),
        Signal("B", start=20, length=9, byte_order="little_endian"),
        Signal("C", start=39, length=16, byte_order="big_endian"),
        Signal("D", start=56, length=8, byte_order="little_endian", is_signed=True),
    ])
    pack, unpack = _layout(message)
    assert pack.__name__ == "pack"
    _assert_layout_matches_cantools(message, pack, unpack)


def test_packing_falls_back_to_cantools_when_formats_disagree(db, monkeypatch, caplog):
    """Should the compiled formats ever pack differently, the codec uses cantools' own calls."""
    from hil.bus import dbc as codec_module

    real = codec_module.create_encode_decode_formats

    def shifted(signals, length):  # a layout one bit off
        formats = real(signals, length)
        little = formats.little_endian

        class Off:
            def pack(self, raw):
                data = little.pack(raw)
                return bytes([data[0] ^ 0x01]) + data[1:]

            def unpack(self, data):
                return little.unpack(data)

        return type(formats)(formats.big_endian, Off(), formats.padding_mask)

    monkeypatch.setattr(codec_module, "create_encode_decode_formats", shifted)
    with caplog.at_level(logging.WARNING, logger="hil.bus.dbc"):
        plant, controller = Codec("Plant", db=db), Codec("Controller", db=db)
    assert "fast packing unavailable" in caplog.text
    spec = plant._by_name["PlantSensors"]
    assert spec.pack.__name__ == "slow_pack"
    frame = plant.encode("PlantSensors", SAMPLES["PlantSensors"])
    name, values = controller.decode(frame)
    assert name == "PlantSensors"
    assert values["Position"] == pytest.approx(SAMPLES["PlantSensors"]["Position"], abs=2e-6)


def test_packing_falls_back_to_cantools_without_the_helper(db, monkeypatch, caplog):
    """A cantools without ``create_encode_decode_formats`` still gives a working codec."""
    from hil.bus import dbc as codec_module

    monkeypatch.setattr(codec_module, "create_encode_decode_formats", None)
    with caplog.at_level(logging.WARNING, logger="hil.bus.dbc"):
        plant, controller = Codec("Plant", db=db), Codec("Controller", db=db)
    assert "is missing" in caplog.text
    frame = controller.encode("ValveCommand", SAMPLES["ValveCommand"])
    name, values = plant.decode(frame)
    assert (name, values["SensorCounter"]) == ("ValveCommand", 7)
    assert values["ValveVoltage"] == pytest.approx(SAMPLES["ValveCommand"]["ValveVoltage"], abs=1e-3)
