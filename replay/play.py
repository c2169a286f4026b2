"""``hil replay``: a log's sample blocks re-emitted in log-time order, paced or as fast as possible.

:func:`replay` is the whole command as a function: it reads a log (or a ROS 2
IMU bag, replay.ros2_import.open_log), optionally keeps one array, some
channels and a time window, paces the blocks at ``speed`` × real time, writes
them to a text stream as NDJSON/CSV (replay.stream) and hands them to a live
view, and returns what went through.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass

from hil.errors import BadInput
from replay.ros2_import import open_log
from replay.stream import SampleStream


@dataclass(frozen=True)
class ReplayResult:
    path: str
    blocks: int
    channel_samples: int
    log_seconds: float  # first to last sample time of the blocks replayed
    wall_seconds: float
    finalized: bool
    broken_pipe: bool = False  # the reader of the text stream went away

    def text(self, fmt: str | None = None) -> str:
        """The line ``hil replay`` prints (on stderr after streaming as ``fmt``)."""
        if fmt:
            return f"{self.path}: streamed {self.channel_samples} channel-samples in {self.blocks} blocks as {fmt}"
        rate = self.log_seconds / self.wall_seconds if self.wall_seconds > 0 else float("inf")
        return (f"{self.path}: replayed {self.blocks} blocks, {self.channel_samples} channel-samples, "
                f"{self.log_seconds:.3f} s of log in {self.wall_seconds:.3f} s ({rate:.1f}× real time)")

    def summary(self) -> dict:
        return {"version": 1, "path": self.path, "blocks": self.blocks, "channel_samples": self.channel_samples,
                "log_seconds": self.log_seconds, "wall_seconds": self.wall_seconds, "finalized": self.finalized}


def replay(path, *, array: str | None = None, channels=None, t_from: float | None = None,
           t_to: float | None = None, speed: float | None = 1.0, fmt: str | None = None, out=None,
           view=None, live_wait: float | None = None, topics=(), stamp: str = "header",
           as_array: str | None = None) -> ReplayResult:
    """Replay ``path``'s blocks.

    ``t_from``/``t_to``: seconds after the first message; ``speed=None``: no
    pacing; ``fmt`` ("ndjson" or "csv"): write every sample to ``out`` (default
    stdout); ``view``: a live view (fusion.live.LiveView: ``announce``,
    ``wait_for_client``, ``tee``, ``close``) that also gets the events, closed
    at the end."""
    if t_from is not None and t_to is not None and t_to <= t_from:
        raise BadInput(f"--to {t_to:g} s must be after --from {t_from:g} s")
    try:
        with open_log(path, topics, stamp=stamp, as_array=as_array) as r:
            blocks, samples, span, broken, wall = _play(r, path, array, channels, t_from, t_to, speed, fmt, out,
                                                        view, live_wait)
            finalized = r.finalized
    finally:
        if view is not None:
            view.close()
    log_s = (span[1] - span[0]) / 1e9 if blocks else 0.0
    return ReplayResult(str(path), blocks, samples, log_s, wall, finalized, broken)


def _play(r, path, array, channels, t_from, t_to, speed, fmt, out, view, live_wait):
    first = next(iter(r.messages()), None)
    if first is None:
        raise BadInput(f"{path}: no messages")
    t0 = None if t_from is None else first.log_time + int(round(t_from * 1e9))
    t1 = None if t_to is None else first.log_time + int(round(t_to * 1e9))
    chans = [c.strip() for c in channels.split(",")] if isinstance(channels, str) else channels
    stream = None
    if fmt:
        if fmt == "csv" and array is None and len(r.arrays()) > 1:
            raise BadInput(f"{path}: --format csv streams one array; name one with --array "
                           f"({', '.join(r.arrays())})")
        stream = SampleStream(out if out is not None else sys.stdout, fmt)
    if view is not None:
        view.announce([array] if array else r.arrays())
        if live_wait:
            view.wait_for_client(live_wait)
    blocks = samples = 0
    span = [None, None]
    broken = False
    wall = time.monotonic()
    it = r.blocks(array, chans, t0, t1, speed=speed)
    if view is not None:
        it = view.tee(it, r.events(t0, t1))
    for b in it:
        if stream is not None:
            try:
                stream.write(b)
            except BrokenPipeError:  # the reader of the pipe is gone (e.g. `| head`)
                os.dup2(os.open(os.devnull, os.O_WRONLY), stream.out.fileno())
                broken = True
                break
        blocks += 1
        samples += b.n * len(b.channels)
        span[0] = int(b.t_ns[0]) if span[0] is None else span[0]
        span[1] = int(b.t_ns[-1])
    return blocks, samples, span, broken, time.monotonic() - wall


__all__ = ["ReplayResult", "replay"]
