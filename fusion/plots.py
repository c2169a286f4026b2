"""Plots of fused estimates (``hil fuse --plot``): the seed's Figs. 3–5 on a log."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.metrics import align


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: Vertices per piece Agg renders a long line in: a decimated min/max trace of 4000 points
#: (the report's time series) renders about 2.5x faster in pieces of 500, the pieces'
#: joins invisible at the plots' scale (a few hundred pixels of a 1100 x 350 figure differ)
AGG_PATH_CHUNK = 500


def save(fig, path, dpi: int = 100) -> str:
    """Lay out, write and close a figure; returns the path."""
    from hil.paths import writing

    fig.tight_layout()
    # the layout is fixed now: without this, the placeholder engine tight_layout leaves
    # makes savefig render the whole figure once more before the real rendering
    fig.set_layout_engine(None)
    try:
        with writing(path), pyplot().rc_context({"agg.path.chunksize": AGG_PATH_CHUNK}):
            fig.savefig(path, dpi=dpi)
    finally:
        pyplot().close(fig)
    return str(path)


def label_log_axes(ax, xlabel: str, ylabel: str, title: str, legend_loc: str = "best") -> None:
    """Labels, title, a grid on every decade and the legend of one log-scaled plot
    (``legend_loc``: where; "best" searches the free space, which takes long among many lines)."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc=legend_loc)


def plot_estimate(est, ref_t, ref, ref_axes, path: str | Path, *, settle_ns: int = 0) -> str:
    """Estimate ± 1σ against the reference rate, and the squared error over time (seed Fig. 5)."""
    plt = pyplot()
    i = np.flatnonzero((est.t_ns >= ref_t[0]) & (est.t_ns <= ref_t[-1]))
    t = (est.t_ns[i] - est.t_ns[0]) / 1e9
    axes = [a for a in est.axes if a in ref_axes]
    fig, ax = plt.subplots(2, len(axes), figsize=(8 * len(axes), 6.5), squeeze=False, sharex=True)
    for k, axis in enumerate(axes):
        a = est.axes.index(axis)
        truth = np.interp(est.t_ns[i], ref_t, ref[:, list(ref_axes).index(axis)])
        v, s = est.value[i, a], np.sqrt(np.abs(est.var[i, a]))
        ax[0, k].plot(t, truth, "k", lw=1.2, label="true Ω")
        ax[0, k].plot(t, v, lw=0.6, label=f"{est.method} estimate")
        ax[0, k].fill_between(t, v - s, v + s, alpha=0.25, lw=0, label="±1σ (filter variance)")
        ax[0, k].set_ylabel(f"rate {axis}, rad/s")
        ax[0, k].legend(fontsize=8, loc="upper right")
        ax[0, k].grid(True, alpha=0.3)
        se = (v - truth) ** 2
        ax[1, k].semilogy(t, np.maximum(se, 1e-16), lw=0.3, alpha=0.5, label="squared error")
        w = max(1, t.size // 200)
        ok = np.isfinite(se)
        run = np.convolve(np.where(ok, se, 0.0), np.ones(w), "same") / np.maximum(
            np.convolve(ok.astype(float), np.ones(w), "same"), 1)
        ax[1, k].semilogy(t, np.maximum(run, 1e-16), "k", lw=1.0, label=f"running mean ({w} samples)")
        if settle_ns:
            ax[1, k].axvline(settle_ns / 1e9, color="r", ls="--", lw=0.8, label="settling window")
        ax[1, k].legend(fontsize=8, loc="upper right")
        ax[1, k].set_ylabel("squared error, (rad/s)²")
        ax[1, k].set_xlabel("time, s")
        ax[1, k].grid(True, which="both", alpha=0.3)
    fig.suptitle(f"{est.array}: {est.method} against the true rate")
    return save(fig, path, 100)


def plot_states(t_est, states_est, t_true, states_true, path: str | Path, title: str = "") -> str:
    """Estimated states x̂1…x̂9 against the true ones (seed Figs. 3–4)."""
    plt = pyplot()
    i, j = align(t_est, t_true)
    t = (t_est[i] - t_est[0]) / 1e9
    fig, ax = plt.subplots(3, 3, figsize=(14, 9), sharex=True)
    for k in range(9):
        a = ax[k // 3, k % 3]
        a.plot(t, states_true[j, k], "k", lw=0.8, label="true")
        a.plot(t, states_est[i, k], lw=0.6, label="EKF")
        a.set_title(f"x{k + 1}", fontsize=9)
        a.grid(True, alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    for a in ax[2]:
        a.set_xlabel("time, s")
    fig.suptitle(title or "seed EKF states against the truth model")
    return save(fig, path, 90)
