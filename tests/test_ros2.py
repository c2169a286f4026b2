"""ROS 2 IMU bags both ways: `hil export --format ros2-imu`, standard bags in, replay streams.

Independent references: rosbags (reader, writer, Jazzy type store, RIHS01 hash),
pymcap-cli doctor, Foxglove's own parsers run by node, allantools-free noise
truth (the white noise the test draws itself).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from cli import main
from hil.block import Status
from hil.log import LogWriter

rosbags = pytest.importorskip("rosbags")
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import Reader, StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

JAZZY = get_typestore(Stores.ROS2_JAZZY)
IMU = "sensor_msgs/msg/Imu"


def run_cli(args, capsys=None):
    try:
        main([str(a) for a in args])
    except SystemExit as e:
        return e.code
    return 0


# ---------------------------------------------------------------------------
# A gyrobench log with the cases the export must handle
# ---------------------------------------------------------------------------

RATE = 200.0
N_ROWS = 1000


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """Three 3-axis devices, one z-only device, a MISSING sample, fused estimates."""
    d = tmp_path_factory.mktemp("ros2src")
    rng = np.random.default_rng(7)
    t = 1_700_000_000_000_000_000 + np.arange(N_ROWS, dtype=np.int64) * int(1e9 / RATE) + 123
    chans = [f"g{i:02d}.{a}" for i in range(3) for a in "xyz"] + ["g03.z"]
    v = rng.standard_normal((N_ROWS, len(chans))) * 1e-3 + 0.01
    status = np.zeros(v.shape, np.uint8)
    status[10, 0:3] = Status.MISSING          # g00 has no sample at row 10
    v[10, 0:3] = np.nan
    status[20, 4] = Status.MISSING            # g01.y missing at row 20 (x, z present)
    v[20, 4] = np.nan
    est = rng.standard_normal((N_ROWS, 3)) * 1e-4
    var = np.abs(rng.standard_normal((N_ROWS, 3))) * 1e-8
    path = d / "run.mcap"
    with LogWriter(path, autoflush=False) as w:
        w.write_samples("board", chans, t, v, status=status, seq=np.arange(N_ROWS))
        w.write_estimates("board", "ratekf", t[5:], est[5:], var[5:], axes=("x", "y", "z"))
    return {"path": path, "t": t, "v": v, "chans": chans, "est": est, "var": var, "dir": d}


@pytest.fixture(scope="module")
def bag(source):
    out = source["dir"] / "bag"
    rc = run_cli(["export", source["path"], "--format", "ros2-imu", "-o", out, "--average",
                  "--fused", "ratekf"])
    assert rc == 0
    return out


def _bits(a):
    return np.asarray(a, np.float64).view(np.int64)


def _read_all(bag_dir):
    """topic -> (log times, stamps, angular velocity[n,3], cov av[n,9], ori cov0, lin cov0, frames)."""
    out = {}
    with Reader(bag_dir) as r:
        for conn, stamp, raw in r.messages():
            m = JAZZY.deserialize_cdr(raw, conn.msgtype)
            rec = out.setdefault(conn.topic, ([], [], [], [], [], [], set()))
            rec[0].append(stamp)
            rec[1].append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
            av = m.angular_velocity
            rec[2].append((av.x, av.y, av.z))
            rec[3].append(np.array(m.angular_velocity_covariance))
            rec[4].append(m.orientation_covariance[0])
            rec[5].append(m.linear_acceleration_covariance[0])
            rec[6].add(m.header.frame_id)
    return {k: (np.array(a), np.array(b), np.array(c, np.float64), np.array(d), np.array(e), np.array(f), g)
            for k, (a, b, c, d, e, f, g) in out.items()}


def test_export_read_by_rosbags(source, bag):
    t, v = source["t"], source["v"]
    msgs = _read_all(bag)
    assert set(msgs) == {"/imu/board/g00", "/imu/board/g01", "/imu/board/g02", "/imu/board/g03",
                         "/imu/board/average", "/imu/board/fused_ratekf"}
    for dev in range(4):
        lt, st, av, cov, ocov, lcov, frames = msgs[f"/imu/board/g{dev:02d}"]
        cols = [source["chans"].index(f"g{dev:02d}.{a}") if f"g{dev:02d}.{a}" in source["chans"] else None
                for a in "xyz"]
        expect = np.full((N_ROWS, 3), np.nan)
        for k, c in enumerate(cols):
            if c is not None:
                expect[:, k] = v[:, c]
        present = ~np.all(np.isnan(expect), axis=1)
        # one message per sample that exists; stamps = sample times
        assert lt.size == int(present.sum()) == (N_ROWS - 1 if dev == 0 else N_ROWS)
        assert np.array_equal(lt, t[present]) and np.array_equal(st, t[present])
        # bit-exact rad/s, NaN where an axis is not measured or a sample is missing
        assert np.array_equal(_bits(av), _bits(expect[present]))
        assert frames == {f"g{dev:02d}"}
        assert np.all(ocov == -1.0) and np.all(lcov == -1.0)   # no orientation, no accelerometer
        assert np.all(cov == 0.0)                               # covariance unknown
    assert np.isnan(msgs["/imu/board/g03"][2][:, :2]).all()
    assert np.isnan(msgs["/imu/board/g01"][2][20, 1]) and not np.isnan(msgs["/imu/board/g01"][2][20, 0])
    # average: per sample mean over the devices that measured the axis
    lt, st, av, *_ = msgs["/imu/board/average"]
    stack = np.stack([v[:, [3 * d + k for k in range(3)]] for d in range(3)] +
                     [np.column_stack([np.full(N_ROWS, np.nan)] * 2 + [v[:, 9]])])
    with np.errstate(invalid="ignore"):
        mean = np.nanmean(stack, axis=0)
    assert lt.size == N_ROWS
    np.testing.assert_allclose(av, mean, rtol=0, atol=1e-18)
    # fused estimate with its variance on the covariance diagonal
    lt, st, av, cov, *_ = msgs["/imu/board/fused_ratekf"]
    assert np.array_equal(lt, t[5:])
    assert np.array_equal(_bits(av), _bits(source["est"][5:]))
    assert np.array_equal(_bits(cov[:, [0, 4, 8]]), _bits(source["var"][5:]))
    assert np.all(cov[:, [1, 2, 3, 5, 6, 7]] == 0)
    # metadata.yaml as rosbags reads it
    with Reader(bag) as r:
        assert r.message_count == sum(m[0].size for m in msgs.values())
        assert r.start_time == int(t[0]) and r.end_time == int(t[-1]) + 1
        assert {c.msgtype for c in r.connections} == {IMU}
        assert {c.digest for c in r.connections} == {JAZZY.hash_rihs01(IMU)}


def test_schema_text_parses_to_the_standard_type(bag):
    """rosbags builds its types from the schema text in the file: same fields as Jazzy's own."""
    from replay.ros2_export import IMU_MSG, IMU_RIHS01
    from rosbags.typesys import get_types_from_msg

    assert IMU_RIHS01 == JAZZY.hash_rihs01(IMU)
    types = get_types_from_msg(IMU_MSG, IMU)
    assert types[IMU] == JAZZY.fielddefs[IMU]
    with AnyReader([bag]) as r:  # types from the bag's own msgdef, deserialized with them
        conn = r.connections[0]
        assert conn.msgdef.data.startswith("# This is a message to hold data from an IMU")
        m = r.deserialize(next(r.messages(connections=[conn]))[2], conn.msgtype)
        assert m.orientation_covariance[0] == -1.0


def test_export_passes_pymcap_doctor(bag):
    from loghelpers import doctor

    s = doctor(next(bag.glob("*.mcap")))
    assert s["returncode"] == 0 and s["errors"] == 0
    assert s["warnings"] == 0, [f for f in s["findings"] if f["severity"] != "info"]
    assert {f["severity"] for f in s["findings"]} <= {"info"}


def test_allan_variance_ros2_reading_pattern(bag):
    """allan_variance_ros2 resolves the type of every topic and deserializes every
    message before it filters; with the standard types only, nothing may fail."""
    types = {}
    n = 0
    with Reader(bag) as r:
        total = r.message_count
        for c in r.connections:
            types[c.topic] = c.msgtype
        for conn, _t, raw in r.messages():
            msgtype = types[conn.topic]
            assert msgtype in JAZZY.types
            m = JAZZY.deserialize_cdr(raw, msgtype)
            assert m.__msgtype__ == IMU
            n += 1
    assert n == total > 0


# ---------------------------------------------------------------------------
# Foxglove's parsers, run by node
# ---------------------------------------------------------------------------

FOX_JS = r"""
const fs = require("fs");
const { parse } = require("@foxglove/rosmsg");
const { MessageReader } = require("@foxglove/rosmsg2-serialization");
const [schemaPath, dataPath] = process.argv.slice(2);
const defs = parse(fs.readFileSync(schemaPath, "utf8"), { ros2: true });
const reader = new MessageReader(defs);
const buf = fs.readFileSync(dataPath);
const out = [];
let o = 0;
const num = (x) => (Number.isFinite(x) ? x : null);
while (o < buf.length) {
  const n = buf.readUInt32LE(o); o += 4;
  const m = reader.readMessage(buf.subarray(o, o + n)); o += n;
  out.push([m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id,
            num(m.angular_velocity.x), num(m.angular_velocity.y), num(m.angular_velocity.z),
            m.orientation_covariance[0], m.linear_acceleration_covariance[0], m.orientation.w]);
}
console.log(JSON.stringify({ names: defs.map((d) => d.name), messages: out }));
"""


def _npm_dir() -> Path:
    base = os.environ.get("GYROBENCH_NPM_CACHE")
    return Path(base) if base else Path(__file__).resolve().parent.parent / ".pytest_cache" / "foxglove-npm"


def _foxglove_modules() -> Path:
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("node/npm not installed")
    d = _npm_dir()
    mods = d / "node_modules" / "@foxglove"
    if not ((mods / "rosmsg").is_dir() and (mods / "rosmsg2-serialization").is_dir()):
        d.mkdir(parents=True, exist_ok=True)
        p = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--silent", "--prefix", str(d),
                            "@foxglove/rosmsg@5", "@foxglove/rosmsg2-serialization@3"],
                           capture_output=True, text=True, timeout=300)
        if p.returncode != 0:
            pytest.skip(f"npm registry unreachable, Foxglove parsers not installed: {p.stderr.strip()[-200:]}")
    return d


def test_export_decodes_with_foxglove_parsers(bag, source, tmp_path):
    d = _foxglove_modules()
    with Reader(bag) as r:
        conn = next(c for c in r.connections if c.topic == "/imu/board/g03")
        raws = [bytes(raw) for c, _t, raw in r.messages(connections=[conn])]
        schema = conn.msgdef.data
    (tmp_path / "schema.msg").write_text(schema)
    with open(tmp_path / "data.bin", "wb") as f:
        for raw in raws:
            f.write(len(raw).to_bytes(4, "little") + raw)
    (tmp_path / "decode.js").write_text(FOX_JS)
    env = dict(os.environ, NODE_PATH=str(d / "node_modules"))
    p = subprocess.run(["node", str(tmp_path / "decode.js"), str(tmp_path / "schema.msg"),
                        str(tmp_path / "data.bin")], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["names"][0] is None or res["names"][0] in ("sensor_msgs/msg/Imu", "sensor_msgs/Imu")
    assert {"std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Quaternion",
            "geometry_msgs/Vector3"} <= set(res["names"])
    msgs = res["messages"]
    assert len(msgs) == N_ROWS
    t = source["t"]
    assert [m[0] * 1_000_000_000 + m[1] for m in msgs] == t.tolist()
    assert {m[2] for m in msgs} == {"g03"}
    z = np.array([m[5] for m in msgs], np.float64)
    assert np.array_equal(_bits(z), _bits(source["v"][:, 9]))          # JSON doubles round-trip exactly
    assert all(m[3] is None and m[4] is None for m in msgs)            # x, y not measured: NaN
    assert all(m[6] == -1 and m[7] == -1 and m[8] == 1 for m in msgs)


# ---------------------------------------------------------------------------
# A bag we did not write: rosbags' writer, 3 topics x 100 Hz x 10 min
# ---------------------------------------------------------------------------

N_DEG = np.array([0.2, 0.35, 0.5])                # ARW of the three IMUs, °/√h
N_ARW = N_DEG * math.pi / 180 / 60                # rad/√s (σ per sample = N·√rate)
IMPORT_RATE = 100.0
IMPORT_SECONDS = 600


@pytest.fixture(scope="module")
def foreign_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("foreign") / "imu_bag"
    rng = np.random.default_rng(11)
    n = int(IMPORT_RATE * IMPORT_SECONDS)
    t0 = 1_650_000_000_000_000_000
    stamps = t0 + np.arange(n, dtype=np.int64) * int(1e9 / IMPORT_RATE)
    Imu = JAZZY.types[IMU]
    Header = JAZZY.types["std_msgs/msg/Header"]
    Time = JAZZY.types["builtin_interfaces/msg/Time"]
    V3 = JAZZY.types["geometry_msgs/msg/Vector3"]
    Q = JAZZY.types["geometry_msgs/msg/Quaternion"]
    cov = np.zeros(9)
    ocov = np.zeros(9)
    ocov[0] = -1
    data = {}
    with Writer(d, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(f"/imu{k}", IMU, typestore=JAZZY) for k in range(3)]
        for k in range(3):
            sigma = N_ARW[k] * math.sqrt(IMPORT_RATE)
            data[k] = rng.standard_normal((n, 3)) * sigma + np.array([1e-3, -2e-3, 5e-4])
        acc = V3(x=0.0, y=0.0, z=9.81)
        q = Q(x=0.0, y=0.0, z=0.0, w=1.0)
        for i in range(n):
            s = int(stamps[i])
            hdr_t = Time(sec=s // 1_000_000_000, nanosec=s % 1_000_000_000)
            for k in range(3):
                g = data[k][i]
                msg = Imu(header=Header(stamp=hdr_t, frame_id=f"imu{k}_link"), orientation=q,
                          orientation_covariance=ocov, angular_velocity=V3(x=g[0], y=g[1], z=g[2]),
                          angular_velocity_covariance=cov, linear_acceleration=acc,
                          linear_acceleration_covariance=cov)
                # log time 2 ms after the stamp (transport latency), as a recorder sees it
                w.write(conns[k], s + 2_000_000, JAZZY.serialize_cdr(msg, IMU))
    return {"path": d, "stamps": stamps, "data": data}


def test_info_reads_a_foreign_bag(foreign_bag, capsys):
    rc = run_cli(["info", foreign_bag["path"], "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    arrays = {a["name"]: a for a in info["arrays"]}
    assert sorted(arrays) == ["imu0", "imu1", "imu2"]
    n = int(IMPORT_RATE * IMPORT_SECONDS)
    assert info["messages"] == 3 * n                           # the bag's Imu messages
    for a in arrays.values():
        assert a["rows"] == n and a["drops"] == 0 and a["time_gaps"] == 0
        assert a["start_ns"] == int(foreign_bag["stamps"][0])       # header.stamp, not log time
        assert a["rate_hz"] == pytest.approx(IMPORT_RATE)
        assert [c["samples"] for c in a["channels"]] == [n, n, n]
    rc = run_cli(["info", foreign_bag["path"], "--json", "--topic", "/imu1", "--stamp", "log"])
    info = json.loads(capsys.readouterr().out)
    assert [a["name"] for a in info["arrays"]] == ["imu1"]
    assert info["arrays"][0]["start_ns"] == int(foreign_bag["stamps"][0]) + 2_000_000
    rc = run_cli(["info", foreign_bag["path"], "--json", "--as-array", "pair", "--topic", "/imu2",
                  "--topic", "/imu0"])
    info = json.loads(capsys.readouterr().out)
    (a,) = info["arrays"]
    assert a["name"] == "pair" and a["rows"] == n and a["drops"] == 0
    assert [c["name"] for c in a["channels"]] == ["imu2.x", "imu2.y", "imu2.z", "imu0.x", "imu0.y", "imu0.z"]
    assert all(c["samples"] == n and c["flagged"] == 0 for c in a["channels"])
    assert [c["device"] for c in a["channels"]] == ["imu2"] * 3 + ["imu0"] * 3


def test_report_recovers_arw_of_a_foreign_bag(foreign_bag, tmp_path, capsys):
    """The three topics as the devices of one array: one report, N of every channel."""
    out = tmp_path / "rep"
    rc = run_cli(["report", foreign_bag["path"], "--as-array", "imus", "-o", out, "--json", "--draws", "1"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["array"] == "imus" and rep["rate_hz"] == pytest.approx(IMPORT_RATE)
    ns = _arw_per_channel(rep)
    assert sorted(ns) == [f"imu{k}.{a}" for k in range(3) for a in "xyz"]
    for name, value in ns.items():
        k = int(name[3])
        assert value == pytest.approx(N_DEG[k], rel=0.10), (name, value, N_DEG[k])
    assert (out / "report.html").is_file()


def _arw_per_channel(rep) -> dict:
    """Channel -> N (°/√h) of the fit, from report.json (docs/report-schema.md)."""
    return {s["name"]: s["coefficients"]["fit"]["N_deg_per_sqrt_h"]
            for s in rep["series"] if s["kind"] == "channel"}


def test_export_and_fuse_of_a_foreign_bag(foreign_bag, tmp_path):
    csv = tmp_path / "imu2.csv"
    assert run_cli(["export", foreign_bag["path"], "--topic", "/imu2", "-o", csv]) == 0
    t = np.loadtxt(csv, delimiter=",", comments="#", skiprows=4, usecols=0, dtype=np.int64)
    vals = np.loadtxt(csv, delimiter=",", comments="#", skiprows=4, usecols=(1, 2, 3))
    assert np.array_equal(t, foreign_bag["stamps"])
    assert np.array_equal(_bits(vals), _bits(foreign_bag["data"][2]))
    out = tmp_path / "fused.mcap"
    assert run_cli(["fuse", foreign_bag["path"], "--topic", "/imu0", "--method", "average", "-o", out]) == 0
    from replay.reader import LogReader

    with LogReader(out) as r:
        assert r.arrays() == ["imu0"]
        est = np.concatenate([b.value for b in r.estimates("imu0", "average")])
    assert est.shape[0] == foreign_bag["stamps"].size


def test_round_trip_export_import(source, bag):
    """Our export read back through the importer: the device arrays come back bit for bit."""
    from replay.ros2_import import open_log

    with open_log(bag, ["/imu/board/g03"]) as r:
        assert r.arrays() == ["imu_board_g03"]
        assert r.array_channels("imu_board_g03") == ("imu_board_g03.z",)   # NaN axes left out
        blocks = list(r.blocks())
    z = np.concatenate([b.values[:, 0] for b in blocks])
    t = np.concatenate([b.t_ns for b in blocks])
    assert np.array_equal(t, source["t"]) and np.array_equal(_bits(z), _bits(source["v"][:, 9]))


# ---------------------------------------------------------------------------
# Bad input: one line, exit 2
# ---------------------------------------------------------------------------


def test_bad_bag_inputs(tmp_path, foreign_bag, capsys):
    empty = tmp_path / "nodir"
    empty.mkdir()
    assert run_cli(["info", empty]) == 2
    assert "metadata.yaml" in capsys.readouterr().err
    assert run_cli(["info", foreign_bag["path"], "--topic", "/nope"]) == 2
    err = capsys.readouterr().err
    assert "/nope" in err and "/imu0" in err and len(err.strip().splitlines()) == 1
    # a damaged Imu message: truncated payload inside an otherwise valid bag
    d = tmp_path / "bad"
    with Writer(d, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/imu", IMU, typestore=JAZZY)
        w.write(c, 5, b"\x00\x01\x00\x00" + bytes(20))
    assert run_cli(["info", d]) == 2
    err = capsys.readouterr().err
    assert "does not decode as sensor_msgs/msg/Imu" in err and len(err.strip().splitlines()) == 1
    before = (foreign_bag["path"] / "metadata.yaml").read_bytes()
    out = tmp_path / "exists"
    out.mkdir()
    (out / "x").write_text("keep")
    assert run_cli(["export", foreign_bag["path"], "--topic", "/imu0", "--format", "ros2-imu", "-o", out]) == 2
    assert (out / "x").read_text() == "keep"
    assert (foreign_bag["path"] / "metadata.yaml").read_bytes() == before


# ---------------------------------------------------------------------------
# replay --format ndjson|csv, compound durations
# ---------------------------------------------------------------------------


def test_replay_streams_ndjson_and_csv(source, capfd):
    assert run_cli(["replay", source["path"], "--max", "--format", "ndjson"]) == 0
    lines = capfd.readouterr().out.splitlines()
    assert len(lines) == N_ROWS
    rows = [json.loads(ln) for ln in lines]
    assert [r["t_ns"] for r in rows] == source["t"].tolist()
    got = np.array([[np.nan if r[c] is None else r[c] for c in source["chans"]] for r in rows])
    assert np.array_equal(_bits(got), _bits(source["v"])) or \
        np.array_equal(np.isnan(got), np.isnan(source["v"])) and \
        np.array_equal(_bits(got[~np.isnan(got)]), _bits(source["v"][~np.isnan(source["v"])]))
    assert rows[10]["g00.x"] is None
    assert run_cli(["replay", source["path"], "--max", "--format", "csv", "--from", "1s", "--to", "2s"]) == 0
    text = capfd.readouterr().out.splitlines()
    assert text[3] == "t_ns," + ",".join(source["chans"])
    tt = np.array([int(ln.split(",", 1)[0]) for ln in text[4:]], np.int64)
    vals = np.array([[float(x) for x in ln.split(",")[1:]] for ln in text[4:]])
    sel = (source["t"] >= source["t"][0] + 1_000_000_000) & (source["t"] < source["t"][0] + 2_000_000_000)
    assert np.array_equal(tt, source["t"][sel])
    assert np.array_equal(_bits(vals), _bits(source["v"][sel]))


def test_replay_stream_is_paced(source, capfd):
    t0 = time.monotonic()
    assert run_cli(["replay", source["path"], "--speed", "4", "--to", "1s500ms", "--format", "ndjson"]) == 0
    wall = time.monotonic() - t0
    assert len(capfd.readouterr().out.splitlines()) == int(1.5 * RATE)
    assert wall >= 1.5 / 4 * 0.8   # blocks start on time: ~1.5 s of log at 4x


def test_compound_durations():
    from hil.errors import BadInput
    from hil.units import parse_duration

    assert parse_duration("1m30s") == 90.0
    assert parse_duration("1h30m") == 5400.0
    assert parse_duration("2m15.5s") == 135.5
    assert parse_duration("1s250ms") == 1.25
    assert parse_duration("1h2m3s4ms") == pytest.approx(3723.004)
    assert parse_duration("90") == 90.0 and parse_duration("5m") == 300.0
    for bad in ("30s1m", "1m1m", "1m30", "m30s", "1m-30s", "0m0s"):
        with pytest.raises(BadInput):
            parse_duration(bad)


def test_export_memory_does_not_grow_with_the_log(tmp_path):
    """The export streams: peak memory for a 3x longer log stays the same."""
    import tracemalloc

    from replay.ros2_export import export_ros2_imu

    rng = np.random.default_rng(3)
    peaks = []
    for seconds in (20, 60):
        path = tmp_path / f"r{seconds}.mcap"
        data = rng.standard_normal((seconds * 1000, 6))
        with LogWriter(path, autoflush=False) as w:
            for s in range(seconds):
                t = (s * 1000 + np.arange(1000, dtype=np.int64)) * 1_000_000
                w.write_samples("a", ["g00.x", "g00.y", "g00.z", "g01.x", "g01.y", "g01.z"], t,
                                data[s * 1000:(s + 1) * 1000])
        if seconds == 20:
            data_20 = data
        tracemalloc.start()
        res = export_ros2_imu(path, tmp_path / f"bag{seconds}", batch_messages=4096)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert res["messages"] == 2 * seconds * 1000
    assert peaks[1] < 1.3 * peaks[0], peaks
    msgs = _read_all(tmp_path / "bag20")      # every device has every row: the interleaved path
    for d in range(2):
        lt, st, av, *_ = msgs[f"/imu/a/g{d:02d}"]
        assert np.array_equal(st, np.arange(20_000, dtype=np.int64) * 1_000_000) and np.array_equal(lt, st)
        assert np.array_equal(_bits(av), _bits(data_20[:, 3 * d:3 * d + 3]))


@pytest.mark.parametrize("compression, field", [("lz4", "lz4"), ("zstd", "zstd"), ("none", "")])
def test_export_compressions_read_by_rosbags_and_mcap(tmp_path, monkeypatch, compression, field):
    """Every ``--compression`` gives the same messages to rosbags and to mcap-python
    (chunk CRCs checked): blocks where every device has every row go through the
    one-kernel interleaved encoding, a block with a device's row MISSING goes
    through the merge; both give per-channel sequences 0, 1, 2, ... and the
    values of the log bit for bit."""
    from mcap.reader import make_reader

    from replay import ros2_export

    paths = []
    for name in ("write_rows", "write"):
        orig = getattr(ros2_export.Ros2ImuBag, name)

        def spy(self, *a, _orig=orig, _name=name):
            ok = _orig(self, *a)
            paths.append((_name, bool(ok)))
            return ok
        monkeypatch.setattr(ros2_export.Ros2ImuBag, name, spy)
    rng = np.random.default_rng(11)
    chans = ["g00.x", "g00.y", "g00.z", "g01.z", "g02.x", "g02.y", "g02.z"]
    n, blocks = 300, 3
    t = 1_650_000_000_987_654_321 + np.arange(n * blocks, dtype=np.int64) * 2_500_000
    v = rng.standard_normal((n * blocks, len(chans)))
    status = np.zeros(v.shape, np.uint8)
    status[n + 17, 4:7] = Status.MISSING     # g02 has no sample there: block 2 is merged
    v[n + 17, 4:7] = np.nan
    status[2 * n + 5, 1] = Status.MISSING    # g00.y alone missing in block 3: still interleaved
    v[2 * n + 5, 1] = np.nan
    path = tmp_path / "run.mcap"
    with LogWriter(path, autoflush=False) as w:
        for b in range(blocks):
            s = slice(b * n, (b + 1) * n)
            w.write_samples("arr", chans, t[s], v[s], status=status[s], seq=np.arange(b * n, (b + 1) * n))
    before = path.read_bytes()
    out = tmp_path / "bag"
    res = ros2_export.export_ros2_imu(path, out, compression=compression, batch_messages=3 * 256)
    assert res["messages"] == 3 * n * blocks - 1 and path.read_bytes() == before
    # batch by batch: interleaved; refused once (g02 missing) and merged instead; interleaved again
    i = paths.index(("write_rows", False))
    assert paths[i + 1] == ("write", True) and paths.count(("write", True)) == 1, paths
    assert ("write_rows", True) in paths[:i] and ("write_rows", True) in paths[i + 2:], paths
    msgs = _read_all(out)
    cols = {"g00": (0, 1, 2), "g01": (None, None, 3), "g02": (4, 5, 6)}
    for dev, cc in cols.items():
        lt, st, av, cov, ori0, lin0, frames = msgs[f"/imu/arr/{dev}"]
        keep = np.ones(n * blocks, bool)
        if dev == "g02":
            keep[n + 17] = False
        want = np.full((n * blocks, 3), np.nan)
        for a, c in enumerate(cc):
            if c is not None:
                want[:, a] = v[:, c]
        assert np.array_equal(lt, t[keep]) and np.array_equal(st, t[keep])
        assert np.array_equal(_bits(av), _bits(want[keep]))
        assert frames == {dev} and np.all(ori0 == -1.0) and np.all(lin0 == -1.0) and not cov.any()
    seqs, datas, comps = {}, [], set()
    with open(out / "bag_0.mcap", "rb") as f:
        r = make_reader(f, validate_crcs=True)
        comps = {c.compression for c in r.get_summary().chunk_indexes}
        for _, ch, m in r.iter_messages(log_time_order=False):
            seqs.setdefault(ch.topic, []).append(m.sequence)
            datas.append((ch.topic, m.log_time, bytes(m.data)))
    assert comps == {field}
    for topic, s in seqs.items():
        assert s == list(range(len(s))), topic
    assert [d[1] for d in datas] == sorted(d[1] for d in datas)     # file order is log-time order
    assert len(datas) == 3 * n * blocks - 1


def test_export_compression_option(tmp_path, source):
    """``--compression`` reaches the chunks; it is refused for CSV (exit 2)."""
    from mcap.reader import make_reader

    out = tmp_path / "bag"
    assert run_cli(["export", source["path"], "--format", "ros2-imu", "-o", out, "--devices", "g01",
                    "--compression", "zstd"]) == 0
    with open(out / "bag_0.mcap", "rb") as f:
        assert {c.compression for c in make_reader(f).get_summary().chunk_indexes} == {"zstd"}
    assert run_cli(["export", source["path"], "-o", tmp_path / "x.csv", "--compression", "lz4"]) == 2
    assert run_cli(["export", source["path"], "--format", "ros2-imu", "-o", tmp_path / "b2",
                    "--compression", "brotli"]) == 2
