"""The cost of the live view: one emulated recording with and without `--live`, side by side.

``--source i2c`` (the default): 22 emulated MPU-6050s (66 channels) at 250 Hz behind
two TCA9548As (88 % of the 400 kHz bus); ``--source emulated``: exactly 64
channels, the seed scenario's 64 vibratory gyros at 20 kHz (no bus). Recorded on
the virtual clock (as fast as the CPU allows) through ``hil.recorder.record``
with online fusion (``average``), first without the live view, then with a
``fusion.live.LiveView`` and a WebSocket client subscribed to every topic (the
rows are decimated, encoded as JSON and sent). Both runs are repeated and the
best wall time of each is kept; the ratio is the overhead. Every sample must
be in the log in both runs.

    python benchmarks/bench_live.py [SECONDS] [REPEATS] [--source i2c|emulated]

On a busy machine the wall times move; the ratio of one process is what counts.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import websocket  # noqa: E402  (websocket-client, the [test] extra)

from drivers import config as bench_config  # noqa: E402
from drivers.bench import i2c_sources  # noqa: E402
from fusion.live import LiveView  # noqa: E402
from fusion.online import FusionSink  # noqa: E402
from hil.emulator import ArraySource, EmulatedArray  # noqa: E402
from hil.recorder import VirtualClock, record  # noqa: E402
from hil.scenario import load_scenario  # noqa: E402


def bench_text(n_chips: int = 22) -> str:
    lines = ['[bench]\nname = "live66"\n', '[buses]\nmain = "emulated"\n',
             '[defaults]\npart = "MPU-6050"\nrange_dps = 500\nodr_hz = 250\n',  # 88 % of the 400 kHz bus
             '[[muxes]]\nname = "mux0"\naddress = 0x70\n', '[[muxes]]\nname = "mux1"\naddress = 0x71\n']
    for i in range(n_chips):
        lines.append(f'[[gyros]]\nname = "g{i:02d}"\nmux = "mux{i // 16}"\nchannel = {(i % 16) // 2}\n'
                     f'address = 0x{(0x68, 0x69)[i % 2]:02x}\n')
    lines.append('[emulation]\nseed = 5\nclock = "virtual"\n'
                 'stimulus.z = { type = "sine", amplitude = 0.5, frequency = 2.0 }\nerrors.arw = 8.7266e-05\n')
    return "\n".join(lines)


class Subscriber:
    """A Foxglove WebSocket client subscribing to every advertised topic, counting data frames."""

    def __init__(self, port: int) -> None:
        self.ws = websocket.create_connection(f"ws://127.0.0.1:{port}", timeout=5,
                                              subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"])
        self.ws.settimeout(0.05)
        self.frames = 0
        self.subscribed: set[int] = set()
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                op, data = self.ws.recv_data()
            except websocket.WebSocketTimeoutException:
                continue
            except Exception:
                return
            if op == websocket.ABNF.OPCODE_TEXT:
                msg = json.loads(data)
                if msg["op"] == "advertise":
                    subs = [{"id": c["id"], "channelId": c["id"]} for c in msg["channels"]
                            if c["id"] not in self.subscribed]
                    self.subscribed.update(s["id"] for s in subs)
                    if subs:
                        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif op == websocket.ABNF.OPCODE_BINARY and data[0] == 0x01:
                self.frames += 1

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        self.ws.close()


def recording(source: str, seconds: float):
    """(array, rate, channels, config text, a factory of fresh recorder sources) of ``source``."""
    if source == "i2c":
        text = bench_text()
        cfg = bench_config.loads(text, "live66.toml")
        return "live66", 250, 66, text, lambda: i2c_sources(cfg, clock="virtual", duration_s=seconds)
    sc = load_scenario("seed")
    return "seed", 20_000, 64, sc.text, lambda: [ArraySource(EmulatedArray(sc, gyros=64, seed=5))]


def run(source: str, seconds: float, out: Path, view: LiveView | None) -> tuple[float, dict]:
    array, rate, _, text, sources_of = recording(source, seconds)
    sources = sources_of()
    fusion = FusionSink("average")
    sinks = [fusion] if view is None else [view.sink(fusion)]
    srcs = sources if view is None else view.watch(sources)
    t0 = time.perf_counter()
    res = record(srcs, out, seconds, clock=VirtualClock(), sinks=sinks, config_text=text, progress=False)
    wall = time.perf_counter() - t0
    missing = sources[0].stats()["missing"] if hasattr(sources[0], "stats") else 0
    if res.samples[array] != int(round(seconds * rate)) or missing:
        raise SystemExit(f"samples lost: {res.samples} (missing {missing})")
    return wall, res.samples


def main(seconds: float | None = None, repeats: int = 3, source: str = "i2c") -> float:
    seconds = seconds if seconds is not None else (10.0 if source == "i2c" else 2.0)
    array, rate, channels, _, _ = recording(source, seconds)
    with tempfile.TemporaryDirectory() as tmp:
        run(source, 0.2, Path(tmp) / "warm.mcap", None)  # compile / load the kernels first
        plain, live = [], []
        with LiveView(port=0) as view:
            client = Subscriber(view.port)
            announced = view.announce([array], ["average"])
            end = time.monotonic() + 5
            while len(client.subscribed) < len(announced) and time.monotonic() < end:
                time.sleep(0.01)
            time.sleep(0.2)
            for _ in range(repeats):  # interleaved, so that machine load hits both alike
                plain.append(run(source, seconds, Path(tmp) / "plain.mcap", None)[0])
                live.append(run(source, seconds, Path(tmp) / "live.mcap", view)[0])
            time.sleep(0.3)
            frames = client.frames
            client.close()
    a, b = min(plain), min(live)
    load = os.getloadavg()[0]
    print(f"{channels} channels x {rate:g} Hz ({source}), {seconds:g} s on the virtual clock, fusion 'average', "
          f"best of {repeats}, load average {load:.1f}: "
          f"without live view {a:.2f} s wall ({seconds / a:.1f}x real time), with live view and one "
          f"subscribed client {b:.2f} s ({seconds / b:.1f}x real time, {frames} messages received); "
          f"overhead ratio {b / a:.3f} (no sample lost in either)")
    return b / a


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("seconds", nargs="?", type=float, default=None,
                    help="recorded seconds per run (default 10 for i2c, 2 for emulated)")
    ap.add_argument("repeats", nargs="?", type=int, default=3, help="runs of each kind; the best is reported")
    ap.add_argument("--source", choices=("i2c", "emulated"), default="i2c",
                    help="i2c: 66 channels on an emulated I2C bus; emulated: exactly 64 emulated gyros")
    a = ap.parse_args()
    main(a.seconds, a.repeats, a.source)
