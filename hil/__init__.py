"""Hardware-in-the-loop emulator of an electrohydraulic servo on a CAN bus.

Layout:
    hil.plant      nonlinear cylinder + valve + load model (the plant emulator's physics)
    hil.scenario   TOML scenario files: plant, controller, trajectory and run parameters
    hil.simulate   in-process lockstep run of plant and firmware (no bus)
    hil.bus        bus configuration, DBC codec
    hil.timing     real-time pacer and timing statistics
    hil.telemetry  Rerun telemetry sinks
    hil.cli        the ``hil`` command line, one module per subcommand
"""

__version__ = "0.1.0"
