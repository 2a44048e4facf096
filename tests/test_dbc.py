"""The DBC message catalogue: loads cleanly, layout and E2E conventions, scaling and resolution."""

from __future__ import annotations

import subprocess
import sys
import warnings

import cantools
import numpy as np
import pytest

from firmware_sim.app import NodeState
from hil.bus.codec import DEFAULT_DBC_PATH, load_database
from hil.errors import HilError

# The catalogue as specified: (message, sender, frame ID, cycle time ms), and per payload signal
# (start bit, length, signed, DBC min, DBC max, unit, largest allowed step).
MESSAGES = {
    "ValveCommand": ("Controller", 0x100, 2.5),
    "PlantSensors": ("Plant", 0x110, 1.25),
    "ControllerStatus": ("Controller", 0x300, 10.0),
    "PlantStatus": ("Plant", 0x310, 10.0),
    "ControllerHeartbeat": ("Controller", 0x700, 100.0),
    "PlantHeartbeat": ("Plant", 0x710, 100.0),
}

_HEARTBEAT = {
    "NodeState": (12, 3, False, 0, 4, "", 1),
    "StaleSensorFault": (None, 1, False, 0, 1, "", 1),
    "CommandTimeoutFault": (None, 1, False, 0, 1, "", 1),
    "DeadlineMisses": (None, 16, False, 0, 65535, "", 1),
    "RejectedFrames": (None, 16, False, 0, 65535, "", 1),
}

SIGNALS = {
    "PlantSensors": {
        "Position": (12, 20, True, -1.0, 1.0, "m", 2e-6),
        "Velocity": (32, 16, True, -0.5, 0.5, "m/s", 2e-5),
        "Acceleration": (48, 16, True, -8.0, 8.0, "m/s^2", 2.5e-4),
    },
    "ValveCommand": {
        "SensorCounter": (12, 4, False, 0, 15, "", 1),
        "ValveVoltage": (16, 16, True, -10.0, 10.0, "V", 5e-4),
    },
    "ControllerStatus": {
        "EquivalentControl": (None, 14, True, -16.0, 16.0, "V", 0.002),
        "DeadZoneEstimate": (None, 14, True, -4.0, 4.0, "V", 0.0005),
        "CombinedError": (None, 12, True, -20.0, 20.0, "m/s^2", 0.01),
        "LoopOverruns": (None, 12, False, 0, 4095, "", 1),
    },
    "PlantStatus": {
        "AppliedVoltage": (None, 14, True, -12.0, 12.0, "V", 0.0015),
        "DeadZoneTrue": (None, 12, True, -2.0, 2.0, "V", 0.001),
        "SupplyPressure": (None, 10, False, 0.0, 12.7e6, "Pa", 12500),
        "LoadPressure": (None, 16, True, -8e6, 8e6, "Pa", 250),
    },
    "ControllerHeartbeat": _HEARTBEAT,
    "PlantHeartbeat": _HEARTBEAT,
}


@pytest.fixture(scope="module")
def db():
    return load_database()


def _is_physical(sig) -> bool:
    return sig.conversion.scale != 1 or sig.conversion.offset != 0


def _bit_positions(sig) -> set[int]:
    assert sig.byte_order == "little_endian"
    return set(range(sig.start, sig.start + sig.length))


def test_loads_without_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        db = cantools.database.load_file(str(DEFAULT_DBC_PATH), strict=True)
        load_database()
    assert {m.name for m in db.messages} == set(MESSAGES)
    assert sorted(n.name for n in db.nodes) == ["Controller", "Plant"]


def test_load_database_errors(tmp_path):
    with pytest.raises(HilError, match="not found"):
        load_database(tmp_path / "missing.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ 256 Broken: 8 Plant\n SG_ X : 0|8@1+ (1,0) [0|255] "" Foo\n garbage (\n')
    with pytest.raises(HilError, match="cannot parse"):
        load_database(bad)


def test_cantools_dump_is_clean():
    proc = subprocess.run([sys.executable, "-m", "cantools", "dump", str(DEFAULT_DBC_PATH)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    for name in MESSAGES:
        assert name in proc.stdout
    assert "Cycle time:     1.25 ms" in proc.stdout


def test_network_attributes(db):
    assert db.dbc.attributes["Baudrate"].value == 1_000_000
    assert db.dbc.attribute_definitions["GenMsgCycleTime"].type_name == "FLOAT"


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_message_frame(db, name):
    sender, frame_id, cycle_ms = MESSAGES[name]
    msg = db.get_message_by_name(name)
    assert msg.length == 8
    assert not msg.is_extended_frame
    assert not msg.is_fd
    assert msg.frame_id == frame_id
    assert msg.frame_id < 0x800
    assert msg.senders == [sender]
    assert msg.cycle_time == pytest.approx(cycle_ms)
    assert msg.send_type == "Cyclic"
    assert msg.comment
    receivers = {r for s in msg.signals for r in s.receivers}
    assert receivers == {"Plant", "Controller"} - {sender}


def test_valve_command_has_highest_priority(db):
    ids = sorted((m.frame_id, m.name) for m in db.messages)
    assert [n for _, n in ids[:2]] == ["ValveCommand", "PlantSensors"]


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_e2e_layout(db, name):
    msg = db.get_message_by_name(name)
    crc = msg.get_signal_by_name("E2E_CRC")
    ctr = msg.get_signal_by_name("E2E_Counter")
    assert (crc.start, crc.length, crc.is_signed, crc.byte_order) == (0, 8, False, "little_endian")
    assert (ctr.start, ctr.length, ctr.is_signed, ctr.byte_order) == (8, 4, False, "little_endian")
    assert crc.conversion.scale == 1 and crc.conversion.offset == 0
    assert ctr.conversion.scale == 1 and ctr.conversion.offset == 0
    # Set explicitly on the message, not inherited from the attribute default.
    assert "E2E_DataID" in msg.dbc.attributes
    assert 0 < msg.dbc.attributes["E2E_DataID"].value <= 255


def test_data_ids_distinct(db):
    ids = [m.dbc.attributes["E2E_DataID"].value for m in db.messages]
    assert len(set(ids)) == len(ids)


def test_max_delta_counter_default(db):
    definition = db.dbc.attribute_definitions["E2E_MaxDeltaCounter"]
    assert definition.default_value == 1


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_signal_table(db, name):
    msg = db.get_message_by_name(name)
    payload = {s.name: s for s in msg.signals if s.name not in ("E2E_CRC", "E2E_Counter")}
    assert set(payload) == set(SIGNALS[name])
    for sig_name, (start, length, signed, lo, hi, unit, max_step) in SIGNALS[name].items():
        sig = payload[sig_name]
        if start is not None:
            assert sig.start == start, sig_name
        assert sig.length == length, sig_name
        assert sig.is_signed == signed, sig_name
        assert sig.byte_order == "little_endian", sig_name
        assert sig.minimum == pytest.approx(lo), sig_name
        assert sig.maximum == pytest.approx(hi), sig_name
        assert (sig.unit or "") == unit, sig_name
        assert sig.conversion.scale <= max_step * (1 + 1e-12), sig_name
        assert sig.comment, sig_name


def test_units_on_physical_signals(db):
    for msg in db.messages:
        for sig in msg.signals:
            if _is_physical(sig):
                assert sig.unit, f"{msg.name}.{sig.name} has no unit"


def test_no_signal_overlap_and_all_inside_frame(db):
    for msg in db.messages:
        used: set[int] = set()
        for sig in msg.signals:
            bits = _bit_positions(sig)
            assert not used & bits, f"{msg.name}.{sig.name} overlaps"
            assert max(bits) < 8 * msg.length
            used |= bits


def test_raw_range_covers_dbc_range(db):
    """Every DBC [min|max] is reachable in raw bits, so no value in range is ever clipped."""
    for msg in db.messages:
        for sig in msg.signals:
            if sig.is_signed:
                raw_lo, raw_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
            else:
                raw_lo, raw_hi = 0, (1 << sig.length) - 1
            scale, offset = sig.conversion.scale, sig.conversion.offset
            assert raw_lo * scale + offset <= sig.minimum + 1e-9, f"{msg.name}.{sig.name}"
            assert raw_hi * scale + offset >= sig.maximum - 1e-9, f"{msg.name}.{sig.name}"


def test_quantization_steps(db):
    sensors = db.get_message_by_name("PlantSensors")
    valve = db.get_message_by_name("ValveCommand")
    assert sensors.get_signal_by_name("Position").conversion.scale <= 2e-6
    assert sensors.get_signal_by_name("Velocity").conversion.scale <= 2e-5
    assert valve.get_signal_by_name("ValveVoltage").conversion.scale <= 5e-4


def test_node_state_value_table(db):
    for name in ("PlantHeartbeat", "ControllerHeartbeat"):
        sig = db.get_message_by_name(name).get_signal_by_name("NodeState")
        assert {int(k): str(v) for k, v in sig.choices.items()} == {
            0: "Booting", 1: "Running", 2: "Fault", 3: "FailSafe", 4: "Stopped"}
        assert {int(k): str(v) for k, v in sig.choices.items()} == {s.value: s.name for s in NodeState}


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_scaling_round_trip_within_half_step(db, name):
    msg = db.get_message_by_name(name)
    rng = np.random.default_rng(1234)
    base = {s.name: (s.minimum if s.minimum is not None and s.minimum > 0 else 0) for s in msg.signals}
    for sig in msg.signals:
        if sig.name in ("E2E_CRC", "E2E_Counter"):
            continue
        step = sig.conversion.scale
        sweep = np.concatenate([np.linspace(sig.minimum, sig.maximum, 401),
                                rng.uniform(sig.minimum, sig.maximum, 200),
                                [sig.minimum, sig.maximum]])
        if not _is_physical(sig):
            sweep = np.round(sweep)
        for value in sweep:
            data = dict(base)
            data[sig.name] = float(value)
            decoded = msg.decode(msg.encode(data, strict=True), decode_choices=False)
            err = abs(decoded[sig.name] - value)
            assert err <= step / 2 * (1 + 1e-9) + 1e-12, f"{name}.{sig.name} {value}: {err}"
            # The other signals are untouched by this one.
            for other, v in base.items():
                if other != sig.name:
                    assert decoded[other] == pytest.approx(v, abs=1e-12)


def test_the_quantity_map_names_the_dbc_signals_with_their_units(db):
    from hil.bus import quantities as q

    sensors = db.get_message_by_name(q.SENSORS)
    assert [(s.name, s.unit) for s in sensors.signals if s.unit] == list(q.SENSOR_SIGNALS)
    command = db.get_message_by_name(q.COMMAND)
    assert command.get_signal_by_name(q.VOLTAGE[0]).unit == q.VOLTAGE[1]
    assert command.get_signal_by_name(q.ANSWERS).maximum == 15  # an E2E counter's range
    assert q.sensor_values(q.sensor_signals(0.1, -0.2, 3.0)) == (0.1, -0.2, 3.0)
    sig = q.command_signals(1.5, 7)
    assert set(sig) == {s.name for s in command.signals} - {"E2E_CRC", "E2E_Counter"}
    assert (q.command_voltage(sig), q.command_answers(sig)) == (1.5, 7)
