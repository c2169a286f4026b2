"""Re-write a log through sinks: everything of the input, plus what the sinks add.

``rewrite(in_path, out_path, sinks)`` copies the sample blocks, truth, events,
metadata and attachments of a log into a new one, handing every sample block
to each sink (hil.protocols.Sink: ``process(block) -> [EstimateBlock]``, then
``flush()``) and logging what they return — the recorder's own loop
(hil.recorder.Pipeline). ``hil fuse`` is this with a fusion sink. Memory stays
bounded: blocks are streamed.
"""

from __future__ import annotations

import heapq

from hil.log import LogWriter, metadata_kind
from hil.paths import distinct_output
from hil.recorder import Pipeline
from replay.ros2_import import open_log


def rewrite(in_path, out_path, sinks=(), *, drop_methods=(), topics=(), stamp: str = "header",
            as_array: str | None = None, drop_events=()) -> dict:
    """Copy ``in_path`` to ``out_path`` through ``sinks``; returns counts.

    Estimates already in the log are kept, except those of ``drop_methods``
    (the methods the sinks compute again), and events of the kinds in
    ``drop_events`` (the decisions the sinks take again). ``in_path`` may be a ROS 2 IMU bag
    (``topics``/``stamp``/``as_array``: replay.ros2_import.open_log)."""
    distinct_output(in_path, out_path)
    truth = 0
    with open_log(in_path, topics, stamp=stamp, as_array=as_array) as r:
        meta = {name: md for name, md in r.metadata() if metadata_kind(name) not in ("device", "gyrobench")}
        atts = [(a["name"], a["data"], a["media_type"]) for a in r.attachments()]
        with LogWriter(out_path, devices=r.devices(), metadata=meta, attachments=atts, wall_clock=False) as w:
            loop = Pipeline(w, sinks)

            def copy(item) -> None:
                nonlocal truth
                kind, x = item[1], item[2]
                if kind == 0:
                    w.write_truth(x.t_ns, x.values, axes=x.axes, recv_ns=x.recv_ns)
                    truth += x.n
                elif kind == 1:
                    loop.write((), (x,))
                else:
                    w.write_estimate_block(x)

            # truth, events and kept estimates go in beside the blocks of the same time,
            # so the new log is written in log-time order (docs/log-format.md)
            others = heapq.merge(((int(tb.t_ns[0]), 0, tb) for tb in r.truth()),
                                 ((ev.t_ns, 1, ev) for ev in r.events() if ev.kind not in drop_events),
                                 ((int(eb.t_ns[0]), 2, eb) for eb in r.estimates()
                                  if eb.method not in drop_methods), key=lambda x: (x[0], x[1]))
            nxt = next(others, None)
            info = [(a, len(r.array_channels(a))) for a in r.arrays()]
            for block in r.blocks():
                while nxt is not None and nxt[0] <= block.t_ns[-1]:
                    copy(nxt)
                    nxt = next(others, None)
                loop.write((block,))
            while nxt is not None:
                copy(nxt)
                nxt = next(others, None)
            loop.flush()
    return {"blocks": loop.blocks, "samples": sum(loop.samples.values()), "truth": truth,
            "events": loop.events, "estimates": loop.estimates, "arrays": dict(info)}
