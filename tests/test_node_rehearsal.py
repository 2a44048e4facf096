"""The rehearsal the nodes run while their pacer spins: real frames are taken in, nothing is sent,
and the node's own state (firmware, plant, alive counters) is exactly what it was.

In process, on python-can's ``virtual`` bus: no sockets, no clocks.
"""

from __future__ import annotations

import itertools

import can
import pytest

from hil.bus.codec import Codec
from hil.nodes.controller import ControllerNode, ControllerNodeConfig
from hil.nodes.plant import PlantNode, PlantNodeConfig
from hil.nodes.port import BusPort
from hil.scenario import load_scenario
from hil.telemetry.groups import NullTelemetry

_channels = itertools.count()


@pytest.fixture
def buses():
    channel = f"rehearsal-{next(_channels)}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    peer_bus = can.Bus(interface="virtual", channel=channel)
    yield node_bus, peer_bus
    node_bus.shutdown()
    peer_bus.shutdown()


def test_controller_rehearsal_takes_frames_in_and_sends_nothing(buses):
    node_bus, peer_bus = buses
    scenario = load_scenario("paper-constant")
    node = ControllerNode(ControllerNodeConfig(scenario=scenario, duration_s=1.0),
                          BusPort(node_bus, Codec("Controller")), NullTelemetry())
    plant = Codec("Plant")
    peer_bus.send(plant.encode("PlantSensors", {"Position": 0.012, "Velocity": -0.003, "Acceleration": 0.2}))
    # run the firmware for a while so that its state is not the initial one
    node.app.on_sensors(0.01, 0.0, 0.0, 0)
    for k in range(50):
        node.app.on_sensors(0.01 + 1e-4 * k, 0.002, 0.0, k & 15)
        node.app.update(k * node.T)
    before = (node.app.control_state, node.app.state, node.app._counter, node.port.codec.stats.tx_sent)

    rehearse = node._rehearsal(drain=True)
    rehearse()
    assert node.port.received == {"PlantSensors": 1}
    assert node._newest[0]["Position"] == pytest.approx(0.012, abs=1e-5)
    sample_state = (node.app._sample, node.app._counter)
    for _ in range(200):
        rehearse()
    assert peer_bus.recv(0.0) is None, "a rehearsal sent a frame"
    assert sum(node.port.sent.values()) == 0
    assert node.port.codec.stats.tx_sent == before[3]
    assert (node.app._sample, node.app._counter) == sample_state
    assert node.app.control_state == before[0] and node.app.state == before[1]


def test_plant_rehearsal_takes_commands_in_and_leaves_the_physics_alone(buses):
    node_bus, peer_bus = buses
    scenario = load_scenario("paper-constant")
    node = PlantNode(PlantNodeConfig(scenario=scenario, duration_s=1.0), BusPort(node_bus, Codec("Plant")),
                     NullTelemetry())
    node.plant.advance(2.0, 40)
    state = (node.plant.state, node.plant.steps, node.plant.u, node.plant.d_applied)
    controller = Codec("Controller")
    peer_bus.send(controller.encode("ValveCommand", {"ValveVoltage": 1.5, "SensorCounter": 3}))

    rehearse = node._rehearsal()
    for _ in range(200):
        rehearse()
    node._account()
    assert node.valve.pending == 1 and node.commands[0][1] == pytest.approx(1.5, abs=1e-3)
    assert node.port.received == {"ValveCommand": 1}
    assert peer_bus.recv(0.0) is None, "a rehearsal sent a frame"
    assert sum(node.port.sent.values()) == 0 and node.port.codec.stats.tx_sent == 0
    assert (node.plant.state, node.plant.steps, node.plant.u, node.plant.d_applied) == state
