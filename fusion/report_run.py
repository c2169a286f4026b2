"""``hil report`` as functions: one log into a report folder, or a folder of logs
into one report each plus a fleet summary table.

:func:`run_report` reads the log (replay), streams it through
:func:`fusion.report.build_report`, checks the spec and writes the files;
:func:`run_fleet` does that for every log of a folder and writes
``fleet.csv``/``fleet.json``/``fleet.html`` beside the reports.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from hil.errors import BadInput
from hil.paths import write_text

#: Fewest rows `hil report` accepts: the shortest Allan curve (τ0, 2τ0, 4τ0)
#: needs 9 samples for one pair of averages at 4τ0.
REPORT_MIN_ROWS = 9
#: Version of ``fleet.json``.
FLEET_JSON_VERSION = 1


def run_report(run, out_dir, spec_path=None, array=None, fused_method=None, coeff_method="slope", draws=3,
               topics=(), stamp="header", as_array=None, *, junit_path=None, progress: bool | None = None,
               workers: int | None = None, dask: str | None = None, accel: dict | None = None):
    """Read the log (replay), build the report (fusion), check the spec, write the files
    (and the JUnit XML of the spec's checks); returns (report, files, failures).
    ``workers``: processes the report's tasks run on (default 1: this process), or
    ``dask``: a Dask scheduler's address or "local" (fusion.report_tasks); the same
    numbers for any.
    ``accel``: ``accel_noise_density``/``accel_random_walk`` for the Kalibr files (fusion.kalibr)."""
    from fusion.report import load_spec
    from hil.block import STATES_SUFFIX
    from hil.config import load_toml
    from replay.info import log_outline
    from replay.ros2_import import open_log

    if draws < 1:
        raise BadInput(f"--draws: must be >= 1, got {draws}")
    spec = load_spec(load_toml(spec_path), spec_path) if spec_path else None
    info = log_outline(run, topics, stamp=stamp, as_array=as_array)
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
    from fusion.cluster import task_map

    with task_map(workers if dask else workers or 1, dask) as tasks:
        return _report(run, out_dir, spec, spec_path, info, array, a, fused_method, fused_axes, coeff_method, draws,
                       topics, stamp, as_array, junit_path, progress, tasks, accel)


def _report(run, out_dir, spec, spec_path, info, array, a, fused_method, fused_axes, coeff_method, draws, topics,
            stamp, as_array, junit_path, progress, tasks, accel):
    from fusion.report import build_report, check_spec, write_report
    from replay.align import aligned
    from replay.ros2_import import open_log

    with open_log(run, topics, stamp=stamp, as_array=as_array) as r:
        sim = dict(r.metadata()).get("simulation", {})
        S = float(sim["scale_factor"]) if "scale_factor" in sim else None
        if a["units"] == "z" and S is None:
            from hil.model import scale_factor

            S = scale_factor(sample_rate=a["rate_hz"])
        settings = dict(log_path=run, array=array, channels=[c["name"] for c in a["channels"]],
                        rate=a["rate_hz"], total_rows=a["rows"], units=a["units"], scale_factor=S,
                        has_reference=info["truth"] is not None,
                        settle_ns=int(float(sim.get("settle_s", "0")) * 1e9),
                        fused_method=fused_method, fused_axes=fused_axes, draws=draws, seed=0, method=coeff_method)
        drawn: dict = {}   # plots started on the workers while the rest is computed here
        if not tasks.serial:
            from fusion.report_tasks import LogSource, parallel_report

            source = LogSource(str(Path(run).resolve()), array, tuple(topics or ()), stamp, as_array, info["truth"] is not None)
            rep = parallel_report(source, settings, tasks, log_path=run, method=coeff_method, progress=progress,
                                  drawn=drawn)
        else:
            rep = build_report(aligned(r, array, truth=info["truth"] is not None, method=fused_method),
                               progress=progress, **settings)
        from fusion.fdi import log_health

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        health, mask_png = log_health(r, array, out_dir)  # a fused log's FDI mask: intervals, delays, plot
        if health is not None:
            rep["fdi"] = health
    failures = check_spec(rep, spec, spec_path) if spec else []
    if spec:
        rep["spec"] = {"file": spec_path, "passed": not failures, "failures": failures}
    files = write_report(rep, out_dir, accel=accel, tasks=tasks, drawn=drawn)
    if mask_png:
        files["fdi_mask_png"] = mask_png
    if junit_path:
        from fusion.junit import report_suite, write_junit

        write_junit(junit_path, [report_suite(rep, spec, spec_path)], inputs=(run, spec_path))
    return rep, files, failures


# ----------------------------------------------------------------------------- fleet


def fleet_logs(folder) -> list[Path]:
    """The logs of a folder, in name order: ``*.mcap`` files and rosbag2 bag directories."""
    from replay.ros2_import import is_ros2_bag

    root = Path(folder)
    logs = sorted(p for p in root.iterdir() if (p.is_file() and p.suffix == ".mcap") or
                  (p.is_dir() and is_ros2_bag(p)))
    if not logs:
        raise BadInput(f"{root}: no logs in the folder (*.mcap files or rosbag2 directories)")
    return logs


def fleet_row(log: Path, rep: dict, out: Path, failures: list, checked: bool = False) -> list[dict]:
    """One summary row per axis of a log's report: the best channel, the mean channel,
    the average and the fused series by the report's coefficient method; ``checked``:
    the report was checked against a spec (else ``spec`` is None)."""
    method = rep["coefficient_method"]
    rows = []
    for axis in rep["axes"]:
        on = [s for s in rep["series"] if s["axis"] == axis]
        chans = [s for s in on if s["kind"] == "channel"]

        def coeff(s, key):
            return None if s is None else s["coefficients"][method].get(key)

        arws = [coeff(s, "N_deg_per_sqrt_h") for s in chans]
        arws = [x for x in arws if x is not None]
        best = min((s for s in chans if coeff(s, "N_deg_per_sqrt_h") is not None),
                   key=lambda s: coeff(s, "N_deg_per_sqrt_h"), default=None)
        avg = next((s for s in on if s["kind"] == "average"), None)
        fused = next((s for s in on if s["kind"] == "fused"), None)
        bs = [x for x in (coeff(s, "B_deg_per_h") for s in chans) if x is not None]
        rows.append({
            "log": log.name, "report": str(out), "array": rep["array"], "axis": axis,
            "channels": len(chans), "duration_s": rep["duration_s"], "rate_hz": rep["rate_hz"],
            "best_channel": None if best is None else best["name"],
            "best_arw_deg_per_sqrt_h": coeff(best, "N_deg_per_sqrt_h"),
            "mean_arw_deg_per_sqrt_h": sum(arws) / len(arws) if arws else None,
            "mean_bias_instability_deg_per_h": sum(bs) / len(bs) if bs else None,
            "average_arw_deg_per_sqrt_h": coeff(avg, "N_deg_per_sqrt_h"),
            "fused": None if fused is None else fused["name"],
            "fused_arw_deg_per_sqrt_h": coeff(fused, "N_deg_per_sqrt_h"),
            "spec": None if not checked else ("pass" if not failures else "fail"),
        })
    return rows


FLEET_COLUMNS = ("log", "array", "axis", "channels", "duration_s", "rate_hz", "best_channel",
                 "best_arw_deg_per_sqrt_h", "mean_arw_deg_per_sqrt_h", "mean_bias_instability_deg_per_h",
                 "average_arw_deg_per_sqrt_h", "fused", "fused_arw_deg_per_sqrt_h", "spec", "report")


def run_fleet(folder, out_dir, spec_path=None, array=None, fused_method=None, coeff_method="slope", draws=3,
              *, junit_path=None, progress: bool | None = None, workers: int | None = None,
              dask: str | None = None):
    """A report per log of ``folder`` into ``out_dir/<log name>/`` and the fleet table
    (``fleet.csv``, ``fleet.json``, ``fleet.html``); returns (fleet dict, files, failures),
    each failure naming its log under ``"log"``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, failures, suites = [], [], []
    logs = fleet_logs(folder)
    for log in logs:
        sub = out / (log.stem if log.is_file() else log.name)
        rep, _files, fails = run_report(str(log), sub, spec_path, array, fused_method, coeff_method, draws,
                                        progress=progress, workers=workers, dask=dask)
        rows += fleet_row(log, rep, sub, fails, checked=spec_path is not None)
        failures += [dict(f, log=log.name) for f in fails]
        if junit_path:
            from fusion.junit import report_suite
            from fusion.report import load_spec
            from hil.config import load_toml

            suites.append(report_suite(rep, load_spec(load_toml(spec_path), spec_path), f"{log.name}: {spec_path}"))
    if junit_path:
        from fusion.junit import write_junit

        write_junit(junit_path, suites, inputs=(*map(str, logs), spec_path))
    fleet = {"version": FLEET_JSON_VERSION, "folder": str(folder), "logs": len(logs),
             "coefficient_method": coeff_method, "rows": rows}
    files = write_fleet(fleet, out)
    return fleet, files, failures


def write_fleet(fleet: dict, out: Path) -> dict:
    """fleet.json, fleet.csv (one row per log and axis; numbers plain, missing empty)
    and fleet.html (the table, each log linked to its report)."""
    import html

    from fusion.report import csv_cell
    from hil.paths import strict_json

    write_text(out / "fleet.json", json.dumps(strict_json(fleet), indent=1) + "\n")
    lines = [",".join(FLEET_COLUMNS)]
    for r in fleet["rows"]:
        lines.append(",".join(csv_cell(r[c]) if not isinstance(r[c], str) and r[c] is not None
                              else _csv_text(r[c]) for c in FLEET_COLUMNS))
    write_text(out / "fleet.csv", "\n".join(lines) + "\n")

    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}" if math.isfinite(v) else "—"
        return "—" if v is None else html.escape(str(v))

    head = "".join(f"<th>{html.escape(c)}</th>" for c in FLEET_COLUMNS if c != "report")
    body = "".join("<tr>" + "".join(
        f"<td><a href='{html.escape(Path(r['report']).name)}/report.html'>{cell(r[c])}</a></td>" if c == "log"
        else f"<td>{cell(r[c])}</td>" for c in FLEET_COLUMNS if c != "report") + "</tr>" for r in fleet["rows"])
    write_text(out / "fleet.html",
        "<!doctype html><html><head><meta charset='utf-8'><title>gyrobench fleet report</title>"
        "<style>body{font-family:sans-serif;margin:2em}td,th{padding:2px 8px;text-align:right}"
        "table{border-collapse:collapse}tr:nth-child(even){background:#f4f4f4}</style></head><body>"
        f"<h1>Fleet: {fleet['logs']} logs in {html.escape(fleet['folder'])}</h1>"
        f"<p>Coefficients by {html.escape(fleet['coefficient_method'])} (IEEE Std 952), one row per log and axis.</p>"
        f"<table><tr>{head}</tr>{body}</table></body></html>\n")
    return {"json": str(out / "fleet.json"), "csv": str(out / "fleet.csv"), "html": str(out / "fleet.html")}


def _csv_text(v) -> str:
    """A text cell: quoted when it holds a comma or a quote (RFC 4180)."""
    if v is None:
        return ""
    s = str(v)
    return '"' + s.replace('"', '""') + '"' if any(c in s for c in ',"\n') else s


def report_lines(report: dict, files: dict):
    """What ``hil report`` prints for one log: each axis's summary, then the HTML file."""
    from fusion.report import summary_lines

    for axis in report["axes"]:
        yield from summary_lines(report, axis)
    yield f"report: {files['html']}"


def fleet_lines(fleet: dict, files: dict):
    """What ``hil report`` prints for a folder of logs: one row per log and axis, then the fleet page."""
    def g(v) -> str:
        return "—" if v is None else f"{v:.4g}"

    for r in fleet["rows"]:
        yield (f"{r['log']} {r['array']}.{r['axis']}: best channel ARW {g(r['best_arw_deg_per_sqrt_h'])}, "
               f"average {g(r['average_arw_deg_per_sqrt_h'])} °/√h -> {r['report']}")
    yield f"fleet: {files['html']}"
