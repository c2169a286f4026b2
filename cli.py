"""``hil``: the gyrobench command line (DESIGN.md §10).

A thin shell over the Python API: each command parses its arguments, calls one
function of ``hil``, ``drivers``, ``fusion`` or ``replay`` and prints the
result. Heavy packages (numpy, numba, scipy, matplotlib) are imported inside
the commands, so ``hil --help`` stays fast.

Exit codes (DESIGN.md §8): 0 ok · 1 a spec or check failed · 2 bad usage,
config or input file · 3 device or transport failure.
"""

from __future__ import annotations

import json
import sys

import click

from hil.errors import HilError


def _print_json(obj) -> None:
    from hil.paths import strict_json

    click.echo(json.dumps(strict_json(obj), indent=2, sort_keys=False, allow_nan=False))


def _topic_option(f):
    """``--topic T`` (repeatable), ``--stamp``, ``--as-array``: how to read a ROS 2 IMU bag (docs/log-format.md)."""
    f = click.option("--as-array", "as_array", default=None,
                     help="ROS 2 bag input: read the topics as the devices of one array NAME, rows matched by stamp.")(f)
    f = click.option("--stamp", type=click.Choice(["header", "log"]), default="header", show_default=True,
                     help="ROS 2 bag input: sample time from header.stamp or the log time.")(f)
    return click.option("--topic", "topics", multiple=True,
                        help="ROS 2 bag input: read this sensor_msgs/msg/Imu topic (repeatable; default: all).")(f)


def _duration(ctx, param, value):
    if value is None:
        return None
    from hil.units import parse_duration

    return parse_duration(value, f"--{param.name}")


#: Range of ``replay --speed``: slower than 1/1000 or faster than 1e6 × real time is
#: a typo (a pause of hours per block, or no pacing at all: use --max).
SPEED_RANGE = (1e-3, 1e6)


def _speed(ctx, param, value):
    import math

    if not (math.isfinite(value) and SPEED_RANGE[0] <= value <= SPEED_RANGE[1]):
        raise click.BadParameter(f"{value!r}: must be a number within {SPEED_RANGE[0]:g} .. {SPEED_RANGE[1]:g} "
                                 "(--max for no pacing)")
    return value


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="gyrobench", prog_name="hil")
def cli() -> None:
    """Hardware-in-the-loop bench for arrays of MEMS gyroscopes.

    Record real or emulated gyro arrays to MCAP, fuse the channels (average,
    EKF), and report Allan variance and the improvement against N.
    """


@cli.command()
@click.option("--out", "out_dir", default="demo-out", show_default=True, type=click.Path(file_okay=False),
              help="Folder for the outputs.")
def demo(out_dir: str) -> None:
    """The main job on emulated devices: record an emulated 16-gyro array, fuse, report; then the seed scenario."""
    from pathlib import Path

    from fusion.demo import DEMO_GYROS, add_to_report, record_static, seed_comparison, summary_lines
    from hil.model_report import model_report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rep = model_report(out / "model")
    click.echo(f"model: S = {rep['scale_factor']:.6f}; seed §13 plots in {out / 'model'}")
    res, run, scenario = record_static(out)
    click.echo(f"recorded {res.duration_s:g} s of {DEMO_GYROS} emulated gyros ({scenario.name} scenario, "
               f"{scenario.sample_rate:g} Hz) with online fusion (ratekf) -> {run}")
    report_dir = out / "report"
    rep, files, _ = _run_report(str(run), report_dir)
    seed = seed_comparison(out / "seed")
    add_to_report(files["html"], seed)
    for line in summary_lines(rep, seed):
        click.echo(line)
    click.echo(f"report: {files['html']}")


@cli.command()
@click.option("--out", "out_dir", default=None, type=click.Path(file_okay=False),
              help="Write bode.png and step.png here.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (docs/cli-json.md).")
def model(out_dir: str | None, as_json: bool) -> None:
    """Seed §13 transfer function (Bode, step PNG), the model's resonances and S."""
    from hil.model_report import format_text, model_report

    report = model_report(out_dir)
    if as_json:
        _print_json(report)
    else:
        click.echo(format_text(report))


@cli.command()
@click.option("--scenario", required=True, help="Built-in scenario name (seed, static, ...) or a scenario .toml.")
@click.option("--duration", required=True, callback=_duration, help="Simulated time: 10s, 5m, 2h.")
@click.option("--channels", "gyros", type=click.IntRange(1), default=None,
              help="Number of gyros (default: the scenario's).")
@click.option("--seed", type=click.IntRange(0, 2**63 - 1), default=0, show_default=True,
              help="Seed of every random draw.")
@click.option("--states", is_flag=True, help="Also log the truth model's nine states per channel.")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="RUN.mcap or RUN.csv.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
def simulate(scenario: str, duration: float, gyros: int | None, seed: int, states: bool, out: str,
             as_json: bool) -> None:
    """Emulated recording with no transport, virtual clock, truth Ω logged too."""
    from hil.paths import check_output
    from hil.scenario import load_scenario
    from hil.simulate import simulate as run

    check_output(out, [scenario])
    res = run(load_scenario(scenario), duration, out, gyros=gyros, seed=seed, states=states)
    if as_json:
        _print_json({"version": 1, **res.summary()})
    else:
        click.echo(f"{res.path}: {len(res.channels)} channels × {res.samples} samples "
                   f"({res.duration:g} s), S = {res.scale_factor:.6f}")

@cli.command()
@click.argument("run", metavar="RUN.mcap", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (docs/log-format.md).")
@_topic_option
def info(run: str, as_json: bool, topics, stamp, as_array) -> None:
    """Duration, arrays, channels and devices, sample counts, gaps, events of a log (or a ROS 2 IMU bag)."""
    from replay.info import format_info, log_info

    data = log_info(run, topics, stamp=stamp, as_array=as_array)
    if as_json:
        _print_json(data)
    else:
        click.echo(format_info(data))


@cli.command()
@click.argument("src", metavar="IN.mcap", type=click.Path(dir_okay=False))
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="Finalized copy.")
@click.option("--json", "as_json", is_flag=True, help="Print the counts as JSON.")
def recover(src: str, out: str, as_json: bool) -> None:
    """Salvage a crashed, truncated or damaged log into a finalized one."""
    from replay.recover import recover as recover_log

    st = recover_log(src, out)
    if as_json:
        _print_json({"version": 1, **st.as_dict()})
    else:
        click.echo(st.line())


@cli.command("import")
@click.argument("csv_path", metavar="DATA.csv", type=click.Path(dir_okay=False))
@click.option("--rate", type=float, default=None, help="Sample rate, Hz (needed without a time column).")
@click.option("--units", type=click.Choice(["deg/s", "rad/s"]), default=None,
              help="Units of the values (else the file's '# units:' line).")
@click.option("--array", default=None, help="Array name (else '# array:' or 'csv').")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="RUN.mcap")
def import_cmd(csv_path: str, rate, units, array, out: str) -> None:
    """Turn a CSV (docs/csv-format.md) into a gyrobench log."""
    from replay.csvio import import_csv

    res = import_csv(csv_path, out, rate=rate, units=units, array=array)
    click.echo(f"{res['output']}: array {res['array']}, {len(res['channels'])} channels × "
               f"{res['rows']} samples ({res['units']}) from {csv_path}")


@cli.command("export")
@click.argument("run", metavar="RUN.mcap", type=click.Path())
@click.option("-o", "--out", required=True, type=click.Path(), help="DATA.csv, or DIR for --format ros2-imu")
@click.option("--format", "fmt", type=click.Choice(["csv", "ros2-imu"]), default="csv", show_default=True,
              help="csv, or ros2-imu: a rosbag2 directory of sensor_msgs/msg/Imu (docs/log-format.md).")
@click.option("--array", default=None, help="Array to export (needed if the log has several).")
@click.option("--units", type=click.Choice(["deg/s", "rad/s"]), default=None,
              help="Output units (default: as stored, exact).")
@click.option("--channels", default=None, help="Comma-separated channel subset.")
@click.option("--devices", default=None, help="ros2-imu: comma-separated device subset (one topic each).")
@click.option("--average", is_flag=True, help="ros2-imu: add the array average as its own topic.")
@click.option("--fused", "fused_method", default=None, help="ros2-imu: add the estimates of this fusion method.")
@click.option("--compression", type=click.Choice(["lz4", "zstd", "none"]), default=None,
              help="ros2-imu: MCAP chunk compression, lz4 (default, fastest), zstd (smallest) or none.")
@_topic_option
def export_cmd(run: str, out: str, fmt, array, units, channels, devices, average, fused_method, topics,
               stamp, as_array, compression) -> None:
    """Write one array of a log as CSV (t_ns + one column per channel) or a ROS 2 IMU bag."""
    from hil.errors import BadInput
    from replay.ros2_import import open_log

    if fmt == "ros2-imu":
        from replay.ros2_export import export_ros2_imu

        if units or channels:
            raise BadInput("--units/--channels: not for --format ros2-imu (rad/s, whole devices; use --devices)")
        devs = [d.strip() for d in devices.split(",") if d.strip()] if devices else None
        with open_log(run, topics, stamp=stamp, as_array=as_array) as r:
            res = export_ros2_imu(run, out, array=array, devices=devs, average=average,
                                  fused=fused_method, reader=r, compression=compression or "lz4")
        click.echo(f"{res['output']}: {res['messages']} sensor_msgs/msg/Imu messages on "
                   f"{len(res['topics'])} topics from {res['rows']} rows of array {res['array']}")
        return
    if devices or average or fused_method or compression:
        raise BadInput("--devices/--average/--fused/--compression: only with --format ros2-imu")
    from replay.csvio import export_csv

    chans = [c.strip() for c in channels.split(",")] if channels else None
    with open_log(run, topics, stamp=stamp, as_array=as_array) as r:
        res = export_csv(run, out, array=array, units=units, channels=chans, reader=r)
    click.echo(f"{res['output']}: {res['rows']} rows of array {res['array']} ({res['units']})")


@cli.command()
@click.argument("run", metavar="RUN.mcap", type=click.Path())
@click.option("--speed", type=float, default=1.0, show_default=True, callback=_speed,
              help="Pace at SPEED × real time (1e-3 .. 1e6).")
@click.option("--max", "as_fast", is_flag=True, help="As fast as possible (no pacing).")
@click.option("--array", default=None, help="Array to replay (default: all).")
@click.option("--channels", default=None, help="Comma-separated channel subset (with --array).")
@click.option("--from", "t_from", default=None, callback=_duration, help="Start after the log start: 10s, 5m.")
@click.option("--to", "t_to", default=None, callback=_duration, help="End after the log start.")
@click.option("--format", "fmt", type=click.Choice(["ndjson", "csv"]), default=None,
              help="Stream the samples to stdout: one JSON object or CSV row per sample (docs/csv-format.md).")
@click.option("--live", "live", is_flag=False, flag_value="127.0.0.1:8765", default=None, metavar="[HOST:PORT]",
              help="Serve the blocks to Foxglove on a WebSocket (default 127.0.0.1:8765; docs/live.md).")
@click.option("--live-allow-remote", is_flag=True, help="Allow --live on a non-loopback address.")
@click.option("--live-wait", default=None, callback=_duration,
              help="With --live: wait up to this long for a client to subscribe before streaming.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
@_topic_option
def replay(run: str, speed: float, as_fast: bool, array, channels, t_from, t_to, fmt, as_json: bool,
           topics, stamp, as_array, live: str | None = None, live_allow_remote: bool = False,
           live_wait: float | None = None) -> None:
    """Re-emit a log's SampleBlocks in log-time order, paced at --speed (or --max)."""
    import time

    from hil.errors import BadInput
    from replay.ros2_import import open_log

    if t_from is not None and t_to is not None and t_to <= t_from:
        raise BadInput(f"--to {t_to:g} s must be after --from {t_from:g} s")
    if fmt and as_json:
        raise BadInput("--format streams samples to stdout; --json prints a summary: use one")
    with open_log(run, topics, stamp=stamp, as_array=as_array) as r:
        first = next(iter(r.messages()), None)
        if first is None:
            raise BadInput(f"{run}: no messages")
        t0 = None if t_from is None else first.log_time + int(round(t_from * 1e9))
        t1 = None if t_to is None else first.log_time + int(round(t_to * 1e9))
        chans = [c.strip() for c in channels.split(",")] if channels else None
        blocks = samples = 0
        span = [None, None]
        view = _live_view(live, live_allow_remote)
        if view is not None:
            view.announce([array] if array else r.arrays())
            if live_wait:
                view.wait_for_client(live_wait)
        wall = time.monotonic()
        stream = None
        if fmt:
            from replay.stream import SampleStream

            if fmt == "csv" and array is None and len(r.arrays()) > 1:
                raise BadInput(f"{run}: --format csv streams one array; name one with --array "
                               f"({', '.join(r.arrays())})")
            stream = SampleStream(sys.stdout, fmt)
        it = r.blocks(array, chans, t0, t1, speed=None if as_fast else speed)
        if view is not None:
            it = view.tee(it, r.events(t0, t1))
        for b in it:
            if stream is not None:
                try:
                    stream.write(b)
                except BrokenPipeError:  # the reader of the pipe is gone (e.g. `| head`)
                    import os

                    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                    return
            blocks += 1
            samples += b.n * len(b.channels)
            span[0] = int(b.t_ns[0]) if span[0] is None else span[0]
            span[1] = int(b.t_ns[-1])
        wall = time.monotonic() - wall
        if view is not None:
            view.close()
    log_s = (span[1] - span[0]) / 1e9 if blocks else 0.0
    summary = {"version": 1, "path": run, "blocks": blocks, "channel_samples": samples,
               "log_seconds": log_s, "wall_seconds": wall, "finalized": r.finalized}
    if fmt:
        click.echo(f"{run}: streamed {samples} channel-samples in {blocks} blocks as {fmt}", err=True)
        return
    if as_json:
        _print_json(summary)
    else:
        click.echo(f"{run}: replayed {blocks} blocks, {samples} channel-samples, {log_s:.3f} s of log "
                   f"in {wall:.3f} s ({log_s / wall if wall > 0 else float('inf'):.1f}× real time)")


@cli.command()
@click.argument("run", metavar="RUN.mcap", type=click.Path())
@click.option("--method", required=True, help="raw, average, ivw, ekf or ratekf (docs/fusion.md).")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="OUT.mcap: the input plus estimates.")
@click.option("--array", "arrays", multiple=True, help="Fuse only this array (repeatable; default: all).")
@click.option("--mask", default=None, help="Comma-separated channels to leave out.")
@click.option("--output", "ekf_output", type=click.Choice(["x6", "x8"]), default=None,
              help="EKF rate estimate: x̂6 (default) or the seed's x̂8/S.")
@click.option("--plot", "plot_dir", default=None, type=click.Path(file_okay=False),
              help="Draw estimates against the truth (and EKF states against true states) here.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary (docs/fusion.md).")
@_topic_option
def fuse(run, method, out, arrays, mask, ekf_output, plot_dir, as_json, topics, stamp, as_array) -> None:
    """Fuse a log's arrays with one method; estimates and their variance go to OUT.mcap."""
    from fusion.online import FusionSink
    from replay.rewrite import rewrite

    from hil.errors import BadInput
    from replay.ros2_import import open_log

    settings = {}
    if mask:
        settings["mask"] = [c.strip() for c in mask.split(",") if c.strip()]
    if ekf_output:
        if method != "ekf":
            raise BadInput(f"--output {ekf_output}: only for --method ekf")
        settings["output"] = ekf_output
    with open_log(run, topics, stamp=stamp, as_array=as_array) as r:
        present = r.arrays()
        sim = dict(r.metadata()).get("simulation", {})
    missing = [a for a in arrays if a not in present]
    if missing:
        raise BadInput(f"{run}: no array {missing[0]!r} (arrays: {', '.join(present) or 'none'})")
    if "scale_factor" in sim:  # the emulated gyros' own S, for averages of z
        settings["scale_factor"] = float(sim["scale_factor"])
    sink = FusionSink(method, arrays=arrays or None, **settings)
    counts = rewrite(run, out, [sink], drop_methods={method, f"{method}_x8", f"{method}_x6"},
                     topics=topics, stamp=stamp, as_array=as_array)
    summary = _fuse_summary(out, method, counts, sink, plot_dir)
    if as_json:
        _print_json(summary)
        return
    click.echo(f"{out}: {method} estimates of {len(summary['arrays'])} array(s), {counts['estimates']} rows "
               f"(with the method's secondary outputs)")
    for name, a in summary["arrays"].items():
        for axis, m in (a.get("mse") or {}).items():
            click.echo(f"  {name}.{axis}: MSE against truth {m['mse']:.4e} (rad/s)², RMS {m['rms']:.4e} rad/s "
                       f"over {m['samples']} samples")
    for f in summary.get("plots", []):
        click.echo(f"wrote {f}")


@cli.command()
@click.argument("run", metavar="RUN.mcap", type=click.Path())
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Report folder.")
@click.option("--spec", "spec_path", default=None, type=click.Path(dir_okay=False),
              help="SPEC.toml with limits per coefficient and channel (docs/report-schema.md); failures exit 1.")
@click.option("--array", default=None, help="Array to report on (needed if the log has several).")
@click.option("--fused", "fused_method", default=None,
              help="Method of the fused series (default: the first found in the log).")
@click.option("--method", "coeff_method", type=click.Choice(["fit", "slope"]), default="slope", show_default=True,
              help="How coefficients are read from the Allan curve: slope = regions the curve shows (IEEE 952), fit = five-term cross-check.")
@click.option("--draws", type=click.IntRange(1, 10_000), default=3, show_default=True, help="Random subsets per k for the improvement.")
@click.option("--json", "as_json", is_flag=True, help="Print report.json to stdout.")
@click.option("--junit", "junit_path", default=None, type=click.Path(dir_okay=False),
              help="Also write the spec's checks as JUnit XML (needs --spec; docs/ci.md).")
@_topic_option
def report(run, out_dir, spec_path, array, fused_method, coeff_method, draws, as_json, junit_path, topics,
           stamp, as_array) -> None:
    """Allan deviation, IEEE 952 coefficients, improvement against N, pass/fail against a spec."""
    from fusion.report import summary_lines
    from hil.errors import SpecFailed

    _check_junit_option(junit_path, spec_path, run)
    rep, files, failures = _run_report(run, out_dir, spec_path, array, fused_method, coeff_method, draws,
                                       topics=topics, stamp=stamp, as_array=as_array)
    if junit_path:
        from fusion.junit import report_suite, write_junit
        from fusion.report import load_spec
        from hil.config import load_toml

        write_junit(junit_path, [report_suite(rep, load_spec(load_toml(spec_path), spec_path), spec_path)],
                    inputs=(run, spec_path))
    if as_json:
        from pathlib import Path

        click.echo(Path(files["json"]).read_text().rstrip())
    else:
        for axis in rep["axes"]:
            for line in summary_lines(rep, axis):
                click.echo(line)
        click.echo(f"report: {files['html']}")
    if failures:
        for f in failures:
            click.echo(f"FAIL {f['series']}: {f['key']} = {f['value']} (min {f['min']}, max {f['max']})", err=True)
        raise SpecFailed(f"{len(failures)} spec limit(s) failed ({spec_path})")


def _check_junit_option(junit_path, spec_path, *inputs) -> None:
    from hil.errors import BadInput
    from hil.paths import distinct_output

    if junit_path is None:
        return
    if spec_path is None:
        raise BadInput("--junit: needs --spec SPEC.toml (each limit of the spec is one test case)")
    for src in (spec_path, *inputs):
        distinct_output(src, junit_path)


#: Fewest rows `hil report` accepts: the shortest Allan curve (τ0, 2τ0, 4τ0)
#: needs 9 samples for one pair of averages at 4τ0.
REPORT_MIN_ROWS = 9


def _run_report(run, out_dir, spec_path=None, array=None, fused_method=None, coeff_method="slope", draws=3,
                topics=(), stamp="header", as_array=None):
    """Read the log (replay), build the report (fusion), check the spec, write the files."""
    from fusion.report import build_report, check_spec, load_spec, write_report
    from hil.config import load_toml
    from hil.errors import BadInput
    from replay.align import aligned
    from replay.info import log_info
    from replay.ros2_import import open_log

    if draws < 1:
        raise BadInput(f"--draws: must be >= 1, got {draws}")
    spec = load_spec(load_toml(spec_path), spec_path) if spec_path else None
    info = log_info(run, topics, stamp=stamp, as_array=as_array)
    from hil.block import STATES_SUFFIX

    arrays = {a["name"]: a for a in info["arrays"] if not a["name"].endswith(STATES_SUFFIX)}
    if array is None:
        if len(arrays) != 1:
            raise BadInput(f"{run}: {len(arrays)} arrays in the log ({', '.join(arrays) or 'none'}); "
                           "name one with --array")
        array = next(iter(arrays))
    if array not in arrays:
        raise BadInput(f"{run}: no array {array!r} (arrays: {', '.join(arrays)})")
    a = arrays[array]
    if not a.get("rate_hz") or a["rows"] < REPORT_MIN_ROWS:
        raise BadInput(f"{run}: array {array!r}: too few rows ({a['rows']}) for a report; the Allan "
                       f"deviation and noise fit need at least {REPORT_MIN_ROWS} samples at a known rate")
    fused = [f for f in info.get("fused", []) if f.get("array") == array]
    if fused_method is None and fused:
        fused_method = fused[0]["method"]
    elif fused_method is not None and not any(f["method"] == fused_method for f in fused):
        raise BadInput(f"{run}: no fused estimates by {fused_method!r} for array {array!r} "
                       f"(run `hil fuse {run} --method {fused_method} -o OUT.mcap` first)")
    fused_axes = next((f["axes"] for f in fused if f["method"] == fused_method), None)
    with open_log(run, topics, stamp=stamp, as_array=as_array) as r:
        sim = dict(r.metadata()).get("simulation", {})
        S = float(sim["scale_factor"]) if "scale_factor" in sim else None
        if a["units"] == "z" and S is None:
            from hil.model import scale_factor

            S = scale_factor(sample_rate=a["rate_hz"])
        rep = build_report(aligned(r, array, truth=info["truth"] is not None, method=fused_method),
                           log_path=run, array=array, channels=[c["name"] for c in a["channels"]],
                           rate=a["rate_hz"], total_rows=a["rows"], units=a["units"], scale_factor=S,
                           has_reference=info["truth"] is not None,
                           settle_ns=int(float(sim.get("settle_s", "0")) * 1e9),
                           fused_method=fused_method, fused_axes=fused_axes, draws=draws, method=coeff_method)
    failures = check_spec(rep, spec, spec_path) if spec else []
    if spec:
        rep["spec"] = {"file": spec_path, "passed": not failures, "failures": failures}
    files = write_report(rep, out_dir)
    return rep, files, failures


def _fuse_summary(out: str, method: str, counts: dict, sink, plot_dir: str | None) -> dict:
    """Counts, diagnostics and (when the log has the truth) the error of each array's estimate."""
    from pathlib import Path

    from fusion.metrics import mse_against
    from hil.block import STATES_SUFFIX, concat_estimates
    from replay.reader import LogReader

    summary = {"version": 1, "output": out, "method": method, "counts": counts, "arrays": {}, "plots": []}
    with LogReader(out) as r:
        truth = list(r.truth())
        sim = dict(r.metadata()).get("simulation", {})
        settle_ns = int(float(sim.get("settle_s", "0")) * 1e9)
        for array in r.arrays():
            ests = list(r.estimates(array, method))
            if not ests:
                continue
            est = concat_estimates(ests)
            entry = {"estimates": est.n, "diagnostics": _jsonable(sink.diagnostics.get(array, {}))}
            if truth:
                import numpy as np

                tt = np.concatenate([b.t_ns for b in truth])
                tv = np.concatenate([b.values for b in truth])
                entry["mse"] = mse_against(est, tt, tv, truth[0].axes, settle_ns=settle_ns)
                if plot_dir:
                    from fusion.plots import plot_estimate

                    Path(plot_dir).mkdir(parents=True, exist_ok=True)
                    summary["plots"].append(plot_estimate(est, tt, tv, truth[0].axes,
                                                          Path(plot_dir) / f"{array}-{method}.png",
                                                          settle_ns=settle_ns))
            summary["arrays"][array] = entry
            if plot_dir and method == "ekf" and f"{array}{STATES_SUFFIX}" in r.arrays():
                summary["plots"].append(_plot_ekf_states(r, array, Path(plot_dir)))
    return summary


def _plot_ekf_states(reader, array: str, plot_dir):
    """Seed Figs. 3–4: the EKF's nine states on the array average against the truth
    model's states of the first channel (logged by `hil simulate --states`)."""
    import numpy as np

    from fusion.average import noise_variance
    from fusion.ekf import run_ekf
    from fusion.online import block_rate
    from fusion.plots import plot_states
    from hil.block import STATES_SUFFIX, concat

    block = concat(list(reader.blocks(array)))
    zbar = block.values.mean(axis=1)
    R = float(np.nanmean(noise_variance(block.values))) / block.values.shape[1]
    out = run_ekf(block.t_ns, zbar, R, block_rate(block), store_states=True)
    true = concat(list(reader.blocks(f"{array}{STATES_SUFFIX}")))
    first = block.channels[0]
    cols = [true.channels.index(f"{first}.x{i + 1}") for i in range(9)]
    return plot_states(block.t_ns, out.states, true.t_ns, true.values[:, cols],
                       plot_dir / f"{array}-ekf-states.png",
                       title=f"{array}: seed EKF states (average of {block.values.shape[1]} gyros) "
                             f"against the truth model ({first})")


def _jsonable(obj):
    from hil.paths import strict_json

    return strict_json(obj)


def _int_list(ctx, param, value):
    from hil.errors import BadInput

    try:
        return tuple(int(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise BadInput(f"--{param.opts[0].lstrip('-')} {value!r}: expected integers separated by commas, "
                       "e.g. 1,2,4,8") from None


@cli.command()
@click.option("--scenario", required=True, help="Built-in scenario name or a scenario .toml.")
@click.option("--n", "ns", default="1,2,4,8,16,32,64", show_default=True, callback=_int_list,
              help="Numbers of gyros, comma separated.")
@click.option("--runs", type=click.IntRange(1, 100_000), default=10, show_default=True, help="Runs (independent seeds) per N.")
@click.option("--duration", default="1s", show_default=True, callback=_duration, help="Simulated time per run.")
@click.option("--methods", default=None, help="Comma-separated subset of raw,average,ivw,ekf,ekf_x8,ratekf.")
@click.option("--rho", type=float, default=None, help="Override the scenario's common-mode correlation ρ.")
@click.option("--seed", type=click.IntRange(0, 2**63 - 1), default=0, show_default=True,
              help="Base seed; each task derives its own.")
@click.option("--workers", type=click.IntRange(1, 1024), default=None, help="Local worker processes (default: all cores).")
@click.option("--dask", "dask_addr", default=None, help="tcp://HOST:PORT of a Dask scheduler, or 'local'.")
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--json", "as_json", is_flag=True, help="Print sweep.json to stdout.")
@click.option("--spec", "spec_path", default=None, type=click.Path(dir_okay=False),
              help="SPEC.toml of MSE limits per method and N (docs/ci.md); failures exit 1.")
@click.option("--junit", "junit_path", default=None, type=click.Path(dir_okay=False),
              help="Also write the spec's checks as JUnit XML (needs --spec).")
def sweep(scenario, ns, runs, duration, methods, rho, seed, workers, dask_addr, out_dir, as_json, spec_path,
          junit_path) -> None:
    """MSE against N for every fusion method, with 95 % confidence intervals."""
    from fusion.sweep import SWEEP_METHODS, SweepSpec, run_sweep, write_outputs
    from hil.errors import BadInput

    if workers is not None and workers < 1:
        raise BadInput(f"--workers: must be >= 1, got {workers}")
    _check_junit_option(junit_path, spec_path)
    spec = SweepSpec(scenario, ns, runs, duration, seed,
                     tuple(m.strip() for m in methods.split(",")) if methods else SWEEP_METHODS, rho)
    spec.validate()
    sc = spec.load()
    if (duration - sc.settle) * sc.sample_rate < 2:
        raise BadInput(f"--duration {duration:g}s: the scenario {sc.name!r} leaves out its first {sc.settle:g} s "
                       f"([analysis].settle); give a duration with samples after that")
    # each task holds its whole run in memory (N gyros × duration × rate)
    sc.check_fits(max(ns), int(duration * sc.sample_rate) + 1,
                  f"--n {max(ns)} --duration {duration:g}s ({sc.name} at {sc.sample_rate:g} Hz)")
    if spec_path:
        from fusion.sweep import load_sweep_spec
        from hil.config import load_toml

        sweep_limits = load_sweep_spec(load_toml(spec_path), spec_path, spec)
    result = run_sweep(spec, out_dir, workers=workers, dask=dask_addr)
    files = write_outputs(result, out_dir)
    data = result.to_json()
    checks = []
    if spec_path:
        from fusion.sweep import check_sweep_spec

        checks = check_sweep_spec(data, sweep_limits, spec_path)
        if junit_path:
            from fusion.junit import sweep_suite, write_junit

            write_junit(junit_path, [sweep_suite(data, checks, spec_path)], inputs=(spec_path,))
    _sweep_print(data, files, as_json)
    failures = [c for c in checks if not c["passed"]]
    if failures:
        from hil.errors import SpecFailed

        for f in failures:
            click.echo(f"FAIL {f['series']}: {f['key']} = {f['value']} (min {f['min']}, max {f['max']})", err=True)
        raise SpecFailed(f"{len(failures)} spec limit(s) failed ({spec_path})")


def _sweep_print(data: dict, files: dict, as_json: bool) -> None:
    if as_json:
        _print_json(data)
        return
    click.echo(f"floor (noise-free model output vs Ω): {data['floor']:.4e} (rad/s)²")
    click.echo(f"{'N':>4} {'method':<8} {'MSE':>11} {'95% CI':>25} {'improvement':>11}")
    for r in data["rows"]:
        click.echo(f"{r['n']:>4} {r['method']:<8} {r['mse']:11.4e} [{r['mse_lo']:11.4e}, {r['mse_hi']:11.4e}] "
                   f"{r.get('improvement', float('nan')):11.2f}")
    click.echo("slope of MSE − floor vs N: " + ", ".join(f"{m} {s:.3f}" for m, s in data["slopes"].items()))
    click.echo(f"wrote {files['html']}")


@cli.group()
def emulate() -> None:
    """Serve emulated devices, so drivers run with no hardware."""


@emulate.command("serial")
@click.argument("config", metavar="CONFIG", type=click.Path(dir_okay=False))
@click.option("--link", default=None, type=click.Path(dir_okay=False),
              help="Keep a symlink to the pty here (its target changes after a hangup fault).")
@click.option("--json", "as_json", is_flag=True, help="On exit, print what was sent and damaged as JSON.")
def emulate_serial(config: str, link: str | None, as_json: bool) -> None:
    """Serve the config's serial arrays on ptys, print each path, until interrupted."""
    import signal
    import threading

    from drivers.bench import build_emulators
    from hil.paths import free_link_path

    if link is not None:
        free_link_path(link)
    _, devices = build_emulators(config, link=link)
    stop = threading.Event()
    handlers = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for dev in devices:
            click.echo(dev.start())
        sys.stdout.flush()
        while not stop.wait(0.2):
            failed = next((d for d in devices if d.error is not None), None)
            if failed is not None:
                raise failed.error
    finally:
        for dev in devices:
            dev.stop()
        for sig, h in handlers.items():
            signal.signal(sig, h)
    if as_json:
        _print_json({"version": 1, "arrays": [d.summary() for d in devices]})


@cli.command()
@click.argument("config", metavar="CONFIG", type=click.Path(dir_okay=False))
@click.option("--duration", required=True, callback=_duration, help="Recording time: 10s, 5m, 2h.")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="RUN.mcap")
@click.option("--port", "ports", multiple=True,
              help="Read this port (path or pyserial URL) instead of the configured one; NAME=PATH with several arrays.")
@click.option("--reconnect", is_flag=True, help="After a hang-up, reopen the port and carry on (else exit 3).")
@click.option("--clock", "clock_kind", type=click.Choice(["virtual", "real"]), default=None,
              help="virtual: emulated I2C buses as fast as the CPU allows; real: wall time "
                   "(default: [emulation].clock; hardware and serial arrays are always real).")
@click.option("--fuse", "fuse_method", default=None,
              help="Fuse online with this method (average, ivw, ekf, ratekf, raw); estimates go to the log.")
@click.option("--live", "live", is_flag=False, flag_value="127.0.0.1:8765", default=None, metavar="[HOST:PORT]",
              help="Serve decimated rates, average, estimates and events to Foxglove (default 127.0.0.1:8765).")
@click.option("--live-allow-remote", is_flag=True, help="Allow --live on a non-loopback address.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
def record(config: str, duration: float, out: str, ports: tuple, reconnect: bool, clock_kind: str | None,
           fuse_method: str | None, as_json: bool, live: str | None = None, live_allow_remote: bool = False) -> None:
    """Record a bench's arrays (I2C gyros, serial arrays) into an MCAP log."""
    from pathlib import Path

    from drivers.bench import build_sources, check_i2c, load_bench
    from hil.bench import BenchMeter
    from hil.errors import BadInput
    from hil.recorder import RealClock, VirtualClock
    from hil.recorder import record as run

    if Path(out).suffix.lower() != ".mcap":
        raise BadInput(f"{out}: output must end in .mcap")
    from hil.paths import check_output

    check_output(out, [config])
    port = list(ports) or None
    recon = True if reconnect else None
    if fuse_method:
        from fusion.api import METHODS

        if fuse_method not in METHODS:
            raise BadInput(f"--fuse: unknown fusion method {fuse_method!r} (methods: {', '.join(METHODS)})")
    bench = load_bench(config, port=port, reconnect=recon)
    i2c_checked = check_i2c(bench)
    kind = _record_clock(clock_kind, bench, i2c_checked)
    _warm_for_record(bench, i2c_checked, fuse_method)  # before any port or bus is opened
    bench, sources = build_sources(config, port=port, reconnect=recon, bench=bench, clock=kind,
                                   duration_s=duration)
    sinks: list = []
    if fuse_method:
        from fusion.online import FusionSink

        sinks.append(FusionSink(fuse_method))  # the recorder logs its estimates beside the samples
    view = _live_view(live, live_allow_remote)
    if view is not None:
        sinks = [view.sink(sinks[0] if sinks else None)]
    meter = BenchMeter(duration, f"record -> {out}")
    from hil.errors import DeviceError

    watched = meter.wrap(sources) if view is None else view.watch(meter.wrap(sources))
    try:
        res = run(watched, out, duration, clock=VirtualClock() if kind == "virtual" else RealClock(),
                  sinks=sinks, config_text=bench.text, config_name=Path(config).name, progress=False,
                  metadata=_record_metadata(sources, kind))
    except DeviceError as e:
        if as_json:  # the documented summary, with the failure in "error" (docs/cli-json.md)
            partial = getattr(e, "result", None)
            base = partial.summary() if partial is not None else {"path": out}
            _print_json({"version": 1, **base, "error": str(e), "clock": kind})
        raise
    finally:
        meter.close()
        if view is not None:
            view.close()
    serial = {s.name: s.counters for s in sources if hasattr(s, "counters")}
    i2c = {s.name: s.stats() for s in sources if hasattr(s, "stats")}
    iio = {s.name: s.iio_counters() for s in sources if hasattr(s, "iio_counters")}
    if as_json:
        _print_json({"version": 1, **res.summary(), "clock": kind, "serial": serial, "i2c": i2c, "iio": iio})
        return
    for name, n in res.samples.items():
        c = serial.get(name, {})
        extra = (f", {c['frames_lost']} frames lost, {c['crc_errors']} CRC errors, "
                 f"{c['resyncs']} resyncs" if c else "")
        base = name.split("@")[0]
        if base in i2c:
            st = i2c[base]
            extra = f", {st['missing']} chip-samples missing, {st['gaps']} gaps, {st['faulty']} chips faulty"
        if name in iio:
            extra = f", {iio[name]['lost']} scans lost in {iio[name]['gaps']} gaps"
        lost = res.losses.get(base, {})
        if "rows_lost" in lost:
            extra += (f", {lost['rows_lost']} rows lost"
                      + (f" (+{lost['rows_lost_at_end']} at the end)" if lost["rows_lost_at_end"] else ""))
        click.echo(f"{res.path}: {name}: {n} samples × {res.channels[name]} channels{extra}")
    if res.interrupted:
        click.echo(f"{res.path}: interrupted after {res.duration_s:.3f} s; the log is finalized", err=True)


def _warm_for_record(bench, i2c, fuse_method: str | None) -> None:
    """Compile the recording's kernels now, saying so when they are not cached yet."""
    from drivers.warm import bench_kernel_files, warm_bench
    from hil.numbacache import announce

    files = bench_kernel_files(bench, i2c)
    if fuse_method:
        from fusion.warm import kernel_files

        files += kernel_files((fuse_method,))
    announce(files)
    warm_bench(bench, i2c)
    if fuse_method:
        from fusion.warm import warm as warm_fusion

        warm_fusion((fuse_method,), allan=False)


def _live_view(address: str | None, allow_remote: bool):
    """The live view of ``--live`` (None without it); a remote address needs ``--live-allow-remote``."""
    if address is None:
        return None
    from fusion.live import LiveView, bind_address

    host, port, warning = bind_address(address, allow_remote)
    if warning:
        click.echo(warning, err=True)
    view = LiveView(host, port)
    click.echo(f"live view: {view.url} (Foxglove: open connection, Foxglove WebSocket)", err=True)
    return view


def _record_clock(option: str | None, bench, i2c) -> str:
    """The recording clock: serial arrays and hardware I2C buses run in real time."""
    from hil.errors import BadInput

    if bench.serial:
        if option == "virtual":
            raise BadInput("--clock virtual: serial arrays run in real time")
        return "real"
    if bench.iio:
        if option == "virtual":
            raise BadInput("--clock virtual: IIO arrays run in real time")
        return "real"
    if i2c is None:
        return option or "real"
    if i2c.hardware_buses:
        if option == "virtual":
            b = i2c.hardware_buses[0]
            raise BadInput(f"--clock virtual: bus {b!r} ({i2c.buses[b].describe()}) is hardware; "
                           f"it runs in real time")
        return "real"
    return option or i2c.emulation.clock


def _record_metadata(sources, kind: str) -> dict:
    meta = {"bench": {"clock": kind, "sources": ",".join(getattr(s, "name", "?") for s in sources)}}
    for s in sources:
        hub = getattr(s, "_truth", None)
        if hub is not None and hasattr(hub, "describe"):
            meta["emulation"] = hub.describe()
    return meta


def _scan_options(f):
    f = click.option("--emulate", "emulate", default=None, type=click.Path(dir_okay=False),
                     help="Scan the emulated buses of this bench config instead.")(f)
    f = click.option("--bus", "bus", type=int, default=None, help="Linux I2C bus number N (/dev/i2c-N).")(f)
    return f


@cli.command()
@_scan_options
@click.option("--iio", "iio", is_flag=True, help="List the Linux IIO devices (kernel drivers) instead.")
@click.option("--iio-root", default=None, type=click.Path(file_okay=False),
              help="Sysfs folder of IIO devices (default /sys/bus/iio/devices).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (docs/config.md, scan JSON).")
def scan(bus: int | None, emulate: str | None, iio: bool, iio_root: str | None, as_json: bool) -> None:
    """Find and identify I2C gyros (read-only probes, like i2cdetect), behind muxes too."""
    from drivers.config import scan_buses

    if iio or iio_root:
        _scan_iio(iio_root, as_json, bus is not None or emulate is not None)
        return
    results = scan_buses(bus=bus, emulate=emulate)
    if as_json:
        _print_json({"version": 1, "buses": [r.as_dict() for r in results]})
        return
    for r in results:
        gyros = sum(1 for d in r.devices if d.part)
        click.echo(f"bus {r.bus}: {len(r.muxes)} mux(es), {gyros} gyro(s), "
                   f"{len(r.devices) - gyros} unknown device(s)")
        for a, spec in r.muxes:
            click.echo(f"  0x{a:02x}          {spec.part} ({spec.channels} channels)")
        for d in r.devices:
            at = "bus " if d.mux is None else f"0x{d.mux:02x}/{d.channel}"
            what = d.part or "unknown"
            who = f"  who-am-i 0x{d.who_am_i:02x}" if d.who_am_i is not None else ""
            click.echo(f"  0x{d.address:02x} {at:>8}  {what}{who}")


def _scan_iio(root: str | None, as_json: bool, with_bus: bool) -> None:
    from drivers.iio import SYSFS_ROOT, scan_iio
    from hil.errors import BadInput

    if with_bus:
        raise BadInput("--iio: give it alone, not with --bus or --emulate")
    devs = scan_iio(root or SYSFS_ROOT)
    if as_json:
        _print_json({"version": 1, "root": root or SYSFS_ROOT, "iio": [d.as_dict() for d in devs]})
        return
    click.echo(f"{root or SYSFS_ROOT}: {len(devs)} IIO device(s), {sum(d.is_gyro for d in devs)} gyro(s)")
    for d in devs:
        what = (f"gyro {''.join(d.axes)}, scale {d.scale!r} rad/s" if d.is_gyro else "no gyro channels")
        rate = "" if d.sampling_frequency is None else f", {d.sampling_frequency:g} Hz"
        buf = ", buffered " + " ".join(f"{k}={v}" for k, v in d.scan_types.items()
                                       if k.startswith("in_anglvel") or k == "in_timestamp") \
            if d.buffered else ", no buffer"
        click.echo(f"  {d.id}  {d.name}: {what}{rate}{buf}")


@cli.command()
@_scan_options
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="bench.toml to write.")
@click.option("--force", is_flag=True, help="Overwrite an existing file.")
def init(bus: int | None, emulate: str | None, out: str, force: bool) -> None:
    """Write a bench config from what a scan finds (loadable by `hil record`)."""
    from drivers.config import init_config
    from hil.paths import check_output

    check_output(out, [emulate])
    _, results = init_config(out, bus=bus, emulate=emulate, force=force)
    gyros = sum(1 for r in results for d in r.devices if d.part)
    muxes = sum(len(r.muxes) for r in results)
    click.echo(f"{out}: {gyros} gyro(s), {muxes} mux(es)")


@cli.command()
@click.option("--root", "root", default=None, type=click.Path(file_okay=False),
              help="Look under this folder's dev/, sys/ and proc/ instead of the machine's (a copied tree).")
@click.option("--no-scan", is_flag=True, help="Do not probe the I2C buses.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (docs/cli-json.md).")
def doctor(root: str | None, no_scan: bool, as_json: bool) -> None:
    """Check this machine for a bench: I2C, serial ports, ptys, numba cache, packages, IIO."""
    from drivers.doctor import Roots, run_checks
    from hil.errors import SpecFailed

    findings = run_checks(Roots.under(root) if root else Roots(), scan=not no_scan)
    problems = [f for f in findings if f.status == "problem"]
    if as_json:
        _print_json({"version": 1, "ok": not problems, "checks": [f.as_dict() for f in findings]})
    else:
        for f in findings:
            click.echo(f"{f.status:<8} {f.check}: {f.detail}")
            if f.advice:
                click.echo(f"         -> {f.advice}")
    if problems:
        raise SpecFailed(f"{len(problems)} problem(s) found: {', '.join(sorted({f.check for f in problems}))}")


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
def warm(as_json: bool) -> None:
    """Compile every numba kernel now (do it once after install, or in a CI image)."""
    import time

    import drivers.serial_protocol
    import hil.errormodel
    import hil.model
    from drivers.warm import warm_decoders, warm_models
    from fusion.warm import kernel_files
    from fusion.warm import warm as warm_fusion
    from hil.numbacache import announce, cache_dir_of

    files = [drivers.serial_protocol.__file__, hil.model.__file__, hil.errormodel.__file__,
             *kernel_files()]
    compiled = announce(files)
    t0 = time.monotonic()
    warm_decoders()
    warm_models()
    warm_fusion()
    took = time.monotonic() - t0
    dirs = sorted({str(cache_dir_of(f)) for f in files})
    if as_json:
        _print_json({"version": 1, "compiled": compiled, "seconds": round(took, 3), "cache_dirs": dirs})
        return
    click.echo(f"kernels {'compiled' if compiled else 'loaded from the cache'} in {took:.1f} s "
               f"({', '.join(dirs)})")


def _output_arg(argv) -> str | None:
    """The ``-o``/``--out`` value of a command line: the file a failed write was writing."""
    args = list(sys.argv[1:] if argv is None else argv)
    for i, a in enumerate(args):
        if a in ("-o", "--out") and i + 1 < len(args):
            return args[i + 1]
        if a.startswith("--out="):
            return a.split("=", 1)[1]
    return None


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: list[str] | None = None) -> None:
    """Console entry point: runs the CLI and maps errors to exit codes.

    Every failure is one line on stderr (DESIGN.md §8). Numeric RuntimeWarnings
    raised on the way are held back: after a failure only the error line is
    printed, after a success each distinct warning is one ``hil: warning:`` line.
    """
    import warnings

    code = 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default", RuntimeWarning)
        try:
            rv = cli.main(args=argv, prog_name="hil", standalone_mode=False)
            code = rv if isinstance(rv, int) else 0
        except click.exceptions.Abort:
            click.echo("hil: aborted", err=True)
            code = 130
        except click.exceptions.Exit as e:
            code = e.exit_code
        except click.ClickException as e:
            ctx = getattr(e, "ctx", None)
            where = ctx.command_path if ctx is not None else "hil"
            click.echo(f"{where}: error: {_one_line(e.format_message())} (see {where} --help)", err=True)
            code = e.exit_code
        except HilError as e:
            click.echo(f"hil: error: {_one_line(e)}", err=True)
            code = e.exit_code
        except OSError as e:
            from hil.paths import DISK_ERRNOS

            name = e.filename if e.filename is not None else _output_arg(argv)
            where = f"{name}: " if name is not None else ""
            click.echo(f"hil: error: {where}{_one_line(e.strerror or e)}", err=True)
            # a full disk or an I/O error is a device failure; a path that cannot be used is bad usage
            code = 3 if e.errno in DISK_ERRNOS or e.filename is None else 2
        except KeyboardInterrupt:
            click.echo("hil: interrupted", err=True)
            code = 130
        if code == 0:
            seen = set()
            for w in caught:
                text = _one_line(w.message)
                if issubclass(w.category, RuntimeWarning) and text not in seen:
                    seen.add(text)
                    click.echo(f"hil: warning: {text}", err=True)
    sys.exit(code)


if __name__ == "__main__":
    main()
