"""Sensor error model on top of the truth model's output (DESIGN.md §4, IEEE Std 952 terms).

Per channel:

    y = (1 + k_c)·base + b_c + w_white + w_bi + w_rrw        then quantised to ``lsb``

- ``base`` is z/S (rate domain, rad/s) or z itself (demodulator domain);
- ``k_c`` scale-factor error and ``b_c`` constant bias, drawn once per channel
  from the configured spreads;
- white noise: per-sample standard deviation ``sigma`` and/or angle random walk
  ``arw`` N (rad/√s: one-sided PSD N², Allan σ(τ) = N/√τ, IEEE 952 Annex C);
- bias instability ``bias_instability`` B (rad/s): a sum of first-order
  Gauss–Markov processes with correlation times spaced geometrically over
  ``bi_tau`` — their summed spectrum approximates flicker noise
  S(f) = h₋₁/f, h₋₁ = B²/π (one-sided), whose Allan floor is
  σ² = 2 ln2·h₋₁ = (2 ln2/π)·B², i.e. B = σ_min/0.6643 (IEEE 952 C.4,
  NIST SP 1065 Table 5);
- rate random walk ``rrw`` K (rad/s/√s): σ(τ) = K·√(τ/3);
- common mode: a fraction ``correlation`` ρ of every noise source's variance is
  shared by all channels of one axis, so two channels correlate with ρ;
- ``noise_spread``: per-channel noise multipliers spaced geometrically from
  1 to this factor across the channels (heterogeneous arrays).

All random numbers come from one seed: the same model, channel count and seed
give the same bits whatever the block sizes the samples are drawn in.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields

import numpy as np

from hil.errors import BadInput


#: Bounds of the parameters (SI output units). Noise terms above LIMIT_NOISE
#: would overflow float64 once squared and summed; 20 Gauss–Markov processes
#: per decade are far more than a flat Allan floor needs (1–3 suffice);
#: correlation times outside [1 ns, 1e12 s] are outside any recording.
LIMIT_NOISE = 1.0e6
LIMIT_PER_DECADE = 20
LIMIT_PROCESSES = 256
LIMIT_TAU = (1.0e-9, 1.0e12)
LIMIT_SCALE_SPREAD = 10.0
LIMIT_NOISE_SPREAD = 1.0e3


@dataclass(frozen=True)
class ErrorModel:
    sigma: float = 0.0  # white noise, per-sample standard deviation (output units)
    arw: float = 0.0  # angle random walk N, rad/√s (output units·√s)
    bias_instability: float = 0.0  # B, output units
    bi_tau: tuple[float, float] = (0.1, 1000.0)  # range of Gauss–Markov correlation times, s
    bi_per_decade: int = 3  # Gauss–Markov processes per decade of correlation time
    rrw: float = 0.0  # rate random walk K, output units/√s
    bias: float = 0.0  # mean constant bias
    bias_spread: float = 0.0  # standard deviation of the constant bias over channels
    scale_spread: float = 0.0  # standard deviation of the scale-factor error (fraction)
    lsb: float = 0.0  # quantisation step; 0 = none
    correlation: float = 0.0  # ρ, common-mode fraction of every noise source
    noise_spread: float = 1.0  # noise multiplier of the noisiest channel (geometric spacing)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_config(cls, cfg: dict, where: str = "errors") -> "ErrorModel":
        """From a config table; unknown keys and bad values are BadInput naming the key."""
        if not isinstance(cfg, dict):
            raise BadInput(f"{where}: expected a table of error-model parameters")
        known = cls.names()
        out = {}
        for key, value in cfg.items():
            if key not in known:
                raise BadInput(f"{where}.{key}: unknown error-model parameter (known: {', '.join(known)})")
            if key == "bi_tau":
                ok = (isinstance(value, list) and len(value) == 2
                      and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
                      and LIMIT_TAU[0] <= value[0] < value[1] <= LIMIT_TAU[1])
                if not ok:
                    raise BadInput(f"{where}.bi_tau: expected [tau_min, tau_max] with "
                                   f"{LIMIT_TAU[0]:g} <= tau_min < tau_max <= {LIMIT_TAU[1]:g} s, got {value!r}")
                out[key] = (float(value[0]), float(value[1]))
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise BadInput(f"{where}.{key}: expected a finite number, got {value!r}")
            if key == "bi_per_decade" and not float(value).is_integer():
                raise BadInput(f"{where}.bi_per_decade: expected an integer, got {value!r}")
            out[key] = int(value) if key == "bi_per_decade" else float(value)
        model = cls(**out)
        model.validate(where)
        return model

    def validate(self, where: str = "errors") -> None:
        for key in ("sigma", "arw", "bias_instability", "rrw", "bias_spread", "scale_spread", "lsb"):
            if getattr(self, key) < 0:
                raise BadInput(f"{where}.{key}: must be >= 0, got {getattr(self, key)!r}")
        for key in ("sigma", "arw", "bias_instability", "rrw", "bias", "bias_spread", "lsb"):
            if not abs(getattr(self, key)) <= LIMIT_NOISE:
                raise BadInput(f"{where}.{key}: must be within ±{LIMIT_NOISE:g} (output units), "
                               f"got {getattr(self, key)!r}")
        if not self.scale_spread <= LIMIT_SCALE_SPREAD:
            raise BadInput(f"{where}.scale_spread: must be <= {LIMIT_SCALE_SPREAD:g}, got {self.scale_spread!r}")
        if not self.noise_spread <= LIMIT_NOISE_SPREAD:
            raise BadInput(f"{where}.noise_spread: must be <= {LIMIT_NOISE_SPREAD:g}, got {self.noise_spread!r}")
        if not 0.0 <= self.correlation <= 1.0:
            raise BadInput(f"{where}.correlation: must be in [0, 1], got {self.correlation!r}")
        if self.noise_spread < 1.0:
            raise BadInput(f"{where}.noise_spread: must be >= 1, got {self.noise_spread!r}")
        if not 1 <= self.bi_per_decade <= LIMIT_PER_DECADE:
            raise BadInput(f"{where}.bi_per_decade: must be in 1..{LIMIT_PER_DECADE}, got {self.bi_per_decade!r}")
        lo, hi = self.bi_tau
        if not LIMIT_TAU[0] <= lo < hi <= LIMIT_TAU[1]:
            raise BadInput(f"{where}.bi_tau: expected {LIMIT_TAU[0]:g} <= tau_min < tau_max <= "
                           f"{LIMIT_TAU[1]:g} s, got {list(self.bi_tau)!r}")
        if self._n_taus() > LIMIT_PROCESSES:
            raise BadInput(f"{where}.bi_per_decade: {self._n_taus()} Gauss–Markov processes per channel "
                           f"over bi_tau {list(self.bi_tau)!r} (limit {LIMIT_PROCESSES})")

    def processes(self) -> int:
        """Number of Gauss–Markov processes per channel (0 without bias instability)."""
        return self._n_taus() if self.bias_instability > 0 else 0

    def _n_taus(self) -> int:
        lo, hi = self.bi_tau
        return max(1, int(round(math.log10(hi / lo) * self.bi_per_decade)) + 1)

    def bytes_per_sample(self) -> int:
        """float64 bytes drawn and held per channel and sample by :meth:`ErrorProcess.noise`
        (own and common-mode normals, the mixed copy, the output)."""
        k = 1 + self.processes() + (1 if self.rrw > 0 else 0)
        return 8 * (3 * k + 1)

    def gauss_markov_taus(self) -> np.ndarray:
        """Correlation times of the bias-instability processes (geometric, inclusive)."""
        lo, hi = self.bi_tau
        return np.geomspace(lo, hi, self._n_taus())


@functools.cache
def _kernel():
    import numba

    @numba.njit(cache=True)
    def colored(w_gm, w_rrw, gm, rrw, phi, q_in, k_rrw, out):
        """Add the Gauss–Markov sum and the rate random walk to ``out``.

        w_gm  float64[n, C, G] unit normals driving each Gauss–Markov process
        w_rrw float64[n, C]    unit normals driving the random walk
        gm    float64[C, G]    process states (updated in place)
        rrw   float64[C]       random-walk state (updated in place)
        phi   float64[G]       exp(-dt/τ_i);  q_in float64[C, G] innovation std per step
        k_rrw float64[C]       random-walk increment std per step
        """
        n, C = out.shape
        G = phi.shape[0]
        for i in range(n):
            for c in range(C):
                acc = 0.0
                for g in range(G):
                    v = phi[g] * gm[c, g] + q_in[c, g] * w_gm[i, c, g]
                    gm[c, g] = v
                    acc += v
                r = rrw[c] + k_rrw[c] * w_rrw[i, c]
                rrw[c] = r
                out[i, c] += acc + r

    return colored


class ErrorProcess:
    """The stateful error model for ``channels`` channels at ``sample_rate``.

    ``axis[c]`` groups channels for the common-mode part. ``rng`` seeds the
    constant errors (drawn here) and the noise (drawn in :meth:`apply`).
    """

    def __init__(self, model: ErrorModel, channels: int, sample_rate: float,
                 seed: int | np.random.SeedSequence = 0, axis: np.ndarray | None = None) -> None:
        model.validate()
        self.model = model
        self.channels = C = int(channels)
        self.dt = 1.0 / float(sample_rate)
        self.axis = np.zeros(C, np.int64) if axis is None else np.asarray(axis, np.int64)
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        # Separate streams, so the draws do not depend on how samples are chunked.
        const_ss, noise_ss, common_ss, init_ss = ss.spawn(4)
        const = np.random.default_rng(const_ss)
        self.bias = model.bias + model.bias_spread * const.standard_normal(C)
        self.scale = 1.0 + model.scale_spread * const.standard_normal(C)
        if C > 1:
            self.noise_gain = model.noise_spread ** (np.arange(C) / (C - 1))
        else:
            self.noise_gain = np.ones(C)
        self._rng = np.random.default_rng(noise_ss)
        self._rng_common = np.random.default_rng(common_ss)
        m = model
        self._white = math.sqrt(m.sigma**2 + m.arw**2 / self.dt)
        self._has_gm = m.bias_instability > 0
        self._has_rrw = m.rrw > 0
        self._axes = np.unique(self.axis)
        rho = m.correlation
        self._w_own, self._w_common = math.sqrt(1.0 - rho), math.sqrt(rho)
        if self._has_gm:
            taus = m.gauss_markov_taus()
            ratio = taus[1] / taus[0] if taus.size > 1 else 10.0
            q = m.bias_instability**2 * math.log(ratio) / math.pi  # variance per process
            self._phi = np.exp(-self.dt / taus)
            self._q_in = np.sqrt(q * (1.0 - self._phi**2))[None, :] * self.noise_gain[:, None]
            init = np.random.default_rng(init_ss)
            # Start in the stationary distribution, so the record has no warm-up.
            self._gm = math.sqrt(q) * init.standard_normal((C, taus.size)) * self.noise_gain[:, None]
        else:
            self._phi = np.zeros(0)
            self._q_in = np.zeros((C, 0))
            self._gm = np.zeros((C, 0))
        self._k_rrw = m.rrw * math.sqrt(self.dt) * self.noise_gain
        self._rrw = np.zeros(C)

    def _normals(self, n: int, k: int) -> np.ndarray:
        """float64[n, C, k] unit normals with the common-mode share mixed in."""
        C = self.channels
        own = self._rng.standard_normal((n, C, k))
        if self._w_common == 0.0:
            return own
        common = self._rng_common.standard_normal((n, self._axes.size, k))
        row = np.searchsorted(self._axes, self.axis)
        return self._w_own * own + self._w_common * common[:, row, :]

    def noise(self, n: int) -> np.ndarray:
        """The noise part only, float64[n, C] (advances the random state)."""
        G = self._phi.size
        k = 1 + G + (1 if self._has_rrw else 0)
        w = self._normals(n, k)
        out = (self._white * self.noise_gain) * w[:, :, 0]
        if G or self._has_rrw:
            w_gm = np.ascontiguousarray(w[:, :, 1:1 + G])
            w_rrw = np.ascontiguousarray(w[:, :, 1 + G]) if self._has_rrw else np.zeros((n, self.channels))
            _kernel()(w_gm, w_rrw, self._gm, self._rrw, self._phi, self._q_in, self._k_rrw, out)
        return out

    def apply(self, base: np.ndarray) -> np.ndarray:
        """Error-laden output for a base signal float64[n, C] (z/S or z)."""
        y = self.scale * base + self.bias + self.noise(base.shape[0])
        if self.model.lsb > 0:
            y = np.round(y / self.model.lsb) * self.model.lsb
        return y
