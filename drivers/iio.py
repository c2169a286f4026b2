"""Gyros bound to Linux kernel IIO drivers: discovery, sysfs reads, the buffered path.

The Linux Industrial I/O subsystem exposes every bound sensor as a folder
``/sys/bus/iio/devices/iio:deviceN`` (Documentation/ABI/testing/sysfs-bus-iio):

``name``                          the driver's device name (``mpu6050``, ``icm42688-gyro``...)
``in_anglvel_{x,y,z}_raw``        one reading in counts (polled path)
``in_anglvel_scale``              rad/s per count, shared by the axes (or ``in_anglvel_x_scale``...)
``in_anglvel_offset``             counts added before scaling, when the driver has one
``sampling_frequency``            Hz (also ``in_anglvel_sampling_frequency``)
``scan_elements/*_en|_index|_type``  which channels go into the buffer, in which order, how
``buffer/enable``, ``buffer/length``  start/stop the buffer, its depth in scans
``trigger/current_trigger``       the trigger that fills it (drivers with a hardware FIFO set their own)
``current_timestamp_clock``       the clock of ``in_timestamp`` (realtime unless changed)

and the buffer itself is read from the character device ``/dev/iio:deviceN``
(Documentation/driver-api/iio/buffers.rst).  A *scan* holds one sample of each
enabled element in ``_index`` order; each element starts at a multiple of its
own size (storagebits/8 × repeat) and the scan is padded to a multiple of its
largest element (drivers/iio/industrialio-buffer.c, iio_compute_scan_bytes).
An element's ``_type`` reads ``[be|le]:[s|u]bits/storagebits[Xrepeat]>>shift``
(sysfs-bus-iio, "scan_elements/<type>_type"): the value is the storage word in
that byte order, shifted right by ``shift``, masked to ``bits`` and
sign-extended when ``s``.

Decoding runs in one numba kernel over a whole read (no Python per scan).
:class:`IIOSource` is a recorder source producing the same SampleBlocks as the
I2C and serial drivers: values are ``(raw + offset) × scale`` rad/s, times the
buffer's own timestamp channel mapped to the recorder's time base.

Kernel drivers this has been checked against (channel names and scan types
from their sources in torvalds/linux, drivers/iio/...):

=================  ========================  ===============================
driver             device ``name``           gyro scan type
=================  ========================  ===============================
inv_mpu6050        ``mpu6050``, ``mpu9250``  ``be:s16/16>>0`` (imu/inv_mpu6050/inv_mpu_core.c,
                                             scale 0.001064724 rad/s at ±2000 °/s)
inv_icm42600       ``icm42688-gyro``         ``be:s16/16>>0`` (imu/inv_icm42600/inv_icm42600_gyro.c,
                                             name ``"%s-gyro"``)
st_lsm6dsx         ``lsm6dso_gyro``          ``le:s16/16>>0`` (imu/st_lsm6dsx/st_lsm6dsx_core.c)
bmg160             ``bmg160``                ``le:s16/16>>0`` (gyro/bmg160_core.c)
st_gyro            ``l3gd20h``...            ``le:s16/16>>0`` (gyro/st_gyro_core.c)
=================  ========================  ===============================

Timestamps (``in_timestamp``) are ``le:s64/64>>0`` on little-endian hosts
(IIO_CHAN_SOFT_TIMESTAMP, CPU order).
"""

from __future__ import annotations

import errno
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from hil.block import SampleBlock, Status
from hil.errors import BadInput, DeviceError
from hil.events import Event
from hil.paths import close_quietly
from hil.protocols import Source

__all__ = ["SYSFS_ROOT", "DEV_ROOT", "ScanType", "ScanElement", "ScanLayout", "parse_type",
           "format_type", "scan_layout", "decode_scans", "IIODeviceInfo", "discover", "find_device",
           "read_polled", "IIOConfig", "IIOSource", "scan_iio", "TIMESTAMP_CLOCKS"]

#: Where the kernel lists IIO devices, and where their character devices live.
SYSFS_ROOT = "/sys/bus/iio/devices"
DEV_ROOT = "/dev"

#: Axes of a gyro and the IIO channel type of angular rate (sysfs-bus-iio: in_anglvel_*).
AXES = ("x", "y", "z")
ANGLVEL = "in_anglvel"
TIMESTAMP = "in_timestamp"

#: ``current_timestamp_clock`` values (sysfs-bus-iio) and the host clock each one is.
TIMESTAMP_CLOCKS = {
    "realtime": time.CLOCK_REALTIME,
    "monotonic": time.CLOCK_MONOTONIC,
    "monotonic_raw": getattr(time, "CLOCK_MONOTONIC_RAW", time.CLOCK_MONOTONIC),
    "realtime_coarse": getattr(time, "CLOCK_REALTIME_COARSE", time.CLOCK_REALTIME),
    "monotonic_coarse": getattr(time, "CLOCK_MONOTONIC_COARSE", time.CLOCK_MONOTONIC),
    "boottime": getattr(time, "CLOCK_BOOTTIME", time.CLOCK_MONOTONIC),
    "tai": getattr(time, "CLOCK_TAI", time.CLOCK_REALTIME),
}

#: Storage sizes the IIO core lays out (whole bytes; the decoder reads up to 8).
_STORAGE_BITS = (8, 16, 32, 64)

_TYPE_RE = re.compile(r"^(be|le):([su])(\d+)/(\d+)(?:X(\d+))?>>(\d+)$")


# =========================================================================== layouts


@dataclass(frozen=True)
class ScanType:
    """One scan element's ``_type``: ``[be|le]:[s|u]bits/storagebits[Xrepeat]>>shift``."""

    big_endian: bool
    signed: bool
    bits: int
    storagebits: int
    shift: int = 0
    repeat: int = 1

    @property
    def nbytes(self) -> int:
        """Bytes the element takes in a scan (and its alignment)."""
        return self.storagebits // 8 * self.repeat


def parse_type(text: str, where: str = "type") -> ScanType:
    """Parse a scan element type; a malformed one is a BadInput naming ``where``."""
    s = text.strip()
    m = _TYPE_RE.match(s)
    if m is None:
        raise BadInput(f"{where}: {s!r} is not a scan element type "
                       f"([be|le]:[s|u]bits/storagebits[Xrepeat]>>shift, e.g. be:s16/16>>0)")
    endian, sign, bits, storage, repeat, shift = m.groups()
    bits, storage, shift = int(bits), int(storage), int(shift)
    repeat = int(repeat) if repeat is not None else 1
    if storage not in _STORAGE_BITS:
        raise BadInput(f"{where}: {s!r}: storage of {storage} bits (expected one of "
                       f"{', '.join(map(str, _STORAGE_BITS))})")
    if not 1 <= bits or bits + shift > storage:
        raise BadInput(f"{where}: {s!r}: {bits} bits shifted by {shift} do not fit in {storage}")
    if repeat < 1:
        raise BadInput(f"{where}: {s!r}: repeat must be >= 1")
    return ScanType(endian == "be", sign == "s", bits, storage, shift, repeat)


def format_type(t: ScanType) -> str:
    """The sysfs text of a type, as the kernel prints it (iio_show_fixed_type)."""
    rep = f"X{t.repeat}" if t.repeat > 1 else ""
    return (f"{'be' if t.big_endian else 'le'}:{'s' if t.signed else 'u'}{t.bits}/"
            f"{t.storagebits}{rep}>>{t.shift}")


@dataclass(frozen=True)
class ScanElement:
    """An enabled element: its sysfs name (``in_anglvel_x``), ``_index`` and ``_type``."""

    name: str
    index: int
    type: ScanType


@dataclass(frozen=True)
class ScanLayout:
    """Elements in scan order, the byte offset of each, and the scan size."""

    elements: tuple[ScanElement, ...]
    offsets: tuple[int, ...]
    scan_bytes: int

    def column(self, name: str) -> int:
        """First decoded column of element ``name`` (each element gives ``repeat`` columns)."""
        col = 0
        for e in self.elements:
            if e.name == name:
                return col
            col += e.type.repeat
        raise KeyError(name)

    @property
    def columns(self) -> int:
        return sum(e.type.repeat for e in self.elements)


def _align(offset: int, size: int) -> int:
    # The kernel uses ALIGN(); for the power-of-two sizes it is given this is the same.
    return -(-offset // size) * size


def scan_layout(elements, where: str = "scan_elements") -> ScanLayout:
    """Lay out enabled elements as the IIO core does (iio_compute_scan_bytes):
    ascending ``_index``, each element at a multiple of its size, the scan
    padded to a multiple of the largest element."""
    els = tuple(sorted(elements, key=lambda e: e.index))
    idx = [e.index for e in els]
    if len(set(idx)) != len(idx):
        dup = next(i for i in idx if idx.count(i) > 1)
        names = ", ".join(e.name for e in els if e.index == dup)
        raise BadInput(f"{where}: index {dup} is used by two elements ({names})")
    off = 0
    largest = 1
    offsets = []
    for e in els:
        n = e.type.nbytes
        off = _align(off, n)
        offsets.append(off)
        off += n
        largest = max(largest, n)
    return ScanLayout(els, tuple(offsets), _align(off, largest) if els else 0)


@numba.njit(cache=True)
def _decode_kernel(buf, nscans, scan_bytes, offsets, sizes, big, signed, bits, shift, repeat, out):
    """Decode ``nscans`` scans of ``buf`` into ``out[nscans, columns]`` (int64).

    Per element: the storage word (``sizes`` bytes, big or little endian),
    shifted right by ``shift``, cut to ``bits``, sign-extended when signed.
    Values of 64-bit unsigned elements above 2**63 wrap (no IIO gyro or
    timestamp has them).
    """
    col = 0
    for e in range(offsets.shape[0]):
        size = sizes[e]
        # the field's top bit to bit 63, then back down: the arithmetic shift
        # sign-extends, the logical one zero-fills (no mask, no branch per value)
        up = np.uint64(64 - bits[e] - shift[e])
        down = np.uint64(64 - bits[e])
        sgn = signed[e]
        for r in range(repeat[e]):
            first = offsets[e] + r * size
            for s in range(nscans):
                p = s * scan_bytes + first
                w = np.uint64(0)
                if big[e]:
                    for k in range(size):
                        w = (w << np.uint64(8)) | np.uint64(buf[p + k])
                else:
                    for k in range(size - 1, -1, -1):
                        w = (w << np.uint64(8)) | np.uint64(buf[p + k])
                w = w << up
                if sgn:
                    out[s, col] = np.int64(w) >> np.int64(down)
                else:
                    out[s, col] = np.int64(w >> down)
            col += 1


def _layout_arrays(layout: ScanLayout):
    els = layout.elements
    return (np.array(layout.offsets, np.int64),
            np.array([e.type.storagebits // 8 for e in els], np.int64),
            np.array([e.type.big_endian for e in els], np.bool_),
            np.array([e.type.signed for e in els], np.bool_),
            np.array([e.type.bits for e in els], np.int64),
            np.array([e.type.shift for e in els], np.int64),
            np.array([e.type.repeat for e in els], np.int64))


def decode_scans(data, layout: ScanLayout) -> np.ndarray:
    """Whole scans of ``data`` (bytes or uint8 array) as int64 ``[scans, columns]``.

    Trailing bytes short of a scan are ignored (the caller keeps them)."""
    buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data
    n = buf.shape[0] // layout.scan_bytes if layout.scan_bytes else 0
    out = np.empty((n, layout.columns), np.int64)
    if n:
        _decode_kernel(buf, n, layout.scan_bytes, *_layout_arrays(layout), out)
    return out


# =========================================================================== sysfs


def _sysfs(path: Path, op, what: str = "", value=None):
    """Run ``op()`` on a sysfs file: a missing file or one we may not touch is a
    BadInput naming it; any other failure (the driver refused, the device went
    away) a DeviceError."""
    try:
        return op()
    except FileNotFoundError:
        raise BadInput(f"{path}: missing{' (' + what + ')' if what else ''}") from None
    except PermissionError:
        raise BadInput(f"{path}: permission denied (a udev rule giving your group access to "
                       f"the IIO device, or root; docs/hardware.md)") from None
    except OSError as e:
        act = "cannot read" if value is None else f"write of {value!r} refused"
        raise DeviceError(f"{path}: {act} ({e.strerror})") from None


def _read_text(path: Path, what: str = "") -> str:
    return _sysfs(path, lambda: path.read_text(encoding="ascii", errors="replace").strip(), what)


def _read_number(path: Path, what: str = "", kind=float):
    text = _read_text(path, what)
    try:
        return kind(text)
    except ValueError:
        raise BadInput(f"{path}: {text!r} is not a number{' (' + what + ')' if what else ''}") from None


def _write_text(path: Path, value) -> None:
    def write():
        with open(path, "w", encoding="ascii") as f:
            f.write(f"{value}\n")

    _sysfs(path, write, value=value)


@dataclass(frozen=True)
class IIODeviceInfo:
    """What discovery learns of one IIO device."""

    id: str                      # iio:deviceN
    path: str                    # its sysfs folder
    name: str                    # the driver's device name
    axes: tuple[str, ...]        # gyro axes with a _raw file or a scan element
    scale: float | None          # rad/s per count (None: no scale file)
    offset: float                # counts added before scaling
    sampling_frequency: float | None
    buffered: bool               # has buffer/ and scan_elements/
    scan_types: dict = field(default_factory=dict)  # element -> type text
    timestamp_clock: str = "realtime"
    trigger: str | None = None

    @property
    def is_gyro(self) -> bool:
        return bool(self.axes)

    def as_dict(self) -> dict:
        return {"id": self.id, "path": self.path, "name": self.name, "axes": list(self.axes),
                "scale": self.scale, "offset": self.offset,
                "sampling_frequency": self.sampling_frequency, "buffered": self.buffered,
                "scan_types": dict(self.scan_types), "timestamp_clock": self.timestamp_clock,
                "trigger": self.trigger}


def _scale_file(dev: Path, axis: str) -> Path | None:
    for p in (dev / f"{ANGLVEL}_scale", dev / f"{ANGLVEL}_{axis}_scale"):
        if p.exists():
            return p
    return None


def _scale(dev: Path, axes) -> float | None:
    """The shared scale, or the per-axis ones if they are all equal."""
    vals = []
    for a in axes:
        p = _scale_file(dev, a)
        if p is None:
            return None
        vals.append(_read_number(p, "rad/s per count"))
    if vals and any(v != vals[0] for v in vals):
        raise BadInput(f"{dev}: in_anglvel_[xyz]_scale differ ({', '.join(map(repr, vals))}); "
                       f"one scale per gyro is supported")
    return vals[0] if vals else None


def _device_number(dev_id: str) -> int | None:
    m = re.fullmatch(r"iio:device(\d+)", dev_id)
    return int(m.group(1)) if m else None


def read_device(path) -> IIODeviceInfo:
    """Read one device folder (BadInput for a folder that is not one)."""
    dev = Path(path)
    name = _read_text(dev / "name", "the device name")
    se = dev / "scan_elements"
    axes = tuple(a for a in AXES if (dev / f"{ANGLVEL}_{a}_raw").exists()
                 or (se / f"{ANGLVEL}_{a}_en").exists())
    scale = _scale(dev, axes) if axes else None
    off_p = dev / f"{ANGLVEL}_offset"
    offset = _read_number(off_p, "counts") if off_p.exists() else 0.0
    freq = None
    for p in (dev / f"{ANGLVEL}_sampling_frequency", dev / "sampling_frequency"):
        if p.exists():
            freq = _read_number(p, "Hz")
            break
    types = {}
    if se.is_dir():
        for t in sorted(se.glob("*_type")):
            types[t.name[:-len("_type")]] = _read_text(t)
    clock_p = dev / "current_timestamp_clock"
    clock = _read_text(clock_p) if clock_p.exists() else "realtime"
    trig_p = dev / "trigger" / "current_trigger"
    trig = (_read_text(trig_p) or None) if trig_p.exists() else None
    return IIODeviceInfo(dev.name, str(dev), name, axes, scale, offset, freq,
                         (dev / "buffer").is_dir() and se.is_dir(), types, clock, trig)


def discover(root: str | os.PathLike = SYSFS_ROOT) -> list[IIODeviceInfo]:
    """Every ``iio:deviceN`` under ``root`` (a folder that is absent: none)."""
    r = Path(root)
    if not r.is_dir():
        return []
    devs = [p for p in r.iterdir() if _device_number(p.name) is not None]
    return [read_device(p) for p in sorted(devs, key=lambda p: _device_number(p.name))]


def find_device(device: str, root: str | os.PathLike = SYSFS_ROOT, where: str = "device") -> IIODeviceInfo:
    """The device named ``device``: an id (``iio:device0``) or a driver name (``mpu6050``)."""
    r = Path(root)
    if _device_number(device) is not None:
        p = r / device
        if not p.is_dir():
            raise DeviceError(f"{p}: no such IIO device (list them with hil scan --iio)")
        return read_device(p)
    found = [d for d in discover(r) if d.name == device]
    if not found:
        names = ", ".join(f"{d.id} ({d.name})" for d in discover(r)) or "none"
        raise DeviceError(f"{where}: no IIO device named {device!r} under {r} (found: {names})")
    if len(found) > 1:
        raise BadInput(f"{where}: {len(found)} IIO devices are named {device!r} "
                       f"({', '.join(d.id for d in found)}); give the id instead")
    return found[0]


def read_polled(info: IIODeviceInfo, axes=AXES) -> np.ndarray:
    """One reading of ``in_anglvel_{axis}_raw`` per axis: int64[len(axes)]."""
    dev = Path(info.path)
    return np.array([_read_number(dev / f"{ANGLVEL}_{a}_raw", "counts", int) for a in axes], np.int64)


def scan_iio(root: str | os.PathLike = SYSFS_ROOT) -> list[IIODeviceInfo]:
    """``hil scan --iio``: the IIO devices under ``root``, gyros or not."""
    return discover(root)


# =========================================================================== config


_IIO_KEYS = ("name", "device", "mode", "sampling_frequency", "buffer_length", "trigger",
             "sysfs_root", "dev_root", "axes", "watermark")
_ARRAY_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class IIOConfig:
    """One ``[[iio]]`` table (docs/config.md)."""

    name: str
    device: str
    mode: str = "buffer"             # "buffer" (scan elements + /dev/iio:deviceN) or "sysfs" (polled)
    sampling_frequency: float | None = None
    buffer_length: int = 1024
    trigger: str | None = None
    sysfs_root: str = SYSFS_ROOT
    dev_root: str = DEV_ROOT
    axes: tuple[str, ...] = AXES
    where: str = "[[iio]]"

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(f"{self.name}.{a}" for a in self.axes)

    @classmethod
    def from_dict(cls, t: dict, where: str, base_dir: Path | None = None) -> "IIOConfig":
        unknown = sorted(set(t) - set(_IIO_KEYS))
        if unknown:
            raise BadInput(f"{where}.{unknown[0]}: unknown key (known: {', '.join(_IIO_KEYS)})")
        for key in ("name", "device"):
            if key not in t:
                raise BadInput(f"{where}.{key}: missing")
            if not isinstance(t[key], str) or not t[key]:
                raise BadInput(f"{where}.{key}: expected a string, got {t[key]!r}")
        if not _ARRAY_RE.match(t["name"]):
            raise BadInput(f"{where}.name: {t['name']!r} is not an array name (letters, digits, _)")
        mode = t.get("mode", "buffer")
        if mode not in ("buffer", "sysfs"):
            raise BadInput(f"{where}.mode: expected \"buffer\" or \"sysfs\", got {mode!r}")
        freq = t.get("sampling_frequency")
        if freq is not None and (isinstance(freq, bool) or not isinstance(freq, (int, float)) or freq <= 0):
            raise BadInput(f"{where}.sampling_frequency: expected a rate in Hz > 0, got {freq!r}")
        length = t.get("buffer_length", 1024)
        if isinstance(length, bool) or not isinstance(length, int) or length < 2:
            raise BadInput(f"{where}.buffer_length: expected an integer >= 2 (scans), got {length!r}")
        trig = t.get("trigger")
        if trig is not None and not isinstance(trig, str):
            raise BadInput(f"{where}.trigger: expected a trigger name, got {trig!r}")
        axes = t.get("axes", list(AXES))
        if (not isinstance(axes, list) or not axes or any(a not in AXES for a in axes)
                or len(set(axes)) != len(axes)):
            raise BadInput(f"{where}.axes: expected a list of distinct axes among x, y, z, got {axes!r}")

        def path(key, default):
            v = t.get(key, default)
            if not isinstance(v, str) or not v:
                raise BadInput(f"{where}.{key}: expected a folder path, got {v!r}")
            p = Path(v)
            if not p.is_absolute() and base_dir is not None:
                p = base_dir / p
            return str(p)

        return cls(t["name"], t["device"], mode, None if freq is None else float(freq), length, trig,
                   path("sysfs_root", SYSFS_ROOT), path("dev_root", DEV_ROOT),
                   tuple(a for a in AXES if a in axes), where)


# =========================================================================== the source


class IIOSource(Source):
    """An IIO gyro as a recorder source (see :mod:`hil.recorder`).

    Buffered mode (``mode = "buffer"``): the buffer is stopped, the gyro axes
    and ``in_timestamp`` are enabled and every other element disabled, the
    trigger, sampling frequency and buffer length are set, the buffer
    started, and ``/dev/iio:deviceN`` opened non-blocking.  Each poll reads
    what the kernel holds, decodes whole scans in one kernel call and returns
    a block whose times come from the timestamp channel:
    ``t = timestamp − (clock_now − now_ns)`` with ``clock_now`` read at the
    first poll in the device's ``current_timestamp_clock``.  Scans stamped
    before the recording's start are dropped (counted in ``scans_before_start``).
    A step of more than 1.5 periods between scans marks the next sample
    ``GAP_BEFORE`` and counts the missing ones (the kernel FIFO drops scans
    when it is full).

    Sysfs mode (``mode = "sysfs"``): each poll reads ``in_anglvel_*_raw``
    once, stamped with the poll time: one sample per poll, for slow checks.

    A device that goes away (end of file or ENODEV on the character device,
    its sysfs folder gone) ends the source: the poll returns what was read
    and a ``device_lost`` event, the next one raises DeviceError (exit 3
    after the log is finalized).
    """

    def __init__(self, config: IIOConfig, *, read_size: int = 1 << 16, until_ns: int | None = None,
                 end_wait_s: float = 1.0) -> None:
        self.config = config
        self.until_ns = until_ns
        self.end_wait_s = float(end_wait_s)
        self.scans_after_end = 0
        self.name = config.name
        self.info = find_device(config.device, config.sysfs_root, f"{config.where}.device")
        dev = Path(self.info.path)
        self._dev = dev
        if not self.info.is_gyro:
            raise BadInput(f"{config.where}.device: {dev} ({self.info.name}) has no in_anglvel channels")
        missing = [a for a in config.axes if a not in self.info.axes]
        if missing:
            raise BadInput(f"{config.where}.axes: {dev} ({self.info.name}) has no in_anglvel_{missing[0]}")
        if self.info.scale is None:
            raise BadInput(f"{dev}/in_anglvel_scale: missing (the driver gives no rad/s per count)")
        self.scale = float(self.info.scale)
        self.offset = float(self.info.offset)
        self.layout: ScanLayout | None = None
        self.period_ns: float | None = None
        self.offset_ns: int | None = None   # timestamp - recorder time, fixed at the first poll
        self.scans = 0
        self.scans_before_start = 0
        self.lost = 0
        self.gaps = 0
        self._seq = -1  # sequence number of the last scan
        self._last_ts: int | None = None
        self._pending = b""
        self._failed: str | None = None
        self._fd: int | None = None
        self._read_size = int(read_size)
        self._started = False
        self._clock = TIMESTAMP_CLOCKS.get(self.info.timestamp_clock)
        if config.mode == "buffer":
            if self._clock is None:
                raise BadInput(f"{dev}/current_timestamp_clock: unknown clock "
                               f"{self.info.timestamp_clock!r} (known: {', '.join(TIMESTAMP_CLOCKS)})")
            self._start_buffer()
        elif config.sampling_frequency is not None:
            self._set_frequency(config.sampling_frequency)

    # -- set-up -------------------------------------------------------------
    def _set_frequency(self, hz: float) -> None:
        for p in (self._dev / f"{ANGLVEL}_sampling_frequency", self._dev / "sampling_frequency"):
            if p.exists():
                _write_text(p, f"{hz:g}")
                got = _read_number(p, "Hz")
                if abs(got - hz) > 1e-6 * hz:
                    raise BadInput(f"{self.config.where}.sampling_frequency: {hz:g} Hz asked, "
                                   f"{p} reads {got:g} Hz (the driver's nearest)")
                return
        raise BadInput(f"{self.config.where}.sampling_frequency: {self._dev} has no sampling_frequency")

    def _start_buffer(self) -> None:
        cfg, dev = self.config, self._dev
        if not self.info.buffered:
            raise BadInput(f"{dev}: no buffer/ or scan_elements/ (the driver has no buffer; "
                           f"use mode = \"sysfs\")")
        se = dev / "scan_elements"
        _write_text(dev / "buffer" / "enable", 0)
        wanted = {f"{ANGLVEL}_{a}" for a in cfg.axes} | {TIMESTAMP}
        if not (se / f"{TIMESTAMP}_en").exists():
            raise BadInput(f"{se}/{TIMESTAMP}_en: missing (the buffer has no timestamp channel)")
        elements = []
        for en in sorted(se.glob("*_en")):
            el = en.name[:-3]
            on = el in wanted
            _write_text(en, 1 if on else 0)
            if not on:
                continue
            if _read_number(en, "", int) != 1:
                raise BadInput(f"{en}: the driver refused to enable {el}")
            idx = _read_number(se / f"{el}_index", "scan index", int)
            typ = parse_type(_read_text(se / f"{el}_type", "scan type"), str(se / f"{el}_type"))
            elements.append(ScanElement(el, idx, typ))
        self.layout = scan_layout(elements, str(se))
        ts = next(e for e in self.layout.elements if e.name == TIMESTAMP)
        if ts.type.bits != 64 or not ts.type.signed:
            raise BadInput(f"{se}/{TIMESTAMP}_type: {format_type(ts.type)} (expected a signed "
                           f"64-bit timestamp in ns)")
        self._cols = [self.layout.column(f"{ANGLVEL}_{a}") for a in cfg.axes]
        self._ts_col = self.layout.column(TIMESTAMP)
        if cfg.trigger is not None:
            _write_text(dev / "trigger" / "current_trigger", cfg.trigger)
        if cfg.sampling_frequency is not None:
            self._set_frequency(cfg.sampling_frequency)
        freq = self.config.sampling_frequency or self.info.sampling_frequency
        if freq is None:
            p = dev / "sampling_frequency"
            freq = _read_number(p, "Hz") if p.exists() else None
        self.period_ns = 1e9 / freq if freq else None
        decode_scans(bytes(self.layout.scan_bytes), self.layout)  # compile the decoder before the start
        _write_text(dev / "buffer" / "length", cfg.buffer_length)
        _write_text(dev / "buffer" / "enable", 1)
        self._started = True
        node = Path(cfg.dev_root) / self.info.id
        try:
            self._fd = os.open(node, os.O_RDONLY | os.O_NONBLOCK)
        except FileNotFoundError:
            self._stop_buffer()
            raise DeviceError(f"{node}: missing (is the IIO character device created? "
                              f"check udev and dev_root)") from None
        except PermissionError:
            self._stop_buffer()
            raise DeviceError(f"{node}: permission denied (a udev rule giving your group "
                              f"read access, or run as root; see docs/hardware.md)") from None
        except OSError as e:
            self._stop_buffer()
            raise DeviceError(f"{node}: cannot open ({e.strerror})") from None
        self._node = node

    def _stop_buffer(self) -> None:
        if self._started:
            self._started = False
            try:
                _write_text(self._dev / "buffer" / "enable", 0)
            except (BadInput, DeviceError):
                pass  # the device went away: nothing left to stop

    # -- source protocol ----------------------------------------------------
    def devices(self) -> list[dict]:
        i, c = self.info, self.config
        d = {"name": c.name, "part": i.name, "bus": "iio", "iio_device": i.id, "sysfs": i.path,
             "mode": c.mode, "scale_rad_s": repr(self.scale), "offset_counts": repr(self.offset),
             "sampling_frequency_hz": "" if i.sampling_frequency is None else repr(i.sampling_frequency),
             "timestamp_clock": i.timestamp_clock, "channels": list(c.channels)}
        if self.layout is not None:
            d["scan"] = ",".join(f"{e.name}@{o}:{format_type(e.type)}"
                                 for e, o in zip(self.layout.elements, self.layout.offsets))
            d["scan_bytes"] = str(self.layout.scan_bytes)
        return [d]

    def _lost(self, why: str, now_ns: int) -> Event:
        self._failed = f"IIO array {self.name}: {why}"
        return Event(int(now_ns), "device_lost", why, "error", self.name)

    def _read_all(self) -> tuple[bytes, str | None]:
        chunks = []
        while True:
            try:
                data = os.read(self._fd, self._read_size)
            except BlockingIOError:
                return b"".join(chunks), None
            except OSError as e:
                if e.errno == errno.EINTR:
                    continue
                return b"".join(chunks), f"{self._node}: read failed ({e.strerror})"
            if not data:
                return b"".join(chunks), f"{self._node}: end of file (the device was removed)"
            chunks.append(data)

    def poll(self, now_ns: int):
        if self._failed is not None:
            raise DeviceError(self._failed)
        if self.config.mode == "sysfs":
            return self._poll_sysfs(int(now_ns))
        if self.offset_ns is None:
            self.offset_ns = time.clock_gettime_ns(self._clock) - int(now_ns)
        data, err = self._read_all()
        if err is None and self.until_ns is not None and now_ns >= self.until_ns:
            data, err = self._read_to_end(data)
        if err is None and not self._dev.is_dir():
            err = f"{self._dev}: gone (the device was removed)"
        events = []
        if err is not None:
            events.append(self._lost(err, now_ns))
        buf = self._pending + data
        n = len(buf) // self.layout.scan_bytes
        self._pending = buf[n * self.layout.scan_bytes:]
        block = self._block(buf[:n * self.layout.scan_bytes], int(now_ns)) if n else None
        return ([block] if block is not None else []), events

    def _read_to_end(self, data: bytes) -> tuple[bytes, str | None]:
        """The last poll: wait (at most ``end_wait_s``) for a scan stamped after the end,
        so every scan stamped up to it is in the recording."""
        end = self.until_ns + self.offset_ns
        deadline = time.monotonic() + self.end_wait_s
        sb = self.layout.scan_bytes
        while True:
            buf = self._pending + data
            n = len(buf) // sb
            if n and decode_scans(buf[(n - 1) * sb:n * sb], self.layout)[0, self._ts_col] > end:
                return data, None
            if time.monotonic() >= deadline:
                return data, None
            time.sleep(0.002)
            more, err = self._read_all()
            data += more
            if err is not None:
                return data, err

    def _block(self, data: bytes, now_ns: int) -> SampleBlock | None:
        raw = decode_scans(data, self.layout)
        t = raw[:, self._ts_col] - self.offset_ns
        keep = t >= 0
        if not keep.all():
            self.scans_before_start += int((~keep).sum())
            raw, t = raw[keep], t[keep]
        if self.until_ns is not None:
            late = t > self.until_ns
            if late.any():
                self.scans_after_end += int(late.sum())
                raw, t = raw[~late], t[~late]
        if raw.shape[0] == 0:
            return None
        counts = raw[:, self._cols]
        ts = raw[:, self._ts_col]
        status = np.zeros(counts.shape, np.uint8)
        missed = np.zeros(ts.shape[0], np.int64)
        if self.period_ns:
            prev = np.concatenate([[self._last_ts if self._last_ts is not None else ts[0]], ts[:-1]])
            dt = ts - prev
            if (dt < 0).any():
                k = int(np.flatnonzero(dt < 0)[0])
                self._failed = (f"IIO array {self.name}: timestamp went back by {-int(dt[k])} ns "
                                f"at scan {self.scans + k}")
                keep = np.arange(ts.shape[0]) < k  # what came before it is kept
                counts, ts, t, dt, status = counts[keep], ts[keep], t[keep], dt[keep], status[keep]
                missed = missed[keep]
                if ts.shape[0] == 0:
                    return None
            big = dt > 1.5 * self.period_ns
            missed[big] = np.rint(dt[big] / self.period_ns).astype(np.int64) - 1
            status[missed > 0] |= np.uint8(Status.GAP_BEFORE)
            self.lost += int(missed.sum())
            self.gaps += int((missed > 0).sum())
        if self._last_ts is None:
            steps = np.concatenate([[0], 1 + missed[1:]])
            seq = np.cumsum(steps)
        else:
            seq = self._seq + np.cumsum(1 + missed)
        self._seq = int(seq[-1])
        self._last_ts = int(ts[-1])
        self.scans += counts.shape[0]
        values = (counts.astype(np.float64) + self.offset) * self.scale
        return SampleBlock(self.name, self.config.channels, np.ascontiguousarray(t, np.int64),
                           np.ascontiguousarray(values), counts.astype(np.int32), status,
                           np.ascontiguousarray(seq, np.int64), recv_ns=now_ns)

    def _poll_sysfs(self, now_ns: int):
        if not self._dev.is_dir():
            return [], [self._lost(f"{self._dev}: gone (the device was removed)", now_ns)]
        try:
            counts = read_polled(self.info, self.config.axes)[None, :]
        except (BadInput, DeviceError) as e:
            return [], [self._lost(str(e), now_ns)]
        values = (counts.astype(np.float64) + self.offset) * self.scale
        block = SampleBlock(self.name, self.config.channels, np.array([now_ns], np.int64), values,
                            counts.astype(np.int32), np.zeros(counts.shape, np.uint8),
                            np.array([self._seq + 1], np.int64), recv_ns=now_ns)
        self._seq += 1
        self.scans += 1
        return [block], []

    def iio_counters(self) -> dict:
        return {"scans": self.scans, "lost": self.lost, "gaps": self.gaps,
                "before_start": self.scans_before_start, "after_end": self.scans_after_end}

    def close(self) -> None:
        close_quietly(self._fd)
        self._fd = None
        self._stop_buffer()
