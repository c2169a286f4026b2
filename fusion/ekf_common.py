"""What the seed EKF's engines share: settings, state, outputs, timing (fusion/ekf.py has the model).

Both engines — the numba kernels behind :class:`fusion.ekf.SeedEKF` and the
filterpy reference :class:`fusion.ekf_filterpy.SeedEKFReference` — take an
:class:`EKFSettings`, carry an :class:`EKFState` in the filter variables
(row 7 is u = x7 - b0·x5, fusion/ekf.py), return an :class:`EKFOutput` per
block and derive their sub-step and scale factor from one :class:`EKFTiming`.
Light: numpy and hil only (no numba, no filterpy).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from hil.errors import BadInput
from hil.model import GyroParams, drive_steady_state, param_matrix, scale_factor

log = logging.getLogger("fusion.ekf")


#: Flag bits of a filtered row (also used by the other filters).
FLAG_NO_UPDATE = 1  # no measurement update at this row (NaN sample or bad R)
FLAG_GAP = 2  # a timestamp gap was bridged just before this row

#: Order of the coefficient vector handed to the kernel.
_COEF = ("a0", "a1", "b1", "b0", "c1", "c0", "A", "w0", "T0", "q2", "q4", "q6", "q8")

#: Default nominal sub-step rate of the propagation, Hz (= hil.model's internal rate).
DEFAULT_SUBSTEP_RATE = 80_000.0


def q6_for_rate_psd(q_omega: float, params: GyroParams = GyroParams()) -> float:
    """q6 that gives the filter's Ω model a second-derivative PSD of ``q_omega``.

    In the filter model x6 ≈ ∫u and u' = -b0 n6, so Ω̈ is white with PSD b0²·q6:
    an integrated random walk. ``q_omega`` is in (rad/s³)²/Hz.
    """
    return q_omega / params.b0**2


@dataclass(frozen=True)
class EKFSettings:
    """Tuning of the seed EKF (PSDs of the process noises, continuous time).

    q2, q4:   PSD of n2, n4 (model error of drive and sense accelerations), (rad/s²)²/Hz
    q_omega:  PSD of Ω̈ in the filter's rate model (sets q6 = q_omega / b0²),
              (rad/s³)²/Hz; the main bandwidth knob (see docs/fusion.md)
    q8:       PSD of n8 (demodulator model error)
    p0:       initial standard deviations of x1..x9 (seed variables; the x7 entry
              is taken as the standard deviation of u = x7 - b0 x5)
    substep_rate: nominal sub-step rate, Hz
    gap_factor:   Δt above gap_factor × nominal period is a gap
    carrier_t0_ns: time at which the drive phase w0·t is zero (the truth model's t = 0)
    params:   the model coefficients (seed §11)
    periodic_tol, periodic_nis_max, periodic_refresh: the periodic-gain engine only
              ("numba-periodic", docs/fusion.md): the agreement of the gains over one
              carrier cycle of samples that locks the gain table, the NIS above which a
              locked sample goes back to the full filter, and the locked samples after
              which the table is verified again
    """

    q2: float = 1e-2
    q4: float = 1e-8
    q_omega: float = 500.0
    q8: float = 1e-6
    p0: tuple[float, ...] = (1e-6, 1e-2, 1e-6, 1e-3, 1e-3, 0.05, 10.0, 1e-3, 0.1)
    substep_rate: float = DEFAULT_SUBSTEP_RATE
    gap_factor: float = 1.5
    carrier_t0_ns: int = 0
    params: GyroParams = GyroParams()
    periodic_tol: float = 1e-4
    periodic_nis_max: float = 25.0
    periodic_refresh: int = 1000

    @property
    def q6(self) -> float:
        return q6_for_rate_psd(self.q_omega, self.params)

    def coef(self) -> np.ndarray:
        p = self.params
        vals = dict(a0=p.a0, a1=p.a1, b1=p.b1, b0=p.b0, c1=p.c1, c0=p.c0, A=p.A, w0=p.w0, T0=p.T0,
                    q2=self.q2, q4=self.q4, q6=self.q6, q8=self.q8)
        return np.array([vals[k] for k in _COEF], dtype=np.float64)

    def replace(self, **kw) -> "EKFSettings":
        names = {f.name for f in dataclasses.fields(self)}
        for k in kw:
            if k not in names:
                raise BadInput(f"unknown EKF setting {k!r} (known: {', '.join(sorted(names))})")
        return dataclasses.replace(self, **kw)

    def check(self) -> None:
        for k in ("q2", "q4", "q_omega", "q8"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise BadInput(f"EKF setting {k}: expected a finite PSD ≥ 0, got {v!r}")
        if len(self.p0) != 9 or not all(math.isfinite(v) and v > 0 for v in self.p0):
            raise BadInput(f"EKF setting p0: expected 9 positive standard deviations, got {self.p0!r}")
        if not (self.gap_factor > 1.0):
            raise BadInput(f"EKF setting gap_factor: expected > 1, got {self.gap_factor!r}")
        if not (math.isfinite(self.periodic_tol) and self.periodic_tol >= 0 and self.periodic_nis_max > 0
                and int(self.periodic_refresh) == self.periodic_refresh and self.periodic_refresh >= 1):
            raise BadInput("EKF settings periodic_tol, periodic_nis_max, periodic_refresh: expected a tolerance ≥ 0, "
                           f"an NIS > 0 and a whole number of samples ≥ 1, got {self.periodic_tol!r}, "
                           f"{self.periodic_nis_max!r}, {self.periodic_refresh!r}")
        if not (self.substep_rate > 0 and math.isfinite(self.substep_rate)):
            raise BadInput(f"EKF setting substep_rate: expected a positive rate, got {self.substep_rate!r}")


def from_u(y: np.ndarray, b0: float) -> np.ndarray:
    """Filter variables -> seed variables (x7 = u + b0 x5); works on [..., 9] rows too."""
    x = np.array(y, dtype=np.float64, copy=True)
    x[..., 6] = y[..., 6] + b0 * y[..., 4]
    return x


def transform_matrix(b0: float) -> np.ndarray:
    """T with u-variables = T · seed variables."""
    T = np.eye(9)
    T[6, 4] = -b0
    return T


@dataclass
class EKFState:
    """Everything the filter carries from one call to the next (filter variables).

    x:      float64[9] state estimate, row 7 is u = x7 - b0 x5
    P:      float64[9, 9] covariance of x (in the same variables)
    t_ns:   time of the state, ns
    counts: int64[4]: updates, NaN/bad-R skips, gaps, samples lost in gaps
    """

    x: np.ndarray
    P: np.ndarray
    t_ns: int
    counts: np.ndarray = field(default_factory=lambda: np.zeros(4, np.int64))

    def copy(self) -> "EKFState":
        return EKFState(self.x.copy(), self.P.copy(), int(self.t_ns), self.counts.copy())


def initial_state(settings: EKFSettings, t_ns: int) -> EKFState:
    """Drive at its Ω = 0 periodic steady state at ``t_ns`` (seed §9), the rest at zero."""
    p = settings.params
    t = (int(t_ns) - int(settings.carrier_t0_ns)) * 1e-9
    x = drive_steady_state(param_matrix(p, 1), t)[:, 0]
    P = np.diag(np.asarray(settings.p0, dtype=np.float64) ** 2)
    return EKFState(np.ascontiguousarray(x), np.ascontiguousarray(P), int(t_ns))


@dataclass(frozen=True)
class EKFOutput:
    """Per-sample outputs of the seed EKF.

    omega_x8, var_x8: x̂8/S and P88/S² (the seed's rate estimate)
    omega_x6, var_x6: x̂6 and P66
    nis:    innovation² / innovation variance (NaN where no update)
    flags:  uint8 FLAG_* bits
    states: float64[n, 9] posterior states in seed variables (if requested)
    """

    t_ns: np.ndarray
    omega_x8: np.ndarray
    var_x8: np.ndarray
    omega_x6: np.ndarray
    var_x6: np.ndarray
    nis: np.ndarray
    flags: np.ndarray
    states: np.ndarray | None = None


def check_times(t_ns: np.ndarray, t_state_ns: int, where: str = "EKF") -> None:
    """Timestamps must increase strictly, also across calls."""
    if t_ns.size == 0:
        return
    if int(t_ns[0]) <= int(t_state_ns) or (t_ns.size > 1 and np.any(np.diff(t_ns) <= 0)):
        bad = 0 if int(t_ns[0]) <= int(t_state_ns) else int(np.flatnonzero(np.diff(t_ns) <= 0)[0]) + 1
        raise BadInput(f"{where}: timestamps must increase; sample {bad} has t_ns={int(t_ns[bad])} "
                       f"after {int(t_state_ns) if bad == 0 else int(t_ns[bad - 1])}")


def carrier_cycle(sample_rate: float, params: GyroParams, max_samples: int = 1000) -> int:
    """L: the fewest samples after which the carrier phase at the samples repeats (L·f0/fs a whole
    number within 1e-9, f0 = w0/2π), or 0 if there is none up to ``max_samples``."""
    r = params.w0 / (2.0 * math.pi) / float(sample_rate)
    for n in range(1, max_samples + 1):
        if abs(n * r - round(n * r)) < 1e-9:
            return n
    return 0


class EKFTiming:
    """Settings, sample period, sub-step and scale factor of an EKF engine (both engines use it)."""

    settings: EKFSettings
    sample_rate: float
    period_ns: float
    nsub: int
    h_nom_ns: float
    S: float

    def init_timing(self, sample_rate: float, settings: EKFSettings | None, overrides: dict) -> None:
        if not (sample_rate and sample_rate > 0 and math.isfinite(sample_rate)):
            raise BadInput(f"EKF: sample rate must be a positive number of Hz, got {sample_rate!r}")
        settings = (settings or EKFSettings()).replace(**overrides) if overrides else (settings or EKFSettings())
        settings.check()
        self.settings = settings
        self.sample_rate = float(sample_rate)
        self.period_ns = 1e9 / self.sample_rate
        self.nsub = max(1, math.ceil(settings.substep_rate / self.sample_rate - 1e-9))
        self.h_nom_ns = self.period_ns / self.nsub
        self.S = scale_factor(settings.params, self.sample_rate)


def empty_output(store_states: bool) -> EKFOutput:
    """The output of a block of no samples."""
    e = np.empty(0)
    return EKFOutput(np.empty(0, np.int64), e, e, e, e, e, np.empty(0, np.uint8),
                     np.empty((0, 9)) if store_states else None)


def output_from_rows(t_ns: np.ndarray, out: np.ndarray, states: np.ndarray | None) -> EKFOutput:
    """An EKFOutput from the rows (x̂8/S, P88/S², x̂6, P66, NIS, flag) an engine fills."""
    return EKFOutput(t_ns, out[:, 0].copy(), out[:, 1].copy(), out[:, 2].copy(), out[:, 3].copy(),
                     out[:, 4].copy(), out[:, 5].astype(np.uint8), states)


def log_counts(name: str, before: np.ndarray, after: np.ndarray) -> None:
    """Warn once per block about skipped updates and gaps (counts as in EKFState.counts)."""
    d = after - before
    if d[1]:
        log.warning("%s: %d sample(s) NaN or with bad variance: update skipped, state propagated", name, int(d[1]))
    if d[2]:
        log.warning("%s: %d timestamp gap(s) (%d sample(s) lost): propagated across without updates",
                    name, int(d[2]), int(d[3]))
