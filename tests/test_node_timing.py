"""The nodes judge frames by when they arrived (the receive timestamp), not by when a held-up
process got round to them, and neither needs the other's clock or grid.

In process, on python-can's ``virtual`` bus with the sender's timestamps kept: the plant applies a
command from its receive timestamp, inside the step; the time-triggered controller takes the
newest sample only while it is young; the sample-triggered one runs on every second sensor frame.
"""

from __future__ import annotations

import itertools
import time

import can
import pytest

from firmware_sim.app import NodeState
from hil.bus.codec import Codec
from hil.nodes.controller import ControllerNode, ControllerNodeConfig
from hil.nodes.plant import PlantNode, PlantNodeConfig
from hil.nodes.port import BusPort
from hil.scenario import load_scenario
from hil.telemetry.groups import NullTelemetry

_channels = itertools.count()


@pytest.fixture
def buses():
    channel = f"timing-{next(_channels)}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    peer_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    yield node_bus, peer_bus
    node_bus.shutdown()
    peer_bus.shutdown()


def _stamped(msg: can.Message, node_clock: float, at: float) -> can.Message:
    """``msg`` stamped as received at node clock time ``at`` (python-can stamps are time.time())."""
    msg.timestamp = time.time() - (node_clock - at)
    return msg


# ----------------------------------------------------------------------------- port


@pytest.mark.parametrize("stamp_offset_s", [-12.5, -3600.0, 2.0])
def test_implausible_timestamp_counts_as_arriving_when_taken(buses, stamp_offset_s):
    """An interface with its own time base, or a clock step: the pickup time is used."""
    node_bus, peer_bus = buses
    port = BusPort(node_bus, Codec("Plant"))
    msg = Codec("Controller").encode("ValveCommand", {"ValveVoltage": 0.5, "SensorCounter": 0})
    msg.timestamp = time.time() + stamp_offset_s
    peer_bus.send(msg)
    assert port.poll(0.1)[0] == "ValveCommand"
    before = port.clock()
    assert before <= port.arrival() <= port.clock()


def test_arrival_is_the_receive_timestamp(buses):
    node_bus, peer_bus = buses
    port = BusPort(node_bus, Codec("Plant"))
    msg = Codec("Controller").encode("ValveCommand", {"ValveVoltage": 0.5, "SensorCounter": 0})
    peer_bus.send(_stamped(msg, port.clock(), port.clock() - 0.25))
    assert port.poll(0.1)[0] == "ValveCommand"
    assert port.arrival() == pytest.approx(port.clock() - 0.25, abs=2e-3)


# ----------------------------------------------------------------------------- plant


@pytest.fixture
def plant(buses):
    node_bus, _ = buses
    node = PlantNode(PlantNodeConfig(scenario=load_scenario("paper-constant"), duration_s=1.0),
                     BusPort(node_bus, Codec("Plant")), NullTelemetry())
    node.origin = node.clock() - 0.1  # sim time 0.1 s now
    node.plant.advance(0.0, 80)  # the plant has integrated up to 0.1 s
    return node


def test_plant_applies_a_command_from_its_receive_timestamp_inside_the_step(buses, plant):
    _, peer_bus = buses
    controller = Codec("Controller")
    counter = plant._publish_sensors()  # the sample of t = 0.1 s
    t0 = plant.plant.t
    arrived = plant.origin + t0 + 0.4e-3  # 0.4 ms after the sample's instant
    msg = controller.encode("ValveCommand", {"ValveVoltage": 2.0, "SensorCounter": counter})
    peer_bus.send(_stamped(msg, plant.clock(), arrived))
    plant._drain()
    plant._account()
    ((t_effect, u, t_sample, echo),) = plant.commands
    assert t_effect == pytest.approx(t0 + 0.4e-3, abs=50e-6)
    assert (u, t_sample, echo) == (pytest.approx(2.0, abs=1e-3), t0, counter)
    assert plant.timing.latency.summary()["max"] == pytest.approx(0.4e-3, abs=50e-6)
    plant._record(plant._step(ran=True))
    assert plant.state == NodeState.Running and plant.rows[-1][4] == pytest.approx(2.0, abs=1e-3)
    assert plant.rows[-1][9] == counter  # the row of the sample's instant names it


def test_plant_applies_the_newest_command_whichever_sample_it_answers(buses, plant):
    _, peer_bus = buses
    controller = Codec("Controller")
    old = plant._publish_sensors()
    plant._record(plant._step(ran=True))
    plant._publish_sensors()
    t0 = plant.plant.t
    msg = controller.encode("ValveCommand", {"ValveVoltage": -1.5, "SensorCounter": old})  # an older sample's
    peer_bus.send(_stamped(msg, plant.clock(), plant.origin + t0 + 0.2e-3))
    plant._drain()
    plant._record(plant._step(ran=True))
    plant._account()
    assert plant.valve.u == pytest.approx(-1.5, abs=1e-3)
    assert plant.timing.latency.summary()["max"] == pytest.approx(plant.h + 0.2e-3, abs=50e-6)


def test_plant_lockstep_takes_a_command_at_sample_time_plus_the_modelled_latency(buses):
    node_bus, peer_bus = buses
    cfg = PlantNodeConfig(scenario=load_scenario("paper-constant"), duration_s=1.0, lockstep=True, latency_s=1.9e-3)
    node = PlantNode(cfg, BusPort(node_bus, Codec("Plant")), NullTelemetry())
    counter = node._publish_sensors()
    peer_bus.send(Codec("Controller").encode("ValveCommand", {"ValveVoltage": 3.0, "SensorCounter": counter}))
    assert node._wait_command(counter, node.clock() + 1.0)
    node._account()
    assert node.commands[0][0] == pytest.approx(1.9e-3)
    node._record(node._step(ran=True))
    assert node.valve.u == 0.0  # not yet: 1.9 ms is in the second step
    node._record(node._step(ran=True))
    assert node.valve.u == pytest.approx(3.0, abs=1e-3)
    assert node.timing.latency.summary()["min"] == pytest.approx(1.9e-3)


# ----------------------------------------------------------------------------- controller


def _controller(node_bus, trigger: str) -> ControllerNode:
    return ControllerNode(ControllerNodeConfig(scenario=load_scenario("paper-constant"), duration_s=1.0,
                                               trigger=trigger),
                          BusPort(node_bus, Codec("Controller")), NullTelemetry())


def _sample(peer_bus, plant: Codec, node: ControllerNode, at: float) -> None:
    msg = plant.encode("PlantSensors", {"Position": 0.01, "Velocity": 0.0, "Acceleration": 0.0})
    peer_bus.send(_stamped(msg, node.clock(), at))


def test_timer_controller_takes_the_newest_sample_only_while_it_is_young(buses):
    """The bound is one sensor cycle (1.25 ms in the DBC) plus 0.25 ms, whatever the plant's phase."""
    node_bus, peer_bus = buses
    node = _controller(node_bus, "timer")
    assert node.max_age == pytest.approx(1.5e-3)
    plant = Codec("Plant")
    period = node.clock()
    _sample(peer_bus, plant, node, period - 1.4e-3)
    node._drain()
    young = node._young_sample(period)
    assert young is not None
    node._control(0.0, young, period)
    assert node.state == NodeState.Running and node.rows[-1][10] == 1.0  # fresh
    assert node._young_sample(period) is None, "a sample is used once"
    _sample(peer_bus, plant, node, period - 1.6e-3)  # older than the bound
    node._drain()
    assert node._young_sample(period) is None
    node._control(node.T, None, period)
    assert node.stale_periods == 1 and node.rows[-1][10] == 0.0


def test_sample_triggered_controller_runs_on_every_second_sensor_frame(buses):
    node_bus, peer_bus = buses
    node = _controller(node_bus, "sample")
    assert node.every == 2
    plant = Codec("Plant")
    triggers = []
    for _ in range(7):
        _sample(peer_bus, plant, node, node.clock())
        decoded = node.port.poll(0.1)
        trig = node._handle(decoded)
        triggers.append(trig)
        if trig:
            if node.origin is None:
                node.origin = node._newest[2]
            node._control(node._newest[2] - node.origin, node._newest, node.clock())
    assert triggers == [True, False, True, False, True, False, True]  # the first frame starts Running
    assert node.steps_done == 4
