"""`hil export --format ros2-imu` against the plain rosbags-writer way, side by side.

A 16-gyro x 3-axis array at 1 kHz (realistic int16-count values) is logged,
then exported as a rosbag2 of sensor_msgs/msg/Imu (one message per device
sample) two ways in this process:

* ours: replay.ros2_export.export_ros2_imu (block-wise numpy records);
* rosbags: the way a converter is usually written, reading the log with
  LogReader and, per sample, building the message objects, serialize_cdr and
  Writer.write (rosbags 0.11, MCAP storage); run on the first ``--peer-seconds``.

Prints messages (= device samples) per second for both, their ratio, and the
load average beside them (the rates are of a shared machine; the ratio, of one
process, is what compares; each side is timed ``--repeat`` times and its best
run kept, as timeit does). Our side is also given per CPU second of this process
(the rate one whole core gives when the machine is shared). ``--compression`` lists the chunk compressions our
export is run with (lz4 is its default; the rosbags writer's MCAP storage
writes zstd chunks).

    .venv/bin/python benchmarks/bench_export.py [--seconds 30] [--peer-seconds 2] [--compression lz4,zstd,none] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.log import LogWriter  # noqa: E402
from replay.reader import LogReader  # noqa: E402
from replay.ros2_export import export_ros2_imu  # noqa: E402

DEVICES = 16
RATE = 1000


def make_log(path: Path, seconds: int) -> int:
    rng = np.random.default_rng(0)
    names = [f"g{i:02d}.{a}" for i in range(DEVICES) for a in "xyz"]
    sens = np.deg2rad(250.0 / 32768.0)
    n = RATE
    with LogWriter(path, autoflush=False) as w:
        for s in range(seconds):
            t = 1_700_000_000_000_000_000 + (s * n + np.arange(n, dtype=np.int64)) * (1_000_000_000 // RATE)
            raw = np.clip(rng.normal(0, 40, size=(n, len(names))), -32768, 32767).astype(np.int32)
            w.write_samples("bench", names, t, raw * sens, raw=raw, seq=s * n + np.arange(n))
    return seconds * n * DEVICES


def rosbags_way(log: Path, out: Path, seconds: float) -> tuple[int, float]:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    imu_t = "sensor_msgs/msg/Imu"
    Imu, Header = ts.types[imu_t], ts.types["std_msgs/msg/Header"]
    Time, V3, Q = ts.types["builtin_interfaces/msg/Time"], ts.types["geometry_msgs/msg/Vector3"], \
        ts.types["geometry_msgs/msg/Quaternion"]
    no = np.zeros(9)
    no[0] = -1.0
    unknown = np.zeros(9)
    q, zero = Q(x=0.0, y=0.0, z=0.0, w=1.0), V3(x=0.0, y=0.0, z=0.0)
    count = 0
    t0 = time.perf_counter()
    with LogReader(log) as r, Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(f"/imu/bench/g{i:02d}", imu_t, typestore=ts) for i in range(DEVICES)]
        t_end = None
        for b in r.blocks("bench"):
            t_end = int(b.t_ns[0]) + int(seconds * 1e9) if t_end is None else t_end
            if b.t_ns[0] >= t_end:
                break
            for k in range(b.n):
                s = int(b.t_ns[k])
                hdr = Time(sec=s // 1_000_000_000, nanosec=s % 1_000_000_000)
                row = b.values[k]
                for d in range(DEVICES):
                    m = Imu(header=Header(stamp=hdr, frame_id=f"g{d:02d}"), orientation=q,
                            orientation_covariance=no, angular_velocity=V3(x=row[3 * d], y=row[3 * d + 1],
                                                                          z=row[3 * d + 2]),
                            angular_velocity_covariance=unknown, linear_acceleration=zero,
                            linear_acceleration_covariance=no)
                    w.write(conns[d], s, ts.serialize_cdr(m, imu_t))
                    count += 1
    return count, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=int, default=30, help="log length for our export (s)")
    ap.add_argument("--peer-seconds", type=float, default=2.0, help="log time the rosbags way converts (s)")
    ap.add_argument("--compression", default="lz4,zstd", help="our export's chunk compressions, comma-separated")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each side; the best is kept (as timeit does)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_export_"))
    try:
        log = tmp / "run.mcap"
        total = make_log(log, args.seconds)
        export_ros2_imu(log, tmp / "warm", devices=["g00"])  # numba compile / cache load outside the timing
        ours = {}
        for comp in args.compression.split(","):
            out = tmp / f"ours_{comp}"
            best = cpu = None
            for _ in range(args.repeat):
                t0, c0 = time.perf_counter(), time.process_time()
                res = export_ros2_imu(log, out, compression=comp)
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
                assert res["messages"] == total
                size = sum(p.stat().st_size for p in out.iterdir())
                shutil.rmtree(out)
                best = dt if best is None else min(best, dt)
                cpu = dc if cpu is None else min(cpu, dc)
            ours[comp] = (total / best, best, size, total / cpu)
        peer_s = None
        for _ in range(args.repeat):
            n_peer, dt = rosbags_way(log, tmp / "peer", args.peer_seconds)
            shutil.rmtree(tmp / "peer")
            peer_s = dt if peer_s is None else min(peer_s, dt)
        peer = n_peer / peer_s
        load = os.getloadavg()
        print(f"array: {DEVICES} gyros x 3 axes at {RATE} Hz, {args.seconds} s = {total} device samples; "
              f"best of {args.repeat} runs each")
        print(f"load average (1/5/15 min): {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
        for comp, (rate, dt, size, per_cpu) in ours.items():
            print(f"ours    (export_ros2_imu, {comp:4s}):      {rate / 1e6:8.3f} M messages/s "
                  f"({total} in {dt:.2f} s, {size / 1e6:.1f} MB bag; {per_cpu / 1e6:.3f} M per CPU second)")
        print(f"rosbags (per-sample serialize+write): {peer / 1e6:8.3f} M messages/s "
              f"({n_peer} in {peer_s:.2f} s)")
        for comp, (rate, *_) in ours.items():
            print(f"ratio ours ({comp})/rosbags: {rate / peer:.1f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
