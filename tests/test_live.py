"""The live view (fusion.live): min/max decimation, the Foxglove WebSocket server
spoken to by a plain client of the Foxglove WebSocket protocol, recording and
replay with the live view on, and the loopback rule."""

from __future__ import annotations

import json
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import websocket  # websocket-client, in the [test] extra

from fusion.live import BUCKET_NS, TOPICS, Decimator, LiveView, bind_address, parse_address
from hil.block import SampleBlock, Status
from hil.errors import BadInput
from hil.events import Event
from loghelpers import mux_bench

ROOT = Path(__file__).resolve().parents[1]


# -- a Foxglove WebSocket client (protocol: foxglove/ws-protocol, docs/spec.md) ----

class Client:
    """Subscribes to topics and collects (arrival wall time, topic, log_time, JSON payload).

    foxglove-sdk 0.30 names the protocol foxglove.sdk.v1 (the same messages as
    foxglove.websocket.v1, which older servers speak); the client offers both."""

    def __init__(self, port: int) -> None:
        self.ws = websocket.create_connection(f"ws://127.0.0.1:{port}", timeout=5,
                                              subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"])
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, str] = {}
        self.messages: list[tuple[float, str, int, dict]] = []
        self.server_info = None
        self._next = 1
        self._lock = threading.Lock()
        self._stop = False
        self.ws.settimeout(0.05)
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
            now = time.monotonic()
            if op == websocket.ABNF.OPCODE_TEXT:
                msg = json.loads(data)
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    with self._lock:
                        for ch in msg["channels"]:
                            self.channels[ch["id"]] = ch
            elif op == websocket.ABNF.OPCODE_BINARY and data[0] == 0x01:
                sub, log_time = struct.unpack_from("<IQ", data, 1)
                with self._lock:
                    topic = self.subs.get(sub)
                    self.messages.append((now, topic, log_time, json.loads(bytes(data[13:]))))

    def wait_topics(self, topics, timeout=5.0) -> dict[str, int]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                found = {c["topic"]: i for i, c in self.channels.items()}
            if all(t in found for t in topics):
                return found
            time.sleep(0.01)
        raise AssertionError(f"topics not advertised: {set(topics) - set(found)}")

    def subscribe(self, topics, timeout=5.0) -> None:
        found = self.wait_topics(topics, timeout)
        subs = []
        with self._lock:
            for t in topics:
                self.subs[self._next] = t
                subs.append({"id": self._next, "channelId": found[t]})
                self._next += 1
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def of(self, topic) -> list:
        with self._lock:
            return [m for m in self.messages if m[1] == topic]

    def wait_for(self, cond, timeout=5.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            time.sleep(0.01)
        return cond()

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        self.ws.close()


def block(array, channels, t_ns, values, status=None) -> SampleBlock:
    n = len(t_ns)
    c = len(channels)
    return SampleBlock(array, tuple(channels), np.asarray(t_ns, np.int64), np.asarray(values, np.float64),
                       np.zeros((n, c), np.int32),
                       np.zeros((n, c), np.uint8) if status is None else status,
                       np.arange(n, dtype=np.int64), 0)


# -- decimation against a plain numpy reference -------------------------------------

def reference_minmax(t, v, width):
    """Per bucket of width ``width``: (first t, last t, per column the extreme seen first, the other)."""
    rows_t, rows_v = [], []
    b = t // width
    for k in np.unique(b):
        i = np.flatnonzero(b == k)
        seg = v[i]
        if len(i) == 1:
            rows_t.append(t[i[0]])
            rows_v.append(seg[0])
            continue
        lo, hi = np.argmin(seg, axis=0), np.argmax(seg, axis=0)
        first = np.where(lo <= hi, seg[lo, range(v.shape[1])], seg[hi, range(v.shape[1])])
        second = np.where(lo <= hi, seg[hi, range(v.shape[1])], seg[lo, range(v.shape[1])])
        rows_t += [t[i[0]], t[i[-1]]]
        rows_v += [first, second]
    return np.array(rows_t), np.array(rows_v)


@pytest.mark.parametrize("rate,cut", [(1000.0, 7), (20000.0, 333), (37.0, 1), (3000.0, 1)])
def test_decimation_matches_reference_whatever_the_blocks(rate, cut):
    rng = np.random.default_rng(int(rate))
    n = int(rate * 1.3) + 5
    t = (np.arange(n) * (1e9 / rate)).astype(np.int64) + 123_456
    v = rng.standard_normal((n, 3))
    v[n // 2, 1] = 50.0  # a one-sample spike survives
    d = Decimator(3)
    parts = [d.push(t[i:i + cut], v[i:i + cut]) for i in range(0, n, cut)] + [d.flush()]
    got_t = np.concatenate([p[0] for p in parts])
    got_v = np.concatenate([p[1] for p in parts])
    ref_t, ref_v = reference_minmax(t, v, BUCKET_NS)
    np.testing.assert_array_equal(got_t, ref_t)
    np.testing.assert_array_equal(got_v, ref_v)
    assert 50.0 in got_v[:, 1]
    # at most 200 points per second of data per channel
    assert len(got_t) <= 2 * (np.ptp(t) // BUCKET_NS + 1)
    assert np.all(np.diff(got_t) > 0) or rate < 100  # time only moves forward


def test_decimation_skips_nan_and_keeps_all_nan_buckets():
    t = np.arange(0, 30_000_000, 1_000_000, dtype=np.int64)  # 3 buckets at 1 kHz
    v = np.arange(30, dtype=np.float64).reshape(30, 1)
    v[:10] = np.nan  # bucket 0: nothing finite
    v[15] = np.nan
    d = Decimator(1)
    rt, rv = d.push(t, v)
    ft, fv = d.flush()
    rows_t, rows_v = np.concatenate([rt, ft]), np.concatenate([rv, fv])[:, 0]
    assert rows_t.tolist() == [0, 9_000_000, 10_000_000, 19_000_000, 20_000_000, 29_000_000]
    assert np.isnan(rows_v[:2]).all() and rows_v[2:].tolist() == [10, 19, 20, 29]


# -- addresses -------------------------------------------------------------------

def test_addresses_default_to_loopback_and_remote_needs_the_flag():
    assert parse_address(None) == ("127.0.0.1", 8765)
    assert parse_address("") == ("127.0.0.1", 8765)
    assert parse_address(":9000") == ("127.0.0.1", 9000)
    assert parse_address("9001") == ("127.0.0.1", 9001)
    assert parse_address("[::1]:9002") == ("::1", 9002)
    assert bind_address("localhost:1234") == ("localhost", 1234, None)
    with pytest.raises(BadInput, match="--live-allow-remote"):
        bind_address("0.0.0.0:8765")
    with pytest.raises(BadInput, match="port"):
        parse_address("127.0.0.1:99999")
    host, port, warning = bind_address("0.0.0.0:8765", allow_remote=True)
    assert (host, port) == ("0.0.0.0", 8765) and "network" in warning


def test_server_binds_loopback_by_default():
    import socket

    with LiveView(port=0) as view:
        assert view.host == "127.0.0.1"
        # the port answers on loopback ...
        with socket.create_connection(("127.0.0.1", view.port), timeout=2):
            pass
        # ... and not on this machine's other addresses
        others = set()
        try:
            others = {a[4][0] for a in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
        except OSError:
            pass
        for addr in others - {"127.0.0.1"}:
            if addr.startswith("127."):
                continue
            with pytest.raises(OSError):
                socket.create_connection((addr, view.port), timeout=1).close()


# -- the server with a real client ----------------------------------------------------

def test_client_receives_decimated_channels_within_100ms_of_arrival():
    channels = ("g00.x", "g01.x", "g02.x", "g03.x")
    rate, block_ms = 1000, 10
    with LiveView(port=0) as view:
        client = Client(view.port)
        try:
            sink = view.sink()
            # the first block advertises the topics; then subscribe
            t = np.arange(block_ms, dtype=np.int64) * 1_000_000
            rng = np.random.default_rng(1)
            first_v = rng.standard_normal((block_ms, 4))
            sink.process(block("b", channels, t, first_v))
            client.subscribe([TOPICS["samples"].format(array="b"), TOPICS["average"].format(array="b")])
            time.sleep(0.3)  # the subscription reaches the server
            arrivals = {}  # block index (= bucket index) -> wall time it was handed over
            all_t, all_v = [t], [None]
            for k in range(1, 51):  # 0.5 s of data, paced in real time
                tk = (k * block_ms + np.arange(block_ms, dtype=np.int64)) * 1_000_000
                vk = rng.standard_normal((block_ms, 4))
                arrivals[k] = time.monotonic()
                sink.process(block("b", channels, tk, vk))
                all_t.append(tk)
                all_v.append(vk)
                time.sleep(block_ms / 1000)
            topic = TOPICS["samples"].format(array="b")
            # buckets 0..49 are complete once the last block is in (bucket 50 is still open)
            assert client.wait_for(lambda: len(client.of(topic)) >= 2 * 50, 3.0), len(client.of(topic))
            msgs = client.of(topic)
            lags = []
            for wall, _, log_time, payload in msgs:
                assert payload["channels"] == list(channels)
                # the row's bucket was completed by the arrival of the next block
                lags.append(wall - arrivals[log_time // BUCKET_NS + 1])
            print(f"LAG max {max(lags) * 1e3:.1f} ms median {sorted(lags)[len(lags) // 2] * 1e3:.1f} ms over {len(lags)} rows")
            assert max(lags) < 0.100, f"max lag {max(lags) * 1e3:.1f} ms"
            # the values are the min/max reference of the samples (all buckets but the open one)
            all_v[0] = first_v
            t1 = np.concatenate(all_t)
            v1 = np.concatenate(all_v)
            ref_t, ref_v = reference_minmax(t1[:-block_ms], v1[:-block_ms], BUCKET_NS)
            got = {m[2]: m[3]["values"] for m in msgs}
            for ti, row in zip(ref_t.tolist(), ref_v.tolist()):
                assert got[ti] == pytest.approx(row, abs=0, rel=0), ti
            assert {m[2] for m in msgs} == set(ref_t.tolist())
            # the array average: the channel mean of each row, then decimated
            avg = client.of(TOPICS["average"].format(array="b"))
            ref_at, ref_av = reference_minmax(t1[:-block_ms], v1[:-block_ms].mean(axis=1, keepdims=True),
                                              BUCKET_NS)
            got_a = {m[2]: m[3]["values"][0] for m in avg}
            assert avg[0][3]["channels"] == ["x"]
            for ti, val in zip(ref_at.tolist(), ref_av[:, 0].tolist()):
                assert got_a[ti] == pytest.approx(val, rel=1e-12)
        finally:
            client.close()


def test_missing_samples_are_left_out_of_the_average():
    with LiveView(port=0) as view:
        client = Client(view.port)
        try:
            t = np.arange(10, dtype=np.int64) * 1_000_000
            v = np.tile([1.0, 3.0, 100.0], (10, 1))
            st = np.zeros((10, 3), np.uint8)
            st[:, 2] = Status.MISSING
            view.publish_block(block("m", ("a.z", "b.z", "c.z"), t, v, st))
            client.subscribe([TOPICS["average"].format(array="m")])
            time.sleep(0.3)
            view.publish_block(block("m", ("a.z", "b.z", "c.z"), t + 10_000_000, v, st))
            view.flush()
            # two buckets of two rows; channel c (MISSING, 100.0) is not in the mean of 1 and 3
            assert client.wait_for(lambda: len(client.of(TOPICS["average"].format(array="m"))) == 4)
            rows = client.of(TOPICS["average"].format(array="m"))
            assert [m[2] for m in rows] == [0, 9_000_000, 10_000_000, 19_000_000]
            assert [m[3]["values"] for m in rows] == [[2.0]] * 4
        finally:
            client.close()


# -- recording and replay with the live view on ---------------------------------------

def bench64_text(seconds_clock="virtual") -> str:
    """At least 64 channels: 22 MPU-6050 (x, y, z: 66 channels) behind two TCA9548A, at
    250 Hz: 88 % of the 400 kHz bus (at 1 kHz they would need 3.4 buses' worth)."""
    return mux_bench("live64", 22, odr_hz=250, range_dps=500, emulation=f"""
seed = 5
clock = "{seconds_clock}"
stimulus.z = {{ type = "sine", amplitude = 0.5, frequency = 2.0 }}
errors.arw = 8.7266e-05
""")


def i2c_recording(seconds):
    """The 66-channel I2C bench above (its bus load checked by drivers/budget.py): (array, rate, channels,
    config text, a factory of fresh sources)."""
    from drivers import config as bench_config
    from drivers.bench import check_budget, i2c_sources

    text = bench64_text("virtual")
    cfg = bench_config.loads(text, "live64.toml")
    check_budget(cfg)  # refuses a bus over 100 %
    return "live64", 250, 66, text, lambda: i2c_sources(cfg, clock="virtual", duration_s=seconds)


def emulator_recording(seconds):
    """Exactly 64 channels: the seed scenario's vibratory gyros (one z axis each, 20 kHz: 1.28 M
    samples/s, 20 × the I2C bench's), emulated without a bus: (array, rate, channels, text, sources)."""
    from hil.emulator import ArraySource, EmulatedArray
    from hil.scenario import load_scenario

    sc = load_scenario("seed")
    return "seed", 20_000, 64, sc.text, lambda: [ArraySource(EmulatedArray(sc, gyros=64, seed=5))]


@pytest.mark.parametrize("recording", [i2c_recording, emulator_recording], ids=["i2c-66ch", "emulated-64ch"])
def test_64_channel_recording_with_live_view_loses_no_samples(tmp_path, recording):
    """64 channels and more with online fusion, a client subscribed to every topic:
    every sample is in the log, and the log's samples and estimates are the bits
    of the same recording without the live view."""
    from fusion.online import FusionSink
    from hil.recorder import VirtualClock, record
    from replay.reader import LogReader

    seconds = 1.5 if recording is i2c_recording else 0.5
    array, rate, channels, text, sources_of = recording(seconds)

    def run(out, view=None):
        sources = sources_of()
        fusion = FusionSink("average")
        sinks = [fusion] if view is None else [view.sink(fusion)]
        srcs = sources if view is None else view.watch(sources)
        res = record(srcs, out, seconds, clock=VirtualClock(), sinks=sinks, config_text=text, progress=False)
        stats = sources[0].stats() if hasattr(sources[0], "stats") else None
        return res, stats

    with LiveView(port=0) as view:
        client = Client(view.port)
        try:
            subscribed = set()
            stop = threading.Event()

            def keep_subscribing():  # subscribe to every topic as soon as it is advertised
                while not stop.is_set():
                    with client._lock:
                        new = [c["topic"] for c in client.channels.values() if c["topic"] not in subscribed]
                    if new:
                        client.subscribe(new)
                        subscribed.update(new)
                    time.sleep(0.005)

            th = threading.Thread(target=keep_subscribing, daemon=True)
            th.start()
            try:
                # on the virtual clock the recording outruns a client: advertise first
                announced = view.announce([array], ["average"])
                assert client.wait_for(lambda: subscribed >= set(announced), 3.0)
                time.sleep(0.2)  # the subscriptions reach the server
                res, stats = run(tmp_path / "live.mcap", view)
            finally:
                stop.set()
                th.join(2)
            topics = {TOPICS["samples"].format(array=array), TOPICS["average"].format(array=array),
                      TOPICS["fused"].format(array=array, method="average")}
            assert client.wait_for(lambda: all(client.of(t) for t in topics), 3.0), \
                {t: len(client.of(t)) for t in topics}
            rows = client.of(TOPICS["samples"].format(array=array))
            assert len(rows[-1][3]["values"]) == channels
            # <= 200 rows per second of data
            span = (rows[-1][2] - rows[0][2]) / 1e9
            assert len(rows) <= 200 * span + 2
        finally:
            client.close()
    ref, ref_stats = run(tmp_path / "plain.mcap")
    n = int(round(seconds * rate))
    assert res.channels[array] == channels
    assert res.samples[array] == ref.samples[array] == n
    if stats is not None:  # the I2C drivers' own loss counters
        assert stats == ref_stats and stats["missing"] == 0 and stats["gaps"] == 0
    assert res.estimates == ref.estimates > 0
    with LogReader(tmp_path / "live.mcap") as a, LogReader(tmp_path / "plain.mcap") as b:
        la, lb = list(a.blocks(array)), list(b.blocks(array))
        ea, eb = list(a.estimates()), list(b.estimates())
    seq = np.concatenate([x.seq for x in la])
    np.testing.assert_array_equal(seq, np.arange(n))
    assert not np.concatenate([x.status for x in la]).any()
    np.testing.assert_array_equal(np.concatenate([x.values for x in la]), np.concatenate([x.values for x in lb]))
    np.testing.assert_array_equal(np.concatenate([x.t_ns for x in la]), np.concatenate([x.t_ns for x in lb]))
    np.testing.assert_array_equal(np.concatenate([x.value for x in ea]), np.concatenate([x.value for x in eb]))


@pytest.mark.parametrize("command", ["record", "replay"])
def test_cli_refuses_a_remote_address_without_the_flag(tmp_path, capsys, command):
    from cli import main

    run = tmp_path / "x.mcap"
    args = ([str(ROOT / "examples" / "emulated-16.toml"), "--duration", "0.1s", "-o", str(run)]
            if command == "record" else [str(ROOT / "tests" / "data" / "missing.mcap")])
    if command == "replay":
        from hil.recorder import VirtualClock, record
        from drivers import config as bench_config
        from drivers.bench import i2c_sources

        cfg = bench_config.loads(bench64_text(), "live64.toml")
        record(i2c_sources(cfg, clock="virtual", duration_s=0.05), run, 0.05, clock=VirtualClock(),
               progress=False)
        args = [str(run), "--max"]
    with pytest.raises(SystemExit) as e:
        main([command, *args, "--live", "0.0.0.0:0"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert len(err.strip().splitlines()) == 1 and "--live-allow-remote" in err and "0.0.0.0:0" in err
    if command == "record":
        assert not run.exists()


def test_cli_replay_serves_the_log_paced(tmp_path):
    import subprocess
    import sys
    import socket

    from drivers import config as bench_config
    from drivers.bench import i2c_sources
    from hil.recorder import VirtualClock, record

    text = bench64_text("virtual")
    cfg = bench_config.loads(text, "live64.toml")
    run = tmp_path / "run.mcap"
    record(i2c_sources(cfg, clock="virtual", duration_s=0.8), run, 0.8, clock=VirtualClock(),
           config_text=text, progress=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-c", "import cli; cli.main()", "replay", str(run), "--speed", "1",
                             "--live", f"127.0.0.1:{port}", "--live-wait", "30s"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        client = None
        end = time.monotonic() + 20
        while client is None and time.monotonic() < end:
            try:
                client = Client(port)
            except OSError:
                time.sleep(0.05)
        assert client is not None, proc.stderr.read() if proc.poll() is not None else "no server"
        topic = TOPICS["samples"].format(array="live64")
        client.subscribe([topic, TOPICS["events"]], timeout=20)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        rows = client.of(topic)
        client.close()
        assert rows, (out, err)
        # paced at 1x: the rows came over a wall span close to their log span
        wall = rows[-1][0] - rows[0][0]
        span = (rows[-1][2] - rows[0][2]) / 1e9
        # paced at 1x: the rows arrive over about their log span (--max would take a fraction
        # of it; a busy machine may only make it longer)
        assert span > 0.7 and wall > 0.8 * span, (wall, span)
        assert all(len(m[3]["values"]) == 66 for m in rows)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_example_layout_plots_topics_the_live_view_publishes(tmp_path):
    from drivers import config as bench_config
    from drivers.bench import i2c_sources
    from hil.recorder import VirtualClock, record
    from replay.reader import LogReader

    layout = json.loads((ROOT / "examples" / "live-layout.json").read_text())
    cfg = bench_config.load_bench(ROOT / "examples" / "emulated-16.toml")
    run = tmp_path / "b.mcap"
    record(i2c_sources(cfg, clock="virtual", duration_s=0.05), run, 0.05, clock=VirtualClock(),
           progress=False)
    with LogReader(run) as r:
        channels = r.array_channels(cfg.name)
    axes = ("x", "y", "z")
    columns = {TOPICS["samples"].format(array=cfg.name): channels,
               TOPICS["average"].format(array=cfg.name): axes,
               TOPICS["fused"].format(array=cfg.name, method="average"): axes}
    plots = [v for k, v in layout["configById"].items() if k.startswith("Plot!")]
    assert len(plots) == 3
    for plot in plots:
        for p in plot["paths"]:
            topic, field = p["value"].split(".", 1)
            assert topic in columns, p
            i = int(field.removeprefix("values[").removesuffix("]"))
            assert columns[topic][i] == p["label"], p  # the label names the column plotted
    logs = [v for k, v in layout["configById"].items() if k.startswith("RosOut!")]
    assert logs and logs[0]["topicToRender"] == TOPICS["events"]

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])

    assert sorted(panels(layout["layout"])) == sorted(layout["configById"])


def test_events_are_published_as_foxglove_log():
    with LiveView(port=0) as view:
        client = Client(view.port)
        try:
            view.publish_event(Event(1, "fault", "first", "warn", "g00"))
            client.subscribe([TOPICS["events"]])
            time.sleep(0.3)
            view.replay([], [Event(2_000_000_123, "transport", "bus gone", "error", "main")])
            assert client.wait_for(lambda: client.of(TOPICS["events"]))
            (m,) = client.of(TOPICS["events"])
            assert m[2] == 2_000_000_123
            assert m[3] == {"timestamp": {"sec": 2, "nsec": 123}, "level": 4, "message": "transport: bus gone",
                            "name": "main", "file": "", "line": 0}
            schema = [c for c in client.channels.values() if c["topic"] == TOPICS["events"]][0]
            assert schema["schemaName"] == "foxglove.Log" and schema["encoding"] == "json"
        finally:
            client.close()


def test_watched_sources_publish_their_events_and_forward_everything():
    class Source:
        name = "s"

        def __init__(self):
            self.closed = False

        def devices(self):
            return [{"name": "s"}]

        def poll(self, now_ns):
            return [], [Event(now_ns, "fault", "nack", "error", "g07")]

        def close(self):
            self.closed = True

    src = Source()
    with LiveView(port=0) as view:
        client = Client(view.port)
        try:
            (w,) = view.watch([src])
            w.poll(1)  # advertises /live/events
            client.subscribe([TOPICS["events"]])
            time.sleep(0.3)
            blocks, events = w.poll(5_000_000)
            assert blocks == [] and events[0].text == "nack" and w.devices() == [{"name": "s"}]
            assert w.take_truth() == []
            assert client.wait_for(lambda: client.of(TOPICS["events"]))
            (m,) = client.of(TOPICS["events"])
            assert (m[2], m[3]["level"], m[3]["name"]) == (5_000_000, 4, "g07")
            w.close()
            assert src.closed
        finally:
            client.close()


def test_a_missing_foxglove_sdk_is_one_line_naming_the_extra(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove -> ImportError
    with pytest.raises(BadInput, match=r"foxglove-sdk.*gyrobench\[live\]"):
        LiveView(port=0)
