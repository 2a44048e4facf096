"""Merging the ``.rrd`` part files of a multi-process run into one recording file.

Two processes cannot append to one file, so with ``save=`` each child of ``hil demo`` writes a
part file and the parent merges them (:mod:`hil.telemetry.session`). The merge is the ``rerun rrd
merge`` command of the Rerun CLI, which ships in the rerun-sdk wheel; ``--continue-on-error`` keeps
what a child killed mid-run had flushed into its part.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from pathlib import Path

from ..errors import HilError
from .viewer import require_rerun_binary


def merge_recordings(parts: Sequence[Path], out: Path) -> Path:
    """Merge ``.rrd`` part files into ``out`` (recording and blueprint stores).

    Uses ``rerun rrd merge --continue-on-error``; raises :class:`HilError` if the ``rerun``
    executable is missing or the merge fails (the part files are left as they are).
    """
    parts = [Path(p) for p in parts]
    if not parts:
        raise HilError(f"no telemetry part files to merge into {out}")
    out = Path(out)
    binary = require_rerun_binary(f"merging the telemetry part files into {out}")
    tmp = out.with_name(f".{out.stem}.merging.rrd")
    env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn"))
    try:
        proc = subprocess.run([binary, "rrd", "merge", "--continue-on-error", "-o", str(tmp),
                               *map(str, parts)], stdin=subprocess.DEVNULL, capture_output=True,
                              text=True, timeout=600, env=env)
    except (OSError, subprocess.TimeoutExpired) as exc:
        tmp.unlink(missing_ok=True)
        raise HilError(f"cannot merge the telemetry part files into {out}: 'rerun rrd merge' failed ({exc})") from None
    if proc.returncode != 0 or not tmp.is_file():
        tmp.unlink(missing_ok=True)
        raise HilError(f"cannot merge the telemetry part files into {out}: 'rerun rrd merge' failed "
                       f"(status {proc.returncode}): {proc.stderr.strip()[-500:]}")
    os.replace(tmp, out)
    return out
