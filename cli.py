"""``hil``: the gyrobench command line (DESIGN.md §10).

A thin shell over the Python API: each command parses its arguments, calls one
function of ``hil``, ``drivers``, ``fusion`` or ``replay`` and prints the
result. Heavy packages (numpy, numba, scipy, matplotlib) are imported inside
the commands, so ``hil --help`` stays fast.

Exit codes (DESIGN.md §8): 0 ok · 1 a spec or check failed · 2 bad usage,
config or input file · 3 device or transport failure.
"""

from __future__ import annotations

import sys

import click

from hil.console import duration as _duration, json_option as _json_option, out_option as _out_option  # noqa: I001
from hil.console import print_json as _print_json, run, speed as _speed, topic_option as _topic_option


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
    from fusion.demo import run_demo

    for line in run_demo(out_dir):
        click.echo(line)


@cli.command()
@click.option("--out", "out_dir", default=None, type=click.Path(file_okay=False),
              help="Write bode.png and step.png here.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (docs/cli-json.md).")
def model(out_dir: str | None, as_json: bool) -> None:
    """Seed §13 transfer function (Bode, step PNG), the model's resonances and S."""
    from hil.model_report import format_text, model_report

    report = model_report(out_dir)
    _print_json(report) if as_json else click.echo(format_text(report))


@cli.command()
@click.option("--scenario", required=True, help="Built-in scenario name (seed, static, ...) or a scenario .toml.")
@click.option("--duration", required=True, callback=_duration, help="Simulated time: 10s, 5m, 2h.")
@click.option("--channels", "gyros", type=click.IntRange(1), default=None,
              help="Number of gyros (default: the scenario's).")
@click.option("--seed", type=click.IntRange(0, 2**63 - 1), default=0, show_default=True,
              help="Seed of every random draw.")
@click.option("--states", is_flag=True, help="Also log the truth model's nine states per channel.")
@_out_option("RUN.mcap or RUN.csv.")
@_json_option("Print a JSON summary.")
def simulate(scenario: str, duration: float, gyros: int | None, seed: int, states: bool, out: str,
             as_json: bool) -> None:
    """Emulated recording with no transport, virtual clock, truth Ω logged too."""
    from hil.simulate import run_simulate

    res = run_simulate(scenario, duration, out, gyros=gyros, seed=seed, states=states)
    _print_json({"version": 1, **res.summary()}) if as_json else click.echo(res.text())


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
@_json_option("Print a JSON summary.")
@_topic_option
def replay(run: str, speed: float, as_fast: bool, array, channels, t_from, t_to, fmt, as_json: bool,
           topics, stamp, as_array, live: str | None = None, live_allow_remote: bool = False,
           live_wait: float | None = None) -> None:
    """Re-emit a log's SampleBlocks in log-time order, paced at --speed (or --max)."""
    from hil.errors import BadInput
    from replay.play import replay as run_replay

    if fmt and as_json:
        raise BadInput("--format streams samples to stdout; --json prints a summary: use one")
    res = run_replay(run, array=array, channels=channels, t_from=t_from, t_to=t_to, speed=None if as_fast else speed,
                     fmt=fmt, view=_live_view(live, live_allow_remote), live_wait=live_wait, topics=topics,
                     stamp=stamp, as_array=as_array)
    _print_json(res.summary()) if as_json else res.broken_pipe or click.echo(res.text(fmt), err=bool(fmt))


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
@click.option("--fdi", type=click.Choice(["on", "off"]), default="on", show_default=True,
              help="Fault detection and isolation of channels (docs/fdi.md).")
@_topic_option
def fuse(run, method, out, arrays, mask, ekf_output, plot_dir, as_json, topics, stamp, as_array, fdi) -> None:
    """Fuse a log's arrays with one method; estimates and their variance go to OUT.mcap."""
    from fusion.fuse_run import fuse_log

    summary = fuse_log(run, out, method, arrays=arrays, mask=mask, ekf_output=ekf_output, plot_dir=plot_dir,
                       topics=topics, stamp=stamp, as_array=as_array, fdi=fdi)
    counts = summary["counts"]
    if as_json:
        _print_json(summary)
        return
    click.echo(f"{out}: {method} estimates of {len(summary['arrays'])} array(s), {counts['estimates']} rows "
               f"(with the method's secondary outputs)")
    for name, a in summary["arrays"].items():
        for axis, m in (a.get("mse") or {}).items():
            click.echo(f"  {name}.{axis}: MSE against truth {m['mse']:.4e} (rad/s)², RMS {m['rms']:.4e} rad/s "
                       f"over {m['samples']} samples")
        if "fdi" in a:
            from fusion.fdi import health_lines

            for line in health_lines(a["fdi"]):
                click.echo(f"  {name}: {line}")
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
    """Allan deviation, IEEE 952 coefficients, improvement against N, pass/fail against a spec.

    RUN may be a folder of logs: one report per log in OUT/<log>/ and the fleet table OUT/fleet.*."""
    from pathlib import Path

    from fusion.report import summary_lines
    from fusion.report_run import run_fleet, run_report
    from hil.errors import SpecFailed
    from replay.ros2_import import is_ros2_bag

    _check_junit_option(junit_path, spec_path, run)
    if Path(run).is_dir() and not is_ros2_bag(run):
        fleet, files, failures = run_fleet(run, out_dir, spec_path, array, fused_method, coeff_method, draws,
                                           junit_path=junit_path, progress=False if as_json else None)
        if as_json:
            click.echo(Path(files["json"]).read_text().rstrip())
        else:
            for r in fleet["rows"]:
                click.echo(f"{r['log']} {r['array']}.{r['axis']}: best channel ARW {_g(r['best_arw_deg_per_sqrt_h'])}, "
                           f"average {_g(r['average_arw_deg_per_sqrt_h'])} °/√h -> {r['report']}")
            click.echo(f"fleet: {files['html']}")
    else:
        rep, files, failures = run_report(run, out_dir, spec_path, array, fused_method, coeff_method, draws,
                                          topics=topics, stamp=stamp, as_array=as_array, junit_path=junit_path,
                                          progress=False if as_json else None)
        if as_json:
            click.echo(Path(files["json"]).read_text().rstrip())
        else:
            for axis in rep["axes"]:
                for line in summary_lines(rep, axis):
                    click.echo(line)
            click.echo(f"report: {files['html']}")
    if failures:
        for f in failures:
            click.echo(f"FAIL {f.get('log', '') and f['log'] + ' '}{f['series']}: {f['key']} = {f['value']} "
                       f"(min {f['min']}, max {f['max']})", err=True)
        raise SpecFailed(f"{len(failures)} spec limit(s) failed ({spec_path})")


def _g(v) -> str:
    return "—" if v is None else f"{v:.4g}"


def _check_junit_option(junit_path, spec_path, *inputs) -> None:
    from hil.errors import BadInput
    from hil.paths import distinct_output

    if junit_path is None:
        return
    if spec_path is None:
        raise BadInput("--junit: needs --spec SPEC.toml (each limit of the spec is one test case)")
    for src in (spec_path, *inputs):
        distinct_output(src, junit_path)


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


def _overload_option(f):
    return click.option("--allow-overload", is_flag=True,
                        help="Accept an I2C bus over 100 % load (its FIFOs overflow, counted as events).")(f)


def _print_budget(loads) -> None:
    for b in loads:
        click.echo(b.describe())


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
@_overload_option
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
@click.option("--fdi", type=click.Choice(["on", "off"]), default="on", show_default=True,
              help="With --fuse: fault detection and isolation, [fdi] of the config (docs/fdi.md).")
def record(config: str, duration: float, out: str, ports: tuple, reconnect: bool, clock_kind: str | None,
           fuse_method: str | None, as_json: bool, live: str | None = None, live_allow_remote: bool = False,
           allow_overload: bool = False, fdi: str = "on") -> None:
    """Record a bench's arrays (I2C gyros, serial arrays) into an MCAP log."""
    from pathlib import Path

    from drivers.bench import build_sources, check_budget
    from drivers.config import load_bench
    from hil.progress import BenchMeter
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
    budget = check_budget(bench, allow_overload=allow_overload)
    kind = _record_clock(clock_kind, bench)
    _warm_for_record(bench, fuse_method)  # before any port or bus is opened
    bench, sources = build_sources(config, port=port, reconnect=recon, bench=bench, clock=kind,
                                   duration_s=duration)
    sinks: list = []
    if fuse_method:
        from fusion.online import FusionSink

        from fusion.fdi import cli_settings

        sinks.append(FusionSink(fuse_method, fdi=cli_settings(fdi, bench.text, config)))  # logged beside the samples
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
    _print_budget(budget)
    if res.interrupted:
        click.echo(f"{res.path}: interrupted after {res.duration_s:.3f} s; the log is finalized", err=True)


def _warm_for_record(bench, fuse_method: str | None) -> None:
    """Compile the recording's kernels now, saying so when they are not cached yet."""
    from drivers.warm import bench_kernel_files, warm_bench
    from hil.numbacache import announce

    files = bench_kernel_files(bench)
    if fuse_method:
        from fusion.warm import kernel_files

        files += kernel_files((fuse_method,))
    announce(files)
    warm_bench(bench)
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


def _record_clock(option: str | None, bench) -> str:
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
    if not bench.gyros:
        return option or "real"
    if bench.hardware_buses:
        if option == "virtual":
            b = bench.hardware_buses[0]
            raise BadInput(f"--clock virtual: bus {b!r} ({bench.buses[b].describe()}) is hardware; "
                           f"it runs in real time")
        return "real"
    return option or bench.emulation.clock


def _record_metadata(sources, kind: str):
    from hil.metadata import Bench, RunMetadata

    emulation = [e for e in (s.emulation() for s in sources) if e is not None]
    return RunMetadata(bench=Bench(kind, tuple(s.name for s in sources)), emulation=(emulation or [None])[-1])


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
@_overload_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (docs/config.md, scan JSON).")
def scan(bus: int | None, emulate: str | None, iio: bool, iio_root: str | None, as_json: bool,
         allow_overload: bool = False) -> None:
    """Find and identify I2C gyros (read-only probes, like i2cdetect), behind muxes too."""
    from drivers.bench import check_budget, scan_buses
    from drivers.config import load_bench

    if iio or iio_root:
        _scan_iio(iio_root, as_json, bus is not None or emulate is not None)
        return
    bench = load_bench(emulate) if emulate is not None else None
    budget = check_budget(bench, allow_overload=allow_overload) if bench is not None else []
    results = scan_buses(bus=bus, bench=bench)
    if as_json:
        _print_json({"version": 1, "buses": [r.as_dict() for r in results],
                     "load": {b.bus: round(b.load, 4) for b in budget}})
        return
    _print_budget(budget)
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
@_overload_option
def init(bus: int | None, emulate: str | None, out: str, force: bool, allow_overload: bool = False) -> None:
    """Write a bench config from what a scan finds (loadable by `hil record`)."""
    from drivers.bench import init_config
    from hil.paths import check_output

    check_output(out, [emulate])
    _, results, budget = init_config(out, bus=bus, emulate=emulate, force=force, allow_overload=allow_overload)
    _print_budget(budget)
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


def main(argv: list[str] | None = None) -> None:
    """Console entry point: runs the CLI, maps errors to exit codes and one line on stderr (hil.console.run)."""
    sys.exit(run(cli, argv))


if __name__ == "__main__":
    main()
