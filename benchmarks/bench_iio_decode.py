"""IIO buffer decoding: the numba kernel against numpy and a per-scan struct loop.

A buffer of inv_mpu6050 scans (gyro x, y, z as be:s16/16>>0 and the s64
timestamp, 16 bytes a scan; drivers/iio.py) is decoded three ways in one
process:

* ``decode_scans`` (drivers.iio): one numba kernel for any layout (endianness,
  sign, bits, shift, repeat);
* numpy: a structured dtype with the elements' offsets, then ``>> shift``,
  mask and sign extension per column (what one writes for one known layout);
* struct: ``struct.iter_unpack`` scan by scan, then the same bit operations
  in Python (the per-sample way of tools/iio/iio_generic_buffer.c).

All three must give the same int64 array. Prints scans/s of each and the
ratios; the kernel is warmed up first (compile time excluded).

    .venv/bin/python benchmarks/bench_iio_decode.py [--scans 1000000]
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from drivers.emulated_iio import PARTS, encode_scans  # noqa: E402
from drivers.iio import ScanElement, decode_scans, parse_type, scan_layout  # noqa: E402


def mpu6050_layout():
    els = [ScanElement(n, i, parse_type(t)) for n, i, t in PARTS["mpu6050"].elements
           if n.startswith("in_anglvel") or n == "in_timestamp"]
    return scan_layout(els)


def numpy_decode(data: bytes, layout) -> np.ndarray:
    fields = {"names": [], "formats": [], "offsets": [], "itemsize": layout.scan_bytes}
    for e, off in zip(layout.elements, layout.offsets):
        t = e.type
        fields["names"].append(e.name)
        fields["formats"].append(f"{'>' if t.big_endian else '<'}u{t.storagebits // 8}")
        fields["offsets"].append(off)
    rec = np.frombuffer(data, np.dtype(fields))
    out = np.empty((rec.shape[0], len(layout.elements)), np.int64)
    for j, e in enumerate(layout.elements):
        t = e.type
        w = rec[e.name].astype(np.uint64) >> np.uint64(t.shift)
        if t.bits < 64:
            w &= np.uint64((1 << t.bits) - 1)
            v = w.astype(np.int64)
            if t.signed:
                v -= (v >> (t.bits - 1)) << t.bits
        else:
            v = w.astype(np.int64)
        out[:, j] = v
    return out


def struct_decode(data: bytes, layout) -> np.ndarray:
    # one struct per element: its storage word in its byte order
    per = [struct.Struct((">" if e.type.big_endian else "<")
                         + {1: "B", 2: "H", 4: "I", 8: "Q"}[e.type.storagebits // 8])
           for e in layout.elements]
    rows = []
    for s in range(len(data) // layout.scan_bytes):
        base = s * layout.scan_bytes
        row = []
        for e, off, st in zip(layout.elements, layout.offsets, per):
            t = e.type
            (w,) = st.unpack_from(data, base + off)
            w = (w >> t.shift) & ((1 << t.bits) - 1)
            if t.signed and w >> (t.bits - 1):
                w -= 1 << t.bits
            row.append(w)
        rows.append(row)
    return np.array(rows, np.int64)


def best_of(fn, repeat: int) -> tuple[float, np.ndarray]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=1_000_000, help="scans in the buffer")
    ap.add_argument("--struct-scans", type=int, default=100_000, help="scans for the struct loop")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs; the best is reported")
    args = ap.parse_args()

    lay = mpu6050_layout()
    rng = np.random.default_rng(0)
    vals = np.empty((args.scans, 4), np.int64)
    vals[:, :3] = rng.integers(-32768, 32768, (args.scans, 3))
    vals[:, 3] = 1_700_000_000_000_000_000 + np.arange(args.scans) * 1_000_000
    data = encode_scans(vals, lay)
    decode_scans(data[:lay.scan_bytes], lay)  # warm-up: compile / cache load

    t_k, out_k = best_of(lambda: decode_scans(data, lay), args.repeat)
    t_n, out_n = best_of(lambda: numpy_decode(data, lay), args.repeat)
    small = data[:args.struct_scans * lay.scan_bytes]
    t_s, out_s = best_of(lambda: struct_decode(small, lay), 1)
    if not (np.array_equal(out_k, vals) and np.array_equal(out_n, vals)
            and np.array_equal(out_s, vals[:args.struct_scans])):
        print("FAIL: the decoders disagree", file=sys.stderr)
        return 1
    rk, rn, rs = args.scans / t_k, args.scans / t_n, args.struct_scans / t_s
    print(f"buffer: {args.scans} inv_mpu6050 scans of {lay.scan_bytes} B "
          f"(gyro be:s16/16>>0 x3 + le:s64 timestamp), best of {args.repeat}")
    print(f"numba decode_scans : {rk / 1e6:8.2f} M scans/s")
    print(f"numpy structured   : {rn / 1e6:8.2f} M scans/s   kernel/numpy  = {rk / rn:6.2f}x")
    print(f"struct per scan    : {rs / 1e6:8.2f} M scans/s   kernel/struct = {rk / rs:6.1f}x "
          f"({args.struct_scans} scans)")
    print(f"a 64-channel bench at 1 kHz is 64 000 scans/s: the kernel decodes that "
          f"{rk / 64_000:.0f}x faster than it arrives")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
