"""Log write/read throughput and our CDR encoder against mcap_ros2's serializer.

A 64-chip x 3-axis array (192 channels) at 8 kHz ODR, delivered in 10 ms
blocks (80 rows) like a FIFO driver does: values are raw int16 counts times
a sensitivity (what a real chip gives, so compression is realistic), plus
raw counts, status and sequence numbers.

    .venv/bin/python benchmarks/bench_log.py [--seconds 5]

Prints sustained write and streaming read rates in channel-samples/s (one
core), and encode/decode rates of our numpy CDR code vs mcap_ros2 (same
message, same process), with the ratio.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.block import SampleBlock  # noqa: E402
from hil.cdr import (SAMPLE_BLOCK_MSG, SAMPLE_BLOCK_TYPE, SampleDecoder,  # noqa: E402
                     encode_sample_block)
from hil.log import LogWriter  # noqa: E402
from replay.reader import iter_blocks  # noqa: E402

CHANNELS = 192
ODR = 8000
BLOCK = 80


def make_second(rng) -> list[tuple]:
    """One second of blocks (time offsets added later)."""
    names = tuple(f"g{i // 3:02d}.{'xyz'[i % 3]}" for i in range(CHANNELS))
    out = []
    sens = np.float64(np.deg2rad(250.0 / 32768.0))
    for k in range(ODR // BLOCK):
        raw = np.clip(rng.normal(0, 40, size=(BLOCK, CHANNELS)), -32768, 32767).astype(np.int32)
        out.append((names, raw.astype(np.float64) * sens, raw))
    return out


def bench_write(path: str, seconds: int, second) -> float:
    dt = 1_000_000_000 // ODR
    status = np.zeros((BLOCK, CHANNELS), np.uint8)
    t_base = 1_700_000_000_000_000_000
    idx = np.arange(BLOCK, dtype=np.int64)
    t0 = time.perf_counter()
    with LogWriter(path, autoflush=False) as w:
        seq = 0
        for s in range(seconds):
            for names, vals, raw in second:
                t = t_base + (seq + idx) * dt
                w.write_block(SampleBlock("bench", names, t, vals, raw, status, seq + idx, int(t[-1])))
                seq += BLOCK
    el = time.perf_counter() - t0
    return seconds * ODR * CHANNELS / el


def bench_read(path: str) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = 0
    acc = 0.0
    for b in iter_blocks(path):
        n += b.values.size
        acc += float(b.values.sum())          # touch every value
    el = time.perf_counter() - t0
    return n / el, n


def bench_cdr(second) -> None:
    from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
    names, vals, raw = second[0]
    t = 1_700_000_000_000_000_000 + np.arange(BLOCK, dtype=np.int64) * 125_000
    blk = SampleBlock("bench", names, t, vals, raw, np.zeros_like(raw, np.uint8),
                      np.arange(BLOCK, dtype=np.int64), 0)
    msg = {"header": {"stamp": {"sec": int(t[0] // 10**9), "nanosec": int(t[0] % 10**9)},
                      "frame_id": "bench"},
           "array": "bench", "channels": list(names), "units": "rad/s", "n_samples": BLOCK,
           "n_channels": CHANNELS, "t_ns": t.tolist(), "values": vals.ravel().tolist(),
           "raw": raw.ravel().tolist(), "status": [0] * (BLOCK * CHANNELS), "seq": list(range(BLOCK))}
    enc = serialize_dynamic(SAMPLE_BLOCK_TYPE, SAMPLE_BLOCK_MSG)[SAMPLE_BLOCK_TYPE]
    dec = generate_dynamic(SAMPLE_BLOCK_TYPE, SAMPLE_BLOCK_MSG)[SAMPLE_BLOCK_TYPE]
    ours = encode_sample_block(blk)
    theirs = bytes(enc(msg))
    assert ours == theirs, "encoders disagree"

    def rate(fn, min_time=0.5):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            el = time.perf_counter() - t0
            if el >= min_time and n >= 3:
                return n / el

    e_ours = rate(lambda: encode_sample_block(blk))
    e_ref = rate(lambda: enc(msg), 1.0)
    samples = SampleDecoder()   # a reader's decoder: the header is known after the first message
    d_ours = rate(lambda: samples.decode(ours).values.sum())
    d_ref = rate(lambda: dec(theirs), 1.0)
    cs = BLOCK * CHANNELS
    print(f"CDR encode, one 80x192 SampleBlock ({len(ours)} bytes): ours {e_ours:,.0f} msg/s "
          f"({e_ours * cs / 1e6:,.1f} M ch-samples/s), mcap_ros2 {e_ref:,.1f} msg/s "
          f"({e_ref * cs / 1e6:,.3f} M) -> ratio {e_ours / e_ref:,.0f}x")
    print(f"CDR decode: ours {d_ours:,.0f} msg/s, mcap_ros2 {d_ref:,.1f} msg/s "
          f"-> ratio {d_ours / d_ref:,.0f}x")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=int, default=5, help="seconds of 192 ch x 8 kHz data")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    second = make_second(rng)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "bench.mcap")
        w = bench_write(path, args.seconds, second)
        size = os.path.getsize(path)
        r, n = bench_read(path)
    total = args.seconds * ODR * CHANNELS
    print(f"write: {total:,} channel-samples ({args.seconds} s of {CHANNELS} ch x {ODR} Hz, "
          f"{BLOCK}-row blocks), {size / 1e6:.1f} MB: {w / 1e6:.1f} M ch-samples/s "
          f"(target >= 2) = {w / (ODR * CHANNELS):.1f}x real time")
    print(f"read (streaming, every value touched): {n:,} channel-samples: "
          f"{r / 1e6:.1f} M ch-samples/s (target >= 10)")
    bench_cdr(second)
    ok = w >= 2e6 and r >= 10e6
    print("PASS" if ok else "FAIL")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
