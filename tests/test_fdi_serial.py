"""Serial bit flips and fault detection (docs/fdi.md §1, issue: FDI through the real paths): bits
flipped on the wire by the emulated serial device (drivers/emulated_serial.py) over a real pty
and pyserial are caught by the protocol's CRC (binary frames) and counted, and never reach the
monitors or the fused estimate; in CSV line mode, which has no checksum, a flipped digit that
still parses is a wrong sample, which the monitors drop as an outlier."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.config import EmulationConf
from drivers.emulated_serial import FATE, EmulatedSerialDevice
from drivers.serial import SerialConfig, SerialSource
from fusion.fdi import EXCLUDED, MASK_METHOD, OUTLIER
from fusion.online import FusionSink
from hil.block import Status, concat, concat_estimates
from hil.model import GyroParams, scale_factor

RATE = 5000.0
ROWS = 10  # rows per frame
SIGMA_CSV = 0.0002


def config(**changes) -> SerialConfig:
    table = {"name": "s", "port": "unused", "channels": 16, "rate": RATE, "rows": ROWS, "format": "int16",
             "scale": 1e-5, "units": "z", **changes}
    return SerialConfig.from_dict(table, "t: [[serial]][0]")


@pytest.fixture(autouse=True, scope="module")
def compiled_kernels():
    """The host starts while the device already streams: compile its decoders and the fusion
    and monitor kernels first, as `hil record --fuse` does before it opens the port."""
    from fusion.warm import warm

    config().warm_up()
    config(mode="csv", format="int32", rows=1).warm_up()
    warm(("average",), allan=False)


def record(cfg: SerialConfig, faults, seconds: float, seed: int, **emulation):
    """Stream the emulated device over a pty for ``seconds``, polling as the recorder does, and
    fuse every block online as `hil record --fuse average` does, with FDI and without it:
    (source, device, block, {fdi: estimates}, mask)."""
    emu = EmulationConf.from_dict({"scenario": "seed", "seed": seed, "faults": faults, **emulation}, "t: [emulation]")
    dev = EmulatedSerialDevice(cfg, emu, keep_samples=True)
    sinks = {True: FusionSink("average", fdi=True, var_window=2000), None: FusionSink("average", var_window=2000)}
    out = {True: [], None: []}
    blocks = []
    with dev:
        src = SerialSource(cfg, port=dev.path)
        try:
            t0 = time.monotonic_ns()
            while time.monotonic_ns() - t0 < seconds * 1e9:
                time.sleep(0.01)
                got, _ = src.poll(time.monotonic_ns() - t0)
                for b in got:
                    blocks.append(b)
                    for k, sink in sinks.items():
                        out[k] += sink.process(b)
        finally:
            src.close()
    for k, sink in sinks.items():
        out[k] += sink.flush()
    est = {k: concat_estimates([e for e in v if e.method == "average"]) for k, v in out.items()}
    mask = concat_estimates([e for e in out[True] if e.method == MASK_METHOD])
    return src, dev, concat(blocks), est, mask


def test_bit_flipped_frames_are_counted_and_never_reach_the_fusion():
    cfg = config()
    src, dev, b, est, mask = record(cfg, [{"kind": "bitflip", "start": 0.6, "duration": 1.4, "rate": 40, "bits": 2}],
                                    2.4, seed=5)
    led = dev.ledger.arrays()
    first = int(np.flatnonzero(led["seq"] == src.stream.first_frame[0])[0])
    last = int(np.flatnonzero(led["seq"] == src.stream._last_seq)[-1])
    fate = led["fate"][first:last + 1]
    damaged = int((fate != 0).sum())
    c = src.counters
    print(f"bit flips injected {dev.counters['bitflip']}, frames damaged {damaged}; driver: crc_errors "
          f"{c['crc_errors']}, resyncs {c['resyncs']}, frames_lost {c['frames_lost']}, rows {b.n}")
    assert dev.counters["bitflip"] >= 30 and not (fate & ~np.uint8(FATE["bitflip"] | FATE["merged"])).any()
    # every damaged frame is counted as lost, its rows too, and the CRC is what caught them
    assert c["frames_lost"] == damaged and c["rows_lost"] == damaged * ROWS
    assert c["frames"] == last - first + 1 - damaged
    assert 0 < c["crc_errors"] <= damaged
    # the rows that were logged are exactly the device's samples of the intact frames
    intact = np.flatnonzero(fate == 0) + first
    early = c["rows_early"]
    want = np.concatenate([led["samples"][k * ROWS:(k + 1) * ROWS] for k in intact])[early:]
    assert np.array_equal(b.raw, want.astype(np.int32))
    after_loss = np.flatnonzero(np.diff(intact) > 1) + 1  # intact frames right after lost ones
    assert np.array_equal(np.flatnonzero(b.status[:, 0] & Status.GAP_BEFORE), after_loss * ROWS - early)
    # nothing reached the monitors: no sample dropped, no channel excluded, so the estimate with FDI
    # is the one without it, bit for bit, and the plain mean of those samples
    assert mask.n == b.n == est[True].n and not np.any(mask.value)
    assert np.array_equal(est[True].value, est[None].value) and np.array_equal(est[True].var, est[None].var)
    S = scale_factor(GyroParams(), RATE)
    ref = want.astype(np.float64).mean(axis=1) * cfg.scale / S
    np.testing.assert_allclose(est[True].value[:, 0], ref, rtol=0, atol=1e-12)


def test_csv_bit_flips_that_still_parse_are_dropped_as_outliers():
    """CSV lines carry no checksum (docs/serial-protocol.md §6): a flipped digit can make a wrong
    but well-formed value. Such a sample far off its channel's level is an outlier: the monitor
    drops it from its row, so the fused estimate stays within a fraction of one channel's noise of
    the mean of the samples the device made, while without FDI it is pulled far off."""
    cfg = config(mode="csv", format="int32", rows=1, channels=8, rate=2000.0, scale=1e-8)
    faults = [{"kind": "bitflip", "start": 1.2, "duration": 1.6, "rate": 150, "bits": 1}]
    # the seed scenario with 1 % of its noise (σ = 0.0002 on z), so that a flip in any of the
    # three leading digits of an 8-digit count is many σ
    src, dev, b, est, mask = record(cfg, faults, 3.2, seed=6, errors={"sigma": SIGMA_CSV})
    led = dev.ledger.arrays()
    c = src.counters
    # The logged rows against the lines the device made, in order: a line no flip hit is the next
    # logged row; a hit line is either dropped (a bad line: lost) or logged with what it parsed
    # to. (Its seq field may have parsed to another number, so the rows are matched by order.)
    first = int(np.flatnonzero(led["seq"] == src.stream.first_frame[0])[0])
    hit, samples = led["fate"] != 0, led["samples"].astype(np.int64)
    raw = b.raw.astype(np.int64)
    truth = np.zeros(raw.shape)
    k = first + c["rows_early"]
    for i in range(b.n):
        while hit[k] and not np.array_equal(raw[i], samples[k]) and \
                (np.count_nonzero(raw[i] != samples[k]) > 1 or np.array_equal(raw[i], samples[k + 1])):
            k += 1  # a hit line that did not reach the log (or not as this row)
        assert hit[k] or np.array_equal(raw[i], samples[k]), (i, k)  # no untouched line is lost or changed
        truth[i] = samples[k]
        k += 1
    err = raw - truth
    sigma = SIGMA_CSV / cfg.scale  # the noise on z, in counts
    wrong = np.abs(err) > 0
    far = np.abs(err) > 8 * sigma
    print(f"bit flips {dev.counters['bitflip']}: rows logged {b.n}, bad lines {c['bad_lines']}; wrong samples "
          f"that parsed {int(wrong.sum())}, of them beyond 8 σ "
          f"{int(far.sum())}")
    assert dev.counters["bitflip"] >= 150 and c["bad_lines"] > 0 and far.sum() >= 5
    bits = mask.value.astype(np.uint8)
    # every sample far off is dropped (an outlier, or its channel excluded), and no channel
    # is excluded for good
    assert np.all(bits[far] & (OUTLIER | EXCLUDED))
    assert not np.any(bits[-1] & EXCLUDED)
    S = scale_factor(GyroParams(), cfg.rate)
    clean = truth.mean(axis=1) * cfg.scale / S
    sig_rate = SIGMA_CSV / S
    dev_on = np.abs(est[True].value[:, 0] - clean)
    dev_off = np.abs(est[None].value[:, 0] - clean)
    print(f"largest distance from the mean of the device's samples: FDI on {dev_on.max() / sig_rate:.2f} σ, "
          f"off {dev_off.max() / sig_rate:.2f} σ (σ: one channel's noise)")
    assert dev_on.max() < 1.5 * sig_rate  # an undropped wrong sample is below ~6 σ + noise: ≤ 12 σ / 8
    assert dev_off.max() > 1.2 * sig_rate
