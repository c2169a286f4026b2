"""An emulated Linux IIO gyro: a fake sysfs tree plus a FIFO as ``/dev/iio:deviceN``.

:class:`EmulatedIIODevice` writes the folder a kernel driver would show
(``name``, ``in_anglvel_*``, ``scan_elements/``, ``buffer/``, ``trigger/``)
under a sysfs root of its own, and makes a named pipe where the character
device would be.  When a reader opens the pipe, a thread reads back which
elements the reader enabled (``scan_elements/*_en``), lays the scan out as
the IIO core does (:func:`drivers.iio.scan_layout`) and writes scans in real
time: counts of the emulator (:class:`hil.emulator.EmulatedArray`, one gyro,
axes x, y, z, rate output at the sampling frequency) quantised by the scale,
stamped ``t0 + round(k·1e9/f)`` in the tree's ``current_timestamp_clock``.
Every scan sent is kept (``sent_counts``, ``sent_timestamps``) for checks.

Part tables below follow the kernel drivers' channel lists (see
:mod:`drivers.iio` for the sources); the scales are the ±2000 °/s entries of
each driver's scale table.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.iio import (ANGLVEL, TIMESTAMP, TIMESTAMP_CLOCKS, ScanElement, ScanLayout, parse_type,
                         scan_layout)

__all__ = ["IIOPart", "PARTS", "encode_scans", "EmulatedIIODevice"]

_TS = "le:s64/64>>0"  # IIO_CHAN_SOFT_TIMESTAMP on a little-endian host


@dataclass(frozen=True)
class IIOPart:
    """A kernel driver's device: its name, scan elements ``(name, index, type)`` and scale text."""

    name: str
    elements: tuple[tuple[str, int, str], ...]
    scale: str                # in_anglvel_scale as the driver prints it (rad/s per count)
    sampling_frequency: float


def _gyro(first: int, typ: str) -> tuple:
    return tuple((f"{ANGLVEL}_{a}", first + i, typ) for i, a in enumerate("xyz"))


PARTS = {
    # inv_mpu6050: accel 0-2, temp 3, gyro 4-6, timestamp 7 (enum inv_mpu6050_scan);
    # gyro_scale_6050[3] = 1064724 nano-rad/s at ±2000 °/s.
    "mpu6050": IIOPart("mpu6050", (*(
        (f"in_accel_{a}", i, "be:s16/16>>0") for i, a in enumerate("xyz")),
        ("in_temp", 3, "be:s16/16>>0"), *_gyro(4, "be:s16/16>>0"), (TIMESTAMP, 7, _TS)),
        "0.001064724", 1000.0),
    # inv_icm42600 gyro device: gyro 0-2, temp 3, timestamp 4; ±2000 °/s: 1065264 nano-rad/s.
    "icm42688-gyro": IIOPart("icm42688-gyro", (*_gyro(0, "be:s16/16>>0"), ("in_temp", 3, "be:s16/16>>0"),
                                               (TIMESTAMP, 4, _TS)), "0.001065264", 1000.0),
    # st_lsm6dsx gyro device: x, y, z then timestamp; 70 mdps/LSB at ±2000 °/s.
    "lsm6dso_gyro": IIOPart("lsm6dso_gyro", (*_gyro(0, "le:s16/16>>0"), (TIMESTAMP, 3, _TS)),
                            "0.001221730", 833.0),
    # bmg160: x, y, z, timestamp; ±2000 °/s: 1065 micro-rad/s.
    "bmg160": IIOPart("bmg160", (*_gyro(0, "le:s16/16>>0"), (TIMESTAMP, 3, _TS)), "0.001065", 1000.0),
    # st_gyro (l3gd20h): x, y, z, timestamp; 70 mdps/LSB at ±2000 °/s.
    "l3gd20h": IIOPart("l3gd20h", (*_gyro(0, "le:s16/16>>0"), (TIMESTAMP, 3, _TS)), "0.001221", 800.0),
}


def encode_scans(values: np.ndarray, layout: ScanLayout) -> bytes:
    """Scans as the kernel would write them: ``values`` int64 [n, columns] in layout order."""
    values = np.asarray(values, np.int64)
    n = values.shape[0]
    out = np.zeros((n, layout.scan_bytes), np.uint8)
    col = 0
    for e, off in zip(layout.elements, layout.offsets):
        t = e.type
        size = t.storagebits // 8
        mask = np.uint64((1 << t.bits) - 1) if t.bits < 64 else np.uint64(0xFFFFFFFFFFFFFFFF)
        dt = np.dtype(f"{'>' if t.big_endian else '<'}u{size}")
        for r in range(t.repeat):
            w = (values[:, col].astype(np.uint64) & mask) << np.uint64(t.shift)
            b = w.astype(dt).view(np.uint8).reshape(n, size)
            out[:, off + r * size: off + (r + 1) * size] = b
            col += 1
    return out.tobytes()


class EmulatedIIODevice:
    """A fake ``iio:deviceN`` under ``root`` (default: a new temporary folder).

    ``part``: a key of :data:`PARTS` or an :class:`IIOPart`; ``scenario`` and
    ``seed`` feed the emulator (default: the static scenario); ``clock``: the
    ``current_timestamp_clock``; ``vanish_after_s``: remove the device (its
    sysfs folder, then the pipe's writer) that long after a reader opened it;
    ``drop``: scan indices the emulated kernel FIFO drops (never written).
    """

    def __init__(self, part="mpu6050", *, root: str | os.PathLike | None = None, number: int = 0,
                 scenario=None, seed: int = 0, clock: str = "monotonic",
                 sampling_frequency: float | None = None, vanish_after_s: float | None = None,
                 drop=(), batch_s: float = 0.004) -> None:
        from hil.scenario import load_scenario

        self.part = PARTS[part] if isinstance(part, str) else part
        self._own_root = root is None
        self.root = Path(tempfile.mkdtemp(prefix="hil-iio-") if root is None else root)
        self.sysfs = self.root / "sys"
        self.dev_root = self.root / "dev"
        self.id = f"iio:device{number}"
        self.path = self.sysfs / self.id
        self.node = self.dev_root / self.id
        self.clock = clock
        self.freq = float(sampling_frequency or self.part.sampling_frequency)
        self.scale = float(self.part.scale)
        self.vanish_after_s = vanish_after_s
        self.drop = set(int(k) for k in drop)
        self.batch_s = float(batch_s)
        sc = load_scenario("static") if scenario is None else scenario
        self.scenario = sc.with_changes(gyros=1, axes=("x", "y", "z"), sample_rate=self.freq,
                                         output="rate", faults=())
        self.seed = int(seed)
        self.sent_counts: list[np.ndarray] = []
        self.sent_timestamps: list[np.ndarray] = []
        self.layout: ScanLayout | None = None
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._write_tree()

    # -- the tree -----------------------------------------------------------
    def _put(self, rel: str, text) -> None:
        p = self.path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(f"{text}\n", encoding="ascii")

    def _write_tree(self) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        self.dev_root.mkdir(parents=True, exist_ok=True)
        self._put("name", self.part.name)
        self._put(f"{ANGLVEL}_scale", self.part.scale)
        self._put("sampling_frequency", f"{self.freq:g}")
        self._put("current_timestamp_clock", self.clock)
        for a in "xyz":
            self._put(f"{ANGLVEL}_{a}_raw", 0)
        for name, idx, typ in self.part.elements:
            self._put(f"scan_elements/{name}_en", 0)
            self._put(f"scan_elements/{name}_index", idx)
            self._put(f"scan_elements/{name}_type", typ)
        self._put("buffer/enable", 0)
        self._put("buffer/length", 480)
        self._put("trigger/current_trigger", "")
        if self.node.exists():
            self.node.unlink()
        os.mkfifo(self.node)

    def counts(self) -> np.ndarray:
        """Every scan's gyro counts sent so far, int64 [n, 3]."""
        return np.concatenate(self.sent_counts) if self.sent_counts else np.zeros((0, 3), np.int64)

    def timestamps(self) -> np.ndarray:
        return np.concatenate(self.sent_timestamps) if self.sent_timestamps else np.zeros(0, np.int64)

    # -- the writer ---------------------------------------------------------
    def start(self) -> "EmulatedIIODevice":
        from hil.emulator import EmulatedArray

        # compile the emulator's kernels now, not while a reader waits for scans
        EmulatedArray(self.scenario, seed=self.seed, array="iio").read(1)
        self._thread = threading.Thread(target=self._run_guarded, name=f"iio-{self.id}", daemon=True)
        self._thread.start()
        return self

    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as e:  # noqa: BLE001 - reported through .error
            self.error = e

    def _open_writer(self) -> int | None:
        while not self._stop.is_set():
            try:
                return os.open(self.node, os.O_WRONLY | os.O_NONBLOCK)
            except OSError as e:
                if e.errno != errno.ENXIO:  # ENXIO: no reader yet
                    raise
            time.sleep(0.002)
        return None

    def _layout(self) -> ScanLayout:
        se = self.path / "scan_elements"
        els = []
        for name, idx, typ in self.part.elements:
            if (se / f"{name}_en").read_text().strip() == "1":
                els.append(ScanElement(name, idx, parse_type(typ)))
        return scan_layout(els)

    def _run(self) -> None:
        from hil.emulator import EmulatedArray

        fd = self._open_writer()
        if fd is None:
            return
        os.set_blocking(fd, True)
        clk = TIMESTAMP_CLOCKS[self.clock]
        self.layout = lay = self._layout()
        emu = EmulatedArray(self.scenario, seed=self.seed, array="iio")
        info = np.iinfo(np.int16)
        gyro_cols = {e.name: i for i, e in enumerate(lay.elements)}
        t0 = time.clock_gettime_ns(clk)
        opened = time.monotonic()
        k = 0
        try:
            while not self._stop.is_set():
                if self.vanish_after_s is not None and time.monotonic() - opened >= self.vanish_after_s:
                    shutil.rmtree(self.path, ignore_errors=True)
                    return
                now = time.clock_gettime_ns(clk)
                due = int((now - t0) * self.freq // 1e9) + 1
                if due > k:
                    block, _ = emu.read(due - k)
                    idx = np.arange(k, due, dtype=np.int64)
                    ts = t0 + np.round(idx * (1e9 / self.freq)).astype(np.int64)
                    counts = np.clip(np.rint(block.values / self.scale), info.min, info.max).astype(np.int64)
                    keep = np.array([i not in self.drop for i in idx], bool) if self.drop else slice(None)
                    counts, ts = counts[keep], ts[keep]
                    vals = np.zeros((counts.shape[0], lay.columns), np.int64)
                    for j, a in enumerate("xyz"):
                        name = f"{ANGLVEL}_{a}"
                        if name in gyro_cols:
                            vals[:, lay.column(name)] = counts[:, j]
                    vals[:, lay.column(TIMESTAMP)] = ts
                    data = encode_scans(vals, lay)
                    try:
                        os.write(fd, data) if data else None
                    except BrokenPipeError:
                        return  # the reader closed the device
                    self.sent_counts.append(counts)
                    self.sent_timestamps.append(ts)
                    k = due
                self._stop.wait(self.batch_s)
        finally:
            os.close(fd)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def cleanup(self) -> None:
        self.stop()
        if self._own_root:
            shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> "EmulatedIIODevice":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.cleanup()
