"""``hil report --workers N`` and ``--dask ADDR|local``: one report as independent tasks.

A task is (the log, a :class:`fusion.report.ReportPart` per axis): it opens the
log itself, reads it from the start and streams every block through builders
that accumulate only its part's series (channels, the average, the fused output,
k-subsets). Its result is small: the part's finished series, its channels' block
sums for noise identification, its subsets' accumulators. The parent assembles
them with :func:`fusion.report.assemble_report`, the same function the one-process
report ends with; every accumulator sees the same samples in the same pieces as
there, so the report has the same bits for any number of tasks and any executor.

The log path must name the same file on every worker (a shared or copied
folder); a worker that cannot open it fails the report with one line naming the
path and the worker's host (docs/allan.md, "Two cores and Dask").

Tasks are made by :func:`plan_tasks`: the series dealt out by an estimate of
their cost, the heaviest first, each to the lightest task so far.
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.errors import BadInput

#: Relative cost per row of a series (measured on 64 ch × 10 min, docs/allan.md):
#: an Allan accumulator, and per channel averaged (a subset's or the average's mean).
SERIES_COST = 1.0
COLUMN_COST = 0.02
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


def plan_tasks(columns: dict, plans: dict, fused_axes, tasks: int) -> list[dict]:
    """Up to ``tasks`` tasks, each {axis: ReportPart}, covering every series once:
    ``columns`` {axis: channels}, ``plans`` {axis: subset plan}, ``fused_axes``: the
    axes with a fused series."""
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
    return [p for p in out if p]


def run_task(source: LogSource, settings: dict, parts: dict, progress: bool | None = False) -> dict:
    """One task: {axis: part result} of ``parts`` from the log (``settings``: the
    keyword arguments of fusion.report.build_report but the stream; ``progress``: its
    progress line on stderr)."""
    return run_shares(source, settings, [parts], progress=progress)[0]


def run_shares(source: LogSource, settings: dict, shares: list, threads: int = 1,
               progress: bool | None = False) -> list:
    """The parts ``shares`` ([{axis: ReportPart}]) from one read of the log, updated
    side by side on ``threads`` threads (fusion.report.build_shares): [{axis: part result}]."""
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
                            progress=progress, **kw)


def _call(job):
    return run_task(*job)


def parallel_report(source: LogSource, settings: dict, tasks, *, log_path: str, method: str = "slope",
                    n_tasks: int | None = None, progress: bool | None = None, drawn: dict | None = None,
                    threads: int | None = None) -> dict:
    """The report of ``source`` from tasks run on ``tasks`` (a fusion.cluster task map:
    processes or Dask); the same dict as fusion.report.build_report on the whole
    stream. ``n_tasks``: how many (default one per worker). ``drawn``: a dict that
    gets the futures of the plots drawn from the series alone, started on the workers
    before the subsets are fitted here (fusion.report.start_plots; for write_report).
    ``threads``: the stream read once in this process and its shares updated on that
    many threads (nothing decoded twice), the pool's processes then drawing the
    plots. Default, and what ``hil report --workers`` does: the tasks run on ``tasks``,
    each reading the log; on a local pool the first runs in this process and shows
    the progress line (docs/allan.md, "Two cores and Dask")."""
    from hil.progress import Progress

    from fusion.report import assemble_report, axis_builders, start_plots

    meta = {k: settings[k] for k in ("array", "channels", "rate", "total_rows", "has_reference", "settle_ns",
                                     "fused_method", "fused_axes", "draws", "seed") if k in settings}
    empty = axis_builders(**meta, parts={})
    columns = {axis: len(b.channels) for axis, (_i, b) in empty.items()}
    plans = {axis: b.plan for axis, (_i, b) in empty.items()}
    fused_axes = [axis for axis in columns if settings.get("fused_method") and axis in (settings["fused_axes"] or [])]
    # on threads, more shares than threads: whichever thread is free takes the next
    plan = plan_tasks(columns, plans, fused_axes, n_tasks or (THREAD_SHARES * threads if threads else tasks.workers))
    if threads:   # one read of the log here, the shares updated on threads
        # the pool's processes are forked after the threads have ended (start_plots):
        # forked before, every page this process then wrote was copied on write
        results = run_shares(source, settings, plan, threads, progress=progress)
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
    def plots(report: dict) -> int:
        drawn.update(start_plots(report, tasks))
        return len(drawn)

    try:
        return assemble_report(empty, parts, log_path, method=method, tasks=tasks,
                               before_fits=None if drawn is None else plots)
    finally:
        for _i, b in empty.values():
            b.close()
