"""Compile the kernels a recording needs before any device is opened.

A real-time stream cannot wait for numba: the first run after an install
compiles for seconds (hil/numbacache.py), so ``hil record`` compiles what the
bench will use first — the serial decoders of its ``[[serial]]`` arrays, the
truth and error models behind emulated I2C buses — and only then opens ports
and buses. ``hil warm`` compiles every kernel of the package.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import drivers.serial_protocol as _protocol_module
import hil.errormodel as _errormodel_module
import hil.model as _model_module
from hil.numbacache import announce, cache_dir_of

__all__ = ["bench_kernel_files", "warm_all", "warm_line", "warm_bench", "warm_decoders", "warm_models"]


def _file(module) -> str:
    return str(Path(module.__file__))


def bench_kernel_files(bench) -> list[str]:
    """Source files whose kernels a recording of ``bench`` (a
    :class:`drivers.config.BenchConfig`) runs."""
    files = []
    if bench.serial:
        files.append(_file(_protocol_module))
    if _emulated(bench):
        files += [_file(_model_module), _file(_errormodel_module)]
    return files


def _emulated(bench) -> bool:
    return any(bench.buses[g.bus].emulated for g in bench.gyros)


def warm_decoders(configs=None) -> None:
    """The serial decoders: of ``configs`` (SerialConfig), or of every format and mode."""
    from drivers.serial import SerialConfig

    if configs is None:
        base = {"name": "w", "port": "-", "channels": 2, "rate": 1000.0, "scale": 1.0}
        configs = [SerialConfig.from_dict({**base, "format": f}, "warm")
                   for f in ("int16", "int24", "int32", "float32")]
        configs.append(SerialConfig.from_dict({**base, "format": "int32", "mode": "csv"}, "warm"))
    for cfg in configs:
        cfg.warm_up()


def warm_models() -> None:
    """The truth model (vector and scalar RK4) and the error model's processes."""
    from hil.emulator import EmulatedArray
    from hil.scenario import load_scenario

    for name in ("seed", "static"):
        sc = load_scenario(name)
        for gyros in (1, 16):
            EmulatedArray(sc, gyros=gyros, seed=1).read(64)


def warm_bench(bench) -> None:
    """Compile what :func:`bench_kernel_files` names."""
    if bench.serial:
        warm_decoders(bench.serial)
    if _emulated(bench):
        warm_models()



def warm_all(also_files=(), also: Callable[[], None] | None = None) -> dict:
    """``hil warm``: compile every recording kernel, then ``also`` (the fusion kernels,
    in ``also_files``: handed in, as drivers does not import fusion) → the JSON summary."""
    files = [_file(_protocol_module), _file(_model_module), _file(_errormodel_module), *also_files]
    compiled = announce(files)
    t0 = time.monotonic()
    warm_decoders()
    warm_models()
    if also is not None:
        also()
    took = time.monotonic() - t0
    return {"version": 1, "compiled": compiled, "seconds": round(took, 3),
            "cache_dirs": sorted({str(cache_dir_of(f)) for f in files})}


def warm_line(res: dict) -> str:
    """What ``hil warm`` prints: compiled or loaded, how long, where the cache is."""
    return (f"kernels {'compiled' if res['compiled'] else 'loaded from the cache'} in {res['seconds']:.1f} s "
            f"({', '.join(res['cache_dirs'])})")
