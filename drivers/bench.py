"""Bench configs: which arrays a bench has, and the recorder sources for them.

A bench config is a TOML file (``examples/serial-16.toml``). Tables read here:

``[[serial]]``    one serial array each (:class:`drivers.serial.SerialConfig`).
``[emulation]``   what emulated devices do (:class:`drivers.emulated_serial.EmulationConfig`):
                  the scenario, inline stimulus/errors/model/spread, seed,
                  device clock and ``[[emulation.faults]]``.
``[[i2c]]``       I2C arrays: parsed by :func:`_i2c_sources` (not handled yet).
``[[iio]]``       gyros bound to Linux kernel IIO drivers (:class:`drivers.iio.IIOConfig`).

:func:`load_bench` checks the whole file before anything is opened (every
mistake is one :class:`~hil.errors.BadInput` naming ``file: table.key``);
:func:`build_sources` opens the ports and returns recorder sources;
:func:`build_emulators` returns the emulated devices ``hil emulate serial``
serves.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from drivers.serial import SerialConfig
from hil.config import load_toml
from hil.errors import BadInput

__all__ = ["BenchConfig", "load_bench", "build_sources", "build_emulators"]

#: Top-level tables a bench config may have (I2C ones: hil.bench / drivers.config).
KNOWN_TABLES = ("serial", "emulation", "i2c", "bench", "buses", "defaults", "muxes", "gyros", "faults",
                "iio")
_I2C_TABLES = ("buses", "muxes", "gyros", "faults", "defaults", "bench")


@dataclass(frozen=True)
class BenchConfig:
    path: str
    text: str
    serial: tuple[SerialConfig, ...] = ()
    emulation: object | None = None  # EmulationConfig, parsed on demand (emulators only)
    emulation_table: dict | None = None
    i2c: tuple[dict, ...] = ()
    data: dict = field(default_factory=dict)
    iio: tuple = ()  # IIOConfig, one per [[iio]] table

    def emulation_config(self):
        """The ``[emulation]`` table, checked (an empty one if absent)."""
        from drivers.emulated_serial import EmulationConfig

        if self.emulation_table is None:
            return EmulationConfig(where=f"{self.path}: [emulation]")
        return EmulationConfig.from_dict(self.emulation_table, f"{self.path}: [emulation]",
                                         Path(self.path).parent)


def _port_overrides(port, names: list[str], path: str) -> dict[str, str]:
    """``--port PATH`` (one serial array) or ``--port NAME=PATH`` (repeatable)."""
    if port is None or port == () or port == []:
        return {}
    items = [port] if isinstance(port, str) else list(port)
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if sep and name in names:
            out[name] = value
        elif len(names) == 1 and len(items) == 1:
            out[names[0]] = item
        elif not names:
            raise BadInput(f"--port {item}: {path} has no [[serial]] array")
        else:
            raise BadInput(f"--port {item}: {path} has {len(names)} serial arrays; "
                           f"use --port NAME=PATH with NAME one of {', '.join(names)}")
    return out


def load_bench(config_path, *, port=None, reconnect: bool | None = None) -> BenchConfig:
    """Read and check a bench config; ``port``/``reconnect`` override the file."""
    path = str(config_path)
    data = load_toml(path)
    unknown = sorted(set(data) - set(KNOWN_TABLES))
    if unknown:
        raise BadInput(f"{path}: {unknown[0]}: unknown table (known: {', '.join(KNOWN_TABLES)})")
    tables = data.get("serial", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise BadInput(f"{path}: serial: expected [[serial]] tables")
    names = [t.get("name") for t in tables]
    overrides = _port_overrides(port, [n for n in names if isinstance(n, str)], path)
    serial = []
    for i, t in enumerate(tables):
        cfg = SerialConfig.from_dict(t, f"{path}: [[serial]][{i}]",
                                     port=overrides.get(t.get("name")), reconnect=reconnect)
        if any(c.name == cfg.name for c in serial):
            raise BadInput(f"{path}: [[serial]][{i}].name: {cfg.name!r} is used by another array")
        serial.append(cfg)
    emu = data.get("emulation")
    if emu is not None and not isinstance(emu, dict):
        raise BadInput(f"{path}: emulation: expected an [emulation] table")
    i2c = data.get("i2c", [])
    if not isinstance(i2c, list):
        raise BadInput(f"{path}: i2c: expected [[i2c]] tables")
    text = Path(path).read_text(encoding="utf-8")
    iio = _iio_configs(data, path, [c.name for c in serial])
    return BenchConfig(path, text, tuple(serial), None, emu, tuple(i2c), data, iio=iio)


def _iio_configs(data: dict, path: str, taken: list[str]) -> tuple:
    """The ``[[iio]]`` tables, checked; array names unique across the bench."""
    tables = data.get("iio", [])
    if not tables:
        return ()
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise BadInput(f"{path}: iio: expected [[iio]] tables")
    from drivers.iio import IIOConfig

    out = []
    for i, t in enumerate(tables):
        cfg = IIOConfig.from_dict(t, f"{path}: [[iio]][{i}]", Path(path).parent)
        if cfg.name in taken or any(c.name == cfg.name for c in out):
            raise BadInput(f"{path}: [[iio]][{i}].name: {cfg.name!r} is used by another array")
        out.append(cfg)
    return tuple(out)


def _i2c_data(bench: BenchConfig) -> dict:
    """The config without the tables the I2C parser does not know."""
    return {k: v for k, v in bench.data.items() if k != "iio"}


def _i2c_sources(bench: BenchConfig, *, clock: str | None = None,
                 duration_s: float | None = None, tick_ns: int = 10_000_000) -> list:
    """Recorder sources for the I2C part ([buses], [[muxes]], [[gyros]]; drivers.config)."""
    if not bench.i2c and not any(k in bench.data for k in _I2C_TABLES):
        return []
    from drivers import config as i2c_config
    from hil.bench import parse_bench

    cfg = i2c_config.check(parse_bench(_i2c_data(bench), bench.path, bench.text, Path(bench.path).parent))
    return i2c_config.i2c_sources(cfg, clock=clock, duration_s=duration_s, tick_ns=tick_ns)


def check_i2c(bench: BenchConfig):
    """The checked I2C part of a bench (a :class:`hil.bench.BenchConfig`), or None."""
    if not bench.i2c and not any(k in bench.data for k in _I2C_TABLES):
        return None
    from drivers import config as i2c_config
    from hil.bench import parse_bench

    return i2c_config.check(parse_bench(_i2c_data(bench), bench.path, bench.text, Path(bench.path).parent))


def build_sources(config_path, port=None, reconnect: bool | None = None, *,
                  bench: BenchConfig | None = None, clock: str | None = None,
                  duration_s: float | None = None, tick_ns: int = 10_000_000) -> tuple[BenchConfig, list]:
    """Check the config, then open every array: ``(bench, sources)``.

    A bad config raises BadInput before any port is opened; a port that cannot
    be opened raises DeviceError (sources opened before it are closed).
    """
    from drivers.serial import SerialSource

    bench = bench or load_bench(config_path, port=port, reconnect=reconnect)
    if not bench.serial and not bench.i2c and "gyros" not in bench.data and not bench.iio:
        raise BadInput(f"{bench.path}: no arrays ([[serial]], [[gyros]] or [[iio]] tables)")
    check_i2c(bench)  # every I2C mistake before any port or bus is opened
    i2c = _i2c_sources(bench, clock=clock, duration_s=duration_s, tick_ns=tick_ns)
    sources: list = []
    try:
        for cfg in bench.serial:
            sources.append(SerialSource(cfg))
        if bench.iio:
            from drivers.iio import IIOSource

            until = None if duration_s is None else int(round(duration_s * 1e9))
            for cfg in bench.iio:
                sources.append(IIOSource(cfg, until_ns=until))
    except BaseException:
        for s in sources + i2c:
            s.close()
        raise
    return bench, sources + i2c


def build_emulators(config_path, *, link: str | None = None, keep_samples: bool = False):
    """The emulated devices of every ``[[serial]]`` table: ``(bench, devices)``.

    With ``link`` (one serial array) the device keeps a symlink there; a config
    with a hangup fault gets one in a temporary folder, so the path a host
    opens survives the reopen.
    """
    from drivers.emulated_serial import EmulatedSerialDevice, temporary_link

    bench = load_bench(config_path)
    if not bench.serial:
        raise BadInput(f"{bench.path}: no [[serial]] tables to emulate")
    if link is not None and len(bench.serial) != 1:
        raise BadInput(f"--link: {bench.path} has {len(bench.serial)} serial arrays; "
                       "links are made automatically for each")
    emu = bench.emulation_config()
    devices = []
    for i, cfg in enumerate(bench.serial):
        faults = emu.faults_for(cfg.name)
        lk = link
        if lk is None and any(f.kind == "hangup" for f in faults):
            lk = temporary_link(cfg.name)
        devices.append(EmulatedSerialDevice(cfg, emu, link=lk, seed=emu.seed + i,
                                            keep_samples=keep_samples))
    return bench, devices
