"""``hil demo``: the main job on emulated devices, and the seed's result beside it.

1. ``record_static``: 5 min of a 16-gyro static array (scenario ``static``)
   recorded through the recorder with online fusion (ratekf), virtual clock.
   The CLI then reports on that log (Allan deviation, IEEE 952 coefficients).
2. ``seed_comparison``: the seed scenario (DESIGN.md §3: Ω = 0.1 sin(2π·10 t),
   σ = 0.02 on z at 20 kHz) for N = 1, 4, 16 through :func:`fusion.sweep.run_sweep`
   (methods ``average`` and ``ekf``): the MSE table with the floor, the
   MSE-against-N plot of the sweep, and a seed Fig. 5-style plot of one N = 16
   run (estimates against the true rate).
3. ``summary_lines``: the static ARW gain and the dynamic MSE gain, each on one
   line, and why the first is not the second.

Fusion cannot lower the angle random walk of a static record: the average of N
channels already holds what the samples say about a constant rate, and a causal
filter on it only trades bandwidth for variance, so the white-noise part of its
Allan deviation (N, read at τ = 1 s) stays that of its input. The seed's gain is
dynamic: on a moving rate the EKF's model of the gyro removes the noise above
the rate's band and the demodulator's lag, which an average cannot.
"""

from __future__ import annotations

import html
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Emulated time recorded by ``hil demo`` (static scenario), s.
DEMO_SECONDS = 300.0
#: Gyros of the demo's static array.
DEMO_GYROS = 16
#: The emulated array has no accelerometer; Kalibr's imu.yaml needs both accelerometer
#: keys, so the demo gives them as a user would (--accel-noise-density/--accel-random-walk):
#: the example IMU of Kalibr's own kalibr_calibrate_imu_camera usage text (m/s²/√Hz, m/s³/√Hz).
#: The files mark them "given, not measured" (docs/ros2.md).
DEMO_ACCEL = {"accel_noise_density": 0.006, "accel_random_walk": 0.0002}
#: The seed part of the demo: numbers of sensors, Monte Carlo runs per N, seconds per run.
SEED_NS = (1, 4, 16)
SEED_RUNS = 8
SEED_SECONDS = 1.0
SEED_METHODS = ("average", "ekf")

#: Why fusion leaves a static record's ARW where the average put it (one sentence).
STATIC_NOTE = ("why the fused ARW is the average's: on a static record the average of the channels already "
               "holds all the samples say about a constant rate, and a causal filter only trades bandwidth "
               "for variance, so the white-noise slope at τ = 1 s (ARW) is unchanged; the EKF's gain is on a "
               "moving rate (below)")


def record_static(out_dir: str | Path, *, seconds: float = DEMO_SECONDS, gyros: int = DEMO_GYROS, seed: int = 1):
    """Record the demo's static array into ``out_dir/demo.mcap``; returns (recorder result, path, scenario)."""
    from fusion.online import FusionSink
    from hil.emulator import ArraySource, EmulatedArray
    from hil.metadata import RunMetadata
    from hil.recorder import VirtualClock, record
    from hil.scenario import load_scenario
    from hil.simulate import simulation_metadata

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario("static")
    run = out / "demo.mcap"
    src = ArraySource(EmulatedArray(scenario, gyros=gyros, seed=seed))
    res = record([src], run, seconds, clock=VirtualClock(1_000_000_000), sinks=[FusionSink("ratekf")],
                 config_text=scenario.text, config_name="scenario.toml",
                 metadata=RunMetadata(simulation=simulation_metadata(src.emu, seed, settle_s=0.0)))
    return res, run, scenario


@dataclass
class SeedComparison:
    """The seed scenario's average against the EKF (x̂6) for a few N.

    rows: per N, {"n", "runs", "average", "ekf", "gain", "average_ci", "ekf_ci"}
    (MSE in (rad/s)², 95 % CI half-widths over the runs); floor: MSE of the
    noise-free z/S against Ω; files: the plots and the sweep's outputs.
    """

    rows: list[dict]
    floor: float
    runs: int
    seconds: float
    files: dict = field(default_factory=dict)

    def gain(self, n: int) -> float:
        return next(r["gain"] for r in self.rows if r["n"] == n)

    def table_lines(self) -> list[str]:
        head = (f"seed scenario, MSE of Ω̂ in (rad/s)² ({self.runs} runs of {self.seconds:g} s per N, "
                f"after the settling window):")
        lines = [head, f"  {'N':>3}  {'average':>10}  {'EKF x̂6':>10}  {'floor':>10}  average/EKF"]
        for r in self.rows:
            lines.append(f"  {r['n']:>3}  {r['average']:10.3e}  {r['ekf']:10.3e}  {self.floor:10.3e}  "
                         f"×{r['gain']:.1f}")
        return lines


def seed_comparison(out_dir: str | Path, *, ns=SEED_NS, runs: int = SEED_RUNS, seconds: float = SEED_SECONDS,
                    workers: int | None = 1, plot_n: int | None = None) -> SeedComparison:
    """Run the seed scenario's sweep (average, EKF) into ``out_dir``; plots of MSE vs N and of one run."""
    import shutil

    from fusion.sweep import SweepSpec, run_sweep, write_outputs

    out = Path(out_dir)
    spec = SweepSpec("seed", tuple(ns), runs, duration=seconds, methods=SEED_METHODS)
    res = run_sweep(spec, out / "sweep", workers=workers, progress=False)
    files = write_outputs(res, out / "sweep")
    by = {(r["n"], r["method"]): r for r in res.rows()}
    rows = []
    for n in sorted(set(ns)):
        a, e = by[(n, "average")], by[(n, "ekf")]
        rows.append({"n": n, "runs": a["runs"], "average": a["mse"], "ekf": e["mse"], "gain": a["mse"] / e["mse"],
                     "average_ci": a["mse_hi"] - a["mse"], "ekf_ci": e["mse_hi"] - e["mse"]})
    mse_png = out / "seed-mse-vs-n.png"
    shutil.copyfile(files["png"], mse_png)
    files["mse_png"] = str(mse_png)
    files["estimate_png"] = plot_seed_run(out / "seed-estimate.png", n=plot_n or max(ns), seconds=seconds)
    return SeedComparison(rows, res.floor, runs, seconds, files)


def plot_seed_run(path: str | Path, *, n: int = 16, seconds: float = SEED_SECONDS, run: int = 0,
                  base_seed: int = 0) -> str:
    """Seed Fig. 5-style: the true rate, the average and the EKF's x̂6 for one run of N gyros.

    The run is task (N, run) of the sweep (the same seed), so the plot shows one
    of the runs the table averages.
    """
    from fusion.api import fuse
    from fusion.plots import pyplot, save
    from fusion.sweep import task_seed
    from hil.emulator import EmulatedArray
    from hil.scenario import load_scenario

    sc = load_scenario("seed")
    emu = EmulatedArray(sc, gyros=n, seed=task_seed(base_seed, n, run))
    block, truth = emu.read(int(round(seconds * emu.sample_rate)))
    axis = "xyz".index(sc.axes[0])
    t = truth.t_ns * 1e-9
    omega = truth.omega[:, axis]
    est = {"average": fuse(block, "average", sample_rate=emu.sample_rate, scale_factor=emu.nominal_S),
           "EKF x̂6": fuse(block, "ekf", sample_rate=emu.sample_rate, scale_factor=emu.nominal_S)}
    keep = truth.t_ns >= sc.settle * 1e9
    plt = pyplot()
    fig, ax = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    show = t <= min(seconds, 0.3)
    ax[0].plot(t[show], omega[show], "k", lw=1.5, label="true Ω", zorder=3)
    w = max(1, int(round(0.002 * emu.sample_rate)))  # 2 ms running mean of the squared error
    for name, r in est.items():
        v = r.estimates.value[:, 0]
        mse = float(np.mean((v[keep] - omega[keep]) ** 2))
        ax[0].plot(t[show], v[show], lw=0.5 if name == "average" else 1.0, alpha=0.6 if name == "average" else 1.0,
                   label=f"{name} (MSE {mse:.2e})")
        se = (v - omega) ** 2
        ax[1].semilogy(t[show], np.convolve(se, np.ones(w) / w, "same")[show], lw=1.0, label=name)
    ax[0].set_ylabel("rate, rad/s")
    ax[0].legend(fontsize=8, loc="upper right")
    ax[0].grid(True, alpha=0.3)
    ax[1].axvline(sc.settle, color="r", ls="--", lw=0.8, label="settling window")
    ax[1].set_ylabel("squared error, (rad/s)², 2 ms mean")
    ax[1].set_xlabel("time, s")
    ax[1].legend(fontsize=8, loc="upper right")
    ax[1].grid(True, which="both", alpha=0.3)
    fig.suptitle(f"Seed scenario, N = {n}: estimates against the true rate (seed Fig. 5)")
    return save(fig, path, 100)


def summary_lines(report: dict, seed: SeedComparison) -> list[str]:
    """The report's summary of the static record, why its fused MSE gain is 1, the seed table and gain."""
    from fusion.report import summary_lines as static_lines

    lines = static_lines(report)
    lines.append(STATIC_NOTE)
    lines += seed.table_lines()
    n = max(r["n"] for r in seed.rows)
    lines.append(f"dynamic gain of the EKF (seed scenario, N = {n}): MSE ×{seed.gain(n):.1f} below the average")
    return lines


def add_to_report(html_path: str | Path, seed: SeedComparison) -> None:
    """Append the seed section (table, both plots, linked beside the page) to a report.html."""
    import shutil

    page = Path(html_path)
    here = page.parent
    links = {}
    for key in ("estimate_png", "mse_png"):
        src = Path(seed.files[key])
        dst = here / src.name
        if src.resolve() != dst.resolve():
            shutil.copyfile(src, dst)
        links[key] = dst.name
    rows = "".join(f"<tr><td>{r['n']}</td><td>{r['average']:.3e}</td><td>{r['ekf']:.3e}</td>"
                   f"<td>{seed.floor:.3e}</td><td>×{r['gain']:.1f}</td></tr>" for r in seed.rows)
    section = f"""<h2>Seed scenario: average against the EKF</h2>
<p>Ω = 0.1 sin(2π·10 t) rad/s, σ = 0.02 on z at 20 kHz (DESIGN.md §3); {seed.runs} runs of {seed.seconds:g} s
per N; MSE after the settling window. The floor is the MSE of the noise-free z/S against Ω (demodulator lag
and ripple); the EKF's x̂6 carries no demodulator lag and can go below it. {html.escape(STATIC_NOTE[0].upper()
+ STATIC_NOTE[1:])}.</p>
<table><tr><th>N</th><th>average MSE</th><th>EKF x̂6 MSE</th><th>floor</th><th>average/EKF</th></tr>{rows}</table>
<p><a href="{links['estimate_png']}"><img alt="seed estimate" src="{links['estimate_png']}" style="max-width:100%"></a></p>
<p><a href="{links['mse_png']}"><img alt="MSE against N" src="{links['mse_png']}" style="max-width:100%"></a></p>
"""
    text = page.read_text()
    cut = text.rfind("</body>")
    page.write_text(text[:cut] + section + text[cut:] if cut >= 0 else text + section)


def run_demo(out_dir: str | Path):
    """``hil demo``: the model's plots, the static record with online fusion, its report (the
    ``hil report`` pipeline, fusion.report_run), the seed comparison; yields the lines to print."""
    from fusion.report_run import run_report
    from hil.model_report import model_report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rep = model_report(out / "model")
    yield f"model: S = {rep['scale_factor']:.6f}; seed §13 plots in {out / 'model'}"
    res, run, scenario = record_static(out)
    yield (f"recorded {res.duration_s:g} s of {DEMO_GYROS} emulated gyros ({scenario.name} scenario, "
           f"{scenario.sample_rate:g} Hz) with online fusion (ratekf) -> {run}")
    rep, files, _ = run_report(str(run), out / "report", accel=DEMO_ACCEL)
    seed = seed_comparison(out / "seed")
    add_to_report(files["html"], seed)
    yield from summary_lines(rep, seed)
    yield f"report: {files['html']}"
