"""The Linux IIO backend: scan-element layouts, the buffered and polled paths, bad input.

Layouts are checked against an encoder written here from the kernel ABI
(Documentation/ABI/testing/sysfs-bus-iio, scan_elements/<type>_type;
drivers/iio/industrialio-buffer.c, iio_compute_scan_bytes) with struct /
int.to_bytes; recordings against the counts the emulated device sent.
"""

from __future__ import annotations

import json
import random
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.bench import build_sources
from drivers.emulated_iio import PARTS, EmulatedIIODevice
from drivers.iio import (ScanElement, ScanType, decode_scans, discover, format_type, parse_type,
                         scan_layout)
from hil.block import Status, concat
from hil.errors import BadInput
from hil.recorder import RealClock, VirtualClock, record
from replay.reader import LogReader
from loghelpers import run_cli


# --------------------------------------------------------------------------- layouts

def kernel_type_text(be, signed, bits, storage, repeat, shift):
    """The text iio_show_fixed_type prints: "%s:%c%d/%dX%d>>%u" or "%s:%c%d/%d>>%u"."""
    e = "be" if be else "le"
    c = "s" if signed else "u"
    if repeat > 1:
        return "%s:%c%d/%dX%d>>%u" % (e, c, bits, storage, repeat, shift)
    return "%s:%c%d/%d>>%u" % (e, c, bits, storage, shift)


@st.composite
def element_types(draw):
    storage = draw(st.sampled_from([8, 16, 32, 64]))
    bits = draw(st.integers(1, storage))
    shift = draw(st.integers(0, storage - bits))
    # repeat: the kernel aligns with ALIGN(), defined for powers of two only
    repeat = draw(st.sampled_from([1, 2, 4]))
    return (draw(st.booleans()), draw(st.booleans()), bits, storage, repeat, shift)


def reference_encode(elements, values, rng):
    """Independent scan encoder: offsets by the kernel's rule, words by int.to_bytes.

    ``elements``: [(index, (be, signed, bits, storage, repeat, shift))] in any
    order; ``values``: per scan, per element (index order), a list of repeat ints.
    Bits outside each field are filled with random garbage (the decoder must mask them).
    """
    order = sorted(elements, key=lambda e: e[0])
    offsets, off, largest = [], 0, 1
    for _, (be, signed, bits, storage, repeat, shift) in order:
        size = storage // 8 * repeat
        while off % size:
            off += 1
        offsets.append(off)
        off += size
        largest = max(largest, size)
    while off % largest:
        off += 1
    scan = bytearray()
    for row in values:
        buf = bytearray(rng.getrandbits(8) for _ in range(off))  # padding is garbage too
        for (_, (be, signed, bits, storage, repeat, shift)), o, vals in zip(order, offsets, row):
            size = storage // 8
            field = ((1 << bits) - 1) << shift
            for r, v in enumerate(vals):
                word = ((v & ((1 << bits) - 1)) << shift) | (rng.getrandbits(storage) & ~field)
                buf[o + r * size:o + (r + 1) * size] = word.to_bytes(size, "big" if be else "little")
        scan += buf
    return bytes(scan), off


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_layout_decode_matches_independent_encoder(data):
    types = data.draw(st.lists(element_types(), min_size=1, max_size=6))
    indices = data.draw(st.permutations(range(len(types) + 3)))[:len(types)]
    n = data.draw(st.integers(1, 5))
    rng = random.Random(data.draw(st.integers(0, 2**32)))
    elements = list(zip(indices, types))
    values = []
    for _ in range(n):
        row = []
        for _, (be, signed, bits, storage, repeat, shift) in sorted(elements):
            lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
            if bits == 64 and not signed:
                hi = (1 << 63) - 1  # decoded as int64
            # the extremes and their neighbours half of the time, else anything in range
            edge = [lo, hi, min(max(0, lo), hi), min(lo + 1, hi), max(hi - 1, lo)]
            row.append([rng.choice(edge) if rng.random() < 0.5 else rng.randint(lo, hi)
                        for _ in range(repeat)])
        values.append(row)
    raw, scan_bytes = reference_encode(elements, values, rng)

    parsed = [ScanElement(f"in_voltage{i}", i, parse_type(kernel_type_text(*t))) for i, t in elements]
    layout = scan_layout(parsed)
    assert layout.scan_bytes == scan_bytes
    got = decode_scans(raw + b"\x00" * (scan_bytes - 1), layout)  # a partial scan is left alone
    want = np.array([[v for vals in row for v in vals] for row in values], np.int64)
    assert got.shape == want.shape
    assert np.array_equal(got, want)


@given(element_types())
def test_type_text_round_trip(t):
    be, signed, bits, storage, repeat, shift = t
    text = kernel_type_text(*t)
    p = parse_type(text)
    assert p == ScanType(be, signed, bits, storage, shift, repeat)
    assert format_type(p) == text


def test_driver_layouts_by_hand():
    # inv_mpu6050 with gyro + timestamp enabled: x, y, z at 0, 2, 4, the s64 at 8; 16 bytes.
    els = [ScanElement(n, i, parse_type(t)) for n, i, t in PARTS["mpu6050"].elements
           if n.startswith("in_anglvel") or n == "in_timestamp"]
    lay = scan_layout(els)
    assert lay.offsets == (0, 2, 4, 8) and lay.scan_bytes == 16
    # a 24-bit value in 32-bit storage after one s16: aligned to 4, scan padded to 8 by the s64
    lay = scan_layout([ScanElement("a", 0, parse_type("le:s16/16>>0")),
                       ScanElement("b", 1, parse_type("be:s24/32>>8")),
                       ScanElement("in_timestamp", 2, parse_type("le:s64/64>>0"))])
    assert lay.offsets == (0, 4, 8) and lay.scan_bytes == 16
    # a u8 then an s16: padded to 4 bytes (largest element 2)
    lay = scan_layout([ScanElement("a", 0, parse_type("le:u8/8>>0")),
                       ScanElement("b", 1, parse_type("le:s16/16>>0"))])
    assert lay.offsets == (0, 2) and lay.scan_bytes == 4
    # decode a 12-bit left-justified big-endian value with status bits below (bmi-style)
    lay = scan_layout([ScanElement("a", 0, parse_type("be:s12/16>>4"))])
    assert decode_scans(struct.pack(">H", (0xF85 << 4) | 0xA), lay)[0, 0] == 0xF85 - 4096


@pytest.mark.parametrize("text", ["be:s16/16", "xe:s16/16>>0", "be:s17/16>>0", "be:s16/12>>0",
                                  "le:s8/16>>9", "be:q16/16>>0", "le:s0/16>>0", ""])
def test_bad_types_are_bad_input(text):
    with pytest.raises(BadInput, match="scan_elements/in_anglvel_x_type"):
        parse_type(text, "scan_elements/in_anglvel_x_type")


# --------------------------------------------------------------------------- the buffered path

def write_bench(tmp_path, dev, **extra):
    lines = ["[[iio]]", 'name = "imu"', f'device = "{dev.part.name}"', f'sysfs_root = "{dev.sysfs}"',
             f'dev_root = "{dev.dev_root}"']
    lines += [f"{k} = {json.dumps(v)}" for k, v in extra.items()]
    p = tmp_path / "bench.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def read_log(path):
    with LogReader(path) as r:
        block = concat(list(r.blocks("imu")))
        return block, list(r.events()), r.devices(), r.finalized


@pytest.mark.parametrize("part", ["mpu6050", "lsm6dso_gyro"])
def test_buffered_path_records_the_emulator_exactly(tmp_path, part):
    with EmulatedIIODevice(part, root=tmp_path / "fake", seed=3) as dev:
        cfg = write_bench(tmp_path, dev, sampling_frequency=dev.freq)
        _, sources = build_sources(cfg, duration_s=0.6)
        src = sources[0]
        out = tmp_path / "run.mcap"
        record(sources, out, 0.6, clock=RealClock(tick_ns=20_000_000), progress=False)
        dev.stop()
        counts, ts = dev.counts(), dev.timestamps()
    block, events, devices, finalized = read_log(out)
    assert finalized
    scale = float(PARTS[part].scale)
    n = block.n
    assert 400 <= n <= 650, n  # 0.6 s at ~1 kHz on a busy machine
    # the recorded scans are the sent ones from the first one stamped after the start
    first = int(np.searchsorted(ts, src.offset_ns))
    assert src.scans_before_start == first
    assert np.array_equal(block.raw, counts[first:first + n].astype(np.int32))
    assert np.array_equal(block.values, counts[first:first + n] * scale)
    assert np.array_equal(block.t_ns + src.offset_ns, ts[first:first + n])
    assert np.array_equal(block.seq, np.arange(n))
    assert not block.status.any()
    assert block.channels == ("imu.x", "imu.y", "imu.z")
    # every scan stamped within the recording is in the log (nothing lost at the end)
    assert n == int(np.searchsorted(ts, src.offset_ns + int(0.6e9), side="right")) - first
    # the counts are the emulator's rates quantised by the scale (a fresh emulator, same seed)
    from hil.emulator import EmulatedArray

    rates, _ = EmulatedArray(dev.scenario, seed=dev.seed).read(counts.shape[0])
    assert np.array_equal(counts, np.clip(np.rint(rates.values / scale), -32768, 32767))
    # the static scenario's rates are not all zero counts: the test is not vacuous
    assert np.abs(counts).max() > 0 and len(np.unique(counts[:, 0])) > 3
    d = devices[0]
    assert d["part"] == part and d["scale_rad_s"] == repr(scale)
    # the buffer was set up as the ABI says, and stopped at the end
    se = dev.path / "scan_elements"
    assert (se / "in_anglvel_x_en").read_text().strip() == "1"
    assert (se / "in_timestamp_en").read_text().strip() == "1"
    assert (dev.path / "buffer" / "enable").read_text().strip() == "0"
    if part == "mpu6050":
        assert (se / "in_accel_x_en").read_text().strip() == "0"
        assert d["scan_bytes"] == "16"


#: scans the emulated kernel FIFO drops: runs of 1, 2 and 3 every 150 scans
DROPS = {s + i for j, s in enumerate(range(60, 5000, 150)) for i in range(j % 3 + 1)}


def test_dropped_scans_are_counted(tmp_path):
    with EmulatedIIODevice("bmg160", root=tmp_path / "fake", seed=1, drop=DROPS) as dev:
        _, sources = build_sources(write_bench(tmp_path, dev), duration_s=0.5)
        src = sources[0]
        record(sources, tmp_path / "run.mcap", 0.5, clock=RealClock(), progress=False)
    block, *_ = read_log(tmp_path / "run.mcap")
    ts = dev.timestamps()
    # the grid index of every recorded scan (scan 0 is never dropped: t0 = ts[0])
    k = np.rint((block.t_ns + src.offset_ns - ts[0]) * dev.freq / 1e9).astype(np.int64)
    missing = sorted(set(range(k[0], k[-1] + 1)) - set(k.tolist()))
    assert missing and set(missing) <= DROPS and len(missing) == len(DROPS & set(range(k[0], k[-1])))
    assert np.array_equal(block.seq, k - k[0])
    gap_rows = np.flatnonzero(np.diff(k) > 1) + 1
    assert np.array_equal(np.flatnonzero(block.status[:, 0]), gap_rows)
    assert (block.status[gap_rows] == Status.GAP_BEFORE).all()
    assert src.lost == len(missing) and src.gaps == len(gap_rows)


def test_scans_split_across_reads(tmp_path):
    """Reads of 7 bytes cut every 16-byte scan: the partial ones wait for their rest."""
    import time

    from drivers.iio import IIOConfig, IIOSource

    with EmulatedIIODevice("mpu6050", root=tmp_path / "fake", seed=2) as dev:
        src = IIOSource(IIOConfig("imu", "mpu6050", sysfs_root=str(dev.sysfs), dev_root=str(dev.dev_root)),
                        read_size=7)
        blocks = []
        for i in range(1, 16):
            time.sleep(0.02)
            blocks += src.poll(i * 20_000_000)[0]
        src.close()
        dev.stop()
    b = concat(blocks)
    counts, ts = dev.counts(), dev.timestamps()
    first = int(np.searchsorted(ts, src.offset_ns))
    assert b.n > 100
    assert np.array_equal(b.raw, counts[first:first + b.n])
    assert np.array_equal(b.t_ns + src.offset_ns, ts[first:first + b.n])
    assert (dev.path / "buffer" / "enable").read_text().strip() == "0"


def test_polled_sysfs_path(tmp_path):
    dev = EmulatedIIODevice("icm42688-gyro", root=tmp_path / "fake")
    for a, v in zip("xyz", (123, -45, 32767)):
        (dev.path / f"in_anglvel_{a}_raw").write_text(f"{v}\n")
    _, sources = build_sources(write_bench(tmp_path, dev, mode="sysfs"))
    record(sources, tmp_path / "run.mcap", 0.05, clock=VirtualClock(10_000_000), progress=False)
    block, *_ = read_log(tmp_path / "run.mcap")
    assert block.n == 5
    assert np.array_equal(block.raw, np.tile([123, -45, 32767], (5, 1)))
    assert np.array_equal(block.values, np.tile([123, -45, 32767], (5, 1)) * 0.001065264)
    assert block.t_ns.tolist() == [10_000_000 * (i + 1) for i in range(5)]


def test_polled_device_vanishing(tmp_path):
    import shutil

    from drivers.iio import IIOConfig, IIOSource
    from hil.errors import DeviceError

    dev = EmulatedIIODevice("bmg160", root=tmp_path / "fake")
    src = IIOSource(IIOConfig("imu", "bmg160", mode="sysfs", sysfs_root=str(dev.sysfs)))
    blocks, events = src.poll(10_000_000)
    assert blocks[0].n == 1 and not events
    shutil.rmtree(dev.path)
    blocks, events = src.poll(20_000_000)
    assert not blocks and [e.kind for e in events] == ["device_lost"]
    with pytest.raises(DeviceError, match="imu: .*iio:device0: gone"):
        src.poll(30_000_000)


def test_example_config_loads():
    from drivers.config import load_bench

    b = load_bench(Path(__file__).resolve().parents[1] / "examples" / "rpi-iio-mpu6050.toml")
    (c,) = b.iio
    assert (c.name, c.device, c.mode, c.sampling_frequency, c.buffer_length) == \
        ("imu", "mpu6050", "buffer", 1000.0, 1024)
    assert c.sysfs_root == "/sys/bus/iio/devices" and c.dev_root == "/dev"


def test_scan_iio_lists_the_device(tmp_path, capsys):
    dev = EmulatedIIODevice("mpu6050", root=tmp_path / "fake")
    code, out, err = run_cli(["scan", "--iio", "--iio-root", dev.sysfs, "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)["iio"][0]
    assert d["id"] == "iio:device0" and d["name"] == "mpu6050" and d["axes"] == ["x", "y", "z"]
    assert d["scale"] == 0.001064724 and d["scan_types"]["in_anglvel_y"] == "be:s16/16>>0"
    code, out, err = run_cli(["scan", "--iio", "--iio-root", dev.sysfs], capsys)
    assert code == 0 and "mpu6050" in out and "0.001064724" in out
    assert [d.name for d in discover(dev.sysfs)] == ["mpu6050"]


# --------------------------------------------------------------------------- bad input

def one_line(err):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_malformed_scan_type_exits_2(tmp_path, capsys):
    dev = EmulatedIIODevice("mpu6050", root=tmp_path / "fake")
    (dev.path / "scan_elements" / "in_anglvel_y_type").write_text("be:s16/sixteen>>0\n")
    out = tmp_path / "run.mcap"
    code, _, err = run_cli(["record", write_bench(tmp_path, dev), "--duration", "1s", "-o", out], capsys)
    assert code == 2
    assert "in_anglvel_y_type" in one_line(err) and "be:s16/sixteen>>0" in err
    assert not out.exists()


def test_device_folder_without_name_exits_2(tmp_path, capsys):
    dev = EmulatedIIODevice("bmg160", root=tmp_path / "fake")
    (dev.path / "name").unlink()
    code, _, err = run_cli(["scan", "--iio", "--iio-root", dev.sysfs], capsys)
    assert code == 2
    assert one_line(err) == f"hil: error: {dev.path / 'name'}: missing (the device name)"


def test_record_json_counts_iio_scans(tmp_path, capsys):
    with EmulatedIIODevice("l3gd20h", root=tmp_path / "fake", drop=DROPS) as dev:
        code, out, err = run_cli(["record", write_bench(tmp_path, dev), "--duration", "0.5s",
                                  "-o", tmp_path / "run.mcap", "--json"], capsys)
    assert code == 0, err
    c = json.loads(out)["iio"]["imu"]
    block, *_ = read_log(tmp_path / "run.mcap")
    gaps = int((block.status[:, 0] == Status.GAP_BEFORE).sum())
    assert c["scans"] == block.n and c["gaps"] == gaps >= 2 and c["lost"] >= gaps
    assert np.diff(block.seq).max() <= 4  # runs of at most three
    assert c["scans"] + c["lost"] == block.seq[-1] + 1


def test_missing_scale_exits_2(tmp_path, capsys):
    dev = EmulatedIIODevice("bmg160", root=tmp_path / "fake")
    (dev.path / "in_anglvel_scale").unlink()
    code, _, err = run_cli(["record", write_bench(tmp_path, dev), "--duration", "1s",
                            "-o", tmp_path / "run.mcap"], capsys)
    assert code == 2
    assert "in_anglvel_scale: missing" in one_line(err)


def test_no_such_device_exits_3(tmp_path, capsys):
    dev = EmulatedIIODevice("bmg160", root=tmp_path / "fake")
    cfg = write_bench(tmp_path, dev)
    cfg.write_text(cfg.read_text().replace('device = "bmg160"', 'device = "mpu9250"'))
    code, _, err = run_cli(["record", cfg, "--duration", "1s", "-o", tmp_path / "run.mcap"], capsys)
    assert code == 3
    assert "mpu9250" in one_line(err) and "iio:device0 (bmg160)" in err


def test_duplicate_scan_index_and_virtual_clock_exit_2(tmp_path, capsys):
    dev = EmulatedIIODevice("lsm6dso_gyro", root=tmp_path / "fake")
    cfg = write_bench(tmp_path, dev)
    code, _, err = run_cli(["record", cfg, "--duration", "1s", "--clock", "virtual",
                            "-o", tmp_path / "run.mcap"], capsys)
    assert code == 2 and "IIO arrays run in real time" in one_line(err)
    (dev.path / "scan_elements" / "in_timestamp_index").write_text("2\n")
    code, _, err = run_cli(["record", cfg, "--duration", "1s", "-o", tmp_path / "run.mcap"], capsys)
    assert code == 2
    assert "scan_elements: index 2 is used by two elements (in_anglvel_z, in_timestamp)" in one_line(err)
    assert (dev.path / "buffer" / "enable").read_text().strip() == "0"


def test_bad_iio_table_exits_2(tmp_path, capsys):
    p = tmp_path / "bench.toml"
    p.write_text('[[iio]]\nname = "imu"\ndevice = "mpu6050"\nmode = "dma"\n')
    code, _, err = run_cli(["record", p, "--duration", "1s", "-o", tmp_path / "run.mcap"], capsys)
    assert code == 2
    assert "[[iio]][0].mode" in one_line(err)


def test_device_vanishing_mid_run_exits_3_with_the_log_finalized(tmp_path, capsys):
    with EmulatedIIODevice("mpu6050", root=tmp_path / "fake", vanish_after_s=0.6) as dev:
        out = tmp_path / "run.mcap"
        code, _, err = run_cli(["record", write_bench(tmp_path, dev), "--duration", "5s", "-o", out],
                               capsys)
    assert code == 3
    line = one_line(err)
    assert "imu" in line and "removed" in line and "log finalized" in line
    block, events, _, finalized = read_log(out)
    assert finalized
    assert 50 < block.n < 700  # what came before the loss is kept
    # everything sent before the device went away was read, from the start on
    assert np.array_equal(block.raw, dev.counts()[-block.n:])
    assert any(e.kind == "device_lost" for e in events)

