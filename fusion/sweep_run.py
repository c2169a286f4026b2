"""``hil sweep`` as one function: check the settings, run the Monte Carlo sweep,
write its files, check a spec of MSE limits and write its JUnit XML.

:func:`run_sweep_cli` returns the sweep's JSON data, the files written and the
failed spec limits; :func:`sweep_lines` is the text summary the command prints.
"""

from __future__ import annotations

from hil.config import load_toml
from hil.errors import BadInput

from fusion.junit import sweep_suite, write_junit
from fusion.sweep import SWEEP_METHODS, SweepSpec, check_sweep_spec, load_sweep_spec, run_sweep, write_outputs


def sweep_spec(scenario: str, ns: tuple, runs: int, duration: float, seed: int = 0, methods: str | None = None,
               rho: float | None = None) -> SweepSpec:
    """The checked :class:`SweepSpec` of the command's options (``methods`` comma separated)."""
    spec = SweepSpec(scenario, ns, runs, duration, seed,
                     tuple(m.strip() for m in methods.split(",")) if methods else SWEEP_METHODS, rho)
    spec.validate()
    sc = spec.load()
    if (duration - sc.settle) * sc.sample_rate < 2:
        raise BadInput(f"--duration {duration:g}s: the scenario {sc.name!r} leaves out its first {sc.settle:g} s "
                       f"([analysis].settle); give a duration with samples after that")
    # each task holds its whole run in memory (N gyros × duration × rate)
    sc.check_fits(max(ns), int(duration * sc.sample_rate) + 1,
                  f"--n {max(ns)} --duration {duration:g}s ({sc.name} at {sc.sample_rate:g} Hz)")
    return spec


def run_sweep_cli(spec: SweepSpec, out_dir, *, workers: int | None = None, dask: str | None = None,
                  spec_path: str | None = None, junit_path: str | None = None) -> tuple[dict, dict, list[dict]]:
    """Run ``spec`` into ``out_dir`` → (sweep.json data, files written, failed spec checks).

    The spec file is read before the sweep runs, so a bad one costs no run.
    """
    if workers is not None and workers < 1:
        raise BadInput(f"--workers: must be >= 1, got {workers}")
    limits = load_sweep_spec(load_toml(spec_path), spec_path, spec) if spec_path else None
    result = run_sweep(spec, out_dir, workers=workers, dask=dask)
    files = write_outputs(result, out_dir)
    data = result.to_json()
    checks = []
    if spec_path:
        checks = check_sweep_spec(data, limits, spec_path)
        if junit_path:
            write_junit(junit_path, [sweep_suite(data, checks, spec_path)], inputs=(spec_path,))
    return data, files, [c for c in checks if not c["passed"]]


def sweep_lines(data: dict, files: dict):
    """The text summary of a sweep: the floor, one row per N and method, the slopes."""
    yield f"floor (noise-free model output vs Ω): {data['floor']:.4e} (rad/s)²"
    yield f"{'N':>4} {'method':<8} {'MSE':>11} {'95% CI':>25} {'improvement':>11}"
    for r in data["rows"]:
        yield (f"{r['n']:>4} {r['method']:<8} {r['mse']:11.4e} [{r['mse_lo']:11.4e}, {r['mse_hi']:11.4e}] "
               f"{r.get('improvement', float('nan')):11.2f}")
    yield "slope of MSE − floor vs N: " + ", ".join(f"{m} {s:.3f}" for m, s in data["slopes"].items())
    yield f"wrote {files['html']}"


__all__ = ["run_sweep_cli", "sweep_lines", "sweep_spec"]
