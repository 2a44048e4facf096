"""The two CAN nodes of a HIL run, each a thin shell of I/O around logic that does none.

    hil.nodes.base            what both nodes share: state, heartbeat, run and stop, summary, pacer
    hil.nodes.port            the node's view of the bus: DBC codec, counted rejections, bus load
    hil.nodes.plant           the plant emulator node (physics from hil.plant, timed valve commands)
    hil.nodes.command_timing  what the plant measures of the commands: misses, latency, intervals
    hil.nodes.watchdog        the plant's command watchdog
    hil.nodes.controller      the controller firmware node (application from firmware_sim.app)
    hil.nodes.timing_models   its two real-time timing models: sample-triggered and timer-triggered
    hil.nodes.runner          the process shell of `hil plant` and `hil controller`
    hil.nodes.status          a node's live status line on a terminal
    hil.nodes.observer        the loop hook a measurement tool may set (none by default)
"""
