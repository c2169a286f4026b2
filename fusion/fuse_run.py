"""``hil fuse`` as one function: fuse a log into a copy with the estimates, the
error against the truth, and the plots.

:func:`fuse_log` reads the log (replay), runs :class:`fusion.online.FusionSink`
over it once (the code path of ``hil record --fuse``), and summarises the
output log. With ``plot_dir`` and the seed EKF, the plot of the EKF's nine
states (seed Figs. 3–4) uses the states of that same run: the filter keeps
them while it fuses, so nothing is filtered twice.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.fdi import health_lines
from hil.block import STATES_SUFFIX, concat, concat_estimates
from hil.errors import BadInput
from hil.paths import strict_json

#: Version of the ``hil fuse --json`` summary (docs/fusion.md).
FUSE_JSON_VERSION = 1


def fuse_log(run: str, out: str, method: str, *, arrays=(), mask=None, ekf_output: str | None = None,
             plot_dir: str | None = None, topics=(), stamp: str = "header", as_array: str | None = None,
             fdi: str = "on") -> dict:
    """Fuse ``run`` with ``method`` into ``out``; the summary dict of ``hil fuse --json``.

    ``arrays``: names to fuse (default all); ``mask``: channels to leave out
    (list or comma-separated); ``ekf_output``: "x6" | "x8" (ekf only);
    ``plot_dir``: draw estimate vs truth (and the EKF states vs the true ones);
    ``fdi``: "on" | "off", fault detection and isolation (docs/fdi.md), with the
    ``[fdi]`` settings of the log's config attachment."""
    from fusion.fdi import EVENT_KIND, MASK_METHOD, cli_settings
    from fusion.online import FusionSink
    from replay.rewrite import rewrite
    from replay.ros2_import import open_log

    settings = {}
    if isinstance(mask, str):
        mask = [c.strip() for c in mask.split(",") if c.strip()]
    if mask:
        settings["mask"] = list(mask)
    if ekf_output:
        if method != "ekf":
            raise BadInput(f"--output {ekf_output}: only for --method ekf")
        settings["output"] = ekf_output
    with open_log(run, topics, stamp=stamp, as_array=as_array) as r:
        present = r.arrays()
        sim = dict(r.metadata()).get("simulation", {})
        settings["fdi"] = cli_settings(fdi, r.config_toml(), f"{run}: config attachment")
    missing = [a for a in arrays if a not in present]
    if missing:
        raise BadInput(f"{run}: no array {missing[0]!r} (arrays: {', '.join(present) or 'none'})")
    if "scale_factor" in sim:  # the emulated gyros' own S, for averages of z
        settings["scale_factor"] = float(sim["scale_factor"])
    if plot_dir and method == "ekf" and any(a.endswith(STATES_SUFFIX) for a in present):
        settings["store_states"] = True
    sink = FusionSink(method, arrays=arrays or None, **settings)
    counts = rewrite(run, out, [sink], drop_methods={method, f"{method}_x8", f"{method}_x6", MASK_METHOD},
                     topics=topics, stamp=stamp, as_array=as_array, drop_events={EVENT_KIND})
    return fuse_summary(out, method, counts, sink, plot_dir)


def fuse_summary(out: str, method: str, counts: dict, sink, plot_dir: str | None = None) -> dict:
    """Counts, diagnostics and (when the log has the truth) the error of each array's
    estimate in the fused log ``out``; plots into ``plot_dir`` when given."""
    from fusion.metrics import mse_against
    from fusion.fdi import log_health
    from replay.reader import LogReader

    summary = {"version": FUSE_JSON_VERSION, "output": out, "method": method, "counts": counts, "arrays": {},
               "plots": []}
    with LogReader(out) as r:
        truth = list(r.truth())
        sim = dict(r.metadata()).get("simulation", {})
        settle_ns = int(float(sim.get("settle_s", "0")) * 1e9)
        for array in r.arrays():
            ests = list(r.estimates(array, method))
            if not ests:
                continue
            est = concat_estimates(ests)
            entry = {"estimates": est.n, "diagnostics": strict_json(sink.diagnostics.get(array, {}))}
            if truth:
                tt = np.concatenate([b.t_ns for b in truth])
                tv = np.concatenate([b.values for b in truth])
                entry["mse"] = mse_against(est, tt, tv, truth[0].axes, settle_ns=settle_ns)
                if plot_dir:
                    from fusion.plots import plot_estimate

                    Path(plot_dir).mkdir(parents=True, exist_ok=True)
                    summary["plots"].append(plot_estimate(est, tt, tv, truth[0].axes,
                                                          Path(plot_dir) / f"{array}-{method}.png",
                                                          settle_ns=settle_ns))
            health, _ = log_health(r, array)  # FDI: excluded intervals, reasons, delays against the faults
            if health is not None:
                entry["fdi"] = health
            summary["arrays"][array] = entry
            fuser = sink.fuser(array)
            if plot_dir and fuser is not None and fuser.store_states and f"{array}{STATES_SUFFIX}" in r.arrays():
                summary["plots"].append(plot_ekf_states(r, array, fuser, Path(plot_dir)))
    return summary


def plot_ekf_states(reader, array: str, fuser, plot_dir) -> str:
    """Seed Figs. 3–4: the states the fusion run's EKF kept (first axis: the array
    average) against the truth model's states of the array's first channel (logged
    by ``hil simulate --states``)."""
    from fusion.plots import plot_states

    t = np.concatenate(fuser.states_t)
    states = np.concatenate(fuser.states[0])
    true = concat(list(reader.blocks(f"{array}{STATES_SUFFIX}")))
    channels = fuser.avg.channels
    first = channels[0]
    cols = [true.channels.index(f"{first}.x{i + 1}") for i in range(9)]
    Path(plot_dir).mkdir(parents=True, exist_ok=True)
    return plot_states(t, states, true.t_ns, true.values[:, cols], Path(plot_dir) / f"{array}-ekf-states.png",
                       title=f"{array}: seed EKF states (average of {len(channels)} gyros) "
                             f"against the truth model ({first})")


def fuse_lines(summary: dict, out: str, method: str):
    """What ``hil fuse`` prints: the rows written, each axis's error against the truth,
    each excluded channel's intervals and the fault delays (FDI), the plots."""
    yield (f"{out}: {method} estimates of {len(summary['arrays'])} array(s), {summary['counts']['estimates']} rows "
           f"(with the method's secondary outputs)")
    for name, a in summary["arrays"].items():
        for axis, m in (a.get("mse") or {}).items():
            yield (f"  {name}.{axis}: MSE against truth {m['mse']:.4e} (rad/s)², RMS {m['rms']:.4e} rad/s "
                   f"over {m['samples']} samples")
        if "fdi" in a:
            for line in health_lines(a["fdi"]):
                yield f"  {name}: {line}"
    for f in summary.get("plots", []):
        yield f"wrote {f}"
