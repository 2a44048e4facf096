"""``hil codegen DIR``: the C a firmware team takes from the project, written into one directory.

- ``<db>.h``, ``<db>.c``: pack and unpack of every message, from ``cantools generate_c_source``
  on the DBC, with ``--use-round`` so that a value's ``_encode`` rounds as the Python codec does
  and C sends the bytes the emulator expects;
- ``e2e_profile2.h``, ``e2e_profile2.c``: the E2E profile-2 protect and check (CRC-8 and the
  alive counter), with the codec's counter rules (shipped in ``firmware_sim/c``);
- the DBC itself, the catalogue the code was generated from.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from ..bus.dbc import DEFAULT_DBC_PATH, load_database
from ..errors import HilError
from . import add_parser

E2E_SOURCES = ("e2e_profile2.h", "e2e_profile2.c")


def e2e_source_dir() -> Path:
    """Where the E2E routine in C lives: ``firmware_sim/c``, in the repository and in the wheel."""
    import firmware_sim

    return Path(firmware_sim.__file__).resolve().parent / "c"


def add_subparser(subparsers) -> None:
    p = add_parser(
        subparsers, "codegen",
        description="Write the C for real firmware into DIR: the DBC's pack/unpack code (cantools "
                    "generate_c_source --use-round), the E2E profile-2 routine, and the DBC.")
    p.add_argument("out", type=Path, metavar="DIR", help="the directory to write into (made if missing)")
    p.add_argument("--dbc", type=Path, default=None, metavar="PATH.dbc",
                   help="generate from this DBC (default: the one shipped with the package)")
    p.set_defaults(func=run)


def run(args) -> int:
    dbc = args.dbc if args.dbc is not None else DEFAULT_DBC_PATH
    load_database(dbc)  # a clear error for a missing or broken DBC before cantools is asked
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HilError(f"cannot make {args.out}: {exc.strerror or exc}") from None
    gen = subprocess.run([sys.executable, "-m", "cantools", "generate_c_source", "--use-round", str(dbc),
                          "-o", str(args.out)], capture_output=True, text=True)
    if gen.returncode != 0:
        raise HilError(f"cantools generate_c_source failed on {dbc}: {(gen.stderr or gen.stdout).strip()}")
    written = [args.out / f"{dbc.stem}.h", args.out / f"{dbc.stem}.c"]
    try:
        for name in E2E_SOURCES:
            written.append(Path(shutil.copyfile(e2e_source_dir() / name, args.out / name)))
        if (args.out / dbc.name).resolve() != dbc.resolve():
            written.append(Path(shutil.copyfile(dbc, args.out / dbc.name)))
    except OSError as exc:
        raise HilError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    for path in written:
        print(f"wrote {path}")
    return 0
