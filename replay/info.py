"""``hil info RUN.mcap [--json]``: what a log holds (schema in docs/log-format.md).

One streaming pass over the samples (bounded memory): per array its channels
and their devices, sample counts per channel, sequence gaps (drops) and time
gaps; the truth and fused topics; events; metadata and attachments; whether
the file is finalized.

Gaps are counted in row order — the order the recorder wrote the blocks
(their MCAP message sequence numbers), not the order of their timestamps — so
a timestamp that went backwards shows as ``non_monotonic``, never as fake
drops. Beside the count made from the rows, each array carries the
recorder's own loss counters (the log's ``losses`` metadata) as
``recorder_losses``: for a serial array ``drops`` equals its ``rows_lost``.
"""

from __future__ import annotations

import numpy as np

from hil.block import Status
from hil.cdr import (ESTIMATE_BLOCK_TYPE, LOG_TYPE, RATE_BLOCK_TYPE, SAMPLE_BLOCK_TYPE,
                     SampleDecoder, decode_estimate_block, decode_event, decode_rate_block)
from hil.log import EVENTS_TOPIC, metadata_kind, sample_topic
from replay.reader import LogReader

#: Version of the ``hil info --json`` schema.
INFO_VERSION = 1
MAX_LISTED = 100  # gaps / events listed individually (all are counted)
REORDER = 256  # sample blocks held back at most to put them in row order


class _RowOrder:
    """Blocks of one topic back in write order (message sequence numbers) from a
    log-time-ordered stream; holds at most ``REORDER`` blocks (a damaged file
    with missing messages is then passed through in the order it comes)."""

    def __init__(self, sink) -> None:
        self.sink = sink
        self.next: int | None = None
        self.held: dict[int, object] = {}

    def add(self, seq: int, block) -> None:
        if self.next is None:
            self.next = seq
        self.held[seq] = block
        self._release()
        while len(self.held) > REORDER:
            self.next = min(self.held)
            self._release()

    def _release(self) -> None:
        while self.next in self.held:
            self.sink(self.held.pop(self.next))
            self.next += 1

    def close(self) -> None:
        for k in sorted(self.held):
            self.sink(self.held.pop(k))


def _device_for(channel: str, devices: list[dict]) -> str | None:
    for d in devices:
        chans = d.get("channels", "")
        if chans and channel in chans.split(","):
            return d.get("name")
    prefix = channel.split(".", 1)[0]
    for d in devices:
        if d.get("name") == prefix:
            return prefix
    return None


class _ArrayStats:
    def __init__(self, name: str, topic: str):
        self.name, self.topic = name, topic
        self.channels: tuple[str, ...] = ()
        self.units = ""
        self.blocks = 0
        self.rows = 0
        self.present = None
        self.flagged = None
        self.last_seq = None
        self.last_t = None
        self.period = None
        self.drops = 0
        self.gaps: list[dict] = []
        self.n_gaps = 0
        self.time_gaps = 0
        self.backwards = 0
        self.t_first = None
        self.recorder: dict | None = None

    def add(self, s) -> None:
        n = s.t_ns.shape[0]
        if n == 0:
            return
        if self.present is None:
            self.channels, self.units = s.channels, s.units
            self.present = np.zeros(len(s.channels), np.int64)
            self.flagged = np.zeros(len(s.channels), np.int64)
            self.t_first = int(s.t_ns[0])
        self.blocks += 1
        self.rows += n
        self.present += n - np.count_nonzero(s.status & Status.MISSING, axis=0)
        self.flagged += np.count_nonzero(s.status, axis=0)
        seq = s.seq if self.last_seq is None else np.concatenate(([self.last_seq], s.seq))
        t = s.t_ns if self.last_t is None else np.concatenate(([self.last_t], s.t_ns))
        dseq = np.diff(seq)
        dt = np.diff(t)
        if self.period is None and dt.size:
            pos = dt[dt > 0]
            if pos.size:
                self.period = float(np.median(pos))
        jumps = np.flatnonzero(dseq != 1)
        for i in jumps[: max(0, MAX_LISTED - len(self.gaps))].tolist():
            self.gaps.append({"t_ns": int(t[i + 1]), "seq_before": int(seq[i]),
                              "seq_after": int(seq[i + 1]), "missing": int(dseq[i] - 1)})
        self.n_gaps += int(jumps.size)
        self.drops += int(np.sum(np.clip(dseq[jumps] - 1, 0, None)))
        self.backwards += int(np.count_nonzero(dt <= 0))
        if self.period:
            self.time_gaps += int(np.count_nonzero(dt > 1.5 * self.period))
        self.last_seq, self.last_t = int(s.seq[-1]), int(s.t_ns[-1])

    def as_dict(self, devices: list[dict]) -> dict:
        chans = [{"name": c, "device": _device_for(c, devices),
                  "samples": int(self.present[i]) if self.present is not None else 0,
                  "flagged": int(self.flagged[i]) if self.flagged is not None else 0}
                 for i, c in enumerate(self.channels)]
        return {
            "name": self.name, "topic": self.topic, "units": self.units,
            "blocks": self.blocks, "rows": self.rows,
            "start_ns": self.t_first, "end_ns": self.last_t,
            "rate_hz": (1e9 / self.period) if self.period else None,
            "channels": chans,
            "drops": self.drops, "gap_count": self.n_gaps, "gaps": self.gaps,
            "time_gaps": self.time_gaps, "non_monotonic": self.backwards,
            "recorder_losses": self.recorder,
        }


def log_info(path, topics=(), *, stamp: str = "header", as_array: str | None = None) -> dict:
    """Describe a log as a dict (the ``hil info --json`` document); ``topics``/``stamp``/
    ``as_array``: for a ROS 2 IMU bag (replay.ros2_import.open_log)."""
    from replay.ros2_import import open_log

    with open_log(path, topics, stamp=stamp, as_array=as_array) as r:
        devices = r.devices()
        meta = r.metadata()
        atts = [{"name": a["name"], "media_type": a["media_type"], "bytes": len(a["data"])}
                for a in r.attachments()]
        arrays = {a: _ArrayStats(a, f"/gyro/{a}") for a in r.arrays()}
        order: dict[int, _RowOrder] = {}
        truth = {"blocks": 0, "samples": 0, "axes": []}
        fused: dict[str, dict] = {}
        events = {"count": 0, "by_kind": {}, "list": []}
        t_min = t_max = None
        messages = 0
        samples = SampleDecoder()
        for m in r.messages():
            messages += 1
            t_min = m.log_time if t_min is None else min(t_min, m.log_time)
            t_max = m.log_time if t_max is None else max(t_max, m.log_time)
            kind = m.schema_name
            if kind == SAMPLE_BLOCK_TYPE:
                s = r.decode(samples.decode, m)
                st = arrays.get(s.array) or arrays.setdefault(s.array, _ArrayStats(s.array, m.channel.topic))
                ro = order.get(m.channel.id)
                if ro is None:
                    ro = order[m.channel.id] = _RowOrder(st.add)
                ro.add(m.sequence, s)
                t_max = max(t_max, int(s.t_ns[-1])) if s.t_ns.size else t_max
            elif kind == RATE_BLOCK_TYPE:
                b = r.decode(decode_rate_block, m)
                truth["blocks"] += 1
                truth["samples"] += b.n
                truth["axes"] = list(b.axes)
            elif kind == ESTIMATE_BLOCK_TYPE:
                b = r.decode(decode_estimate_block, m)
                f = fused.setdefault(m.channel.topic, {"topic": m.channel.topic, "array": b.array,
                                                       "method": b.method, "axes": list(b.axes),
                                                       "blocks": 0, "samples": 0})
                f["blocks"] += 1
                f["samples"] += b.n
            elif kind == LOG_TYPE or m.channel.topic == EVENTS_TOPIC:
                ev = r.decode(decode_event, m)
                events["count"] += 1
                events["by_kind"][ev.kind] = events["by_kind"].get(ev.kind, 0) + 1
                if len(events["list"]) < MAX_LISTED:
                    events["list"].append({"t_ns": ev.t_ns, "kind": ev.kind, "level": ev.level,
                                           "source": ev.source, "text": ev.text})
        for ro in order.values():
            ro.close()
        for name, d in meta:
            if metadata_kind(name) == "losses" and d.get("array") in arrays:
                arrays[d["array"]].recorder = {k: int(v) for k, v in d.items()
                                               if k != "array" and v.lstrip("-").isdigit()}
        messages = getattr(r, "source_messages", None) or messages  # a ROS 2 bag: its Imu messages
        finalized = r.finalized
        reason = "" if finalized else r.not_finalized_reason
        truncated = r.truncated_at
    return {
        "version": INFO_VERSION,
        "path": str(path),
        "format_version": next((int(d.get("format_version", 0)) for n, d in meta if n == "gyrobench"), None),
        "finalized": finalized,
        "not_finalized_reason": reason or None,
        "truncated_at": truncated,
        "profile": r.profile,
        "library": r.library,
        "start_ns": t_min,
        "end_ns": t_max,
        "duration_s": ((t_max - t_min) / 1e9) if t_min is not None else 0.0,
        "messages": messages,
        "arrays": [a.as_dict(devices) for a in arrays.values()],
        "devices": devices,
        "truth": truth if truth["blocks"] else None,
        "fused": list(fused.values()),
        "events": events,
        "metadata": [{"name": n, "data": d} for n, d in meta if metadata_kind(n) not in ("device", "losses")],
        "attachments": atts,
    }


def log_outline(path, topics=(), *, stamp: str = "header", as_array: str | None = None) -> dict:
    """What a report needs to know before it streams a log: the ``arrays`` (name, topic,
    units, rows, rate_hz, channels), ``truth`` (None when the log has none) and ``fused``
    (topic, array, method, axes) entries of :func:`log_info`, with the same values.

    One pass over the sample messages reading only each block's header (its row
    count); the rate comes from the first blocks, the truth and estimate topics from
    their first message. A ROS 2 IMU bag is described by :func:`log_info`."""
    from replay.ros2_import import open_log

    with open_log(path, topics, stamp=stamp, as_array=as_array) as r:
        if not isinstance(r, LogReader):
            return log_info(path, topics, stamp=stamp, as_array=as_array)
        arrays: dict[str, dict] = {}
        last_t: dict[str, int] = {}
        topic_array = {sample_topic(a): a for a in r.arrays()}
        for m in r.messages(list(topic_array)):
            if m.schema_name != SAMPLE_BLOCK_TYPE:
                continue
            a = arrays.get(m.channel.topic)
            if a is not None and a["rate_hz"] is not None:
                if all(b["rate_hz"] is not None for b in arrays.values()) and len(arrays) == len(topic_array):
                    break
                continue
            # full decode until the sample period is known (as _ArrayStats finds it)
            s = r.decode(r.samples.decode, m)
            if s.t_ns.size == 0:
                continue
            if a is None:
                a = arrays[m.channel.topic] = {
                    "name": s.array, "topic": m.channel.topic, "units": s.units, "rows": 0,
                    "rate_hz": None, "channels": [{"name": c} for c in s.channels]}
            t = s.t_ns if m.channel.topic not in last_t else np.concatenate(([last_t[m.channel.topic]], s.t_ns))
            dt = np.diff(t)
            pos = dt[dt > 0]
            if pos.size:
                a["rate_hz"] = 1e9 / float(np.median(pos))
            last_t[m.channel.topic] = int(s.t_ns[-1])
        for topic, a in arrays.items():   # the rows from each block's header, in one pass per array
            a["rows"] = r.sample_rows(topic_array[topic])
        truth = None
        first = next(iter(r.truth()), None)
        if first is not None:
            truth = {"axes": list(first.axes)}
        for name, topic in ((a, t) for t, a in topic_array.items() if t not in arrays):
            arrays[topic] = {"name": name, "topic": topic, "units": "", "rows": 0, "rate_hz": None,
                             "channels": [{"name": c} for c in r.array_channels(name)]}
        # estimate topics in the order their first message comes in log time (as log_info lists them)
        todo = {c.topic for c in r.channels.values() if r.schema_name(c) == ESTIMATE_BLOCK_TYPE}
        fused = {}
        for m in (r.messages(sorted(todo)) if todo else ()):
            if m.schema_name != ESTIMATE_BLOCK_TYPE or m.channel.topic in fused:
                continue
            b = r.decode(decode_estimate_block, m)
            fused[m.channel.topic] = {"topic": m.channel.topic, "array": b.array, "method": b.method,
                                      "axes": list(b.axes)}
            if len(fused) == len(todo):
                break
    return {"version": INFO_VERSION, "path": str(path), "arrays": list(arrays.values()), "truth": truth,
            "fused": list(fused.values())}


def format_info(info: dict) -> str:
    """The human-readable text of ``hil info`` (without --json)."""
    lines = [f"{info['path']}: {'finalized' if info['finalized'] else 'NOT finalized (run hil recover)'}"
             f", {info['duration_s']:.3f} s, {info['messages']} messages"]
    for a in info["arrays"]:
        rate = f"{a['rate_hz']:.1f} Hz" if a["rate_hz"] else "? Hz"
        lines.append(f"  array {a['name']} ({a['topic']}): {len(a['channels'])} channels, {a['rows']} rows, "
                     f"{rate}, {a['units']}; drops {a['drops']} in {a['gap_count']} gaps, "
                     f"time gaps {a['time_gaps']}, non-monotonic {a['non_monotonic']}")
        if a.get("recorder_losses"):
            c = a["recorder_losses"]
            lines.append("    recorder losses: " + ", ".join(f"{k} {v}" for k, v in c.items()))
        for c in a["channels"]:
            dev = f" [{c['device']}]" if c["device"] else ""
            lines.append(f"    {c['name']}{dev}: {c['samples']} samples, {c['flagged']} flagged")
    if info["truth"]:
        lines.append(f"  truth: {info['truth']['samples']} samples, axes {','.join(info['truth']['axes'])}")
    for f in info["fused"]:
        lines.append(f"  fused {f['topic']}: {f['samples']} samples")
    ev = info["events"]
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(ev["by_kind"].items()))
    lines.append(f"  events: {ev['count']}" + (f" ({kinds})" if kinds else ""))
    for d in info["devices"]:
        lines.append("  device " + ", ".join(f"{k}={v}" for k, v in d.items()))
    for a in info["attachments"]:
        lines.append(f"  attachment {a['name']} ({a['media_type']}, {a['bytes']} bytes)")
    return "\n".join(lines)

