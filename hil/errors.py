"""User-facing errors.

Anything a user can cause (a bad scenario file, a wrong bus name, a node that failed) raises a
subclass of :class:`HilError`. The command line prints it as ``error: <message>`` and exits with
status 1; every other exception is a bug and shows a traceback only under ``--debug``.
"""


class HilError(Exception):
    """An error caused by input or environment, reported to the user without a traceback."""


class ScenarioError(HilError):
    """A scenario file is missing, malformed or physically impossible."""


class BusConfigError(HilError):
    """A bus specification cannot be opened, or is refused for safety."""


class NodeFailure(HilError):
    """A node of a HIL run failed (crashed, timed out, or reported a fault)."""
