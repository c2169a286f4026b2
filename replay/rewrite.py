"""Re-write a log through sinks: everything of the input, plus what the sinks add.

``rewrite(in_path, out_path, sinks)`` copies the sample blocks, truth, events,
metadata and attachments of a log into a new one, handing every sample block
to each sink (``process(block) -> [EstimateBlock]``, then ``flush()``) and
logging what they return. ``hil fuse`` is this with a fusion sink. Memory
stays bounded: blocks are streamed.
"""

from __future__ import annotations

from hil.log import LogWriter


def rewrite(in_path, out_path, sinks=(), *, drop_methods=(), topics=(), stamp: str = "header",
            as_array: str | None = None, drop_events=()) -> dict:
    """Copy ``in_path`` to ``out_path`` through ``sinks``; returns counts.

    Estimates already in the log are kept, except those of ``drop_methods``
    (the methods the sinks compute again), and events of the kinds in
    ``drop_events`` (the decisions the sinks take again). ``in_path`` may be a ROS 2 IMU bag
    (``topics``/``stamp``/``as_array``: replay.ros2_import.open_log)."""
    from hil.paths import distinct_output
    from replay.ros2_import import open_log

    distinct_output(in_path, out_path)
    counts = {"blocks": 0, "samples": 0, "truth": 0, "events": 0, "estimates": 0}
    with open_log(in_path, topics, stamp=stamp, as_array=as_array) as r:
        meta = {name: md for name, md in r.metadata() if name not in ("device", "gyrobench")}
        atts = [(a["name"], a["data"], a["media_type"]) for a in r.attachments()]
        with LogWriter(out_path, devices=r.devices(), metadata=meta, attachments=atts) as w:
            for tb in r.truth():
                w.write_truth(tb.t_ns, tb.values, axes=tb.axes, recv_ns=tb.recv_ns)
                counts["truth"] += tb.n
            for ev in r.events():
                if ev.kind in drop_events:
                    continue
                w.write_event(ev.t_ns, ev.kind, ev.text, level=ev.level, source=ev.source)
                counts["events"] += 1
            for eb in r.estimates():
                if eb.method not in drop_methods:
                    w.write_estimate_block(eb)
            info = [(a, len(r.array_channels(a))) for a in r.arrays()]
            for block in r.blocks():
                w.write_block(block)
                counts["blocks"] += 1
                counts["samples"] += block.n
                for sink in sinks:
                    for est in sink.process(block):
                        w.write_estimate_block(est)
                        counts["estimates"] += est.n
                    _sink_events(w, sink, counts)
            for sink in sinks:
                for est in getattr(sink, "flush", lambda: [])():
                    w.write_estimate_block(est)
                    counts["estimates"] += est.n
                _sink_events(w, sink, counts)
    counts["arrays"] = dict(info)
    return counts


def _sink_events(w: LogWriter, sink, counts: dict) -> None:
    """Events a sink decided on (fault exclusions of fusion) go to /events."""
    for ev in getattr(sink, "take_events", lambda: [])():
        w.write_event(ev.t_ns, ev.kind, ev.text, level=ev.level, source=ev.source)
        counts["events"] += 1
