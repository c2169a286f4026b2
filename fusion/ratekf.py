"""Rate-domain Kalman filters (issue 6, item 3): linear, small, one numba kernel.

Two models, both with the rate Ω as an integrated random walk (states Ω, Ω̇;
Ω̈ white with PSD ``q_omega``):

``model="rate"`` — digital chips (MPU-6050 & co) that output rate:
    states  [Ω, Ω̇, b_1 … b_C]   (bias states optional, ``biases=True``)
    b_i' = w_i (random walk, PSD ``q_bias``), initial sd ``bias_sd``
    y_i = Ω + b_i + v_i         (``measure="channels"``: every channel, sequential
                                 scalar updates, R_i = σ_i²)
    y   = Ω + v                 (``measure="average"``: the channel average,
                                 R = its variance)
    With bias states only differences of biases are observable from the data;
    their common part is held by the prior (bias_sd).

``model="demod"`` — analog channels that output the demodulator's z (the seed
scenario). The demodulator's linear dynamics (DESIGN.md §3, x8/x9 rows, with the
sense axis in the slowly-varying approximation: the envelope of c0·x4·sin(w0 t)
is c0·S·Ω) are modelled:
    states  [z, ż, Ω, Ω̇]
    z'' = -c0 z - c1 ż + c0·S·Ω,   y = z + v
so the filter undoes the demodulator's lag (the floor of z/S). Causal filter
only; no smoother (the causal filter meets the accuracy target, see
docs/fusion.md).

Discretisation: exact (Van Loan: Φ = e^{F·Δt}, Q_d = ∫ e^{Fs} L q Lᵀ e^{Fᵀs} ds)
at the nominal period. Timestamps are taken as on the nominal grid; an interval
longer than ``gap_factor`` periods is a gap, bridged by round(Δt/period)
prediction steps without updates (flag GAP). NaN measurements are skipped (no
update; flag NO_UPDATE when a row had none). Updates are the symmetric form
P - p pᵀ/s of the scalar update (p = P hᵀ, s = h P hᵀ + R), kept exactly
symmetric.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from hil.errors import BadInput
from hil.model import GyroParams, scale_factor

from fusion.ekf_common import check_times

log = logging.getLogger("fusion.ratekf")


@dataclass(frozen=True)
class RateKFSettings:
    """model: "rate" | "demod"; measure: "average" | "channels" (rate model)."""

    model: str = "rate"
    measure: str = "average"
    q_omega: float = 500.0  # PSD of Ω̈, (rad/s³)²/Hz
    omega_sd: float = 0.1  # initial sd of Ω
    omega_dot_sd: float = 10.0  # initial sd of Ω̇
    biases: bool = False
    q_bias: float = 1e-10  # PSD of each bias random walk, (rad/s)²/s
    bias_sd: float = 0.01  # initial sd of each bias
    q_z: float = 0.0  # demod model: PSD of white noise on z'' (model error)
    gap_factor: float = 1.5
    params: GyroParams = GyroParams()

    def check(self) -> None:
        if self.model not in ("rate", "demod"):
            raise BadInput(f"ratekf model {self.model!r}: expected 'rate' or 'demod'")
        if self.measure not in ("average", "channels"):
            raise BadInput(f"ratekf measure {self.measure!r}: expected 'average' or 'channels'")
        if self.model == "demod" and (self.biases or self.measure != "average"):
            raise BadInput("ratekf model 'demod' filters the averaged z: no bias states, measure='average'")
        for k in ("q_omega", "q_bias", "q_z"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise BadInput(f"ratekf setting {k}: expected a finite PSD ≥ 0, got {v!r}")
        for k in ("omega_sd", "omega_dot_sd", "bias_sd"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise BadInput(f"ratekf setting {k}: expected a positive number, got {v!r}")
        if not self.gap_factor > 1.0:
            raise BadInput(f"ratekf setting gap_factor: expected > 1, got {self.gap_factor!r}")


def continuous_model(settings: RateKFSettings, sample_rate: float):
    """(F, L·q·Lᵀ, omega index, measured-state index, gain, P0 diagonal) of the dynamic block."""
    if settings.model == "rate":
        F = np.array([[0.0, 1.0], [0.0, 0.0]])
        W = np.diag([0.0, settings.q_omega])
        return F, W, 0, 0, np.array([settings.omega_sd, settings.omega_dot_sd]) ** 2
    p = settings.params
    S = scale_factor(p, sample_rate)
    F = np.array([[0.0, 1.0, 0.0, 0.0],
                  [-p.c0, -p.c1, p.c0 * S, 0.0],
                  [0.0, 0.0, 0.0, 1.0],
                  [0.0, 0.0, 0.0, 0.0]])
    W = np.diag([0.0, settings.q_z, 0.0, settings.q_omega])
    # the prior on z, ż follows that on Ω through the steady-state gain
    sd = np.array([S * settings.omega_sd, S * settings.omega_sd * 2 * math.pi * 300.0,
                   settings.omega_sd, settings.omega_dot_sd])
    return F, W, 2, 0, sd**2


def discretise(F: np.ndarray, W: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Van Loan: Φ = e^{F dt}, Q_d = ∫₀^dt e^{F s} W e^{Fᵀ s} ds."""
    d = F.shape[0]
    M = np.zeros((2 * d, 2 * d))
    M[:d, :d] = -F
    M[:d, d:] = W
    M[d:, d:] = F.T
    E = scipy.linalg.expm(M * dt)
    Phi = E[d:, d:].T
    Qd = Phi @ E[:d, d:]
    return np.ascontiguousarray(Phi), np.ascontiguousarray(0.5 * (Qd + Qd.T))


@dataclass(frozen=True)
class RateKFOutput:
    t_ns: np.ndarray
    omega: np.ndarray
    var: np.ndarray
    nis: np.ndarray  # sum of the row's normalised innovations squared (NaN: no update)
    flags: np.ndarray


class RateKF:
    """Streaming rate-domain Kalman filter (one axis): ``process(t_ns, y, R)`` block after block.

    y is [n] (average) or [n, m] (channels); R the matching variances.
    Blocks in turn give the same bits as one call on the concatenation.
    """

    def __init__(self, sample_rate: float, settings: RateKFSettings | None = None, *, channels: int = 1,
                 t0_ns: int | None = None, **overrides) -> None:
        if not (sample_rate and sample_rate > 0 and math.isfinite(sample_rate)):
            raise BadInput(f"ratekf: sample rate must be a positive number of Hz, got {sample_rate!r}")
        settings = settings or RateKFSettings()
        if overrides:
            known = {f.name for f in dataclasses.fields(settings)}
            for k in overrides:
                if k not in known:
                    raise BadInput(f"unknown ratekf setting {k!r} (known: {', '.join(sorted(known))})")
            settings = dataclasses.replace(settings, **overrides)
        settings.check()
        self.settings = settings
        self.sample_rate = float(sample_rate)
        self.period_ns = 1e9 / self.sample_rate
        F, W, self.om, self.obs, p0 = continuous_model(settings, self.sample_rate)
        self.Phi, self.Qd = discretise(F, W, 1.0 / self.sample_rate)
        self.m = channels if settings.measure == "channels" else 1
        d = F.shape[0]
        nb = self.m if settings.biases else 0
        self.bias_idx = (np.arange(d, d + nb) if nb else np.full(self.m, -1)).astype(np.int64)
        self.qb = settings.q_bias / self.sample_rate if nb else 0.0
        self.x = np.zeros(d + nb)
        self.P = np.diag(np.concatenate([p0, np.full(nb, settings.bias_sd**2)]))
        self.t_ns = None if t0_ns is None else int(t0_ns)
        self.counts = np.zeros(4, np.int64)

    def process(self, t_ns: np.ndarray, y: np.ndarray, R) -> RateKFOutput:
        t_ns = np.ascontiguousarray(t_ns, np.int64)
        n = t_ns.shape[0]
        y = np.asarray(y, np.float64)
        if y.ndim == 1:
            y = y[:, None]
        if y.shape != (n, self.m):
            raise BadInput(f"ratekf: expected measurements [{n}, {self.m}], got {list(y.shape)}")
        y = np.ascontiguousarray(y)
        R = np.ascontiguousarray(np.broadcast_to(np.asarray(R, np.float64).reshape(
            (-1, self.m) if np.ndim(R) else (1, 1)), (n, self.m)))
        if n == 0:
            e = np.empty(0)
            return RateKFOutput(t_ns, e, e, e, np.empty(0, np.uint8))
        if self.t_ns is None:
            self.t_ns = int(t_ns[0]) - int(round(self.period_ns))
        check_times(t_ns, self.t_ns, "ratekf")
        out = np.empty((n, 4))
        tstate = np.array([self.t_ns], np.int64)
        before = self.counts.copy()
        from fusion.ratekf_kernel import ratekf_run

        ratekf_run(t_ns, y, R, self.Phi, self.Qd, self.bias_idx, self.qb, self.obs, self.om, self.x, self.P,
                   tstate, self.counts, self.period_ns, float(self.settings.gap_factor), out)
        self.t_ns = int(tstate[0])
        d = self.counts - before
        if d[1]:
            log.warning("ratekf: %d row(s) without a valid measurement: predicted only", int(d[1]))
        if d[2]:
            log.warning("ratekf: %d timestamp gap(s) (%d sample(s) lost): predicted across", int(d[2]), int(d[3]))
        return RateKFOutput(t_ns, out[:, 0].copy(), out[:, 1].copy(), out[:, 2].copy(), out[:, 3].astype(np.uint8))

    @property
    def count_dict(self) -> dict[str, int]:
        c = self.counts
        return dict(updates=int(c[0]), rows_without_update=int(c[1]), gaps=int(c[2]), lost_in_gaps=int(c[3]))

