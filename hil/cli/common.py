"""Pieces shared by several subcommands."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..argtypes import at_least_one, milliseconds, positive_float  # noqa: F401 - the subcommands import them from here
from ..scenario import shipped_scenarios


def add_scenario_argument(parser: argparse.ArgumentParser, multiple: bool = False) -> None:
    names = "|".join(shipped_scenarios())
    kwargs = dict(action="append") if multiple else dict(default="paper-constant")
    parser.add_argument("--scenario", metavar=f"{names}|PATH.toml",
                        help="a shipped scenario or a TOML file (default: paper-constant)"
                        + ("; repeat to run several" if multiple else ""), **kwargs)
    parser.add_argument("--duration", type=positive_float, metavar="S",
                        help="simulated seconds (default: the scenario's run.duration_s)")


def add_law_argument(parser: argparse.ArgumentParser, multiple: bool = False) -> None:
    from firmware_sim.laws import LAW_NAMES

    parser.add_argument("--law", choices=LAW_NAMES, action="append" if multiple else "store",
                        help="the control law (default: the scenario's [controller] law, fuzzy in the shipped "
                             "ones): fuzzy = the paper's, nocomp = no dead-zone compensation, inverse = the exact "
                             "dead-zone inverse (knows the true dead-zone: an upper bound), pid = PID with "
                             "velocity feedforward" + ("; repeat to run several side by side" if multiple else ""))


def numbered_path(path: Path, label: str, several: bool) -> Path:
    """``run.csv`` for a single run; ``run.<label>.csv`` when one option serves several runs."""
    if not several:
        return path
    slug = "".join(c if c.isalnum() or c in "-_" else "-" for c in label).strip("-")
    return path.with_name(f"{path.stem}.{slug}{path.suffix}")


class Progress:
    """A percentage bar on stderr for long runs, only when stderr is a terminal and ``enabled``;
    call it with (done, total)."""

    def __init__(self, desc: str, enabled: bool = True) -> None:
        self._bar = None
        if sys.stderr.isatty() and enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=100, desc=desc, unit="%", leave=False,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}")
        self._done = 0

    def __call__(self, done: int, total: int) -> None:
        if self._bar is None or total == 0:
            return
        pct = 100 * done // total
        if pct > self._done:
            self._bar.update(pct - self._done)
            self._done = pct

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
