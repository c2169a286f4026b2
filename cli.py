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
from hil.console import check_junit_option as _check_junit_option, echo_lines as _echo_lines, workers_options as _workers_options
from hil.console import int_list as _int_list, overload_option as _overload_option, scan_options as _scan_options
from hil.console import force_option as _force_option, spec_failed as _spec_failed, spec_options as _spec_options
from hil.console import accel_options as _accel_options, fdi_option as _fdi_option, live_options as _live_options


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
@_force_option("out_dir")
def demo(out_dir: str) -> None:
    """The main job on emulated devices: record an emulated 16-gyro array, fuse, report; then the seed scenario."""
    from fusion.demo import run_demo

    for line in run_demo(out_dir):
        click.echo(line)


@cli.command()
@click.option("--out", "out_dir", default=None, type=click.Path(file_okay=False),
              help="Write bode.png and step.png here.")
@_force_option("out_dir")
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
@_force_option("out", inputs=("scenario",))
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
    _print_json(data) if as_json else click.echo(format_info(data))


@cli.command()
@click.argument("src", metavar="IN.mcap", type=click.Path(dir_okay=False))
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="Finalized copy.")
@_force_option("out", inputs=("src",))
@click.option("--json", "as_json", is_flag=True, help="Print the counts as JSON.")
def recover(src: str, out: str, as_json: bool) -> None:
    """Salvage a crashed, truncated or damaged log into a finalized one."""
    from replay.recover import recover as recover_log

    st = recover_log(src, out)
    _print_json({"version": 1, **st.as_dict()}) if as_json else click.echo(st.line())


@cli.command("import")
@click.argument("csv_path", metavar="DATA.csv", type=click.Path(dir_okay=False))
@click.option("--rate", type=float, default=None, help="Sample rate, Hz (needed without a time column).")
@click.option("--units", type=click.Choice(["deg/s", "rad/s"]), default=None,
              help="Units of the values (else the file's '# units:' line).")
@click.option("--array", default=None, help="Array name (else '# array:' or 'csv').")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="RUN.mcap")
@_force_option("out", inputs=("csv_path",))
def import_cmd(csv_path: str, rate, units, array, out: str) -> None:
    """Turn a CSV (docs/csv-format.md) into a gyrobench log."""
    from replay.convert import import_log

    click.echo(import_log(csv_path, out, rate=rate, units=units, array=array))


@cli.command("export")
@click.argument("run", metavar="RUN.mcap", type=click.Path())
@click.option("-o", "--out", required=True, type=click.Path(), help="DATA.csv, or DIR for --format ros2-imu")
@_force_option("out", inputs=("run",))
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
               stamp, as_array, compression, force: bool = False) -> None:
    """Write one array of a log as CSV (t_ns + one column per channel) or a ROS 2 IMU bag."""
    from replay.convert import export_log

    click.echo(export_log(run, out, fmt, array=array, units=units, channels=channels, devices=devices,
                          average=average, fused=fused_method, compression=compression, topics=topics,
                          stamp=stamp, as_array=as_array, force=force))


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
@_live_options("Serve the blocks to Foxglove on a WebSocket (default 127.0.0.1:8765; docs/live.md).")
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
@_force_option("out", "plot_dir", inputs=("run",))
@click.option("--array", "arrays", multiple=True, help="Fuse only this array (repeatable; default: all).")
@click.option("--mask", default=None, help="Comma-separated channels to leave out.")
@click.option("--output", "ekf_output", type=click.Choice(["x6", "x8"]), default=None,
              help="EKF rate estimate: x̂6 (default) or the seed's x̂8/S.")
@click.option("--plot", "plot_dir", default=None, type=click.Path(file_okay=False),
              help="Draw estimates against the truth (and EKF states against true states) here.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary (docs/fusion.md).")
@_fdi_option("Fault detection and isolation of channels (docs/fdi.md).")
@_topic_option
def fuse(run, method, out, arrays, mask, ekf_output, plot_dir, as_json, topics, stamp, as_array, fdi) -> None:
    """Fuse a log's arrays with one method; estimates and their variance go to OUT.mcap."""
    from fusion.fuse_run import fuse_lines, fuse_log

    summary = fuse_log(run, out, method, arrays=arrays, mask=mask, ekf_output=ekf_output, plot_dir=plot_dir,
                       topics=topics, stamp=stamp, as_array=as_array, fdi=fdi)
    _print_json(summary) if as_json else _echo_lines(fuse_lines(summary, out, method))


@cli.command()
@click.argument("run", metavar="RUN.mcap", type=click.Path())
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Report folder.")
@_force_option("out_dir", "junit_path", inputs=("run", "spec_path"))
@_spec_options("SPEC.toml with limits per coefficient and channel (docs/report-schema.md); failures exit 1.")
@click.option("--array", default=None, help="Array to report on (needed if the log has several).")
@click.option("--fused", "fused_method", default=None,
              help="Method of the fused series (default: the first found in the log).")
@click.option("--method", "coeff_method", type=click.Choice(["fit", "slope"]), default="slope", show_default=True,
              help="How coefficients are read from the Allan curve: slope = regions the curve shows (IEEE 952), fit = five-term cross-check.")
@click.option("--draws", type=click.IntRange(1, 10_000), default=3, show_default=True, help="Random subsets per k for the improvement.")
@_workers_options("Workers: W processes (this one, reading the log once and feeding its pieces to W - 1 others), each accumulating a share of the series; the fits shared, the plots drawn on the others (default 1; the same numbers for any, docs/allan.md).")
@click.option("--json", "as_json", is_flag=True, help="Print report.json to stdout.")
@_accel_options
@_topic_option
def report(run, out_dir, spec_path, array, fused_method, coeff_method, draws, workers, as_json, junit_path,
           topics, stamp, as_array, accel=None, dask=None) -> None:
    """Allan deviation, IEEE 952 coefficients, improvement against N, pass/fail against a spec.

    RUN may be a folder of logs: one report per log in OUT/<log>/ and the fleet table OUT/fleet.*."""
    from pathlib import Path

    from fusion.report_run import fleet_lines, report_lines, run_fleet, run_report
    from replay.ros2_import import is_ros2_bag

    _check_junit_option(junit_path, spec_path, run)
    if Path(run).is_dir() and not is_ros2_bag(run):
        rep, files, failures = run_fleet(run, out_dir, spec_path, array, fused_method, coeff_method, draws,
                                         junit_path=junit_path, progress=False if as_json else None,
                                         workers=workers, dask=dask)
        lines = fleet_lines(rep, files)
    else:
        rep, files, failures = run_report(run, out_dir, spec_path, array, fused_method, coeff_method, draws,
                                          topics=topics, stamp=stamp, as_array=as_array, junit_path=junit_path,
                                          progress=False if as_json else None, workers=workers, accel=accel, dask=dask)
        _echo_lines((f"hil: {m}" for m in rep.get("kalibr", {}).get("messages", [])), err=True)
        lines = report_lines(rep, files)
    click.echo(Path(files["json"]).read_text().rstrip()) if as_json else _echo_lines(lines)
    _spec_failed(failures, spec_path)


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
@_force_option("out_dir", "junit_path", inputs=("scenario", "spec_path"))
@click.option("--json", "as_json", is_flag=True, help="Print sweep.json to stdout.")
@_spec_options("SPEC.toml of MSE limits per method and N (docs/ci.md); failures exit 1.")
def sweep(scenario, ns, runs, duration, methods, rho, seed, workers, dask_addr, out_dir, as_json, spec_path,
          junit_path) -> None:
    """MSE against N for every fusion method, with 95 % confidence intervals."""
    from fusion.sweep_run import run_sweep_cli, sweep_lines, sweep_spec

    _check_junit_option(junit_path, spec_path)
    spec = sweep_spec(scenario, ns, runs, duration, seed, methods, rho)
    data, files, failures = run_sweep_cli(spec, out_dir, workers=workers, dask=dask_addr, spec_path=spec_path,
                                          junit_path=junit_path)
    _print_json(data) if as_json else _echo_lines(sweep_lines(data, files))
    _spec_failed(failures, spec_path)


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
    from drivers.record_run import serve_serial

    devices = serve_serial(config, link, on_start=lambda path: (click.echo(path), sys.stdout.flush()))
    if as_json:
        _print_json({"version": 1, "arrays": [d.summary() for d in devices]})


@cli.command()
@click.argument("config", metavar="CONFIG", type=click.Path(dir_okay=False))
@click.option("--duration", default=None, callback=_duration,
              help="Recording time: 10s, 5m, 1m30s (default: until Ctrl-C or SIGTERM, real clock only).")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="RUN.mcap")
@_force_option("out", inputs=("config",))
@click.option("--port", "ports", multiple=True,
              help="Read this port (path or pyserial URL) instead of the configured one; NAME=PATH with several arrays.")
@click.option("--reconnect", is_flag=True, help="After a hang-up, reopen the port and carry on (else exit 3).")
@click.option("--clock", "clock_kind", type=click.Choice(["virtual", "real"]), default=None,
              help="virtual: emulated I2C buses as fast as the CPU allows; real: wall time "
                   "(default: [emulation].clock; hardware and serial arrays are always real).")
@click.option("--fuse", "fuse_method", default=None,
              help="Fuse online with this method (average, ivw, ekf, ratekf, raw); estimates go to the log.")
@_live_options("Serve decimated rates, average, estimates and events to Foxglove (default 127.0.0.1:8765).")
@_overload_option
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
@_fdi_option("With --fuse: fault detection and isolation, [fdi] of the config (docs/fdi.md).")
def record(config: str, duration: float | None, out: str, ports: tuple, reconnect: bool, clock_kind: str | None,
           fuse_method: str | None, as_json: bool, live: str | None = None, live_allow_remote: bool = False,
           allow_overload: bool = False, fdi: str = "on") -> None:
    """Record a bench's arrays (I2C gyros, serial arrays) into an MCAP log."""
    from drivers.record_run import record_bench

    fusion = None
    if fuse_method:
        from fusion.record_fusion import RecordFusion

        fusion = RecordFusion(fuse_method, fdi, config)
    rec = record_bench(config, duration, out, ports=ports, reconnect=reconnect, clock_kind=clock_kind,
                       allow_overload=allow_overload, fusion=fusion, live=lambda: _live_view(live, live_allow_remote),
                       on_failure=_print_json if as_json else None)
    _print_json(rec.summary()) if as_json else _echo_lines(rec.lines())
    if rec.interrupted_line() and not as_json:
        click.echo(rec.interrupted_line(), err=True)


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
    from drivers import record_run as rr

    if iio or iio_root:
        root, devs = rr.scan_iio_devices(iio_root, bus is not None or emulate is not None)
        _print_json(rr.iio_json(root, devs)) if as_json else _echo_lines(rr.iio_lines(root, devs))
        return
    results, budget = rr.scan_bench(bus, emulate, allow_overload)
    _print_json(rr.scan_json(results, budget)) if as_json else _echo_lines(rr.scan_lines(results, budget))


@cli.command()
@_scan_options
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="bench.toml to write.")
@_force_option("out", inputs=("emulate",))
@_overload_option
def init(bus: int | None, emulate: str | None, out: str, force: bool = False, allow_overload: bool = False) -> None:
    """Write a bench config from what a scan finds (loadable by `hil record`)."""
    from drivers.record_run import init_bench

    _echo_lines(init_bench(out, bus=bus, emulate=emulate, force=force, allow_overload=allow_overload))


@cli.command()
@click.option("--root", "root", default=None, type=click.Path(file_okay=False),
              help="Look under this folder's dev/, sys/ and proc/ instead of the machine's (a copied tree).")
@click.option("--no-scan", is_flag=True, help="Do not probe the I2C buses.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (docs/cli-json.md).")
def doctor(root: str | None, no_scan: bool, as_json: bool) -> None:
    """Check this machine for a bench: I2C, serial ports, ptys, numba cache, packages, IIO."""
    from drivers.doctor import Roots, doctor_json, doctor_lines, problems_found, run_checks

    findings = run_checks(Roots.under(root) if root else Roots(), scan=not no_scan)
    _print_json(doctor_json(findings)) if as_json else _echo_lines(doctor_lines(findings))
    problems_found(findings)


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary.")
def warm(as_json: bool) -> None:
    """Compile every numba kernel now (do it once after install, or in a CI image)."""
    from drivers.warm import warm_all, warm_line
    from fusion.warm import kernel_files, warm as warm_fusion

    res = warm_all(kernel_files(), warm_fusion)
    _print_json(res) if as_json else click.echo(warm_line(res))


def _live_view(address: str | None, allow_remote: bool):
    """The live view of ``--live`` (None without it); a remote address needs ``--live-allow-remote``."""
    if address is None:
        return None
    from fusion.live import open_view

    return open_view(address, allow_remote, lambda text: click.echo(text, err=True))


def main(argv: list[str] | None = None) -> None:
    """Console entry point: runs the CLI, maps errors to exit codes and one line on stderr (hil.console.run)."""
    sys.exit(run(cli, argv))


if __name__ == "__main__":
    main()
