"""CSV import/export (``hil import DATA.csv --rate HZ -o RUN.mcap``, ``hil export``).

Layout (docs/csv-format.md)::

    # gyrobench csv v1          optional comment lines ('#' first)
    # units: deg/s              optional declarations "# key: value"
    # array: bench1               (units, array, rate_hz)
    t_ns,g00.x,g00.y,g00.z      header row: optional time column, then one
    1000000000,0.5,-0.25,1e-3   column per channel; one row per sample

The time column, if present, is the first column and is named ``t_ns``
(integer nanoseconds) or ``t_s`` / ``time`` (seconds, decimal). Without one,
``rate`` (Hz) gives the sample times ``t0_ns + round(i * 1e9 / rate)``.

Values are parsed with numpy (correctly rounded) and written with
``%.17g``, which identifies every float64 uniquely, so import -> export and
write -> export give back the same float64 bits and the same ns integers.
deg/s data are stored in the log as deg/s (the message says so) and become
rad/s when read as SampleBlocks, so exporting in deg/s is exact too.
"""

from __future__ import annotations

import codecs
import contextlib
import math
import re
import warnings

import numpy as np

from hil.block import Status
from hil.errors import BadInput
from hil.log import DEFAULT_BLOCK_NS, LogWriter
from hil.paths import check_output, csv_rows, input_file, writing
from replay.reader import LogReader

CSV_UNITS = ("deg/s", "rad/s")
TIME_COLUMNS = {"t_ns": "ns", "t_s": "s", "time": "s"}
_DECL = re.compile(r"^#\s*([A-Za-z_]+)\s*:\s*(.*?)\s*$")
#: Latest time a log can hold: ROS builtin_interfaces/Time has int32 seconds.
MAX_T_NS = (2**31 - 1) * 10**9 + 999_999_999
#: The text encoding of a CSV; a UTF-8 byte order mark is skipped ("utf-8-sig").
CSV_ENCODING = "utf-8-sig"


def _check_text(path: str) -> None:
    """One line for a file that is not UTF-8 text (an MCAP log, a Latin-1 export)."""
    with open(path, "rb") as f:
        head = f.read(8)
        if head == b"\x89MCAP0\r\n":
            raise BadInput(f"{path}: is an MCAP log, not a CSV (use `hil export` to get a CSV from it)")
        f.seek(0)
        dec = codecs.getincrementaldecoder(CSV_ENCODING)()
        off = 0
        while True:
            block = f.read(1 << 20)
            try:
                dec.decode(block, final=not block)
            except UnicodeDecodeError as e:
                raise BadInput(f"{path}: byte {off + e.start}: not UTF-8 text "
                               f"(0x{block[e.start]:02x}); save the CSV as UTF-8") from None
            if not block:
                return
            off += len(block)


def _head(path: str, delimiter: str):
    """Declarations, header names, and the 0-based index of the header line."""
    decl: dict[str, str] = {}
    try:
        f = open(path, "r", encoding=CSV_ENCODING, newline="")
    except OSError as e:
        raise BadInput(f"{path}: cannot open: {e.strerror}") from None
    with f:
        for i, line in enumerate(f):
            s = line.strip()
            if not s:
                continue
            if s.startswith("#"):
                m = _DECL.match(s)
                if m:
                    decl[m.group(1).lower()] = m.group(2)
                continue
            names = [c.strip() for c in s.split(delimiter)]
            return decl, names, i
    raise BadInput(f"{path}: no header row (expected a line of column names)")


def _locate_error(path: str, start: int, names: list[str], delimiter: str, tcol: str | None):
    """Slow path after numpy refused the file: find the first bad line and cell."""
    with open(path, "r", encoding=CSV_ENCODING, newline="") as f:
        for i, line in enumerate(f):
            if i <= start:
                continue
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            cells = [c.strip() for c in s.split(delimiter)]
            if len(cells) != len(names):
                return BadInput(f"{path}: line {i + 1}: {len(cells)} cells, the header has {len(names)}")
            for j, cell in enumerate(cells):
                try:
                    if j == 0 and tcol == "t_ns":
                        int(cell)
                    else:
                        float(cell)
                except ValueError:
                    return BadInput(f"{path}: line {i + 1}, column {j + 1} ({names[j]}): "
                                    f"{cell!r} is not a number")
    return None


def read_csv(csv_path, *, rate: float | None = None, units: str | None = None,
             t0_ns: int = 0, delimiter: str = ","):
    """Parse a CSV in the documented layout: ``(channels, t_ns, values, units, decl)``."""

    path = input_file(csv_path, "CSV")
    _check_text(path)
    decl, names, hline = _head(path, delimiter)
    if units is None:
        units = decl.get("units")
        if units is None:
            raise BadInput(f"{path}: units not declared: pass units ('deg/s' or 'rad/s') "
                           f"or add a '# units: deg/s' line")
    elif decl.get("units") and decl["units"] != units:
        raise BadInput(f"{path}: the file declares units {decl['units']!r}, {units!r} was given")
    if units not in CSV_UNITS:
        raise BadInput(f"{path}: units {units!r}: expected one of {', '.join(CSV_UNITS)}")
    tcol = names[0] if names and names[0] in TIME_COLUMNS else None
    channels = names[1:] if tcol else names
    if not channels:
        raise BadInput(f"{path}: line {hline + 1}: no channel columns")
    for j, c in enumerate(names):
        if not c:
            raise BadInput(f"{path}: line {hline + 1}, column {j + 1}: empty column name")
    if len(set(names)) != len(names):
        dup = next(c for c in names if names.count(c) > 1)
        raise BadInput(f"{path}: line {hline + 1}: column {dup!r} appears twice")
    if rate is None and decl.get("rate_hz"):
        try:
            rate = float(decl["rate_hz"])
        except ValueError:
            raise BadInput(f"{path}: '# rate_hz: {decl['rate_hz']}' is not a number") from None
    if tcol is None and (rate is None or not math.isfinite(rate) or rate <= 0):
        raise BadInput(f"{path}: no time column (t_ns, t_s or time) and no positive rate given")
    first = 1 if tcol else 0
    kw = dict(delimiter=delimiter, skiprows=hline + 1, comments="#", ndmin=2, encoding=CSV_ENCODING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = np.loadtxt(path, dtype=np.float64, usecols=range(first, len(names)), **kw)
            if values.shape[1] != len(channels):
                raise ValueError("column count")
            # a ragged row with extra cells would slip past usecols: check the widths
            allcols = np.loadtxt(path, dtype=np.float64 if tcol != "t_ns" else np.int64,
                                 usecols=[0], **kw) if tcol else None
            _check_width(path, hline, len(names), delimiter)
    except ValueError as e:
        err = _locate_error(path, hline, names, delimiter, tcol)
        raise (err or BadInput(f"{path}: {e}")) from None
    n = values.shape[0]
    if n == 0:
        raise BadInput(f"{path}: no data rows after the header (line {hline + 1})")
    if tcol == "t_ns":
        t_ns = allcols[:, 0].astype(np.int64)
    elif tcol:
        t_s = allcols[:, 0]
        if not np.all(np.isfinite(t_s)):
            raise BadInput(f"{path}: column {tcol}: non-finite time")
        big = np.flatnonzero(np.abs(t_s) > MAX_T_NS / 1e9)
        if big.size:
            raise BadInput(f"{path}: data row {int(big[0]) + 1}: {tcol} = {t_s[big[0]]!r} is past the "
                           f"latest time a log holds ({MAX_T_NS / 1e9:.0f} s)")
        t_ns = np.rint(t_s * 1e9).astype(np.int64)
    else:
        last = int(t0_ns) + (n - 1) * (1e9 / rate)
        if last > MAX_T_NS:
            raise BadInput(f"{path}: {n} rows at {rate!r} Hz end at {last:.4g} ns, past the latest time "
                           f"a log holds ({MAX_T_NS} ns)")
        t_ns = int(t0_ns) + np.rint(np.arange(n, dtype=np.float64) * (1e9 / rate)).astype(np.int64)
    bad = np.flatnonzero(np.diff(t_ns) <= 0)
    if bad.size:
        raise BadInput(f"{path}: time column not increasing at data row {int(bad[0]) + 2} "
                       f"({int(t_ns[bad[0]])} then {int(t_ns[bad[0] + 1])} ns)")
    if t_ns[0] < 0:
        raise BadInput(f"{path}: negative time {int(t_ns[0])} ns in the first row")
    if t_ns[-1] > MAX_T_NS:
        raise BadInput(f"{path}: time {int(t_ns[-1])} ns in the last row is past the latest time a log "
                       f"holds ({MAX_T_NS} ns: int32 seconds)")
    return tuple(channels), t_ns, values, units, decl


def _check_width(path: str, hline: int, width: int, delimiter: str) -> None:
    """Raise ValueError when any data row has a different number of cells (numpy pass)."""
    with open(path, "rb") as f:
        data = f.read()
    lines = data.split(b"\n")[hline + 1:]
    d = delimiter.encode()
    counts = np.fromiter((ln.count(d) for ln in lines if ln.strip() and not ln.lstrip().startswith(b"#")),
                         dtype=np.int64)
    if counts.size and np.any(counts != width - 1):
        raise ValueError("ragged row")


def import_csv(csv_path, out_path, *, rate: float | None = None, units: str | None = None,
               array: str | None = None, t0_ns: int = 0, delimiter: str = ",",
               block_ns: int = DEFAULT_BLOCK_NS) -> dict:
    """Write a CSV (documented layout) as a gyrobench log; returns a summary dict.

    NaN cells become samples with the MISSING status bit.
    """

    check_output(out_path, [csv_path])
    channels, t_ns, values, units, decl = read_csv(csv_path, rate=rate, units=units,
                                                   t0_ns=t0_ns, delimiter=delimiter)
    array = array or decl.get("array") or "csv"
    status = np.where(np.isnan(values), np.uint8(Status.MISSING), np.uint8(0)).astype(np.uint8)
    md = {"source": str(csv_path), "units": units, "rows": str(len(t_ns))}
    if rate:
        md["rate_hz"] = repr(float(rate))
    with LogWriter(out_path, metadata={"csv_import": md}, block_ns=block_ns, wall_clock=False) as w:
        w.write_samples(array, channels, t_ns, values, status=status,
                        seq=np.arange(len(t_ns), dtype=np.int64), units=units)
    return {"array": array, "channels": list(channels), "rows": int(len(t_ns)), "units": units,
            "output": str(out_path)}


def export_csv(log_path, csv_path, *, array: str | None = None, channels=None,
               units: str | None = None, t0: int | None = None, t1: int | None = None,
               reader=None) -> dict:
    """Write one array of a log as CSV (``t_ns`` column + one column per channel).

    ``units``: "rad/s" or "deg/s"; default: the units stored in the log (so a
    deg/s import exports as deg/s, bit for bit). ``reader``: an open reader to
    use instead of opening ``log_path`` (e.g. a ROS 2 IMU bag, replay.ros2_import).
    """

    check_output(csv_path, [log_path])
    rows = 0
    with (LogReader(log_path) if reader is None else contextlib.nullcontext(reader)) as r, writing(csv_path):
        arrays = r.arrays()
        if array is None:
            if len(arrays) != 1:
                raise BadInput(f"{log_path}: {len(arrays)} arrays in the log, name one "
                               f"({', '.join(arrays) or 'none'})")
            array = arrays[0]
        with open(csv_path, "w", encoding="utf-8", newline="") as f:
            header = None
            for s, _m in r.stored_blocks(array, t0, t1):
                vals, t = s.values, s.t_ns
                if t0 is not None or t1 is not None:
                    i = 0 if t0 is None else int(np.searchsorted(t, t0))
                    j = len(t) if t1 is None else int(np.searchsorted(t, t1))
                    vals, t = vals[i:j], t[i:j]
                    if not len(t):
                        continue
                if header is None:
                    out_units = units or s.units
                    cols = list(s.channels)
                    idx = None
                    if channels is not None:
                        missing = [c for c in channels if c not in cols]
                        if missing:
                            raise BadInput(f"{log_path}: channel {missing[0]!r} not in array {array!r}")
                        idx = [cols.index(c) for c in channels]
                        cols = list(channels)
                    if out_units not in CSV_UNITS and out_units != s.units:
                        raise BadInput(f"units {out_units!r}: expected one of {', '.join(CSV_UNITS)}")
                    header = [f"# gyrobench csv v1\n# array: {array}\n# units: {out_units}\n",
                              ",".join(["t_ns"] + cols) + "\n"]
                    f.write("".join(header))
                if idx is not None:
                    vals = vals[:, idx]
                vals = _convert(vals, s.units, out_units, log_path)
                f.write(csv_rows(t, vals))
                rows += len(t)
    if header is None:
        raise BadInput(f"{log_path}: no samples of array {array!r} to export")
    return {"array": array, "rows": rows, "units": out_units, "output": str(csv_path)}


def _convert(v: np.ndarray, src: str, dst: str, path) -> np.ndarray:
    if src == dst:
        return v
    if (src, dst) == ("rad/s", "deg/s"):
        return v * (180.0 / np.pi)
    if (src, dst) == ("deg/s", "rad/s"):
        return v * (np.pi / 180.0)
    raise BadInput(f"{path}: cannot convert {src} to {dst}")
