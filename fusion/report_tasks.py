"""``hil report --workers N`` and ``--dask ADDR|local``: one report as independent tasks.

A task is (the log, a :class:`fusion.report.ReportPart` per axis): it streams
every block of the log through builders that accumulate only its part's series
(channels, the average, the fused output, k-subsets). Its result is small: the
part's finished series, its channels' block sums for noise identification, its
subsets' accumulators. The parent assembles them with
:func:`fusion.report.assemble_report`, the same function the one-process report
ends with; every accumulator sees the same samples in the same pieces as there,
so the report has the same bits for any number of tasks and any executor.

On local processes (``--workers``) the first task reads the log here and feeds
every piece it prepares to the others over a Unix socket (:func:`_fed_report`):
the log is decoded once. On Dask each task opens the log itself, so the log path
must name the same file on every worker (a shared or copied folder); a worker
that cannot open it fails the report with one line naming the path and the
worker's host (docs/allan.md, "Two cores and Dask").

Tasks are made by :func:`plan_tasks`: the series dealt out by an estimate of
their cost, the heaviest first, each to the lightest task so far (the reader
starting with the cost of reading).
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.errors import BadInput

#: Relative cost per row of a series (measured on 64 ch × 10 min, docs/allan.md):
#: an Allan accumulator, and per channel averaged (a subset's or the average's mean).
SERIES_COST = 1.0
COLUMN_COST = 0.02
#: Cost of reading the log and preparing its pieces, per channel, in the same units:
#: the process that reads the log for the other local tasks carries that much less
#: of the series (measured on 64 ch × 10 min, docs/allan.md).
READ_COST = 1.0
#: Pieces a fed task receives ahead of its updates, so that the reader does not wait.
FEED_DEPTH = 3
#: Longest the reader waits for its fed tasks to connect (a worker kept busy elsewhere).
FEED_START_S = 120.0
#: The settings a fed task needs (fusion.report.fed_shares): the builders', none of the log's.
FED_KEYS = ("array", "channels", "rate", "total_rows", "has_reference", "settle_ns", "fused_method", "fused_axes",
            "draws", "seed")
#: Shares per thread when the stream's series are updated on threads in this
#: process: the threads take them as they come free, which evens out the error
#: of the cost estimate.
THREAD_SHARES = 4


@dataclass(frozen=True)
class LogSource:
    """What a task needs to open and align the log itself (replay.ros2_import.open_log)."""

    path: str
    array: str
    topics: tuple = ()
    stamp: str = "header"
    as_array: str | None = None
    truth: bool = False


def plan_tasks(columns: dict, plans: dict, fused_axes, tasks: int, reader: float = 0.0) -> list[dict]:
    """Up to ``tasks`` tasks, each {axis: ReportPart}, covering every series once:
    ``columns`` {axis: channels}, ``plans`` {axis: subset plan}, ``fused_axes``: the
    axes with a fused series; ``reader``: the cost the first task carries before any
    series (it reads the log for the others), which is kept even when it gets none."""
    from fusion.report import ReportPart

    items = []   # (cost, axis, what, index)
    for axis, n in columns.items():
        items += [(SERIES_COST, axis, "channel", i) for i in range(n)]
        items.append((SERIES_COST + COLUMN_COST * n, axis, "average", 0))
        if axis in fused_axes:
            items.append((SERIES_COST, axis, "fused", 0))
        items += [(SERIES_COST + COLUMN_COST * k, axis, "subset", j) for j, (k, _idx) in enumerate(plans[axis])]
    tasks = max(1, min(int(tasks), len(items)))
    load = [0.0] * tasks
    load[0] = float(reader)
    share = [dict() for _ in range(tasks)]
    for cost, axis, what, i in sorted(items, key=lambda x: (-x[0], x[1], x[2], x[3])):
        t = min(range(tasks), key=lambda w: (load[w], w))
        load[t] += cost
        share[t].setdefault(axis, []).append((what, i))
    out = []
    for sh in share:
        parts = {}
        for axis, got in sh.items():
            parts[axis] = ReportPart(tuple(sorted(i for w, i in got if w == "channel")),
                                     average=any(w == "average" for w, _ in got),
                                     fused=any(w == "fused" for w, _ in got),
                                     subsets=tuple(sorted(i for w, i in got if w == "subset")))
        out.append(parts)
    return [p for i, p in enumerate(out) if p or (i == 0 and reader)]


def run_task(source: LogSource, settings: dict, parts: dict, progress: bool | None = False) -> dict:
    """One task: {axis: part result} of ``parts`` from the log (``settings``: the
    keyword arguments of fusion.report.build_report but the stream; ``progress``: its
    progress line on stderr)."""
    return run_shares(source, settings, [parts], progress=progress)[0]


def run_shares(source: LogSource, settings: dict, shares: list, threads: int = 1,
               progress: bool | None = False, sink=None) -> list:
    """The parts ``shares`` ([{axis: ReportPart}]) from one read of the log, updated
    side by side on ``threads`` threads (fusion.report.build_shares): [{axis: part result}];
    ``sink``: each prepared piece handed on (build_shares)."""
    import socket

    from fusion.report import build_shares
    from replay.align import aligned
    from replay.ros2_import import open_log

    fused = settings.get("fused_method") if any(p.fused for s in shares for p in s.values()) else None
    try:
        r = open_log(source.path, source.topics, stamp=source.stamp, as_array=source.as_array)
    except (OSError, BadInput) as e:
        raise BadInput(f"{source.path}: cannot be read on worker {socket.gethostname()} ({e}); "
                       "the log must be at this path on every worker") from None
    with r:
        kw = {k: v for k, v in settings.items() if k != "method"}
        return build_shares(aligned(r, source.array, truth=source.truth, method=fused), shares, threads=threads,
                            progress=progress, sink=sink, **kw)


def _call(job):
    return run_task(*job)


# ----------------------------------------------------------------------------- fed tasks
# On local processes one task reads the log and hands every prepared piece to the
# others over a Unix socket: the log is decoded once, and each process updates only
# its share's accumulators. A piece travels as its pickle with the arrays' bytes out
# of band (protocol 5), so the arrays arrive with their bits and their layout.


def can_feed(tasks, n_tasks: int) -> bool:
    """Whether ``n_tasks`` tasks on ``tasks`` can be fed by the first: local processes,
    each task on its own (a task waiting for a free worker would never be fed), and
    Unix sockets."""
    import socket

    return bool(tasks.local and not tasks.serial and 1 < n_tasks <= tasks.workers and hasattr(socket, "AF_UNIX"))


def _segments(feed) -> list:
    """A piece (or None: the end) as the segments to send: their count and lengths, the
    pickle, the arrays' bytes."""
    import pickle
    import struct

    if feed is None:
        return [struct.pack("<Q", 0)]
    bufs: list = []
    head = pickle.dumps(feed, protocol=5, buffer_callback=bufs.append)
    raws = [b.raw() for b in bufs]
    return [struct.pack(f"<{len(raws) + 2}Q", len(raws) + 1, len(head), *(r.nbytes for r in raws)), head, *raws]


def _receive_exact(sock, n: int):
    import numpy as np

    buf = np.empty(n, np.uint8)   # numpy's allocation: the arrays on it are aligned
    view, got = memoryview(buf), 0
    while got < n:
        r = sock.recv_into(view[got:])
        if not r:
            raise EOFError("the report's reader closed the feed before its end")
        got += r
    return buf


def _receive(sock):
    """The next piece from ``sock`` (None at the end)."""
    import pickle
    import struct

    count = struct.unpack("<Q", _receive_exact(sock, 8))[0]
    if count == 0:
        return None
    lengths = struct.unpack(f"<{count}Q", _receive_exact(sock, 8 * count))
    head = _receive_exact(sock, lengths[0])
    return pickle.loads(head, buffers=[_receive_exact(sock, n) for n in lengths[1:]])


def _received(sock):
    """The pieces arriving on ``sock``, in order; a thread receives up to FEED_DEPTH
    ahead while the caller updates its builders."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(FEED_DEPTH)
    stop = threading.Event()

    def receive() -> None:
        while not stop.is_set():
            try:
                item = _receive(sock)
            except BaseException as e:   # handed to the consumer, which raises it
                item = e
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.2)
                    break
                except queue.Full:
                    pass
            if item is None or isinstance(item, BaseException):
                return

    t = threading.Thread(target=receive, name="report-feed", daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()


def _fed_task(job) -> dict:
    """A task fed by the reader: ``job`` = (socket path, the builders' settings, parts)."""
    import socket

    from fusion.report import fed_shares

    path, meta, parts = job
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.connect(path)
        try:
            return fed_shares(_received(sock), [parts], **meta)[0]
        finally:   # the reader's next send fails at once if this ended early
            sock.shutdown(socket.SHUT_RDWR)


def _fed_report(source: LogSource, settings: dict, plan: list, tasks, progress) -> list:
    """The results of ``plan``'s tasks: the first here, reading the log, the others on
    ``tasks``' pool, fed the pieces it prepares."""
    import shutil
    import socket
    import tempfile
    import time
    from pathlib import Path

    folder = tempfile.mkdtemp(prefix="gyrobench-report-")
    path = str(Path(folder) / "feed")
    meta = {k: settings[k] for k in FED_KEYS if k in settings}
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    conns: list = []
    try:
        server.bind(path)
        server.listen(len(plan))
        futures = [tasks.submit(_fed_task, (path, meta, parts)) for parts in plan[1:]]
        server.settimeout(0.2)
        deadline = time.monotonic() + FEED_START_S
        while len(conns) < len(futures):
            try:
                conns.append(server.accept()[0])
            except TimeoutError:
                for f in futures:
                    if f.done():
                        f.result()   # its error
                        raise RuntimeError("a report task ended before it was fed")
                if time.monotonic() > deadline:   # its worker never came free: no hang
                    raise RuntimeError(f"{len(futures) - len(conns)} report task(s) did not start within "
                                       f"{FEED_START_S:g} s")
        for c in conns:
            c.settimeout(None)

        def sink(feed) -> None:
            segments = _segments(feed)
            for c in conns:
                for seg in segments:
                    c.sendall(seg)

        try:
            mine = run_shares(source, settings, [plan[0]], progress=progress, sink=sink)[0]
        except (BrokenPipeError, ConnectionError):
            for f in futures:
                f.result()   # the task's own error, if one ended early
            raise
        return [mine, *(f.result() for f in futures)]
    finally:
        for c in conns:
            c.close()
        server.close()
        shutil.rmtree(folder, ignore_errors=True)


def parallel_report(source: LogSource, settings: dict, tasks, *, log_path: str, method: str = "slope",
                    n_tasks: int | None = None, progress: bool | None = None, drawn: dict | None = None,
                    threads: int | None = None) -> dict:
    """The report of ``source`` from tasks run on ``tasks`` (a fusion.cluster task map:
    processes or Dask); the same dict as fusion.report.build_report on the whole
    stream. ``n_tasks``: how many (default one per worker). ``drawn``: a dict that
    gets the futures of the plots drawn from the series alone, started on the workers
    before the subsets are fitted here (fusion.report.start_plots; for write_report).
    ``threads``: the stream read once in this process and its shares updated on that
    many threads, the pool's processes then drawing the plots. Default, and what
    ``hil report --workers`` does: on a local pool with a worker per task, the first
    task reads the log here, shows the progress line and feeds the others its pieces
    (nothing decoded twice, no GIL shared); on Dask (or more tasks than workers) the
    tasks run on ``tasks``, each reading the log (docs/allan.md, "Two cores and Dask")."""
    from hil.progress import Progress

    from fusion.report import assemble_report, axis_builders, start_plots

    meta = {k: settings[k] for k in ("array", "channels", "rate", "total_rows", "has_reference", "settle_ns",
                                     "fused_method", "fused_axes", "draws", "seed") if k in settings}
    empty = axis_builders(**meta, parts={})
    columns = {axis: len(b.channels) for axis, (_i, b) in empty.items()}
    plans = {axis: b.plan for axis, (_i, b) in empty.items()}
    fused_axes = [axis for axis in columns if settings.get("fused_method") and axis in (settings["fused_axes"] or [])]
    # on threads, more shares than threads: whichever thread is free takes the next
    n = n_tasks or (THREAD_SHARES * threads if threads else tasks.workers)
    fed = not threads and can_feed(tasks, n)
    plan = plan_tasks(columns, plans, fused_axes, n, reader=READ_COST * sum(columns.values()) if fed else 0.0)
    if threads:   # one read of the log here, the shares updated on threads
        # the pool's processes are forked after the threads have ended (start_plots):
        # forked before, every page this process then wrote was copied on write
        results = run_shares(source, settings, plan, threads, progress=progress)
    elif fed:   # the first task reads the log here and feeds the others; its progress line is the report's
        results = _fed_report(source, settings, plan, tasks, progress)
    elif tasks.local:   # the first task runs here (fusion.cluster): its progress line is the report's
        jobs = [(source, settings, parts, progress if i == 0 else False) for i, parts in enumerate(plan)]
        results = tasks.map(_call, jobs)
    else:
        bar = Progress(len(plan), f"report {source.array}", " tasks", enabled=progress)
        try:
            results = tasks.map(_call, [(source, settings, parts) for parts in plan], done=lambda: bar.update(1))
        finally:
            bar.close()
    parts = {axis: [r[axis] for r in results if axis in r] for axis in columns}
    def plots(report: dict):
        if not hasattr(tasks, "shared"):   # both now; the fits take the other workers
            drawn.update(start_plots(report, tasks))
            return len(drawn), None
        # on a local pool: the time series now, the fits shared by the pool and this
        # process, the Allan plot behind them on the pool (the improvement plot,
        # drawn here, waits for the fits)
        drawn.update(start_plots(report, tasks, keys=("timeseries_png",)))
        return 1, lambda: drawn.update(start_plots(report, tasks, keys=("allan_png",)))

    try:
        return assemble_report(empty, parts, log_path, method=method, tasks=tasks,
                               before_fits=None if drawn is None else plots)
    finally:
        for _i, b in empty.values():
            b.close()
