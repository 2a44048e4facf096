"""``hil sweep SPEC``: a parameter grid or Monte Carlo run over the batch simulator."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import add_parser
from .common import Progress, at_least_one, positive_float


def add_subparser(subparsers) -> None:
    from ..sweep.spec import shipped_sweeps

    p = add_parser(
        subparsers, "sweep",
        description="Run every run of a sweep spec (TOML: base scenario, laws, [grid] and/or [random]) in the batch "
                    "simulator; write DIR/runs.csv, DIR/summary.json and the plots, and print the per-law summary.")
    p.add_argument("spec", metavar="SPEC", help=f"a sweep spec file, or a shipped one: {', '.join(shipped_sweeps())}")
    p.add_argument("--out", type=Path, metavar="DIR", help="where to write the outputs (default: sweep-<spec name>)")
    p.add_argument("--workers", type=at_least_one, metavar="N",
                   help="run the chunks in N local processes (default: this process, numba on every core)")
    p.add_argument("--dask", metavar="ADDRESS|local",
                   help="run the chunks on a dask.distributed cluster (a scheduler address), or on a LocalCluster "
                        "of --workers processes (default 2) on this machine; needs the [cluster] extra")
    p.add_argument("--spec-rms", type=positive_float, default=5.0, metavar="MM",
                   help="the tracking spec: a run is within it if its RMS error over the 2nd period is at most MM "
                        "(default 5)")
    p.add_argument("--engine", choices=("auto", "numba", "numpy"), default="auto",
                   help="the batch kernel (default auto: numba when installed)")
    p.add_argument("--chunk", type=at_least_one, default=256, metavar="N",
                   help="runs per kernel call, the unit of work a worker takes (default 256)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import HilError
    from ..sweep.run import format_summary, run_sweep, write_outputs
    from ..sweep.spec import load_sweep

    spec = load_sweep(args.spec)
    out = args.out or Path(f"sweep-{spec.name}")
    if args.dask and args.workers and args.dask != "local":
        raise HilError("--workers applies to --dask local only: a cluster has its own workers")
    cluster = None
    map_chunks = None
    try:
        if args.dask:
            from ..sweep.cluster import DaskCluster

            cluster = DaskCluster(args.dask, args.workers)
            map_chunks = cluster.map_chunks
        elif args.workers and args.workers > 1:
            from ..sweep.cluster import local_processes

            map_chunks = local_processes(args.workers)
        bar = Progress(spec.name)
        try:
            outcome = run_sweep(spec, engine=args.engine, spec_rms_m=args.spec_rms * 1e-3, map_chunks=map_chunks,
                                progress=bar, chunk_size=args.chunk)
        finally:
            bar.close()
    finally:
        if cluster is not None:
            cluster.close()
    paths = write_outputs(outcome, out)
    if not args.no_plots:
        from ..sweep.plots import write_plots

        paths += write_plots(outcome, out, args.engine)
    for path in paths:
        print(f"wrote {path}")
    n = len(outcome.values)
    print(f"{spec.name}: {n} runs x {len(spec.laws)} laws; {outcome.result.diverged} diverged")
    print(format_summary(outcome.summary))
    return 0
