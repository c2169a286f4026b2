"""What emulated devices measure: the ``[emulation]`` scenario tables of a bench config.

The bus-agnostic part of a bench config (docs/config.md): a built-in scenario
or a scenario file gives the stimulus, error model, model coefficients, spread
and analysis tables; inline ``[emulation.stimulus]``, ``.errors``, ``.model``,
``.spread`` and ``.analysis`` tables override it by one rule,
:func:`merge_tables`. Buses, chips and serial links are read by
:mod:`drivers.config`.
"""

from __future__ import annotations

from pathlib import Path

from hil.config import load_toml, tomllib
from hil.errors import BadInput
from hil.scenario import builtin_names, load_scenario

__all__ = ["SCENARIO_TABLES", "merge_tables", "scenario_tables"]

#: ``[emulation]`` tables with the meaning they have in a scenario file (hil/scenario.py)
SCENARIO_TABLES = ("stimulus", "errors", "model", "spread", "analysis", "shaping")
#: stimulus axes: an axis is replaced whole (a sine does not keep a step's keys)
_WHOLE = ("x", "y", "z")


def merge_tables(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``, key by key: a key given replaces the scenario's,
    a key not given keeps it; nested tables merge the same way, except a stimulus
    axis (``x``/``y``/``z``), which is replaced whole."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k not in _WHOLE:
            out[k] = merge_tables(out[k], v)
        else:
            out[k] = v
    return out


def scenario_tables(raw: dict, where: str, base_dir: Path | None) -> tuple[dict, Path | None]:
    """The scenario tables of an ``[emulation]`` table and the folder its paths are
    relative to: the named scenario (built-in, or a ``.toml`` path relative to
    ``base_dir``) with the inline tables merged on top by :func:`merge_tables`."""
    data: dict = {}
    if "scenario" in raw:
        sc = raw["scenario"]
        if not isinstance(sc, str):
            raise BadInput(f"{where}.scenario: expected a built-in scenario name or a path, got {sc!r}")
        if sc in builtin_names():
            data = tomllib.loads(load_scenario(sc).text)
        else:
            path = Path(sc)
            if not path.is_absolute() and base_dir is not None:
                path = base_dir / path
            if path.suffix != ".toml" or not path.exists():
                raise BadInput(f"{where}.scenario: unknown scenario {sc!r} (built-in: "
                               f"{', '.join(builtin_names())}; or the path of a scenario .toml)")
            load_scenario(str(path))  # its own mistakes, named in its own file
            data = load_toml(path)
            base_dir = path.parent
    for key in SCENARIO_TABLES:
        if key in raw:
            if not isinstance(raw[key], dict):
                raise BadInput(f"{where}.{key}: expected a table")
            data[key] = merge_tables(data.get(key, {}), raw[key])
    return data, base_dir
