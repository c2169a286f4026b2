"""The cost of the live view: one emulated recording with and without `--live`, side by side.

22 emulated MPU-6050s (66 channels) at 1 kHz behind two TCA9548As, recorded on
the virtual clock (as fast as the CPU allows) through ``hil.recorder.record``
with online fusion (``average``), first without the live view, then with a
``fusion.live.LiveView`` and a WebSocket client subscribed to every topic (the
rows are decimated, encoded as JSON and sent). Both runs are repeated and the
best wall time of each is kept; the ratio is the overhead. Every sample must
be in the log in both runs.

    python benchmarks/bench_live.py [SECONDS] [REPEATS]

On a busy machine the wall times move; the ratio of one process is what counts.
"""

from __future__ import annotations

import json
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
from hil.recorder import VirtualClock, record  # noqa: E402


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


def run(text: str, seconds: float, out: Path, view: LiveView | None) -> tuple[float, dict]:
    cfg = bench_config.loads(text, "live66.toml")
    sources = i2c_sources(cfg, clock="virtual", duration_s=seconds)
    fusion = FusionSink("average")
    sinks = [fusion] if view is None else [view.sink(fusion)]
    srcs = sources if view is None else view.watch(sources)
    t0 = time.perf_counter()
    res = record(srcs, out, seconds, clock=VirtualClock(), sinks=sinks, config_text=text, progress=False)
    wall = time.perf_counter() - t0
    if res.samples["live66"] != int(seconds * 250) or sources[0].stats()["missing"]:
        raise SystemExit(f"samples lost: {res.samples} {sources[0].stats()}")
    return wall, res.samples


def main(seconds: float = 10.0, repeats: int = 3) -> float:
    text = bench_text()
    with tempfile.TemporaryDirectory() as tmp:
        run(text, 0.2, Path(tmp) / "warm.mcap", None)  # compile / load the kernels first
        plain, live = [], []
        with LiveView(port=0) as view:
            client = Subscriber(view.port)
            announced = view.announce(["live66"], ["average"])
            end = time.monotonic() + 5
            while len(client.subscribed) < len(announced) and time.monotonic() < end:
                time.sleep(0.01)
            time.sleep(0.2)
            for _ in range(repeats):  # interleaved, so that machine load hits both alike
                plain.append(run(text, seconds, Path(tmp) / "plain.mcap", None)[0])
                live.append(run(text, seconds, Path(tmp) / "live.mcap", view)[0])
            time.sleep(0.3)
            frames = client.frames
            client.close()
    a, b = min(plain), min(live)
    print(f"66 channels x 250 Hz, {seconds:g} s on the virtual clock, fusion 'average', best of {repeats}: "
          f"without live view {a:.2f} s wall ({seconds / a:.1f}x real time), with live view and one "
          f"subscribed client {b:.2f} s ({seconds / b:.1f}x real time, {frames} messages received); "
          f"overhead ratio {b / a:.3f} (no sample lost in either)")
    return b / a


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("seconds", nargs="?", type=float, default=10.0, help="recorded seconds per run")
    ap.add_argument("repeats", nargs="?", type=int, default=3, help="runs of each kind; the best is reported")
    a = ap.parse_args()
    main(a.seconds, a.repeats)
