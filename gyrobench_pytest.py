"""pytest plugin of gyrobench: emulated benches, recorded logs and spec-checked reports as fixtures.

Installed with the package (entry point ``pytest11``), so a project that has
gyrobench in its test environment gets, with no conftest:

``emulated_bench(config_or_dict, clock="virtual")``
    an :class:`drivers.emulated.EmulatedBus` (smbus2 methods, register-level
    chips, faults from the config's ``[[faults]]``) for an I2C bench config;
    for a config with ``[[serial]]`` arrays, the started
    :class:`drivers.emulated_serial.EmulatedSerialDevice` (open ``.path`` with
    pyserial). Closed or stopped after the test.
``recorded_log(config_or_dict, duration, seed=None, fuse=None, block="10ms")``
    records an emulated I2C bench on the virtual clock, like ``hil record
    CONFIG --clock virtual``, and returns the finalized log's path. Same config
    and seed give the same bits, whatever ``block`` (the recorder's poll step).
``gyro_report(log, spec=None, array=None, fused=None, method="slope")``
    the report of ``hil report`` (``GyroReport``: ``.data`` is report.json) and
    the checks of ``spec``; ``assert_spec()`` fails naming every broken limit.
    Without ``spec`` it takes the test's ``@pytest.mark.gyro_spec("file.toml")``
    (a path relative to the test file).

A config is a bench config path (docs/config.md) or the same tables as a dict.
It composes drivers, hil, fusion and replay as the ``hil`` commands do; the
report is made by the ``hil report`` command itself, so a CI job and a test
see the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

MARKER = "gyro_spec"


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", f"{MARKER}(path): the spec file (docs/report-schema.md) gyro_report checks the log against; "
                   "relative to the test file")


# ----------------------------------------------------------------------------- configs


def config_file(config, folder: Path, name: str = "bench.toml", seed: int | None = None) -> Path:
    """A bench config as a file: ``config`` itself, or the dict written as TOML in ``folder``.

    With ``seed``, a copy of the config with ``[emulation] seed`` replaced.
    """
    if isinstance(config, (str, Path)) and seed is None:
        return Path(config)
    if isinstance(config, (str, Path)):
        from hil.config import load_toml

        data, base = load_toml(config), Path(config).resolve().parent
    elif isinstance(config, dict):
        data, base = config, None
    else:
        raise TypeError(f"a bench config is a path or a dict, not {type(config).__name__}")
    data = dict(data)
    if seed is not None:
        data["emulation"] = {**data.get("emulation", {}), "seed": int(seed)}
    if base is not None:
        # a scenario file named relative to the original config stays found
        scen = data.get("emulation", {}).get("scenario")
        if isinstance(scen, str) and scen.endswith(".toml") and not Path(scen).is_absolute():
            data["emulation"] = {**data["emulation"], "scenario": str(base / scen)}
    import tomli_w

    folder.mkdir(parents=True, exist_ok=True)
    p = folder / name
    p.write_text(tomli_w.dumps(data), encoding="utf-8")
    return p


def _duration_s(value) -> float:
    if isinstance(value, (int, float)):
        return float(value)
    from hil.units import parse_duration

    return parse_duration(str(value), "duration")


# ----------------------------------------------------------------------------- recording


def record_virtual(config_path, out, duration, *, fuse: str | None = None, block="10ms") -> Path:
    """Record an emulated I2C bench on the virtual clock (``hil record --clock virtual``)."""
    from drivers.bench import build_sources
    from drivers.config import load_bench
    from hil.errors import BadInput
    from hil.metadata import Bench, RunMetadata
    from hil.recorder import VirtualClock, record

    seconds = _duration_s(duration)
    tick_ns = int(round(_duration_s(block) * 1e9))
    if tick_ns <= 0:
        raise BadInput(f"block: must be a positive time, got {block!r}")
    bench = load_bench(config_path)
    if bench.serial:
        raise BadInput(f"{config_path}: serial arrays run in real time; serve them with emulated_bench "
                       "and record with `hil record CONFIG --port PATH`")
    if not bench.gyros or bench.hardware_buses:
        raise BadInput(f"{config_path}: recorded_log needs an emulated I2C bench ([buses] main = \"emulated\")")
    bench, sources = build_sources(config_path, bench=bench, clock="virtual", duration_s=seconds, tick_ns=tick_ns)
    sinks = []
    if fuse:
        from fusion.online import FusionSink

        sinks.append(FusionSink(fuse))
    meta = RunMetadata(bench=Bench("virtual", tuple(s.name for s in sources)))
    record(sources, out, seconds, clock=VirtualClock(tick_ns), sinks=sinks, config_text=bench.text,
           config_name=Path(config_path).name, progress=False, metadata=meta)
    return Path(out)


# ----------------------------------------------------------------------------- reports


@dataclass
class GyroReport:
    """A report (report.json of ``hil report``) and the checks of one spec."""

    data: dict
    folder: Path
    spec_path: str | None = None
    checks: list = field(default_factory=list)  # fusion.junit.Check, passed or not

    @property
    def failures(self) -> list:
        return [c for c in self.checks if not c.passed]

    @property
    def passed(self) -> bool:
        return not self.failures

    def series(self, name: str, axis: str | None = None) -> dict:
        """A series by name (``g03.z``, ``average``, ``fused``; ``axis`` for the array ones)."""
        for s in self.data["series"]:
            if s["name"] == name and (axis is None or s.get("axis") == axis):
                return s
        names = sorted({s["name"] for s in self.data["series"]})
        raise KeyError(f"no series {name!r} in the report (series: {', '.join(names)})")

    def coefficient(self, name: str, key: str, axis: str | None = None) -> float | None:
        """One IEEE 952 coefficient (e.g. ``N_deg_per_sqrt_h``) of a series; None if not identified."""
        method = self.data.get("coefficient_method", "slope")
        return self.series(name, axis)["coefficients"][method].get(key)

    def __repr__(self) -> str:
        verdict = "no spec" if self.spec_path is None else f"{len(self.failures)} of {len(self.checks)} failed"
        return f"<GyroReport {self.data.get('array')!r} of {self.data.get('log')!r}: {verdict}>"

    def assert_spec(self) -> None:
        """Fail, naming each broken limit, value and bounds, if a limit of the spec is not met."""
        __tracebackhide__ = True
        if self.spec_path is None:
            raise pytest.UsageError("gyro_report: no spec (pass spec= or mark the test with @pytest.mark.gyro_spec)")
        if self.failures:
            lines = "\n".join(f"  {c.message()}" for c in self.failures)
            raise AssertionError(f"{len(self.failures)} of {len(self.checks)} limit(s) of {self.spec_path} "
                                 f"failed:\n{lines}")

    def assert_within(self, name: str, key: str, *, min: float | None = None, max: float | None = None,
                      axis: str | None = None) -> float:
        """Assert one coefficient is within [min, max]; the message names the limit. Returns the value."""
        from fusion.junit import Check

        __tracebackhide__ = True
        v = self.coefficient(name, key, axis)
        ok = v is not None and (min is None or v >= min) and (max is None or v <= max)
        label = name if axis is None else f"{name}.{axis}"
        if not ok:
            raise AssertionError(Check(label, key, v, min, max, False).message())
        return v


def build_gyro_report(log, folder: Path, spec=None, *, array=None, fused=None, method="slope") -> GyroReport:
    """``hil report LOG -o FOLDER`` and, with ``spec``, its checks (fusion.junit.report_checks)."""
    import json

    from cli import cli as hil_cli
    from fusion.junit import report_checks
    from fusion.report import load_spec
    from hil.config import load_toml

    args = ["report", str(log), "-o", str(folder), "--method", method]
    if array:
        args += ["--array", array]
    if fused:
        args += ["--fused", fused]
    hil_cli.main(args=args, prog_name="hil", standalone_mode=False)
    data = json.loads((folder / "report.json").read_text())
    rep = GyroReport(data, folder)
    if spec is not None:
        spec_text = str(spec)
        limits = load_spec(load_toml(spec_text), spec_text)
        if method != "slope" and "method" not in limits:
            limits = {**limits, "method": method}
        rep.spec_path, rep.checks = spec_text, report_checks(data, limits, spec_text)
    return rep


# ----------------------------------------------------------------------------- fixtures


def _folder(tmp_path: Path, stem: str) -> Path:
    i = 0
    while (tmp_path / f"{stem}{i}").exists():
        i += 1
    return tmp_path / f"{stem}{i}"


@pytest.fixture
def emulated_bench(tmp_path):
    """Factory: ``emulated_bench(config_or_dict, clock="virtual")`` → EmulatedBus, or the
    started serial device (``.path`` is the pty) for a config of serial arrays."""
    opened = []

    def make(config, *, clock: str = "virtual"):
        from drivers.bench import build_emulators
        from drivers.config import load_bench
        from drivers.emulated import EmulatedBus

        path = config_file(config, _folder(tmp_path, "bench"))
        if load_bench(path).serial:
            _, devices = build_emulators(path)
            for d in devices:
                d.start()
                opened.append(d.stop)
            return devices[0] if len(devices) == 1 else devices
        bus = EmulatedBus.from_toml(path, clock=clock)
        opened.append(bus.close)
        return bus

    yield make
    for close in reversed(opened):
        close()


@pytest.fixture
def recorded_log(tmp_path):
    """Factory: ``recorded_log(config_or_dict, duration, seed=None, fuse=None, block="10ms")``
    → the path of a finalized MCAP log recorded on the virtual clock."""

    def make(config, duration, *, seed: int | None = None, fuse: str | None = None, block="10ms") -> Path:
        folder = _folder(tmp_path, "log")
        path = config_file(config, folder, seed=seed)
        return record_virtual(path, folder / "run.mcap", duration, fuse=fuse, block=block)

    return make


@pytest.fixture
def gyro_report(tmp_path, request):
    """Factory: ``gyro_report(log, spec=None, array=None, fused=None, method="slope")`` → GyroReport.

    Without ``spec``, the test's ``gyro_spec`` marker names it."""

    def make(log, spec=None, *, array=None, fused=None, method="slope") -> GyroReport:
        if spec is None:
            marker = request.node.get_closest_marker(MARKER)
            if marker is not None:
                if not marker.args:
                    raise pytest.UsageError(f"@pytest.mark.{MARKER} needs the spec file's path")
                spec = (Path(request.node.path).parent / marker.args[0]).resolve()
        return build_gyro_report(log, _folder(tmp_path, "report"), spec, array=array, fused=fused, method=method)

    return make
