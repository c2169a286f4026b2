"""MSE against the number of sensors N: Monte Carlo sweeps (``hil sweep``, seed §13 Fig. 5).

For every N and run (an independent, reproducible seed per task) the scenario's
array of N gyros is emulated, fused with every method, and the mean square error
of the rate estimate against the true Ω is taken after the settling window.
Runs are reduced in a fixed order, so the result is bit-identical whatever the
executor (local process pool or a Dask cluster) and the number of workers.

Each finished task is written to ``DIR/tasks/`` at once; a sweep interrupted and
started again with the same settings resumes from the tasks already there.

The floor is the MSE of the noise-free model output z/S against Ω (demodulator
lag and 6 kHz ripple, DESIGN.md §3); "falls as 1/N" is about the noise part,
MSE − floor.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.errormodel import ErrorModel
from hil.errors import BadInput
from hil.paths import write_text
from hil.scenario import Scenario, load_scenario

JSON_VERSION = 1
#: Methods of a sweep; "ekf_x8" is the seed EKF's own output Ω̂ = x̂8/S beside x̂6.
SWEEP_METHODS = ("raw", "average", "ivw", "ekf", "ekf_x8", "ratekf")


@dataclass(frozen=True)
class SweepSpec:
    scenario: str  # name or path, as given
    ns: tuple[int, ...]
    runs: int
    duration: float = 1.0
    seed: int = 0
    methods: tuple[str, ...] = SWEEP_METHODS
    correlation: float | None = None  # overrides the scenario's ρ

    def validate(self) -> None:
        if not self.ns:
            raise BadInput("--n: give at least one number of sensors, e.g. 1,2,4,8")
        bad = [n for n in self.ns if n < 1]
        if bad:
            raise BadInput(f"--n: number of sensors must be >= 1, got {bad[0]}")
        if self.runs < 1:
            raise BadInput(f"--runs: must be >= 1, got {self.runs}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise BadInput(f"--duration: must be a positive time, got {self.duration!r}")
        unknown = [m for m in self.methods if m not in SWEEP_METHODS]
        if unknown:
            raise BadInput(f"unknown method {unknown[0]!r} (methods: {', '.join(SWEEP_METHODS)})")
        if self.correlation is not None and not 0.0 <= self.correlation <= 1.0:
            raise BadInput(f"--rho: must be in [0, 1], got {self.correlation!r}")

    def load(self) -> Scenario:
        sc = load_scenario(self.scenario)
        if self.correlation is not None:
            from dataclasses import replace

            sc = sc.with_changes(errors=replace(sc.errors, correlation=self.correlation))
        return sc

    def key(self, sc: Scenario) -> str:
        """A digest of everything that changes a task's result."""
        text = json.dumps({"scenario": repr(sc), "duration": self.duration, "seed": self.seed,
                           "methods": list(self.methods), "version": JSON_VERSION,
                           **({"fdi_columns": 1} if sc.faults else {})}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def task_seed(base: int, n: int, run: int) -> int:
    """The seed of task (N, run): independent streams, the same on every machine."""
    return int(np.random.SeedSequence([base, n, run]).generate_state(1, np.uint64)[0] >> 1)


def _rate(values: np.ndarray, units: str, S: float) -> np.ndarray:
    return values / S if units == "z" else values


def run_task(scenario: Scenario, n: int, run: int, duration: float, seed: int,
             methods: tuple[str, ...]) -> dict:
    """Emulate N gyros once and return the MSE of every method (and of the floor)."""
    from fusion.api import fuse
    from hil.emulator import EmulatedArray

    emu = EmulatedArray(scenario, gyros=n, seed=task_seed(seed, n, run))
    samples = int(round(duration * emu.sample_rate))
    block, truth = emu.read(samples)
    axis = "xyz".index(scenario.axes[0])
    keep = truth.t_ns >= scenario.settle * 1e9
    omega = truth.omega[keep, axis]
    out = {"n": n, "run": run, "mse": {}}
    needed = {m.split("_")[0] for m in methods}  # ekf_x8 comes with ekf
    for method in sorted(needed):
        # Noise variances are estimated from the data, as on a real bench.
        res = fuse(block, method, sample_rate=emu.sample_rate, scale_factor=emu.nominal_S)
        ests = {method: res.estimates, **res.extra}
        for name, est in ests.items():
            if name not in methods:
                continue
            value = est.value[:, 0]  # rad/s for every method
            err = value[keep[: value.shape[0]]] - omega
            out["mse"][name] = float(np.mean(err**2))
    if scenario.faults:
        out.update(fault_mse(scenario, n, task_seed(seed, n, run), block, truth, methods))
    return out


def fault_mse(scenario: Scenario, n: int, seed: int, block, truth, methods: tuple[str, ...]) -> dict:
    """For a scenario with faults: the MSE of each method with FDI on (``mse_fdi``) and that of the
    healthy array of the N − k channels no fault touches (``mse_healthy``, the same seed, no FDI).
    The first-channel ``raw`` estimate has no FDI column: it uses one channel whatever the mask."""
    from fusion.api import fuse
    from fusion.fdi import scenario_faults
    from hil.emulator import EmulatedArray

    axis = "xyz".index(scenario.axes[0])
    out = {"mse_fdi": {}, "mse_healthy": {}}
    needed = sorted({m.split("_")[0] for m in methods})

    def mse(res, blk_truth, key):
        keep = blk_truth.t_ns >= scenario.settle * 1e9
        for name, est in {res.estimates.method: res.estimates, **res.extra}.items():
            if name in methods:
                v = est.value[:, 0]
                out[key][name] = float(np.mean((v[keep[: v.shape[0]]] - blk_truth.omega[keep, axis]) ** 2))

    emu = EmulatedArray(scenario, gyros=n, seed=seed)
    for method in needed:
        if method != "raw":
            mse(fuse(block, method, sample_rate=emu.sample_rate, scale_factor=emu.nominal_S, fdi=True), truth,
                "mse_fdi")
    good = n - len({ch for ch, _, _ in scenario_faults(scenario, emu.channels)})
    if good >= 1:
        healthy = EmulatedArray(scenario.with_changes(faults=()), gyros=good, seed=seed)
        hb, ht = healthy.read(block.n)
        for method in needed:
            mse(fuse(hb, method, sample_rate=healthy.sample_rate, scale_factor=healthy.nominal_S), ht, "mse_healthy")
    return out


def floor_mse(scenario: Scenario, duration: float) -> float:
    """MSE of the noise-free model output z/S (or rate output) against Ω."""
    from hil.emulator import EmulatedArray

    clean = scenario.with_changes(errors=ErrorModel(), faults=())
    emu = EmulatedArray(clean, gyros=1, seed=0)
    block, truth = emu.read(int(round(duration * emu.sample_rate)))
    axis = "xyz".index(scenario.axes[0])
    keep = truth.t_ns >= scenario.settle * 1e9
    est = _rate(block.values[:, 0], block.units, emu.nominal_S)
    return float(np.mean((est[keep] - truth.omega[keep, axis]) ** 2))


def _mean_ci(v: np.ndarray) -> tuple[float, float, float]:
    """Mean of the runs and its 95 % Student-t interval (NaN bounds from one run)."""
    from scipy import stats

    mean = float(np.mean(v))
    half = float(stats.t.ppf(0.975, v.size - 1) * np.std(v, ddof=1) / math.sqrt(v.size)) if v.size > 1 else math.nan
    return mean, mean - half, mean + half


@dataclass
class SweepResult:
    spec: SweepSpec
    scenario: Scenario
    floor: float
    tasks: list[dict] = field(default_factory=list)

    def rows(self) -> list[dict]:
        """Mean and 95 % confidence interval over runs per (N, method), fixed order."""
        by = {}
        for t in sorted(self.tasks, key=lambda t: (t["n"], t["run"])):
            for m, v in t["mse"].items():
                by.setdefault((t["n"], m), []).append(v)
        extra = {}  # FDI on and the healthy N − k array, for scenarios with faults
        for t in sorted(self.tasks, key=lambda t: (t["n"], t["run"])):
            for col in ("mse_fdi", "mse_healthy"):
                for m, v in t.get(col, {}).items():
                    extra.setdefault((col, t["n"], m), []).append(v)
        ref = {n: np.mean(v) for (n, m), v in by.items() if m == "raw"}
        rows = []
        for n in sorted(set(self.spec.ns)):
            for m in self.spec.methods:
                v = np.array(by.get((n, m), []))
                if v.size == 0:
                    continue
                mean, lo, hi = _mean_ci(v)
                row = {"n": n, "method": m, "mse": mean, "mse_lo": lo, "mse_hi": hi,
                       "runs": int(v.size), "noise": mean - self.floor}
                if n in ref:
                    row["improvement"] = float(ref[n] / mean)
                for col in ("mse_fdi", "mse_healthy"):
                    if (col, n, m) in extra:
                        row[col], row[f"{col}_lo"], row[f"{col}_hi"] = _mean_ci(np.array(extra[(col, n, m)]))
                rows.append(row)
        return rows

    def slopes(self, rows: list[dict]) -> dict:
        """Log-log slope of the noise part (MSE − floor) against N, per method."""
        out = {}
        for m in self.spec.methods:
            pts = [(r["n"], r["noise"]) for r in rows if r["method"] == m and r["noise"] > 0]
            if len(pts) >= 2 and len({p[0] for p in pts}) >= 2:
                x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
                out[m] = float(np.polyfit(x, y, 1)[0])
        return out

    def theory(self) -> dict:
        """Noise of the plain average predicted from the error model: (σ/S)²(1 + (N−1)ρ)/N."""
        e = self.scenario.errors
        if e.sigma <= 0 or e.noise_spread != 1.0:
            return {}
        from hil.model import scale_factor

        S = scale_factor(self.scenario.params, self.scenario.sample_rate, self.scenario.internal_rate)
        s2 = (e.sigma / S) ** 2 if self.scenario.output == "z" else e.sigma**2
        return {str(n): s2 * (1 + (n - 1) * e.correlation) / n for n in sorted(set(self.spec.ns))}

    def to_json(self) -> dict:
        rows = self.rows()
        return {
            "version": JSON_VERSION,
            "scenario": self.scenario.name,
            "duration_s": self.spec.duration,
            "runs": self.spec.runs,
            "seed": self.spec.seed,
            "n": sorted(set(self.spec.ns)),
            "methods": list(self.spec.methods),
            "correlation": self.scenario.errors.correlation,
            "floor": self.floor,
            "rows": rows,
            "slopes": self.slopes(rows),
            "average_noise_theory": self.theory(),
        }


def _task_path(root: Path, n: int, run: int) -> Path:
    return root / "tasks" / f"n{n:04d}-r{run:04d}.json"


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, workers: int | None = None, dask: str | None = None,
              progress: bool | None = None) -> SweepResult:
    """Run (or resume) a sweep into ``out_dir``; see the module doc."""
    from hil.progress import Progress

    spec.validate()
    sc = spec.load()
    root = Path(out_dir)
    (root / "tasks").mkdir(parents=True, exist_ok=True)
    key = spec.key(sc)
    stamp = root / "sweep-key.txt"
    if stamp.exists() and stamp.read_text().strip() != key:
        raise BadInput(f"{root}: holds the tasks of a different sweep (other scenario, duration, seed or "
                       "methods); choose another -o or remove the folder")
    write_text(stamp, key + "\n")
    todo, done = [], []
    for n in sorted(set(spec.ns)):
        for run in range(spec.runs):
            p = _task_path(root, n, run)
            if p.exists():
                try:
                    done.append(json.loads(p.read_text()))
                    continue
                except json.JSONDecodeError:
                    pass  # a task cut short while being written: run it again
            todo.append((n, run))
    floor = floor_mse(sc, spec.duration)
    bar = Progress(len(todo) + len(done), f"sweep {sc.name}", " tasks", enabled=progress)
    bar.update(len(done))

    def keep(result: dict) -> None:
        p = _task_path(root, result["n"], result["run"])
        tmp = p.with_suffix(".tmp")
        write_text(tmp, json.dumps(result))
        os.replace(tmp, p)
        done.append(result)
        bar.update(1)

    try:
        if todo:
            args = [(sc, n, run, spec.duration, spec.seed, spec.methods) for n, run in todo]
            if dask is not None:
                _run_dask(args, dask, workers, keep)
            else:
                _run_local(args, workers, keep)
    finally:
        bar.close()
    return SweepResult(spec, sc, floor, done)


def _call(args):
    return run_task(*args)


def _run_local(args, workers, keep) -> None:
    from concurrent.futures import as_completed

    from fusion.cluster import default_workers, process_pool

    if default_workers(workers) == 1:
        for a in args:
            keep(_call(a))
        return
    # Larger tasks first keeps the pool busy to the end.
    order = sorted(range(len(args)), key=lambda i: -args[i][1])
    with process_pool(workers) as pool:
        futures = [pool.submit(_call, args[i]) for i in order]
        for f in as_completed(futures):
            keep(f.result())


def _run_dask(args, address: str, workers, keep) -> None:
    from fusion.cluster import dask_client

    with dask_client(address, workers) as client:
        from distributed import as_completed

        futures = client.map(_call, args, pure=False)
        for f in as_completed(futures):
            keep(f.result())


def write_outputs(result: SweepResult, out_dir: str | Path) -> dict:
    """sweep.json, sweep.csv, sweep.png (MSE vs N with CIs, floor, 1/N line), sweep.html."""
    root = Path(out_dir)
    data = result.to_json()
    from hil.paths import strict_json

    write_text(root / "sweep.json", json.dumps(strict_json(data), indent=1, allow_nan=False) + "\n")
    cols = ["n", "method", "mse", "mse_lo", "mse_hi", "runs", "noise", "improvement"]
    if any("mse_fdi" in r or "mse_healthy" in r for r in data["rows"]):
        cols += ["mse_fdi", "mse_fdi_lo", "mse_fdi_hi", "mse_healthy", "mse_healthy_lo", "mse_healthy_hi"]
    lines = [",".join(cols)] + [",".join(repr(r.get(c, "")) if not isinstance(r.get(c), str) else r[c]
                                         for c in cols) for r in data["rows"]]
    write_text(root / "sweep.csv", "\n".join(lines) + "\n")
    png = _plot(data, root / "sweep.png")
    _html(data, root / "sweep.html", png)
    return {"json": str(root / "sweep.json"), "csv": str(root / "sweep.csv"), "png": str(png),
            "html": str(root / "sweep.html")}


_LABELS = {"raw": "single gyro", "average": "average", "ivw": "inverse-variance average",
           "ekf": "seed EKF (x̂6)", "ekf_x8": "seed EKF (x̂8/S)", "ratekf": "rate-domain KF"}


def _plot(data: dict, path: Path) -> Path:
    from fusion.plots import label_log_axes, pyplot, save

    fig, ax = pyplot().subplots(figsize=(7.5, 5))
    ns = np.array(data["n"], float)
    for m in data["methods"]:
        rows = [r for r in data["rows"] if r["method"] == m]
        if not rows:
            continue
        x = np.array([r["n"] for r in rows], float)
        y = np.array([r["mse"] for r in rows])
        lo = np.array([r["mse_lo"] for r in rows])
        hi = np.array([r["mse_hi"] for r in rows])
        yerr = np.vstack([np.nan_to_num(y - lo), np.nan_to_num(hi - y)])
        ax.errorbar(x, y, yerr=yerr, marker="o", ms=4, capsize=3, label=_LABELS.get(m, m))
    avg1 = [r for r in data["rows"] if r["method"] == "average" and r["n"] == min(data["n"])]
    if avg1:
        n0 = avg1[0]["n"]
        ax.plot(ns, data["floor"] + avg1[0]["noise"] * n0 / ns, "k:", lw=1, label="floor + noise·1/N")
    theory = data.get("average_noise_theory") or {}
    if theory and data.get("correlation", 0) > 0:
        ax.plot(ns, [data["floor"] + theory[str(int(n))] for n in ns], "r--", lw=1,
                label="floor + σ²(1+(N−1)ρ)/N")
    ax.axhline(data["floor"], color="0.5", lw=1, ls="--", label=f"floor {data['floor']:.2e}")
    ax.set_xscale("log", base=2)
    ax.set_xticks(ns)
    ax.set_xticklabels([str(int(n)) for n in ns])
    ax.set_yscale("log")
    label_log_axes(ax, "number of gyros N", "MSE of Ω̂ against Ω, (rad/s)²",
                   f"Scenario {data['scenario']}: MSE vs N ({data['runs']} runs, 95 % CI)")
    return save(fig, path, 110)


def _html(data: dict, path: Path, png: Path) -> None:
    import base64
    import html

    img = base64.b64encode(Path(png).read_bytes()).decode()
    rows = "".join(
        f"<tr><td>{r['n']}</td><td>{html.escape(_LABELS.get(r['method'], r['method']))}</td>"
        f"<td>{r['mse']:.4e}</td><td>{r['mse_lo']:.4e} … {r['mse_hi']:.4e}</td>"
        f"<td>{r['noise']:.4e}</td><td>{r.get('improvement', float('nan')):.2f}</td></tr>"
        for r in data["rows"])
    slopes = "".join(f"<li>{html.escape(_LABELS.get(m, m))}: {s:.3f}</li>" for m, s in data["slopes"].items())
    write_text(path, f"""<!doctype html><html><head><meta charset="utf-8"><title>Sweep {html.escape(data['scenario'])}</title>
<style>body{{font-family:sans-serif;max-width:60em;margin:2em auto}}td,th{{padding:2px 8px;text-align:right}}
table{{border-collapse:collapse}}tr:nth-child(even){{background:#f3f3f3}}</style></head><body>
<h1>MSE against N — scenario {html.escape(data['scenario'])}</h1>
<p>{data['runs']} runs of {data['duration_s']:g} s per N, seed {data['seed']}. Floor (noise-free model
output against Ω): {data['floor']:.4e} (rad/s)². Noise = MSE − floor.</p>
<img alt="MSE vs N" src="data:image/png;base64,{img}">
<h2>Log-log slope of the noise part against N</h2><ul>{slopes}</ul>
<h2>Table</h2><table><tr><th>N</th><th>method</th><th>MSE</th><th>95 % CI</th><th>noise</th>
<th>improvement over one gyro</th></tr>{rows}</table></body></html>
""")


# ----------------------------------------------------------------------------- spec

#: What a sweep spec may limit per method: a table by N, or (slope) one limit.
SWEEP_SPEC_KEYS = ("mse", "noise", "improvement", "slope")


def load_sweep_spec(data: dict, where: str, sweep: SweepSpec | None = None) -> dict:
    """Check a sweep spec: ``[limits.<method>]`` with ``mse``, ``noise`` (MSE − floor) and
    ``improvement`` (over one gyro) as tables ``{N = limit}``, and ``slope`` (of the noise
    part against N, log-log) as one limit; a limit is a maximum or ``{min = .., max = ..}``.
    With ``sweep``, a method or N it does not run is refused before anything runs."""
    if set(data) - {"limits"}:
        raise BadInput(f"{where}: unknown table {sorted(set(data) - {'limits'})[0]!r} (known: limits)")
    limits = data.get("limits", {})
    if not isinstance(limits, dict):
        raise BadInput(f"{where}: limits: expected a table")
    for method, table in limits.items():
        if method not in SWEEP_METHODS:
            raise BadInput(f"{where}: limits.{method}: unknown method (methods: {', '.join(SWEEP_METHODS)})")
        if not isinstance(table, dict):
            raise BadInput(f"{where}: limits.{method}: expected a table of {', '.join(SWEEP_SPEC_KEYS)}")
        for key, val in table.items():
            here = f"{where}: limits.{method}.{key}"
            if key not in SWEEP_SPEC_KEYS:
                raise BadInput(f"{here}: unknown key (known: {', '.join(SWEEP_SPEC_KEYS)})")
            if key == "slope":
                _limit(val, here)
                continue
            if not isinstance(val, dict) or not val:
                raise BadInput(f"{here}: expected a table of N = limit, e.g. {{ 16 = 1e-4 }}")
            for n, lim in val.items():
                if not (n.isdigit() and int(n) >= 1):
                    raise BadInput(f"{here}.{n}: expected a number of gyros N >= 1")
                _limit(lim, f"{here}.{n}")
    if sweep is not None:
        check_sweep_spec({"n": sorted(set(sweep.ns)), "methods": list(sweep.methods), "slopes": {},
                          "rows": [{"n": n, "method": m} for n in set(sweep.ns) for m in sweep.methods]},
                         data, where)
    return data


def _limit(lim, where: str) -> tuple[float | None, float | None]:
    if isinstance(lim, dict):
        if not lim or set(lim) - {"min", "max"}:
            raise BadInput(f"{where}: expected a number or {{min = .., max = ..}}, got {lim!r}")
        vals, lo, hi = list(lim.values()), lim.get("min"), lim.get("max")
    else:
        vals, lo, hi = [lim], None, lim
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in vals):
        raise BadInput(f"{where}: expected a number or {{min = .., max = ..}}, got {lim!r}")
    return lo, hi


def check_sweep_spec(data: dict, spec: dict, where: str) -> list[dict]:
    """Every check of a sweep spec on ``SweepResult.to_json()``: rows {series, key, value,
    min, max, passed}; a spec naming a method or N the sweep did not run is BadInput."""
    rows = {(r["n"], r["method"]): r for r in data["rows"]}
    out = []
    for method, table in spec.get("limits", {}).items():
        if method not in data["methods"]:
            raise BadInput(f"{where}: limits.{method}: the sweep did not run {method!r} "
                           f"(methods: {', '.join(data['methods'])})")
        for key, val in table.items():
            if key == "slope":
                targets = [("slope", data["slopes"].get(method), val)]
            else:
                targets = []
                for n, lim in val.items():
                    if (int(n), method) not in rows:
                        raise BadInput(f"{where}: limits.{method}.{key}.{n}: no N = {n} in the sweep "
                                       f"(N: {', '.join(map(str, data['n']))})")
                    targets.append((f"{key}_N{int(n)}", rows[(int(n), method)].get(key), lim))
            for name, v, lim in targets:
                lo, hi = _limit(lim, where)
                ok = v is not None and math.isfinite(v) and (lo is None or v >= lo) and (hi is None or v <= hi)
                out.append({"series": method, "key": name, "value": v, "min": lo, "max": hi, "passed": ok})
    return out
