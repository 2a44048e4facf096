"""Entity paths shared by the nodes, and the default Rerun blueprint sent with every recording.

Every node logs under ``/<node>/<signal>``: the plant under ``/plant/...``, the controller
firmware under ``/controller/...``. The signal names each node logs are listed in
:data:`PLANT_SIGNALS` and :data:`CONTROLLER_SIGNALS`; nodes pass them to
:meth:`hil.telemetry.Telemetry.group` (several groups per node are fine, e.g. one for the
physics at 800 Hz and one for timing and bus counters at a lower rate). The full entity paths
are exported as constants (``PLANT_X`` is ``/plant/position/x``) so that the blueprint, the
reader and the tests all use the same names.

The default blueprint has the paper's four panels (tracking, control voltage, tracking error,
dead-zone estimate against the true dead zone) on the left, and timing, bus and node states on
the right. The time panel starts on the ``sim_time`` timeline.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import rerun.blueprint as rrb


APP_ID = "ehs_hil"
"""The Rerun application id of every recording of this project."""

PLANT = "plant"
CONTROLLER = "controller"

SIM_TIMELINE = "sim_time"
"""Simulated time since the start of the run, a duration exact to the nanosecond."""
WALL_TIMELINE = "wall_time"
"""Wall-clock time at which the sample was taken (Unix epoch, nanoseconds)."""

STATE = "state"
"""Signal name of a node's state text (``/plant/state``, ``/controller/state``)."""

# The groups the nodes log, each appended as one row: the plant's physics at every plant step,
# the controller's law at every period, and both nodes' timing and bus counters at their status
# cycle. A row's values are in the order of its group's signals.
PLANT_PHYSICS: tuple[str, ...] = (
    "position/x",
    "velocity/x_dot",
    "acceleration/x_ddot",
    "valve/u_applied",
    "valve/d_true",
    "supply/P_s",
    "load/P_L",
)
PLANT_TIMING: tuple[str, ...] = (
    "timing/latency",
    "timing/jitter",
    "timing/deadline_misses",
    "bus/frames_per_s",
    "bus/load_percent",
    "bus/rejected",
)
CONTROLLER_MAIN: tuple[str, ...] = (
    "reference/x_d",
    "command/u",
    "estimate/u_hat",
    "estimate/d_hat",
    "error/e",
    "error/tracking",
)
CONTROLLER_TIMING: tuple[str, ...] = (
    "timing/jitter",
    "timing/overruns",
    "bus/frames_per_s",
    "bus/rejected",
)
PLANT_SIGNALS = PLANT_PHYSICS + PLANT_TIMING
CONTROLLER_SIGNALS = CONTROLLER_MAIN + CONTROLLER_TIMING

# Which sample is which, so that a reader can join the two nodes' rows as ``hil demo`` does
# (:mod:`hil.join`): the plant logs each sample it sends (alive counter, clock time of the send),
# the controller the sample each period used (counter, clock time it was taken in, 1 if new), and
# each node once the clock time of its time 0 (NaN in lockstep, where both count from the first
# sample).
PLANT_SAMPLE_SIGNALS: tuple[str, ...] = ("sample/counter", "sample/sent")
CONTROLLER_SAMPLE_SIGNALS: tuple[str, ...] = ("sample/counter", "sample/taken", "sample/fresh")
ORIGIN_SIGNAL = "clock/origin"


def entity(node: str, signal: str) -> str:
    """The entity path of ``signal`` of ``node``: ``entity("plant", "position/x")`` is ``/plant/position/x``."""
    return f"/{node.strip('/')}/{signal.strip('/')}"


# --- entity paths used by the blueprint (and by tests / reports) ---------------------------
PLANT_X = entity(PLANT, "position/x")
PLANT_X_DOT = entity(PLANT, "velocity/x_dot")
PLANT_X_DDOT = entity(PLANT, "acceleration/x_ddot")
PLANT_U_APPLIED = entity(PLANT, "valve/u_applied")
PLANT_D_TRUE = entity(PLANT, "valve/d_true")
PLANT_P_S = entity(PLANT, "supply/P_s")
PLANT_P_L = entity(PLANT, "load/P_L")
PLANT_LATENCY = entity(PLANT, "timing/latency")
PLANT_JITTER = entity(PLANT, "timing/jitter")
PLANT_DEADLINE_MISSES = entity(PLANT, "timing/deadline_misses")
PLANT_BUS_FRAMES = entity(PLANT, "bus/frames_per_s")
PLANT_BUS_LOAD = entity(PLANT, "bus/load_percent")
PLANT_BUS_REJECTED = entity(PLANT, "bus/rejected")
PLANT_STATE = entity(PLANT, STATE)

CONTROLLER_X_D = entity(CONTROLLER, "reference/x_d")
CONTROLLER_U = entity(CONTROLLER, "command/u")
CONTROLLER_U_HAT = entity(CONTROLLER, "estimate/u_hat")
CONTROLLER_D_HAT = entity(CONTROLLER, "estimate/d_hat")
CONTROLLER_E = entity(CONTROLLER, "error/e")
CONTROLLER_TRACKING = entity(CONTROLLER, "error/tracking")
CONTROLLER_JITTER = entity(CONTROLLER, "timing/jitter")
CONTROLLER_OVERRUNS = entity(CONTROLLER, "timing/overruns")
CONTROLLER_BUS_FRAMES = entity(CONTROLLER, "bus/frames_per_s")
CONTROLLER_BUS_REJECTED = entity(CONTROLLER, "bus/rejected")
CONTROLLER_STATE = entity(CONTROLLER, STATE)

PLANT_SAMPLE_COUNTER, PLANT_SAMPLE_SENT = (entity(PLANT, s) for s in PLANT_SAMPLE_SIGNALS)
CONTROLLER_SAMPLE_COUNTER, CONTROLLER_SAMPLE_TAKEN, CONTROLLER_SAMPLE_FRESH = (
    entity(CONTROLLER, s) for s in CONTROLLER_SAMPLE_SIGNALS)
PLANT_ORIGIN = entity(PLANT, ORIGIN_SIGNAL)
CONTROLLER_ORIGIN = entity(CONTROLLER, ORIGIN_SIGNAL)

PLANT_ENTITIES: tuple[str, ...] = tuple(entity(PLANT, s) for s in PLANT_SIGNALS)
CONTROLLER_ENTITIES: tuple[str, ...] = tuple(entity(CONTROLLER, s) for s in CONTROLLER_SIGNALS)

# --- series styling: entity -> (legend name, RGB) ------------------------------------------
_BLUE = (31, 119, 180)
_ORANGE = (255, 127, 14)
_GREEN = (44, 160, 44)
_RED = (214, 39, 40)
_PURPLE = (148, 103, 189)
_BROWN = (140, 86, 75)
_PINK = (227, 119, 194)
_GREY = (127, 127, 127)
_OLIVE = (188, 189, 34)
_CYAN = (23, 190, 207)

SERIES_STYLE: dict[str, tuple[str, tuple[int, int, int]]] = {
    PLANT_X: ("x (plant)", _BLUE),
    CONTROLLER_X_D: ("x_d (reference)", _ORANGE),
    CONTROLLER_U: ("u commanded", _GREEN),
    PLANT_U_APPLIED: ("u applied (plant)", _PURPLE),
    CONTROLLER_TRACKING: ("x - x_d", _RED),
    CONTROLLER_E: ("e (combined error)", _PINK),
    CONTROLLER_D_HAT: ("d_hat (estimate)", _GREEN),
    PLANT_D_TRUE: ("d(u) true", _GREY),
    CONTROLLER_U_HAT: ("u_hat", _OLIVE),
    PLANT_X_DOT: ("x_dot", _BLUE),
    PLANT_X_DDOT: ("x_ddot", _CYAN),
    PLANT_P_S: ("P_s", _BROWN),
    PLANT_P_L: ("P_L", _CYAN),
    PLANT_LATENCY: ("plant latency", _BLUE),
    PLANT_JITTER: ("plant jitter", _ORANGE),
    CONTROLLER_JITTER: ("controller jitter", _GREEN),
    PLANT_DEADLINE_MISSES: ("plant deadline misses", _RED),
    CONTROLLER_OVERRUNS: ("controller overruns", _PURPLE),
    PLANT_BUS_FRAMES: ("plant frames/s", _BLUE),
    CONTROLLER_BUS_FRAMES: ("controller frames/s", _ORANGE),
    PLANT_BUS_LOAD: ("bus load %", _BROWN),
    PLANT_BUS_REJECTED: ("plant rejected", _RED),
    CONTROLLER_BUS_REJECTED: ("controller rejected", _PINK),
}


def series_style(entity_path: str) -> tuple[str, tuple[int, int, int] | None]:
    """Legend name and colour of a series; unknown entities get their last path part and no colour."""
    if entity_path in SERIES_STYLE:
        return SERIES_STYLE[entity_path]
    return entity_path.rstrip("/").rsplit("/", 1)[-1], None


def _series(name: str, *entities: str) -> rrb.TimeSeriesView:
    import rerun.blueprint as rrb

    return rrb.TimeSeriesView(origin="/", contents=list(entities), name=name)


def default_blueprint() -> rrb.Blueprint:
    """The layout every recording of this project opens with."""
    import rerun.blueprint as rrb  # only where a recording is made: importing Rerun takes 0.3 to 0.5 s

    paper = rrb.Vertical(
        _series("Tracking: x and x_d [m]", PLANT_X, CONTROLLER_X_D),
        _series("Control voltage u [V]", CONTROLLER_U, PLANT_U_APPLIED),
        _series("Tracking error x - x_d [m]", CONTROLLER_TRACKING),
        _series("Dead zone: d_hat vs d(u) [V]", CONTROLLER_D_HAT, PLANT_D_TRUE),
        name="Paper",
    )
    timing = rrb.Vertical(
        _series("Timing: latency and jitter [s]", PLANT_LATENCY, PLANT_JITTER, CONTROLLER_JITTER),
        _series("Timing: deadline misses and overruns", PLANT_DEADLINE_MISSES, CONTROLLER_OVERRUNS),
        name="Timing",
    )
    bus = rrb.Vertical(
        _series("Bus: frames/s", PLANT_BUS_FRAMES, CONTROLLER_BUS_FRAMES),
        _series("Bus: load [%] and rejected frames", PLANT_BUS_LOAD, PLANT_BUS_REJECTED,
                CONTROLLER_BUS_REJECTED),
        name="Bus",
    )
    states = rrb.TextLogView(origin="/", contents=[PLANT_STATE, CONTROLLER_STATE], name="Node states")
    side = rrb.Vertical(timing, bus, states, row_shares=[3, 3, 2.5], name="Run")
    return rrb.Blueprint(
        rrb.Horizontal(paper, side, column_shares=[3, 2]),
        rrb.TimePanel(timeline=SIM_TIMELINE),
        collapse_panels=False,
    )
