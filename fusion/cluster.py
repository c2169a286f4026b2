"""Where parallel work runs: a local process pool or a Dask cluster.

``hil sweep`` and ``hil report`` hand independent tasks (a plain function and
picklable arguments) to one of these, and get each task's result back whole, so
the results do not depend on the executor or the number of workers.

:func:`process_pool` is a ``concurrent.futures`` pool of ``workers`` processes;
:func:`dask_client` connects to a scheduler (``tcp://HOST:PORT``) or starts a
``LocalCluster`` of processes (``"local"``) and closes what it opened on exit.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

from hil.errors import BadInput


def default_workers(workers: int | None) -> int:
    """``workers``, or one per core."""
    return workers or os.cpu_count() or 1


def process_pool(workers: int | None):
    """A ProcessPoolExecutor of ``workers`` processes (default one per core)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    # fork where there is one: workers inherit the loaded kernels, and a user's
    # script needs no `if __name__ == "__main__":` guard (spawn re-imports it).
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    return ProcessPoolExecutor(max_workers=default_workers(workers), mp_context=ctx)


@contextmanager
def dask_client(address: str, workers: int | None = None):
    """A ``distributed.Client`` of the scheduler at ``address`` or, for ``"local"``, of a
    LocalCluster of ``workers`` single-threaded processes (default one per core)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise BadInput("--dask needs the optional dependency: pip install 'gyrobench[dask]'") from None
    cluster = None
    try:
        if address == "local":
            cluster = LocalCluster(n_workers=default_workers(workers), threads_per_worker=1,
                                   processes=True, dashboard_address=None)
            client = Client(cluster, timeout="30s")
        else:
            client = Client(address, timeout="5s")
    except (OSError, TimeoutError, ValueError) as e:
        if cluster is not None:
            cluster.close()
        raise BadInput(f"--dask {address}: cannot reach the scheduler ({e})") from None
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class _Done:
    """A job run at once in this process, with a future's ``result()``."""

    def __init__(self, fn, job) -> None:
        self._value = fn(job)

    def result(self):
        return self._value


class SerialMap:
    """``map(fn, jobs)`` in this process: the executor of one worker."""

    workers = 1
    serial = True
    local = True

    def map(self, fn, jobs, done=None) -> list:
        out = []
        for job in jobs:
            out.append(fn(job))
            if done is not None:
                done()
        return out

    def submit(self, fn, job):
        return _Done(fn, job)


def _in_order(futures: list, as_completed, done) -> list:
    """The futures' results in their order, waited for as they complete."""
    where = {id(f): i for i, f in enumerate(futures)}
    out: list = [None] * len(futures)
    for f in as_completed(futures):
        out[where[id(f)]] = f.result()
        if done is not None:
            done()
    return out


class _PoolMap:
    """``workers`` processes: this one and a pool of ``workers - 1``. ``map`` runs its
    first job here while the pool runs the others, so that job's result is not
    copied between processes, and this process does not sit idle while it waits."""

    serial = False
    local = True   # its processes are on this host, beside this one

    def __init__(self, pool, workers: int) -> None:
        self.pool, self.workers = pool, workers

    def map(self, fn, jobs, done=None) -> list:
        from concurrent.futures import as_completed

        jobs = list(jobs)
        if not jobs:
            return []
        rest = [self.pool.submit(fn, job) for job in jobs[1:]]
        first = fn(jobs[0])
        if done is not None:
            done()
        return [first, *_in_order(rest, as_completed, done)]

    def submit(self, fn, job):
        """A future of ``fn(job)`` on the pool."""
        return self.pool.submit(fn, job)

    def shared(self, fn, jobs, then=None) -> list:
        """[fn(job) for job in jobs], shared out as each side comes free: the pool takes
        the jobs from the front, this process from the back those the pool has not
        begun, so that neither waits while the other has work of uneven cost;
        ``then()`` is called once the jobs are queued (work for the pool behind them)."""
        jobs = list(jobs)
        futures = [self.pool.submit(fn, job) for job in jobs]
        if then is not None:
            then()
        out: list = [None] * len(jobs)
        first = len(jobs)   # jobs[first:] ran here
        while first and futures[first - 1].cancel():
            first -= 1
            out[first] = fn(jobs[first])
        for i in range(first):   # the pool takes jobs in order: all before one it began are its own
            out[i] = futures[i].result()
        return out


class _DaskMap:
    serial = False
    local = False

    def __init__(self, client, workers: int) -> None:
        self.client, self.workers = client, workers

    def map(self, fn, jobs, done=None) -> list:
        from distributed import as_completed

        return _in_order(self.client.map(fn, list(jobs), pure=False), as_completed, done)

    def submit(self, fn, job):
        """A future of ``fn(job)`` on the cluster."""
        return self.client.submit(fn, job, pure=False)


@contextmanager
def task_map(workers: int | None = None, dask: str | None = None):
    """An object whose ``map(fn, jobs, done=None)`` returns [fn(job) for job in jobs] in
    order, computed on ``workers`` local processes (this one and a pool of
    ``workers - 1``; this process alone for one) or on the Dask cluster at ``dask``;
    ``done()`` is called as each job finishes; ``submit(fn, job)`` gives a future
    (``result()``) of one job on the pool or cluster (at once, here, for one worker);
    ``workers``: how many run at once (to size the jobs); ``serial``: this process."""
    if dask is not None:
        with dask_client(dask, workers) as client:
            n = len(client.scheduler_info().get("workers", {})) or default_workers(workers)
            yield _DaskMap(client, n)
        return
    n = default_workers(workers)
    if n == 1:
        yield SerialMap()
        return
    pool = process_pool(n - 1)   # this process is the n-th
    try:
        yield _PoolMap(pool, n)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
