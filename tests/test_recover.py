"""Recovery of killed, truncated and damaged logs; crash behaviour of a live writer."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hil.block import concat
from hil.errors import BadInput
from hil.log import LogWriter
from replay.reader import LogReader, read_blocks
from replay.recover import recover
from loghelpers import assert_doctor_ok, bits, make_blocks

ROOT = Path(__file__).resolve().parents[1]


def _finalized(tmp_path, n_blocks=120):
    """A finalized log with many small chunks, and its chunk index (read by mcap)."""
    p = tmp_path / "good.mcap"
    blocks = make_blocks(n_blocks, 20, 4)
    with LogWriter(p, autoflush=False, chunk_bytes=6000, min_block_rows=1) as w:
        for b in blocks:
            w.write_block(b)
    with open(p, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    return p, concat(blocks), chunks


def test_footerless_file(tmp_path):
    p, ref, chunks = _finalized(tmp_path)
    data = p.read_bytes()
    cut = chunks[-1].chunk_start_offset + chunks[-1].chunk_length + 200   # after the last chunk's indexes
    bad = tmp_path / "nofooter.mcap"
    bad.write_bytes(data[:cut])
    with pytest.raises(Exception):
        with open(bad, "rb") as f:
            make_reader(f).get_summary() or list(make_reader(f).iter_messages())
    out = tmp_path / "fixed.mcap"
    st = recover(bad, out)
    assert_doctor_ok(out)
    got = read_blocks(out)
    assert np.array_equal(got.seq, ref.seq) and np.array_equal(bits(got.values), bits(ref.values))
    windows = len(np.unique(ref.t_ns // 10_000_000))          # one message per 10 ms window
    assert st.messages_kept == windows and st.samples_kept == ref.n and not st.input_finalized
    assert f"kept {windows} messages" in st.line()


@pytest.mark.parametrize("frac", [0.13, 0.5, 0.77, 0.999])
def test_truncated_tail(tmp_path, frac):
    p, ref, chunks = _finalized(tmp_path)
    data = p.read_bytes()
    cut = int(len(data) * frac)
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[:cut])
    out = tmp_path / "fixed.mcap"
    st = recover(bad, out)
    assert_doctor_ok(out)
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    t_done = max(c.message_end_time for c in complete)
    got = read_blocks(out)
    must = ref.seq[ref.t_ns <= t_done]
    assert np.array_equal(got.seq[:must.size], must)             # every complete chunk kept
    assert np.array_equal(got.seq, ref.seq[:got.n])               # and nothing invented
    assert np.array_equal(bits(got.values), bits(ref.values[:got.n]))
    assert st.tail_bytes_lost > 0 or cut > chunks[-1].chunk_start_offset + chunks[-1].chunk_length


def test_damaged_chunk_loses_only_that_chunk(tmp_path):
    p, ref, chunks = _finalized(tmp_path)
    data = bytearray(p.read_bytes())
    k = len(chunks) // 2
    c = chunks[k]
    mid = c.chunk_start_offset + c.chunk_length // 2
    data[mid:mid + 64] = bytes(64)                               # zero out compressed bytes
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(BadInput, match="byte"):
        read_blocks(bad)
    out = tmp_path / "fixed.mcap"
    st = recover(bad, out)
    assert_doctor_ok(out)
    got = read_blocks(out)
    lost = (ref.t_ns >= c.message_start_time) & (ref.t_ns <= c.message_end_time + 9_999_999)
    in_chunk = set(ref.seq[(ref.t_ns // 10_000_000 >= c.message_start_time // 10_000_000) &
                           (ref.t_ns // 10_000_000 <= c.message_end_time // 10_000_000)].tolist())
    assert set(got.seq.tolist()) == set(ref.seq.tolist()) - in_chunk
    assert lost.sum() == len(in_chunk)
    assert st.chunks_damaged == 1 and st.chunks_kept == len(chunks) - 1
    n_msgs = len({t // 10_000_000 for t in ref.t_ns[list(in_chunk)].tolist()})
    assert st.messages_lost == n_msgs


def test_corrupt_length_field_resyncs(tmp_path):
    p, ref, chunks = _finalized(tmp_path)
    data = bytearray(p.read_bytes())
    c = chunks[3]
    struct.pack_into("<Q", data, c.chunk_start_offset + 1, 7 << 30)    # claims 7 GiB
    cut = chunks[-1].chunk_start_offset + chunks[-1].chunk_length    # and no footer
    bad = tmp_path / "len.mcap"
    bad.write_bytes(bytes(data[:cut]))
    out = tmp_path / "fixed.mcap"
    st = recover(bad, out)
    assert_doctor_ok(out)
    got = read_blocks(out)
    # the chunk's own header gives its true length and its CRC matches: nothing is lost
    assert np.array_equal(got.seq, ref.seq) and np.array_equal(bits(got.values), bits(ref.values))
    assert st.bytes_skipped == 0 and st.lost_chunks == [] and st.chunks_kept == len(chunks)


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all" * 10, b"\x89MCAP0\r\n\x01"])
def test_recover_rejects_non_mcap(tmp_path, content):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(BadInput) as e:
        recover(p, tmp_path / "y.mcap")
    assert str(p) in str(e.value) and "\n" not in str(e.value)


# -- a live writer, killed ---------------------------------------------------------

WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from hil.block import SampleBlock
    from hil.log import LogWriter, finalize_on_signals
    out, side = sys.argv[1], sys.argv[2]
    rate, n, c = 1000, 10, 16
    names = [f"g{i:02d}.x" for i in range(c)]
    rng = np.random.default_rng(0)
    f = open(side, "w", buffering=1)
    with LogWriter(out, config_toml="x = 1\\n") as w, finalize_on_signals(w):
        seq = 0
        t_start = time.time_ns()
        f.write("start\\n")
        while True:
            t = t_start + (seq + np.arange(n)) * (10**9 // rate)
            wait = (int(t[-1]) - time.time_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            b = SampleBlock.from_values("rt", names, t, rng.normal(size=(n, c)), seq0=seq,
                                        recv_ns=time.time_ns())
            w.write_block(b)
            seq += n
            f.write(f"{seq - 1} {int(t[-1])}\\n")
""")


def _start_writer(tmp_path):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    out, side = tmp_path / "rt.mcap", tmp_path / "rt.seq"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, str(script), str(out), str(side)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if side.exists() and side.read_text().startswith("start"):
            break
        time.sleep(0.05)
    else:
        proc.kill()
        raise AssertionError("writer did not start: " + proc.stderr.read().decode()[-2000:])
    return proc, out, side


def _reported(side):
    rows = [ln.split() for ln in side.read_text().splitlines()[1:] if ln.strip()]
    return np.array([[int(a), int(b)] for a, b in rows if b], dtype=np.int64)


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    proc, out, side = _start_writer(tmp_path)
    time.sleep(3.0)
    kill_ns = time.time_ns()
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    rep = _reported(side)
    with LogReader(out) as r:
        assert not r.finalized
    fixed = tmp_path / "fixed.mcap"
    st = recover(out, fixed)
    assert_doctor_ok(fixed)
    got = read_blocks(fixed)
    old = rep[rep[:, 1] < kill_ns - 1_000_000_000]
    need = int(old[-1, 0]) + 1                            # samples 0..need-1 are > 1 s old
    print(f"\nSIGKILL after ~3 s: writer reported {int(rep[-1, 0]) + 1} samples, "
          f"{need} older than 1 s; recovered {got.n}; {st.line()}")
    assert need >= 1500
    assert got.n >= need
    assert np.array_equal(got.seq, np.arange(got.n))      # a gap-free prefix
    assert got.n <= int(rep[-1, 0]) + 1 + 10


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_sigterm_finalize(tmp_path, sig):
    proc, out, side = _start_writer(tmp_path)
    time.sleep(1.2)
    proc.send_signal(sig)
    rc = proc.wait(15)
    assert rc in (1, 130, 143, -sig), proc.stderr.read().decode()[-2000:]
    rep = _reported(side)
    assert_doctor_ok(out)
    with LogReader(out) as r:
        assert r.finalized and r.config_toml() == "x = 1\n"
        got = concat(list(r.blocks()))
    assert got.n >= int(rep[-1, 0]) + 1                  # everything written is there
    assert np.array_equal(got.seq, np.arange(got.n))
