"""The two CAN nodes of a HIL run, each a thin shell of I/O around logic that does none.

    hil.nodes.port        the node's view of the bus: DBC codec, counted rejections, bus load
    hil.nodes.plant       the plant emulator node (physics from hil.plant)
    hil.nodes.controller  the controller firmware node (application from firmware_sim.app)
"""
