"""The reference firmware (examples/firmware/gyrobench_stream), built for the host.

A stand-in for the Arduino API (Serial to stdout, micros() a fake clock,
analogRead() a counter) lets the sketch run unchanged; its bytes are checked
against the protocol's test vector V1 and unpacked by a COBS decoder written
here (Cheshire & Baker 1999) and the host's strict frame parser.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from drivers.serial_protocol import parse_payload

ROOT = Path(__file__).resolve().parents[1]
SKETCH = ROOT / "examples" / "firmware" / "gyrobench_stream" / "gyrobench_stream.ino"
CXX = shutil.which("g++") or shutil.which("c++") or shutil.which("clang++")

SHIM = r"""
#include <cstdio>
#include <cstdint>
#include <cstddef>
#include <cstring>
enum { A0 = 14, A1, A2, A3 };
static uint32_t g_us = 0;
static uint32_t micros() { return g_us; }
static uint32_t g_reads = 0;
static int analogRead(uint8_t pin) { return (int)((pin * 37u + g_reads++) & 1023u); }
struct HostSerial {
    void begin(long) {}
    explicit operator bool() const { return true; }
    size_t write(uint8_t b) { return fwrite(&b, 1, 1, stdout); }
    size_t write(const uint8_t *p, size_t n) { return fwrite(p, 1, n, stdout); }
} Serial;
#include "SKETCH"
int main(int argc, char **argv) {
    if (argc > 1 && !strcmp(argv[1], "v1")) {
        crc32_init();
        const int16_t s[] = {1, -2, 300, -32768};
        send_frame_int16(1, 1000, 2, 2, s);
        return 0;
    }
    setup();
    for (g_us = 0; g_us <= 60000; g_us += 50) {
        loop();
        if (g_us == 25050) g_us += 3500;   // the host stops reading for 3.5 ms
    }
    return 0;
}
"""


@pytest.fixture(scope="module")
def binary(tmp_path_factory):
    if CXX is None:
        pytest.skip("no C++ compiler on this machine")
    d = tmp_path_factory.mktemp("fw")
    src = d / "host.cpp"
    src.write_text(SHIM.replace("SKETCH", str(SKETCH)))
    exe = d / "host"
    r = subprocess.run([CXX, "-std=c++11", "-O1", "-Wall", "-Wextra", "-Werror", "-o", str(exe), str(src)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return exe


def cobs_unstuff(block: bytes) -> bytes:
    """One COBS packet back to its bytes: code k, then k-1 data bytes and a zero
    unless k is 255 or the packet ends."""
    out, i = bytearray(), 0
    while i < len(block):
        k = block[i]
        assert k != 0 and i + k <= len(block), f"bad COBS code at {i}"
        out += block[i + 1:i + k]
        i += k
        if k < 255 and i < len(block):
            out.append(0)
    return bytes(out)


def frames(wire: bytes):
    for packet in wire.split(b"\x00"):
        if packet:
            yield parse_payload(cobs_unstuff(packet))


def test_frame_matches_the_protocol_vector(binary):
    out = subprocess.run([str(binary), "v1"], capture_output=True, check=True).stdout
    # V1's wire bytes of docs/serial-protocol.md §7
    assert out.hex() == ("04470101020101010" "3e80301020202020201" "05feff2c010680bd2fed9d00")
    (h, samples), = frames(out)
    assert (h.seq, h.t_us, h.rows) == (1, 1000, 2) and samples.tolist() == [[1, -2], [300, -32768]]


def test_stream_timing_and_samples(binary):
    out = subprocess.run([str(binary)], capture_output=True, check=True).stdout
    assert out[0] == 0  # the start-up delimiter
    got = list(frames(out))  # every CRC checks (parse_payload raises otherwise)
    assert [h.seq for h, _ in got] == list(range(len(got)))
    assert all(h.channels == 4 for h, _ in got)
    # rows on the 1 ms grid from 1 ms; the frame hit by the 3.5 ms stall is cut
    # after 25 ms, the next one starts at 28 ms: 26 and 27 ms are missing
    assert [h.t_us for h, _ in got][:4] == [1000, 11000, 21000, 28000]
    assert [h.rows for h, _ in got] == [10, 10, 5, 10, 10, 10]
    t = np.concatenate([h.t_us + 1000 * np.arange(h.rows) for h, _ in got])
    assert np.all(np.diff(t) == np.where(t[1:] == 28000, 3000, 1000))
    # every read in order: the ADC counter runs on, the stall costs no reads
    samples = np.concatenate([s for _, s in got])
    i = np.arange(samples.shape[0])[:, None] * 4 + np.arange(4)[None, :]
    pins = np.array([14, 15, 16, 17])[None, :]
    assert np.array_equal(samples, ((pins * 37 + i) & 1023) - 512)


def test_the_sketch_in_the_docs_is_the_file():
    text = (ROOT / "docs" / "hardware.md").read_text()
    blocks = re.findall(r"```cpp\n(.*?)```", text, re.S)
    assert SKETCH.read_text() in blocks
