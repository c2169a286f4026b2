"""Spec results as JUnit XML (``hil report --junit``, ``hil sweep --junit``), for CI systems.

GitHub Actions reporters, GitLab (``artifacts:reports:junit``) and Jenkins (the
``junit`` step) all read the Ant/Jenkins JUnit layout, the one of the Jenkins
xunit plugin's ``junit-10.xsd``: a ``<testsuites>`` root holding
``<testsuite name tests failures errors skipped>`` elements, each with an
optional ``<properties>`` of ``<property name value>``, then ``<testcase name
classname>`` elements holding at most a ``<failure message type>`` and a
``<system-out>``. That schema has no ``<properties>`` inside a test case, so the
measured value and the limits of each case are in its ``<system-out>`` (and in
the failure message), and the suite's context (log, spec, method) is in the
suite's properties.

One check of a spec is one test case named ``<series>.<key>`` (``g00.z.N_deg_per_sqrt_h``,
``average.z.N_deg_per_sqrt_h``, ``ekf.mse_N16``); one array (or one sweep) is one
test suite. Pure functions: checks in, XML text out.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from hil.paths import distinct_output


@dataclass(frozen=True)
class Check:
    """One limit of a spec applied to one measured value."""

    series: str
    key: str
    value: float | None  # None: not identified / not measured
    min: float | None
    max: float | None
    passed: bool

    @property
    def name(self) -> str:
        return f"{self.series}.{self.key}"

    def message(self) -> str:
        """One line naming the value and the limit it breaks (or keeps)."""
        shown = "not identified" if self.value is None else _num(self.value)
        return f"{self.name} = {shown}, limits {limits_text(self.min, self.max)}"


@dataclass(frozen=True)
class Suite:
    """The checks of one array (or one sweep) against one spec."""

    name: str
    checks: tuple[Check, ...]
    properties: tuple[tuple[str, str], ...] = ()

    @property
    def failures(self) -> int:
        return sum(not c.passed for c in self.checks)


def _num(v) -> str:
    # repr gives the shortest text that reads back to the same float64
    return repr(float(v)) if v is not None else ""


def limits_text(lo, hi) -> str:
    """``[min 0.1, max 0.4]``, ``[max 0.4]``, ``[min 3.0]``."""
    parts = ([f"min {_num(lo)}"] if lo is not None else []) + ([f"max {_num(hi)}"] if hi is not None else [])
    return "[" + ", ".join(parts) + "]"


def _row_check(row: dict, passed: bool) -> Check:
    v = row.get("value")
    v = None if v is None or (isinstance(v, float) and not math.isfinite(v)) else float(v)
    return Check(str(row["series"]), str(row["key"]), v, row.get("min"), row.get("max"), passed)


def report_checks(report: dict, spec: dict, where: str) -> list[Check]:
    """Every check ``fusion.report.check_spec`` makes of ``spec`` on ``report``, passed or not.

    ``check_spec`` returns the failing rows only; the passing ones are found with
    the same function, one limit at a time: against a limit no value can meet
    (min = +inf) every row of that limit fails and so is listed with its value;
    against the spec's own limit only the real failures are. The choice of
    series, axes and coefficient method thus stays in one place.
    """
    from fusion.report import check_spec

    base = {"method": spec["method"]} if "method" in spec else {}
    out: list[Check] = []
    for target, table in spec.get("limits", {}).items():
        for key, lim in table.items():
            rows = check_spec(report, {**base, "limits": {target: {key: {"min": math.inf}}}}, where)
            failed = {(f["series"], f["key"]) for f in
                      check_spec(report, {**base, "limits": {target: {key: lim}}}, where)}
            lo, hi = (lim.get("min"), lim.get("max")) if isinstance(lim, dict) else (None, lim)
            for r in rows:
                passed = (r["series"], r["key"]) not in failed
                out.append(_row_check({**r, "min": lo, "max": hi}, passed))
    for key, lim in spec.get("improvement", {}).items():
        rows = check_spec(report, {**base, "improvement": {key: math.inf}}, where)
        failed = {(f["series"], f["key"]) for f in check_spec(report, {**base, "improvement": {key: lim}}, where)}
        for r in rows:
            out.append(_row_check({**r, "min": lim, "max": None}, (r["series"], r["key"]) not in failed))
    return out


def report_suite(report: dict, spec: dict, spec_path: str) -> Suite:
    """The test suite of one array's report against a spec."""
    props = (("log", str(report.get("log", ""))), ("array", str(report["array"])), ("spec", str(spec_path)),
             ("coefficient_method", str(spec.get("method", report.get("coefficient_method", "slope")))))
    return Suite(str(report["array"]), tuple(report_checks(report, spec, spec_path)), props)


def sweep_suite(data: dict, checks: list[dict], spec_path: str) -> Suite:
    """The test suite of a sweep (``SweepResult.to_json()``) against its spec's checks."""
    props = (("scenario", str(data["scenario"])), ("spec", str(spec_path)), ("runs", str(data["runs"])),
             ("duration_s", _num(data["duration_s"])), ("seed", str(data["seed"])), ("floor", _num(data["floor"])))
    return Suite(f"sweep {data['scenario']}",
                 tuple(_row_check(c, bool(c["passed"])) for c in checks), props)


def to_xml(suites: list[Suite]) -> str:
    """The JUnit XML document of ``suites`` (UTF-8 text with its declaration)."""
    root = ET.Element("testsuites", {
        "name": "gyrobench", "tests": str(sum(len(s.checks) for s in suites)),
        "failures": str(sum(s.failures for s in suites)), "errors": "0"})
    for s in suites:
        el = ET.SubElement(root, "testsuite", {
            "name": s.name, "tests": str(len(s.checks)), "failures": str(s.failures), "errors": "0",
            "skipped": "0"})
        if s.properties:
            props = ET.SubElement(el, "properties")
            for k, v in s.properties:
                ET.SubElement(props, "property", {"name": k, "value": v})
        for c in s.checks:
            case = ET.SubElement(el, "testcase", {"name": c.name, "classname": s.name})
            if not c.passed:
                f = ET.SubElement(case, "failure", {"message": c.message(), "type": "SpecFailed"})
                f.text = c.message()
            out = ET.SubElement(case, "system-out")
            out.text = (f"value = {'not identified' if c.value is None else _num(c.value)}\n"
                        f"limits = {limits_text(c.min, c.max)}\n"
                        f"passed = {'true' if c.passed else 'false'}\n")
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def write_junit(path, suites: list[Suite], *, inputs=()) -> str:
    """Write ``to_xml(suites)`` to ``path`` atomically (never over one of ``inputs``)."""
    for src in inputs:
        distinct_output(src, path)
    p = Path(path)
    if p.parent != Path(""):
        p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(to_xml(suites), encoding="utf-8")
    os.replace(tmp, p)
    return str(p)
