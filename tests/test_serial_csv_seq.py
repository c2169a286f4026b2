"""CSV lines have no checksum, so a flipped digit in a line's ``seq`` must not be taken for a
gap worth the digit and then a device restart (docs/serial-protocol.md §6, docs/fdi.md §8):
a ``seq`` that says "gap" or "restart" while the line's ``t_us`` says "the next line" is a
corrupt line, dropped and counted once (its row as one lost line). Real gaps move ``t_us``
on by the lines lost and real restarts start a new device clock: both are still counted
exactly. The lines are written by ``encode_csv_line`` and damaged by hand."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.serial import SerialConfig, SerialStream
from drivers.serial_protocol import CsvLineDecoder, encode_csv_line

RATE = 1000.0          # a line every 1000 µs of device time
LINES = 3000


def config() -> SerialConfig:
    return SerialConfig.from_dict({"name": "c", "port": "p", "mode": "csv", "channels": 2, "rate": RATE,
                                   "scale": 1.0}, "t: [[serial]][0]")


def lines(seqs, t_us) -> list[bytes]:
    return [encode_csv_line(int(s), int(t), [int(s) % 1000, -(int(s) % 1000)]) for s, t in zip(seqs, t_us)]


def flip_seq(line: bytes, digit: int, to: str) -> bytes:
    """``line`` with the ``digit``-th character of its seq field replaced by ``to``."""
    head, rest = line.split(b",", 1)
    h = bytearray(head)
    h[digit] = ord(to)
    return bytes(h) + b"," + rest


def run(wire: list[bytes], recv_ns=None):
    """Feed the lines as a device would send them (one each line period after a 5 ms latency)
    and return the logged block and the stream's and decoder's counters."""
    stream = SerialStream(config())
    stream.feed(b"\n", 0)
    recv = recv_ns if recv_ns is not None else 1_000_000_000 + np.arange(len(wire)) * 1_000_000
    out = []
    for k in range(0, len(wire), 100):
        for i in range(k, min(k + 100, len(wire))):
            stream.feed(wire[i], int(recv[i]))
        b = stream.block()
        if b is not None:
            out.append(b)
    seq = np.concatenate([b.seq for b in out])
    raw = np.concatenate([b.raw for b in out])
    return seq, raw, stream.counters, stream.decoder_counters()


SEQ = np.arange(1000, 1000 + LINES)
T_US = 7_000_000 + np.arange(LINES) * 1000


@pytest.mark.parametrize("at,digit,to", [(500, 1, "9"), (1234, 2, "0"), (2001, 0, "8"), (2999, 3, "7")])
def test_a_flipped_seq_digit_is_one_corrupt_line(at, digit, to):
    wire = lines(SEQ, T_US)
    bad = flip_seq(wire[at], digit, to)
    assert bad != wire[at]
    wire[at] = bad
    seq, raw, k, d = run(wire)
    if at == LINES - 1:          # the last line: nothing after it to show its loss
        assert k.frames_lost == 0 and k.rows_lost == 0 and k.seq_gaps == 0
    else:
        assert (k.seq_gaps, k.frames_lost, k.rows_lost) == (1, 1, 1)
    assert k.seq_resets == 0 and d["seq_resets"] == 0
    assert d["bad_seq"] == 1 and d["bad_lines"] == 1
    kept = np.delete(np.arange(LINES), at)
    assert seq.size == LINES - 1 and np.array_equal(raw[:, 0], (SEQ[kept] % 1000))
    assert np.array_equal(seq, kept)                 # row indices: one row missing where the line was


def test_without_the_line_period_a_flip_is_a_gap_and_a_restart():
    """What the stream did before the check (the decoder alone still does it): a digit flip
    of line 1500 (seq 2500 -> 2900) is a gap of 400 lines, then a restart."""
    wire = lines(SEQ, T_US)
    wire[1500] = flip_seq(wire[1500], 1, "9")
    dec = CsvLineDecoder(2)
    batch = dec.feed(b"\n" + b"".join(wire))
    c = dec.counters
    assert batch.seq.size == LINES and (c.seq_gaps, c.frames_lost, c.seq_resets, c.bad_seq) == (1, 400, 1, 0)
    dec = CsvLineDecoder(2, period_us=1e6 / RATE)
    batch = dec.feed(b"\n" + b"".join(wire))
    c = dec.counters
    assert batch.seq.size == LINES - 1 and (c.seq_gaps, c.frames_lost, c.seq_resets, c.bad_seq) == (1, 1, 0, 1)


def test_real_gaps_and_a_real_restart_are_still_counted_exactly():
    """Lines 700-704 and 1800 never arrive (t_us moves on with them), a flipped seq at 1200,
    and the device restarts after line 2400 (seq from 0, a new clock, 50 ms later)."""
    keep = np.ones(LINES, bool)
    keep[700:705] = False
    keep[1800] = False
    seqs, t_us = SEQ.copy(), T_US.copy()
    seqs[2400:] = np.arange(LINES - 2400)
    t_us[2400:] = 123 + np.arange(LINES - 2400) * 1000
    recv = 1_000_000_000 + np.arange(LINES) * 1_000_000
    recv[2400:] += 50_000_000
    wire = lines(seqs, t_us)
    wire[1200] = flip_seq(wire[1200], 1, "0")        # seq 2200 -> 2000: "back", a restart by seq alone
    assert wire[1200].startswith(b"2000,")
    idx = np.flatnonzero(keep)
    seq, raw, k, d = run([wire[i] for i in idx], recv[idx])
    assert d["bad_seq"] == 1 and d["seq_resets"] == 1 and k.seq_resets == 1
    # 5 + 1 lines missing + the corrupt one; the restart's loss is judged from host time
    restart_rows = k.rows_lost - 7
    assert (k.seq_gaps, k.frames_lost) == (3, 7) and 45 <= restart_rows <= 55
    assert seq.size == idx.size - 1
    assert np.array_equal(raw[:, 0], np.delete(seqs[idx], np.flatnonzero(idx == 1200)) % 1000)


def test_bit_flips_through_the_emulated_device_are_counted_line_for_line():
    """240 single-bit flips in CSV lines served on a pty and read with pyserial: every line the
    device made between the first and the last one logged is either logged or counted lost,
    and no flip is taken for a device restart."""
    import time

    from drivers.config import EmulationConf
    from drivers.emulated_serial import EmulatedSerialDevice
    from drivers.serial import SerialSource

    cfg = SerialConfig.from_dict({"name": "s", "port": "unused", "mode": "csv", "format": "int32", "rows": 1,
                                  "channels": 8, "rate": 2000.0, "scale": 1e-8, "units": "z"}, "t: [[serial]][0]")
    cfg.warm_up()
    emu = EmulationConf.from_dict({"scenario": "seed", "seed": 6, "errors": {"sigma": 0.0002},
                                   "faults": [{"kind": "bitflip", "start": 1.2, "duration": 1.6, "rate": 150,
                                               "bits": 1}]}, "t: [emulation]")
    dev = EmulatedSerialDevice(cfg, emu, keep_samples=True)
    rows = 0
    with dev:
        src = SerialSource(cfg, port=dev.path)
        try:
            t0 = time.monotonic_ns()
            while time.monotonic_ns() - t0 < 5e9:
                time.sleep(0.01)
                got, _ = src.poll(time.monotonic_ns() - t0)
                rows += sum(b.n for b in got)
        finally:
            src.close()
    c = src.counters
    led = dev.ledger.arrays()
    first = int(np.flatnonzero(led["seq"] == src.stream.first_frame[0])[0])
    last = int(np.flatnonzero(led["seq"] == src.stream._last_seq)[-1])
    print(f"bit flips {dev.counters['bitflip']}: lines {last - first + 1}, logged {rows}, lost {c['rows_lost']} "
          f"(bad lines {c['bad_lines']}, of them bad seq {c['bad_seq']}), early {c['rows_early']}, "
          f"restarts {c['seq_resets']}")
    assert dev.counters["bitflip"] >= 200
    assert last - first + 1 == rows + c["rows_lost"] + c["rows_early"]
    assert c["seq_resets"] == 0 and c["frames_lost"] == c["rows_lost"]
