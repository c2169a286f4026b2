"""What every ``hil`` command shares: option decorators, JSON printing, and the
mapping of errors to exit codes and one line of text (DESIGN.md §8, §10).

Light on purpose (click and the standard library only), so ``hil --help``
stays fast: cli.py imports it at the top.
"""

from __future__ import annotations

import functools
import inspect
import json
import math
import sys
import warnings

import click

from hil.errors import BadInput, HilError, SpecFailed
from hil.paths import DISK_ERRNOS, distinct_output, refuse_existing, strict_json
from hil.units import parse_duration

#: Range of ``replay --speed``: slower than 1/1000 or faster than 1e6 × real time is
#: a typo (a pause of hours per block, or no pacing at all: use --max).
SPEED_RANGE = (1e-3, 1e6)


def print_json(obj) -> None:
    click.echo(json.dumps(strict_json(obj), indent=2, sort_keys=False, allow_nan=False))


def json_option(help_text: str = "Print a JSON summary (docs/cli-json.md)."):
    """``--json`` (the flag ``as_json``)."""
    return click.option("--json", "as_json", is_flag=True, help=help_text)


def out_option(help_text: str, **kw):
    """``-o/--out`` (``out``), a required file path unless ``kw`` says otherwise."""
    kw.setdefault("type", click.Path(dir_okay=False))
    return click.option("-o", "--out", "out", required=kw.pop("required", True), help=help_text, **kw)


def force_option(*outputs: str, inputs: tuple[str, ...] = ()):
    """``--force``: allow the command to overwrite its outputs, the parameters named
    ``outputs`` (e.g. ``"out"``, ``"junit_path"``). Before any work, an output that is
    one of the ``inputs`` parameters' files is refused (even with ``--force``), then an
    existing output that holds data is refused without ``--force`` (hil.paths, exit 2).
    A command with a ``force`` parameter is given the flag too."""
    def decorate(f):
        takes_force = "force" in inspect.signature(f).parameters   # e.g. to replace a bag's files

        @functools.wraps(f)
        def checked(*args, force: bool = False, **kwargs):
            outs = [kwargs.get(name) for name in outputs]
            for out in outs:
                if out is not None:
                    distinct_output([kwargs.get(name) for name in inputs], out)
            refuse_existing(outs, force)
            return f(*args, **kwargs, **({"force": force} if takes_force else {}))

        return click.option("--force", "force", is_flag=True,
                            help="Overwrite an existing output (else it is refused).")(checked)

    return decorate


def topic_option(f):
    """``--topic T`` (repeatable), ``--stamp``, ``--as-array``: how to read a ROS 2 IMU bag (docs/log-format.md)."""
    f = click.option("--as-array", "as_array", default=None,
                     help="ROS 2 bag input: read the topics as the devices of one array NAME, rows matched by stamp.")(f)
    f = click.option("--stamp", type=click.Choice(["header", "log"]), default="header", show_default=True,
                     help="ROS 2 bag input: sample time from header.stamp or the log time.")(f)
    return click.option("--topic", "topics", multiple=True,
                        help="ROS 2 bag input: read this sensor_msgs/msg/Imu topic (repeatable; default: all).")(f)


def duration(ctx, param, value):
    """Option callback: ``10s``, ``5m``, ``2h`` → seconds (hil.units.parse_duration)."""
    if value is None:
        return None
    return parse_duration(value, f"--{param.name}")


def speed(ctx, param, value):
    """Option callback: a replay speed within :data:`SPEED_RANGE`."""
    if not (math.isfinite(value) and SPEED_RANGE[0] <= value <= SPEED_RANGE[1]):
        raise click.BadParameter(f"{value!r}: must be a number within {SPEED_RANGE[0]:g} .. {SPEED_RANGE[1]:g} "
                                 "(--max for no pacing)")
    return value


def int_list(ctx, param, value):
    """Option callback: ``1,2,4,8`` → a tuple of ints."""
    try:
        return tuple(int(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise BadInput(f"--{param.opts[0].lstrip('-')} {value!r}: expected integers separated by commas, "
                       "e.g. 1,2,4,8") from None


def overload_option(f):
    """``--allow-overload``: accept an I2C bus over 100 % load."""
    return click.option("--allow-overload", is_flag=True,
                        help="Accept an I2C bus over 100 % load (its FIFOs overflow, counted as events).")(f)


def spec_options(spec_help: str):
    """``--spec SPEC.toml`` (limits; failures exit 1) and ``--junit FILE.xml`` (the checks as JUnit XML)."""
    def decorate(f):
        f = click.option("--junit", "junit_path", default=None, type=click.Path(dir_okay=False),
                         help="Also write the spec's checks as JUnit XML (needs --spec; docs/ci.md).")(f)
        return click.option("--spec", "spec_path", default=None, type=click.Path(dir_okay=False), help=spec_help)(f)
    return decorate


def live_options(live_help: str):
    """``--live [HOST:PORT]`` (Foxglove WebSocket, loopback by default) and ``--live-allow-remote``."""
    def decorate(f):
        f = click.option("--live-allow-remote", is_flag=True, help="Allow --live on a non-loopback address.")(f)
        return click.option("--live", "live", is_flag=False, flag_value="127.0.0.1:8765", default=None,
                            metavar="[HOST:PORT]", help=live_help)(f)
    return decorate


def accel_options(f):
    """``--accel-noise-density`` / ``--accel-random-walk``: the Kalibr accelerometer values, passed on as
    ``accel`` (a dict of both) to the command."""
    @functools.wraps(f)
    def packed(*args, accel_noise_density=None, accel_random_walk=None, **kwargs):
        return f(*args, accel={"accel_noise_density": accel_noise_density,
                               "accel_random_walk": accel_random_walk}, **kwargs)

    cmd = click.option("--accel-random-walk", type=float, default=None,
                       help="Kalibr imu.yaml: accelerometer_random_walk, m/s³/√Hz (docs/ros2.md).")(packed)
    return click.option("--accel-noise-density", type=float, default=None,
                        help="Kalibr imu.yaml: accelerometer_noise_density, m/s²/√Hz (the log has no accelerometer).")(cmd)


def workers_options(workers_help: str):
    """``--workers W`` (processes, 1 to 256) and ``--dask ADDR|local`` (a Dask scheduler's
    tcp://HOST:PORT, or a LocalCluster started for the command)."""
    def decorate(f):
        f = click.option("--dask", "dask", default=None, metavar="ADDR|local",
                         help="Run the tasks on the Dask scheduler at tcp://HOST:PORT, or 'local' (a LocalCluster).")(f)
        return click.option("--workers", type=click.IntRange(1, 256), default=None, help=workers_help)(f)
    return decorate


def fdi_option(fdi_help: str):
    """``--fdi on|off`` (default on): fault detection and isolation (docs/fdi.md)."""
    return click.option("--fdi", type=click.Choice(["on", "off"]), default="on", show_default=True, help=fdi_help)


def scan_options(f):
    """``--bus N`` / ``--emulate CONFIG``: the buses ``hil scan`` and ``hil init`` probe."""
    f = click.option("--emulate", "emulate", default=None, type=click.Path(dir_okay=False),
                     help="Scan the emulated buses of this bench config instead.")(f)
    return click.option("--bus", "bus", type=int, default=None, help="Linux I2C bus number N (/dev/i2c-N).")(f)


def check_junit_option(junit_path, spec_path, *inputs) -> None:
    """``--junit FILE.xml`` needs ``--spec`` and must be none of the command's inputs."""
    if junit_path is None:
        return
    if spec_path is None:
        raise BadInput("--junit: needs --spec SPEC.toml (each limit of the spec is one test case)")
    for src in (spec_path, *inputs):
        distinct_output(src, junit_path)


def spec_failed(failures: list[dict], spec_path) -> None:
    """One ``FAIL`` line on stderr per failed spec limit, then exit 1 (:class:`SpecFailed`); nothing if none."""
    if not failures:
        return
    for f in failures:
        click.echo(f"FAIL {f.get('log', '') and f['log'] + ' '}{f['series']}: {f['key']} = {f['value']} "
                   f"(min {f['min']}, max {f['max']})", err=True)
    raise SpecFailed(f"{len(failures)} spec limit(s) failed ({spec_path})")


def echo_lines(lines, err: bool = False) -> None:
    """Print each line of an iterable (on stderr with ``err``)."""
    for line in lines:
        click.echo(line, err=err)


def output_arg(argv) -> str | None:
    """The ``-o``/``--out`` value of a command line: the file a failed write was writing."""
    args = list(sys.argv[1:] if argv is None else argv)
    for i, a in enumerate(args):
        if a in ("-o", "--out") and i + 1 < len(args):
            return args[i + 1]
        if a.startswith("--out="):
            return a.split("=", 1)[1]
    return None


def one_line(text) -> str:
    return " ".join(str(text).split())


def run(group: click.Group, argv: list[str] | None = None) -> int:
    """Run ``group`` on ``argv`` and return the exit code (DESIGN.md §8).

    Every failure is one line on stderr. Numeric RuntimeWarnings raised on the
    way are held back: after a failure only the error line is printed, after a
    success each distinct warning is one ``hil: warning:`` line.
    """
    code = 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default", RuntimeWarning)
        try:
            rv = group.main(args=argv, prog_name="hil", standalone_mode=False)
            code = rv if isinstance(rv, int) else 0
        except click.exceptions.Abort:
            click.echo("hil: aborted", err=True)
            code = 130
        except click.exceptions.Exit as e:
            code = e.exit_code
        except click.ClickException as e:
            ctx = getattr(e, "ctx", None)
            where = ctx.command_path if ctx is not None else "hil"
            click.echo(f"{where}: error: {one_line(e.format_message())} (see {where} --help)", err=True)
            code = e.exit_code
        except HilError as e:
            click.echo(f"hil: error: {one_line(e)}", err=True)
            code = e.exit_code
        except OSError as e:
            name = e.filename if e.filename is not None else output_arg(argv)
            where = f"{name}: " if name is not None else ""
            click.echo(f"hil: error: {where}{one_line(e.strerror or e)}", err=True)
            # a full disk or an I/O error is a device failure; a path that cannot be used is bad usage
            code = 3 if e.errno in DISK_ERRNOS or e.filename is None else 2
        except KeyboardInterrupt:
            click.echo("hil: interrupted", err=True)
            code = 130
        if code == 0:
            seen = set()
            for w in caught:
                text = one_line(w.message)
                if issubclass(w.category, RuntimeWarning) and text not in seen:
                    seen.add(text)
                    click.echo(f"hil: warning: {text}", err=True)
    return code


__all__ = ["SPEED_RANGE", "accel_options", "check_junit_option", "duration", "echo_lines", "fdi_option",
           "force_option", "int_list", "json_option", "live_options", "one_line", "out_option", "output_arg",
           "overload_option", "print_json", "run", "scan_options", "spec_failed", "spec_options", "speed",
           "topic_option"]
