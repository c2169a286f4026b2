"""An emulated serial gyro array on a pseudo-terminal, with fault injection.

N emulated analog vibratory gyros (:class:`hil.emulator.EmulatedArray`: the
truth model of DESIGN.md §3 and the sensor error model) sampled by an
emulated ADC at the configured rate, quantized to counts with the configured
scale and streamed as protocol frames (``docs/serial-protocol.md``) or CSV
lines on a pty, in real time: the device runs on the wall clock and makes
frames in blocks of ``block_s`` (5 ms), so no Python runs per sample.

It behaves like firmware behind USB CDC-ACM:

* it streams while a host holds the port open (the pty master reports a
  hang-up while no one has the slave open) and drops what it samples while no
  host is connected — like firmware that waits for DTR — starting each
  connection with one 0x00 delimiter;
* it keeps sampling while the host is slow: frames wait in a transmit buffer
  of ``tx_buffer`` bytes (4 MB, seconds of data) and the oldest are dropped
  when it overflows;
* its clock is a free-running u32 µs counter (``clock_start_us``, default 0,
  so a start near 2**32 tests the wrap) that may run ``clock_ppm`` fast or slow.

Faults (``[[emulation.faults]]`` in the bench config, :class:`SerialFault`):
``bitflip`` (flip ``bits`` random bits of a frame), ``drop`` (remove
``bytes`` random bytes of a frame), ``garbage`` (insert a burst of ``bytes``
random bytes before a frame), ``truncate`` (cut a frame short and end it),
``hangup`` (close the pty for ``duration`` s and open a new one). Each kind
hits ``rate`` frames per second from ``start`` for ``duration`` s (at most
``count`` times); fault times count from the moment the first host opened
the port (streaming starts then, as with firmware waiting for DTR), so a
fault lands at the same point of a recording however long the host took to
start. A fault may land on a frame's delimiter, and garbage may or
may not end in 0x00, so one fault can cost the next frame too; the
:class:`Ledger` records for every frame made whether it went out intact and
if not why, so tests know exactly which frames a receiver can recover.

A hang-up closes the pty master (the host's reads fail) and opens a new pty;
its path changes, so give the device a ``link`` path: it keeps a symlink
there pointing at the current pty (replaced atomically on reopen) and hosts
open the link. ``hil emulate serial`` makes one in a temporary folder when
the config has a hangup fault.
"""

from __future__ import annotations

import math
import os
import select
import tempfile
import threading
import time
import tty

import numpy as np

from drivers.config import SERIAL_FAULT_KINDS, EmulationConf, SerialFault
from drivers.serial import SerialConfig
from drivers.serial_protocol import SampleFormat, encode_csv_line, encode_frames
from hil.emulator import EmulatedArray
from hil.paths import close_quietly

__all__ = ["Ledger", "EmulatedSerialDevice", "FATE"]

_U32 = 0xFFFFFFFF

#: Ledger fate bits of a frame (0 = went out intact).
FATE = {
    "bitflip": 1,  # bits flipped in its bytes or its delimiter
    "drop": 2,  # bytes removed from it or its delimiter
    "truncate": 4,  # cut short
    "merged": 8,  # the bytes before it were not a clean delimiter (garbage, a damaged frame)
    "overflow": 16,  # dropped from a full transmit buffer
    "no_host": 32,  # made while no host had the port open (or cut off by a disconnect)
    "hangup": 64,  # made while the pty was closed by a hangup fault, or lost with it
}


# =========================================================================== config

# =========================================================================== ledger

class Ledger:
    """What the device made, frame by frame: its sequence number, device time,
    rows, fate (:data:`FATE` bits; 0 = went out intact) and, with
    ``keep_samples``, the counts it sent."""

    def __init__(self, keep_samples: bool = False) -> None:
        self.keep_samples = keep_samples
        self._lock = threading.Lock()
        self._k: list[np.ndarray] = []
        self._seq: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._rows: list[np.ndarray] = []
        self._fate: list[np.ndarray] = []
        self._samples: list[np.ndarray] = []

    def add(self, k, seq, t_us, rows, fate, samples=None) -> None:
        with self._lock:
            self._k.append(k)
            self._seq.append(seq)
            self._t.append(t_us)
            self._rows.append(rows)
            self._fate.append(fate)  # mutable until its bytes went out
            if self.keep_samples and samples is not None:
                self._samples.append(samples)

    def arrays(self) -> dict[str, np.ndarray]:
        """Concatenated: ``k`` (frame counter from 0), ``seq`` and ``t_us`` (as on
        the wire), ``rows``, ``fate``, and ``samples`` [rows, channels] if kept."""
        with self._lock:
            def cat(parts, dtype):
                return np.concatenate(parts) if parts else np.empty(0, dtype)

            out = {"k": cat(self._k, np.int64), "seq": cat(self._seq, np.int64),
                   "t_us": cat(self._t, np.int64), "rows": cat(self._rows, np.int64),
                   "fate": cat(self._fate, np.uint8).copy()}
            if self.keep_samples:
                out["samples"] = (np.concatenate(self._samples) if self._samples else None)
            return out


class _TxItem:
    __slots__ = ("data", "off", "fate", "ends", "lead_free")

    def __init__(self, data: bytes, fate: np.ndarray, ends: np.ndarray, lead_free: bool) -> None:
        self.data = data
        self.off = 0
        self.fate = fate  # the ledger's array for this block (updated in place)
        self.ends = ends  # byte offset after each frame's delimiter
        self.lead_free = lead_free  # frame 0 follows whatever was sent before


# =========================================================================== device

class EmulatedSerialDevice:
    """An emulated serial array served on a pty, in real time.

    ``start()`` opens the pty and streams from a thread (``stop()`` ends it);
    ``run()`` streams in the calling thread until ``stop()`` (the CLI). The
    port to open is :attr:`path` (the ``link`` if given, else the pty).
    ``counters`` and ``ledger`` say what was made, sent and damaged.
    """

    def __init__(self, config: SerialConfig, emulation: EmulationConf | None = None, *,
                 link: str | os.PathLike | None = None, seed: int | None = None,
                 faults: tuple[SerialFault, ...] | None = None, keep_samples: bool = False,
                 tx_buffer: int = 4 << 20, block_s: float = 0.02) -> None:
        emulation = emulation or EmulationConf.from_dict({})
        self.config = config
        self.emulation = emulation
        scenario = emulation.scenario_for(config)
        index_seed = emulation.seed if seed is None else seed
        self.array = EmulatedArray(scenario, gyros=config.channels, seed=index_seed,
                                   array=config.name)
        self.faults = tuple(f for f in (emulation.faults_for(config.name) if faults is None
                                        else faults) if f.kind in SERIAL_FAULT_KINDS)
        self._hangups = sorted((f for f in self.faults if f.kind == "hangup"),
                               key=lambda f: f.start)
        self._byte_faults = [f for f in self.faults if f.kind != "hangup"]
        self._rng = np.random.default_rng([index_seed, 0x5E41A1])
        self.ledger = Ledger(keep_samples)
        self.link = None if link is None else str(link)
        self.tx_cap = int(tx_buffer)
        self.R = config.rows
        self.rate_true = config.rate * (1.0 + emulation.clock_ppm * 1e-6)
        self.block_frames = max(1, int(round(block_s * config.rate / self.R)))
        self.max_block_frames = 20 * self.block_frames
        self.t_us0 = emulation.clock_start_us
        self.seq0 = emulation.seq_start
        self._warm = False
        self._lo, self._hi = {SampleFormat.INT16: (-(1 << 15), (1 << 15) - 1),
                              SampleFormat.INT24: (-(1 << 23), (1 << 23) - 1),
                              SampleFormat.INT32: (-(1 << 31), (1 << 31) - 1)}.get(
                                  config.fmt, (None, None))
        if config.mode == "csv":
            self._lo, self._hi = -(1 << 31), (1 << 31) - 1
        self.counters = {k: 0 for k in (
            "frames_made", "rows_made", "frames_sent", "bytes_sent", "bitflip", "drop",
            "truncate", "garbage", "hangup", "overflow_frames", "no_host_frames",
            "hangup_frames", "saturated", "connects")}
        self._master: int | None = None
        self._pty: str | None = None
        self._poll = None
        self._connected = False
        self._down_until: float | None = None
        self._tx: list[_TxItem] = []
        self._tx_bytes = 0
        self._delim = 10 if config.mode == "csv" else 0
        self._last_byte = self._delim
        self._made = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._fault_t0: float | None = None  # device s when the first host connected
        self._lock = threading.Lock()
        self.error: BaseException | None = None

    # -- pty ------------------------------------------------------------------
    @property
    def path(self) -> str:
        """What a host opens: the link if there is one, else the pty's slave path."""
        if self.link is not None:
            return self.link
        if self._pty is None:
            raise RuntimeError("device not started")
        return self._pty

    @property
    def pty(self) -> str | None:
        """The current pty slave path (changes after a hangup)."""
        return self._pty

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        self._pty = os.ttyname(slave)
        # the slave is not held: the master then reports POLLHUP until a host opens it
        os.close(slave)
        os.set_blocking(master, False)
        self._master = master
        self._poll = select.poll()
        self._poll.register(master, select.POLLOUT | select.POLLHUP)
        self._connected = False
        if self.link is not None:
            tmp = f"{self.link}.{os.getpid()}.tmp"
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            os.symlink(self._pty, tmp)
            os.replace(tmp, self.link)

    def _close_pty(self, fate: str) -> None:
        self._drop_tx(fate)
        close_quietly(self._master)
        self._master = None
        self._connected = False

    # -- lifecycle ----------------------------------------------------------------
    def open(self) -> str:
        """Create the pty (and link); return the path a host should open."""
        if not self._warm:
            self.warm_up()
            self._warm = True
        if self._master is None:
            self._open_pty()
        return self.path

    def warm_up(self) -> None:
        """Compile the truth model's, error model's and encoder's kernels on a throwaway
        copy of the array, so streaming starts on time (the real-time clock starts
        after this); the device's own stream and random draws are untouched."""
        cfg = self.config
        spare = EmulatedArray(self.array.scenario, gyros=cfg.channels, seed=1, array=cfg.name)
        block, _ = spare.read(self.block_frames * self.R)
        counts = block.values / cfg.scale
        if self._lo is not None:
            counts = np.clip(np.rint(counts), self._lo, self._hi)
        if cfg.mode == "csv":
            encode_csv_line(0, 0, counts[0].astype(np.int64))
        else:
            dtype = np.float32 if cfg.fmt is SampleFormat.FLOAT32 else np.int32
            encode_frames(np.zeros(1, np.int64), np.zeros(1, np.int64), counts[: self.R].astype(dtype),
                          self.R, cfg.fmt)

    def start(self) -> str:
        """Open the pty and stream from a background thread; return the path."""
        self.open()
        self._thread = threading.Thread(target=self._run_safe, name="emulated-serial", daemon=True)
        self._thread.start()
        return self.path

    def _run_safe(self) -> None:
        try:
            self.run()
        except BaseException as e:  # noqa: BLE001 - reported to whoever joins
            self.error = e

    def stop(self) -> None:
        """Stop streaming, close the pty and remove the link."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_pty("no_host")
        if self.link is not None:
            try:
                if os.path.islink(self.link):
                    os.unlink(self.link)
            except OSError:
                pass

    def __enter__(self) -> "EmulatedSerialDevice":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def elapsed(self) -> float:
        """Seconds since streaming started (the device's true time)."""
        return time.monotonic() - self._t0 if self._t0 else 0.0

    def run(self) -> None:
        """Stream until :meth:`stop` (or ``_stop`` is set by a signal handler)."""
        self.open()
        self._t0 = time.monotonic()
        R = self.R
        while not self._stop.is_set():
            now = time.monotonic() - self._t0
            self._hangup_step(now)
            due = int((now * self.rate_true + 1.0) // R)
            pending = due - self._made
            if pending >= self.block_frames:
                self._make(min(pending, self.max_block_frames), now)
                # behind real time (a busy host): keep sending while catching up
                self._check_host()
                self._write()
                continue
            self._check_host()
            self._write()
            next_t = ((self._made + self.block_frames) * R - 1) / self.rate_true
            wait = max(0.0, next_t - (time.monotonic() - self._t0))
            if self._down_until is not None:
                wait = min(wait, max(0.0, self._down_until - now))
            h = self._next_hangup()
            if h is not None and self._fault_t0 is not None:
                wait = min(wait, max(0.0, self._fault_t0 + h.start - now))
            if self._tx and self._connected:
                self._poll.poll(int(math.ceil(wait * 1000)))
            elif wait > 0:
                self._stop.wait(wait)

    # -- hang-up faults -----------------------------------------------------------
    def _next_hangup(self):
        return self._hangups[0] if self._hangups and self._down_until is None else None

    def _hangup_step(self, now: float) -> None:
        if self._down_until is not None and now >= self._down_until:
            self._down_until = None
            self._open_pty()
        h = self._next_hangup()
        if h is not None and self._fault_t0 is not None and now >= self._fault_t0 + h.start:
            self._hangups.pop(0)
            self.counters["hangup"] += 1
            self._close_pty("hangup")
            self._down_until = self._fault_t0 + h.start + h.duration

    # -- host connection -------------------------------------------------------
    def _check_host(self) -> None:
        if self._master is None:
            return
        ev = self._poll.poll(0)
        hup = any(e & select.POLLHUP for _, e in ev)
        if hup and self._connected:
            self._connected = False
            self._drop_tx("no_host")
        elif not hup and not self._connected:
            self._connected = True
            if self._fault_t0 is None:
                self._fault_t0 = time.monotonic() - self._t0 if self._t0 else 0.0
            self.counters["connects"] += 1
            self._last_byte = self._delim
            self._tx.insert(0, _TxItem(b"\x00" if self._delim == 0 else b"\n", np.zeros(0, np.uint8), np.zeros(0, np.int64),
                                       False))
            self._tx_bytes += 1

    def _drop_tx(self, fate: str) -> None:
        bit = np.uint8(FATE[fate])
        key = {"no_host": "no_host_frames", "hangup": "hangup_frames",
               "overflow": "overflow_frames"}[fate]
        for item in self._tx:
            unsent = item.ends > item.off  # frames not completely written
            item.fate[unsent] |= bit
            self.counters[key] += int(unsent.sum())
            self.counters["frames_sent"] += int((~unsent).sum()) if item.off else 0
        self._tx = []
        self._tx_bytes = 0

    def _write(self) -> None:
        if self._master is None or not self._connected:
            return
        while self._tx:
            item = self._tx[0]
            if (item.off == 0 and item.lead_free and item.fate.shape[0]
                    and self._last_byte != self._delim):
                item.fate[0] |= np.uint8(FATE["merged"])
            try:
                n = os.write(self._master, memoryview(item.data)[item.off:])
            except BlockingIOError:
                return
            except OSError:  # the host went away between polls
                self._connected = False
                self._drop_tx("no_host")
                return
            if n <= 0:
                return
            item.off += n
            self._tx_bytes -= n
            self.counters["bytes_sent"] += n
            self._last_byte = item.data[item.off - 1]
            if item.off < len(item.data):
                return
            self._tx.pop(0)
            self.counters["frames_sent"] += int(item.ends.shape[0])

    # -- making frames ---------------------------------------------------------
    def _make(self, nframes: int, now: float) -> None:
        cfg = self.config
        R = self.R
        k = np.arange(self._made, self._made + nframes, dtype=np.int64)
        block, _truth = self.array.read(nframes * R)
        samples = self.quantize(block.values)
        first_row = k * R
        t_us = (self.t_us0 + np.rint(first_row * cfg.period_us).astype(np.int64)) & _U32
        seq = (self.seq0 + k) & _U32
        fate = np.zeros(nframes, np.uint8)
        self._made += nframes
        self.counters["frames_made"] += nframes
        self.counters["rows_made"] += nframes * R
        self.ledger.add(k, seq, t_us, np.full(nframes, R, np.int64), fate,
                        samples if self.ledger.keep_samples else None)
        if self._down_until is not None:
            fate |= np.uint8(FATE["hangup"])
            self.counters["hangup_frames"] += nframes
            return
        self._check_host()
        if not self._connected:
            fate |= np.uint8(FATE["no_host"])
            self.counters["no_host_frames"] += nframes
            return
        data, ends, lead_free = self._encode(samples, seq, t_us, fate, k)
        self._tx.append(_TxItem(data, fate, ends, lead_free))
        self._tx_bytes += len(data)
        while self._tx_bytes > self.tx_cap and len(self._tx) > 1:
            # drop the oldest block whose bytes have not started going out
            i = next((j for j, it in enumerate(self._tx) if it.off == 0 and it.fate.shape[0]), None)
            if i is None or i == len(self._tx) - 1:
                break
            it = self._tx.pop(i)
            it.fate |= np.uint8(FATE["overflow"])
            self.counters["overflow_frames"] += int(it.fate.shape[0])
            self._tx_bytes -= len(it.data)

    def quantize(self, values: np.ndarray) -> np.ndarray:
        """The emulated ADC: values in the configured units → samples on the wire
        (counts rounded to nearest and clipped to the format's range; float32
        samples are values/scale)."""
        cfg = self.config
        scaled = values / cfg.scale
        if cfg.fmt is SampleFormat.FLOAT32 and cfg.mode == "binary":
            return scaled.astype(np.float32)
        counts = np.rint(scaled)
        sat = (counts < self._lo) | (counts > self._hi)
        self.counters["saturated"] += int(sat.sum())
        return np.clip(counts, self._lo, self._hi).astype(
            np.int16 if cfg.fmt is SampleFormat.INT16 and cfg.mode == "binary" else np.int32)

    def _encode(self, samples, seq, t_us, fate, k):
        """Wire bytes of a block of frames, with this block's faults applied."""
        cfg = self.config
        R = self.R
        n = seq.shape[0]
        delim = 10 if cfg.mode == "csv" else 0
        # faults hitting this block: each hit lands on the frame due at or after it
        due = (k * R + R - 1) / self.rate_true
        garbage: dict[int, bytes] = {}
        edits: dict[int, list] = {}
        prev_due = (k[0] * R - 1) / self.rate_true if k[0] > 0 else -1.0
        f0 = self._fault_t0 or 0.0  # fault times count from the first connection
        for f in self._byte_faults:
            for t in (f.hit_times(prev_due - f0, float(due[-1]) - f0) + f0).tolist():
                j = int(np.searchsorted(due, t, side="left"))
                if f.kind == "garbage":
                    garbage[j] = garbage.get(j, b"") + self._rng.integers(
                        0, 256, f.nbytes, dtype=np.uint8).tobytes()
                    self.counters["garbage"] += 1
                else:
                    edits.setdefault(j, []).append(f)
        if cfg.mode == "csv":
            frames = [encode_csv_line(int(seq[j]), int(t_us[j]), samples[j]) for j in range(n)]
        else:
            # every frame of the block in one kernel call; split only if a fault hits it
            data, ends = encode_frames(seq, t_us, samples, R, cfg.fmt)
            if not garbage and not edits:
                return data, ends, True
            starts = np.r_[0, ends[:-1]].tolist()
            frames = [data[a:b] for a, b in zip(starts, ends.tolist())]
        pieces = []
        ends = np.empty(n, np.int64)
        pos = 0
        prev_clean = None  # unknown for frame 0: decided when the block goes out
        lead_free = True
        for j in range(n):
            g = garbage.get(j)
            if g:
                pieces.append(g)
                pos += len(g)
                prev_clean = g[-1] == delim
                if j == 0:
                    lead_free = False
            enc = frames[j]
            for f in edits.get(j, ()):
                enc = self._damage(enc, f, delim)
                fate[j] |= np.uint8(FATE[f.kind])
                self.counters[f.kind] += 1
            if prev_clean is False:
                fate[j] |= np.uint8(FATE["merged"])
            pieces.append(enc)
            pos += len(enc)
            ends[j] = pos
            prev_clean = len(enc) > 0 and enc[-1] == delim
        return b"".join(pieces), ends, lead_free

    def _damage(self, enc: bytes, f: SerialFault, delim: int) -> bytes:
        rng = self._rng
        b = bytearray(enc)
        if f.kind == "bitflip":
            for _ in range(f.bits):
                i = int(rng.integers(0, len(b)))
                b[i] ^= 1 << int(rng.integers(0, 8))
        elif f.kind == "drop":
            for _ in range(min(f.nbytes, len(b) - 1)):
                del b[int(rng.integers(0, len(b)))]
        elif f.kind == "truncate":
            cut = int(rng.integers(1, max(2, len(b) - 2)))
            b = b[:cut] + bytes([delim])
        return bytes(b)

    # -- summary ------------------------------------------------------------------
    def summary(self) -> dict:
        """Counters plus the configuration in one dict (``hil emulate serial --json``)."""
        return {"array": self.config.name, "path": self.path if (self.link or self._pty) else None,
                "channels": self.config.channels, "rate_hz": self.config.rate,
                "rows_per_frame": self.R, "elapsed_s": round(self.elapsed, 3), **self.counters}


def temporary_link(name: str) -> str:
    """A fresh path for a device symlink, in a new temporary folder."""
    d = tempfile.mkdtemp(prefix="gyrobench-serial-")
    return os.path.join(d, name)
