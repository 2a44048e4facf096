"""Deadlines judged by when a frame arrived, not by when a held-up process got round to it.

The receive timestamp of a frame (the kernel's on udp_multicast and SocketCAN, the adapter's on
most hardware) says when it reached the node. A plant that the host held up past its deadline,
with the command already queued, has no deadline miss (the command was on time: a late pickup);
a command that came after the deadline is a miss even though the plant takes it in. The
controller does not take the previous plant step's sample, delayed by a late plant, for the
period's sample. In process, on python-can's ``virtual`` bus with the sender's timestamps kept.
"""

from __future__ import annotations

import itertools
import time

import can
import pytest

from hil.bus.codec import Codec
from hil.cli.demo import miss_reasons
from hil.nodes.controller import ControllerNode, ControllerNodeConfig
from hil.nodes.plant import PlantNode, PlantNodeConfig
from hil.nodes.port import BusPort
from hil.scenario import load_scenario
from hil.telemetry.recorder import NullTelemetry

_channels = itertools.count()
WAIT = 1.1e-3  # the plant's command wait at 800 Hz
CONTROLLER = Codec("Controller")  # the peer's codec: one alive-counter sequence for a whole test


@pytest.fixture
def buses():
    channel = f"deadline-{next(_channels)}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    peer_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    yield node_bus, peer_bus
    node_bus.shutdown()
    peer_bus.shutdown()


@pytest.fixture
def plant(buses):
    """A plant that has been through one exchange already (first calls are slow), counters at 0."""
    node_bus, peer_bus = buses
    node = PlantNode(PlantNodeConfig(scenario=load_scenario("paper-constant"), duration_s=1.0),
                     BusPort(node_bus, Codec("Plant")), NullTelemetry())
    counter = node._publish_sensors(0, node.clock())
    _command(peer_bus, CONTROLLER, counter, time.time())
    node._take_command(0, counter, node.clock() + 1.0)
    assert (node.deadline_misses, node.late_pickups, node.late_commands) == (0, 0, 0)
    node.latency = type(node.latency)()
    return node


def _command(peer_bus, codec: Codec, echo: int, arrived_wall: float, volts: float = 1.5) -> None:
    msg = codec.encode("ValveCommand", {"ValveVoltage": volts, "SensorCounter": echo})
    msg.timestamp = arrived_wall
    peer_bus.send(msg)


def test_plant_on_time_command_is_no_miss(buses, plant):
    _, peer_bus = buses
    sent = plant.clock()
    counter = plant._publish_sensors(0, sent)
    _command(peer_bus, CONTROLLER, counter, time.time())
    assert plant._take_command(0, counter, sent + WAIT)
    assert (plant.deadline_misses, plant.late_pickups, plant.late_commands) == (0, 0, 0)
    assert plant.u_command == pytest.approx(1.5, abs=1e-3)


def test_held_up_plant_finds_its_command_in_time(buses, plant):
    """The command came 0.2 ms after the sample; the plant was held up until 3 ms after it."""
    _, peer_bus = buses
    sent = plant.clock()
    counter = plant._publish_sensors(0, sent)
    _command(peer_bus, CONTROLLER, counter, time.time() + 0.2e-3)
    while plant.clock() < sent + 3e-3:
        pass
    assert plant._take_command(0, counter, sent + WAIT)
    assert (plant.deadline_misses, plant.late_pickups) == (0, 1)
    assert plant.u_command == pytest.approx(1.5, abs=1e-3)
    # latency is the command's arrival less the sample's send, not the 3 ms of the pickup
    assert plant.latency.summary()["max"] == pytest.approx(0.2e-3, abs=0.15e-3)


def test_command_after_the_deadline_is_a_miss_even_when_taken_in(buses, plant):
    _, peer_bus = buses
    sent = plant.clock() - 2e-3  # the sample went out 2 ms ago: the deadline has passed
    counter = plant._publish_sensors(0, sent)
    _command(peer_bus, CONTROLLER, counter, time.time())
    assert not plant._take_command(0, counter, sent + WAIT)
    assert (plant.deadline_misses, plant.late_pickups, plant.late_commands) == (1, 0, 1)
    assert plant.u_command == pytest.approx(1.5, abs=1e-3), "the late command is still the newest one"
    ((t, kind, latency),) = plant.miss_details
    assert (t, kind) == (0.0, "late") and latency == pytest.approx(2e-3, abs=0.5e-3)
    assert plant.report()["deadline_misses_by_kind"] == {"stall": 0, "late": 1, "older": 0, "none": 0}


def test_command_for_an_older_sample_is_a_miss(buses, plant):
    _, peer_bus = buses
    older = plant._publish_sensors(0, plant.clock())
    sent = plant.clock()
    counter = plant._publish_sensors(1, sent)
    assert counter != older
    _command(peer_bus, CONTROLLER, older, time.time())
    assert not plant._take_command(2, counter, sent + WAIT)
    assert plant.deadline_misses == 1
    assert plant.report()["deadline_miss_details"] == [{"t_s": 2 * plant.h, "kind": "older", "latency_s": None}]


def test_missing_command_is_a_miss_and_its_latency_is_filled_in_when_it_comes(buses, plant):
    _, peer_bus = buses
    sent = plant.clock() - 2e-3
    counter = plant._publish_sensors(4, sent)
    assert not plant._take_command(4, counter, sent + WAIT)
    assert plant.miss_details == [[4 * plant.h, "none", None]]
    _command(peer_bus, CONTROLLER, counter, time.time())  # it comes, 2 ms after its sample
    plant._drain(5)
    assert plant.miss_details[0][1] == "none" and plant.miss_details[0][2] == pytest.approx(2e-3, abs=0.5e-3)
    assert "1 no command for the sample (it came 2." in miss_reasons(plant.report())


def test_miss_reasons_read_like_a_sentence():
    plant = {"deadline_misses_by_kind": {"stall": 2, "late": 2, "older": 0, "none": 1},
             "deadline_miss_details": [{"t_s": 0.1, "kind": "late", "latency_s": 1.2e-3},
                                       {"t_s": 0.2, "kind": "late", "latency_s": 1.6e-3},
                                       {"t_s": 0.3, "kind": "none", "latency_s": None}]}
    assert miss_reasons(plant) == ("2 the host stalled through the step; 2 the command came after the deadline "
                                   "(they came 1.20 ms to 1.60 ms after the sample); 1 no command for the sample")
    assert miss_reasons({"deadline_misses_by_kind": {"stall": 0}}) == ""


@pytest.mark.parametrize("stamp_offset_s", [-12.5, -3600.0, 2.0])
def test_implausible_timestamp_counts_as_arriving_when_taken(buses, stamp_offset_s):
    """An interface with its own time base, or a clock step: the pickup time is used."""
    node_bus, peer_bus = buses
    port = BusPort(node_bus, Codec("Plant"))
    msg = Codec("Controller").encode("ValveCommand", {"ValveVoltage": 0.5, "SensorCounter": 0})
    msg.timestamp = time.time() + stamp_offset_s
    peer_bus.send(msg)
    assert port.poll(0.1)[0] == "ValveCommand"
    now = port.clock()
    assert port.arrival(now) == now


def test_arrival_is_the_receive_timestamp(buses):
    node_bus, peer_bus = buses
    port = BusPort(node_bus, Codec("Plant"))
    msg = Codec("Controller").encode("ValveCommand", {"ValveVoltage": 0.5, "SensorCounter": 0})
    msg.timestamp = time.time() - 0.25
    peer_bus.send(msg)
    assert port.poll(0.1)[0] == "ValveCommand"
    now = port.clock()
    assert port.arrival(now) == pytest.approx(now - 0.25, abs=5e-3)


def _controller(node_bus, epoch):
    return ControllerNode(ControllerNodeConfig(scenario=load_scenario("paper-constant"), duration_s=1.0, epoch=epoch),
                          BusPort(node_bus, Codec("Controller")), NullTelemetry())


def _sample(peer_bus, plant: Codec, node, period_start: float, offset_s: float) -> None:
    """A sensor frame stamped as arriving ``offset_s`` after ``period_start`` (node clock)."""
    msg = plant.encode("PlantSensors", {"Position": 0.01, "Velocity": 0.0, "Acceleration": 0.0})
    msg.timestamp = time.time() - (node.clock() - period_start) + offset_s
    peer_bus.send(msg)


def test_controller_does_not_take_the_previous_plant_steps_sample(buses):
    """Shared grid: the plant step before the period, held up 0.95 ms, sent its sample 0.3 ms
    before the period start. That is not the period's sample (the node waits for the next one)."""
    node_bus, peer_bus = buses
    node = _controller(node_bus, epoch=time.perf_counter())
    plant = Codec("Plant")
    period_start = node.clock()
    _sample(peer_bus, plant, node, period_start, -0.3e-3)
    node._drain()
    assert not node._has_sample_since(period_start)
    _sample(peer_bus, plant, node, period_start, 0.05e-3)  # the period's sample, sent at the period start
    node._drain()
    assert node._has_sample_since(period_start)


def test_controller_alone_takes_a_recent_sample_of_unknown_phase(buses):
    """No shared grid: the newest sample is the period's while it is at most half a sensor cycle
    (1.25 ms in the DBC) plus the margin old; an older one is not (the next comes in the window)."""
    node_bus, peer_bus = buses
    node = _controller(node_bus, epoch=None)
    plant = Codec("Plant")
    period_start = node.clock()
    _sample(peer_bus, plant, node, period_start, -0.6e-3)
    node._drain()
    assert node._has_sample_since(period_start)
    node._fresh = False  # the period's command went out
    _sample(peer_bus, plant, node, period_start, -0.85e-3)
    node._drain()
    assert not node._has_sample_since(period_start)


def test_sample_rules_follow_an_epoch_set_after_construction(buses):
    """``hil demo`` hands the shared epoch to a node already built: the rules follow it."""
    node_bus, _ = buses
    node = _controller(node_bus, epoch=None)
    alone = node.sample_max_age_s
    node.cfg = type(node.cfg)(**{**node.cfg.__dict__, "epoch": time.perf_counter()})
    node._set_sample_rules()
    assert node.sample_max_age_s == pytest.approx(0.1e-3)
    assert alone == pytest.approx(0.625e-3 + 0.1e-3)
    assert node.sample_window_s == pytest.approx(2.0e-3)  # 80 % of the 2.5 ms period caps it


def test_plant_withholds_only_a_late_sample_between_control_boundaries(plant):
    h = plant.h  # 1.25 ms; a control boundary every second step
    assert plant._sample_due(2, 0.0) and plant._sample_due(2, 0.9 * h), "a boundary always sends"
    assert plant._sample_due(3, 0.0) and plant._sample_due(3, 0.4 * h)
    assert not plant._sample_due(3, 0.6 * h)
