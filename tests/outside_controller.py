"""A controller written outside the project: a PD law at 400 Hz on its own clock, speaking only the DBC.

It uses python-can, cantools and the DBC file, nothing of ``hil`` or ``firmware_sim``: the E2E
protection (AUTOSAR profile 2: CRC-8 in byte 0, alive counter in the low nibble of byte 1, the
message's ``E2E_DataID`` attribute) comes from ``cantools.autosar.end_to_end``, the frame IDs and
layout from the DBC. Each period it takes the newest PlantSensors frame, computes
``u = Kp (x_d - x) - Kd x'`` and sends a ValveCommand echoing the sample's counter. It stops
after DURATION_S, or once the plant has been silent for 0.1 s.

    python outside_controller.py DBC PORT DURATION_S LOG.json

``LOG.json`` gets every command sent: ``[[clock time, u sent (as encoded), echoed counter], ...]``.
"""

import json
import math
import sys
import time

import can
import cantools
from cantools.autosar.end_to_end import compute_profile2_crc

GROUP = "ff11::e45:6869:6c00"  # interface-local: never leaves the host
PERIOD_S = 1 / 400
KP, KD = 100.0, 2.0  # V/m, V s/m


def main() -> None:
    dbc, port, duration, log_path = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    db = cantools.database.load_file(dbc)
    sensors, command = db.get_message_by_name("PlantSensors"), db.get_message_by_name("ValveCommand")
    data_id = command.dbc.attributes["E2E_DataID"].value
    bus = can.Bus(interface="udp_multicast", channel=GROUP, port=port, fd=False)
    print("ready", flush=True)
    newest, counter, sent = None, 0, []
    heard = None  # when the newest sensor frame came
    start = time.perf_counter() + 0.05
    k, t_first = 0, None
    try:
        while True:
            deadline = start + k * PERIOD_S
            while (left := deadline - time.perf_counter()) > 0:
                msg = bus.recv(min(left, 0.5e-3))  # take sensor frames in while waiting for the tick
                if msg is not None and msg.arbitration_id == sensors.frame_id and len(msg.data) == 8:
                    newest, heard = sensors.decode(msg.data), time.perf_counter()
            while (msg := bus.recv(0.0)) is not None:
                if msg.arbitration_id == sensors.frame_id and len(msg.data) == 8:
                    newest, heard = sensors.decode(msg.data), time.perf_counter()
            k += 1
            if newest is None:
                continue
            if time.perf_counter() - heard > 0.1:
                break
            if t_first is None:
                t_first = deadline
            t = deadline - t_first
            if t > duration:
                break
            x_d = 0.05 * math.sin(t)
            u = max(-10.0, min(10.0, KP * (x_d - newest["Position"]) - KD * newest["Velocity"]))
            payload = bytearray(command.encode({"E2E_CRC": 0, "E2E_Counter": counter,
                                                "SensorCounter": int(newest["E2E_Counter"]), "ValveVoltage": u}))
            payload[0] = compute_profile2_crc(bytes(payload), data_id)
            bus.send(can.Message(arbitration_id=command.frame_id, data=payload, is_extended_id=False))
            sent.append([time.perf_counter(), command.decode(bytes(payload))["ValveVoltage"],
                         int(newest["E2E_Counter"])])
            counter = (counter + 1) & 0x0F
    finally:
        bus.shutdown()
        with open(log_path, "w") as f:
            json.dump(sent, f)


if __name__ == "__main__":
    main()
