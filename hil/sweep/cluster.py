"""Where a sweep's chunks run: here, in local worker processes, or on a Dask cluster.

Each is a ``map_chunks(fn, chunks, engine)`` that yields the chunks' results as they finish, in
any order: :func:`hil.batch.collect` puts them back in run order, so the result is the same row
for row wherever it ran. The draws are made before (:func:`hil.sweep.spec.draw_values`), so the
number of workers changes nothing either.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed

from ..errors import HilError


def _one_thread() -> None:
    # each worker process runs its chunk on one core: the processes share the machine
    try:
        import numba

        numba.set_num_threads(1)
    except ImportError:
        pass


def local_processes(workers: int):
    def map_chunks(fn, chunks, engine):
        ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold numba's threads
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_one_thread) as pool:
            futures = [pool.submit(fn, c, engine) for c in chunks]
            for f in as_completed(futures):
                yield f.result()

    return map_chunks


class DaskCluster:
    """A dask.distributed client: ``local`` starts a LocalCluster of ``workers`` processes on
    127.0.0.1 (no dashboard), anything else is a scheduler address such as tcp://host:8786."""

    def __init__(self, address: str, workers: int | None = None) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise HilError("--dask needs dask.distributed: pip install 'ehs-hil[cluster]'") from None
        self.cluster = None
        if address == "local":
            n = workers or min(2, os.cpu_count() or 1)
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                        dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(address, timeout=10)
            except (OSError, TimeoutError, ValueError) as exc:
                raise HilError(f"--dask {address}: cannot reach the scheduler: {exc}") from None
        self.client.run(_one_thread)

    def map_chunks(self, fn, chunks, engine):
        from dask.distributed import as_completed as dask_completed

        futures = self.client.map(fn, chunks, engine=engine, pure=False)
        for f in dask_completed(futures):
            yield f.result()

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
