"""The reference firmware (examples/firmware/gyrobench_stream), built for the host.

A stand-in for the Arduino API (Serial to stdout, micros() a fake clock,
analogRead() a counter) lets the sketch run unchanged; its bytes are checked
against the protocol's own encoder and decoded by the host's FrameDecoder.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from drivers.serial_protocol import FrameDecoder, encode_frame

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


def test_frame_matches_the_protocol_encoder(binary):
    out = subprocess.run([str(binary), "v1"], capture_output=True, check=True).stdout
    assert out == encode_frame(1, 1000, np.array([[1, -2], [300, -32768]]), "int16")
    # V1's wire bytes of docs/serial-protocol.md §7
    assert out.hex() == ("04470101020101010" "3e80301020202020201" "05feff2c010680bd2fed9d00").replace(" ", "")


def test_stream_timing_and_samples(binary):
    out = subprocess.run([str(binary)], capture_output=True, check=True).stdout
    assert out[0] == 0  # the start-up delimiter
    dec = FrameDecoder(4, "int16", max_rows=10, synced=True)
    b = dec.feed(out)
    c = dec.counters.as_dict()
    assert c["resyncs"] == 0 and c["crc_errors"] == 0
    assert b.seq.tolist() == list(range(b.n_frames))
    # rows on the 1 ms grid from 1 ms; the frame hit by the 3.5 ms stall is cut
    # after 25 ms, the next one starts at 28 ms: 26 and 27 ms are missing
    assert b.t_us[:4].tolist() == [1000, 11000, 21000, 28000]
    assert b.rows.tolist() == [10, 10, 5, 10, 10, 10]
    t = b.t_us[b.frame_index].astype(np.int64) + 1000 * b.row_in_frame
    assert np.all(np.diff(t) == np.where(t[1:] == 28000, 3000, 1000))
    # every read in order: the ADC counter runs on, the stall costs no reads
    i = np.arange(b.n_rows)[:, None] * 4 + np.arange(4)[None, :]
    pins = np.array([14, 15, 16, 17])[None, :]
    assert np.array_equal(b.samples, ((pins * 37 + i) & 1023) - 512)


def test_the_sketch_in_the_docs_is_the_file():
    text = (ROOT / "docs" / "hardware.md").read_text()
    blocks = re.findall(r"```cpp\n(.*?)```", text, re.S)
    assert SKETCH.read_text() in blocks
