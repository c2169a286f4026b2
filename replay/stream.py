"""``hil replay --format ndjson|csv``: samples streamed to a text pipe.

* ``csv``: the CSV layout of docs/csv-format.md (``# units:`` line, header row
  ``t_ns,<channels>``, one row per sample, ``%.17g``); one array only.
* ``ndjson``: one JSON object per sample and array,
  ``{"t_ns": 5, "array": "board", "g00.x": 0.01, ...}``; NaN (a missing sample)
  is ``null``, so every line is strict JSON.

Each block is formatted by one %-operation (hil.paths.csv_rows does the same
for CSV), and written and flushed as it arrives, so a paced replay reaches the
reader of the pipe in time.
"""

from __future__ import annotations

import json
import re

import numpy as np

from hil.block import SampleBlock
from hil.errors import BadInput
from hil.paths import csv_rows

FORMATS = ("ndjson", "csv")
_NONFINITE = re.compile(r":(?:-?nan|-?inf)(?=[,}])")


def ndjson_rows(array: str, channels, t_ns, values) -> str:
    """NDJSON text of a block: one object per row, values with ``%.17g``."""
    t_ns = np.asarray(t_ns, np.int64)
    values = np.asarray(values, np.float64)
    n, c = values.shape
    if n == 0:
        return ""
    head = '{"t_ns":%d,"array":' + json.dumps(array).replace("%", "%%")
    row = head + "".join("," + json.dumps(ch).replace("%", "%%") + ":%.17g" for ch in channels) + "}\n"
    flat = np.empty((n, c + 1), dtype=object)
    flat[:, 0] = t_ns.tolist()
    flat[:, 1:] = values.tolist()
    text = (row * n) % tuple(flat.ravel().tolist())
    if not np.isfinite(values).all():
        text = _NONFINITE.sub(":null", text)
    return text


class SampleStream:
    """Writes blocks to ``out`` (a text file) as ``fmt`` ("ndjson" or "csv")."""

    def __init__(self, out, fmt: str):
        if fmt not in FORMATS:
            raise BadInput(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
        self.out, self.fmt = out, fmt
        self._array: str | None = None
        self._channels: tuple[str, ...] | None = None
        self.rows = 0

    def write(self, b: SampleBlock) -> None:
        if self.fmt == "csv":
            if self._array is None:
                self._array, self._channels = b.array, b.channels
                self.out.write(f"# gyrobench csv v1\n# array: {b.array}\n# units: {b.units}\n"
                               + ",".join(("t_ns",) + b.channels) + "\n")
            elif b.array != self._array or b.channels != self._channels:
                raise BadInput(f"--format csv streams one array; the log also has {b.array!r} "
                               f"(pick one with --array)")
            self.out.write(csv_rows(b.t_ns, b.values))
        else:
            self.out.write(ndjson_rows(b.array, b.channels, b.t_ns, b.values))
        self.out.flush()
        self.rows += b.n
