"""Truth model (DESIGN.md §3): the kernel against scipy's DOP853, the scale factor S."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hil.errors import BadInput
from hil.model import (GyroParams, TruthModel, drive_steady_state, param_matrix, rhs,
                       scale_factor)

P = GyroParams()


def seed_omega(t):
    return 0.1 * np.sin(2 * np.pi * 10 * t)


def run_kernel(duration, sample_rate, internal_rate, omega=seed_omega, params=P):
    m = TruthModel(params, sample_rate, channels=1, internal_rate=internal_rate)
    n = int(round(duration * sample_rate))
    z, xs = m.advance(n, lambda t: omega(t)[None, :], states=True)
    return m, z[:, 0], xs[:, :, 0]


def reference(duration, sample_rate, omega=seed_omega, params=P):
    """scipy's DOP853 at rtol 1e-10 from the same initial state (seed variables)."""
    x0 = drive_steady_state(param_matrix(params, 1))[:, 0]
    t_eval = np.arange(1, int(round(duration * sample_rate)) + 1) / sample_rate
    sol = solve_ivp(lambda t, x: rhs(t, x, params, omega), (0.0, t_eval[-1]), x0,
                    method="DOP853", rtol=1e-10, atol=1e-14, t_eval=t_eval)
    assert sol.success
    return sol.y


@pytest.fixture(scope="module")
def dop853_20ms():
    return reference(0.020, 20_000.0)


def test_kernel_matches_dop853_on_20ms_of_the_seed_model(dop853_20ms):
    # A finer internal step than the default: the criterion is on the method, whose
    # error falls as h^4 (the default step is checked below with its own bound).
    _, z, xs = run_kernel(0.020, 20_000.0, internal_rate=320_000.0)
    ref = dop853_20ms
    assert np.max(np.abs(z - ref[7])) <= 1e-6 * np.max(np.abs(ref[7]))
    # Every state, x7 restored from u = x7 - b0 x5 included.
    for i in range(9):
        scale = np.max(np.abs(ref[i]))
        assert np.max(np.abs(xs[:, i] - ref[i])) <= 1e-5 * scale, f"x{i + 1}"


def test_default_step_error_is_small_and_fourth_order(dop853_20ms):
    ref = dop853_20ms
    z_err, x4_err = [], []
    for rate in (80_000.0, 160_000.0):
        _, z, xs = run_kernel(0.020, 20_000.0, internal_rate=rate)
        z_err.append(np.max(np.abs(z - ref[7])) / np.max(np.abs(ref[7])))
        x4_err.append(np.max(np.abs(xs[:, 3] - ref[3])) / np.max(np.abs(ref[3])))
    assert z_err[0] < 2e-5
    # RK4: halving h divides the error by ~16 (seen on the sense rate x4; z's
    # error at the default step happens to sit near a cancellation).
    assert 12 < x4_err[0] / x4_err[1] < 20


def test_scale_factor_converged_at_default_step():
    s1 = scale_factor(P, 20_000.0)
    s2 = scale_factor(P, 20_000.0, internal_rate=2 * 80_000.0)
    assert abs(s1 - s2) / s2 < 1e-5
    assert 0.95 < s1 < 1.0  # ≈0.974 for the seed coefficients


def test_scale_factor_matches_an_independent_long_run():
    # Independent measurement: start from rest (not the steady state), a larger
    # constant rate, a different sample rate, run 0.6 s so that the platform's
    # ringing (ζ≈0.0026, 20 ms time constant) has decayed, and average z over a
    # whole number of 6 kHz ripple periods.
    omega = 0.05
    sr = 24_000.0  # 4 samples per ripple period
    m = TruthModel(P, sr, channels=1, internal_rate=96_000.0)
    m.set_states(np.zeros((9, 1)))
    const = lambda t: np.full((1, t.shape[0]), omega)  # noqa: E731
    m.advance(int(0.6 * sr), const)
    z = m.advance(int(0.2 * sr), const)[:, 0]
    s_long = z.mean() / omega
    assert abs(s_long - scale_factor(P, 20_000.0)) / s_long < 1e-4


def test_scale_factor_follows_the_coefficients():
    # A weaker Coriolis coupling gives a proportionally smaller S (x4 ∝ A·Ω).
    s = scale_factor(P)
    s_half = scale_factor(P.replace(A=P.A / 2))
    assert abs(s_half / s - 0.5) < 1e-6


def test_chunking_gives_identical_bits():
    m1 = TruthModel(P, 20_000.0, channels=3, axis=np.array([0, 1, 2]))
    m2 = TruthModel(P, 20_000.0, channels=3, axis=np.array([0, 1, 2]))
    om = lambda t: np.stack([seed_omega(t), 0.5 * seed_omega(t), np.full_like(t, 0.02)])  # noqa: E731
    z1 = m1.advance(300, om)
    z2 = np.concatenate([m2.advance(n, om) for n in (1, 17, 100, 182)])
    assert np.array_equal(z1, z2)


def test_channels_with_spread_match_single_channel_runs():
    # Per-channel overrides are honoured and channels do not leak into each other.
    params = [P, P.replace(a0=P.a0 * 1.01), P.replace(w0=P.w0 * 1.001), P.replace(A=P.A * 0.9)]
    om = lambda t: np.stack([seed_omega(t), 0.3 + 0 * t])  # noqa: E731
    axis = np.array([1, 0, 1, 0])
    many = TruthModel(params, 20_000.0, axis=axis).advance(200, om)
    for c, p in enumerate(params):
        one = TruthModel(p, 20_000.0, channels=1).advance(200, lambda t: om(t)[axis[c]][None, :])
        np.testing.assert_allclose(many[:, c], one[:, 0], rtol=0, atol=1e-15)


def test_starts_in_the_zero_rate_periodic_steady_state():
    # With Ω = 0 the state after one carrier period returns to where it started.
    m = TruthModel(P, 24_000.0, channels=1, internal_rate=192_000.0)
    x0 = m.states()[:, 0].copy()
    m.advance(8, lambda t: np.zeros((1, t.shape[0])))  # 8 samples = one 3 kHz period
    x1 = m.states()[:, 0]
    assert np.max(np.abs(x1[:2] - x0[:2]) / np.abs(x0[:2]).max()) < 1e-5
    assert np.all(x1[2:] == 0.0)


def test_pairs_natural_frequency_and_damping():
    pairs = P.pairs()
    fa, za = pairs["a"]
    assert abs(fa - math.sqrt(3.4483e8) / (2 * math.pi)) < 1e-9 and abs(fa - 2955.5) < 1
    assert abs(za - 1.8621e4 / (2 * math.sqrt(3.4483e8))) < 1e-12 and abs(za - 0.5014) < 1e-3
    fb, zb = pairs["b"]
    assert abs(fb - 2923.9) < 1 and abs(zb - 0.00255) < 1e-4
    fc, zc = pairs["c"]
    assert abs(fc - 300.0) < 1e-9 and abs(zc - 1.0) < 1e-12


def test_unknown_parameter_is_bad_input():
    with pytest.raises(BadInput, match="unknown model parameter 'a2'"):
        P.replace(a2=1.0)
    with pytest.raises(BadInput, match="'a0'"):
        P.replace(a0=float("nan"))


def test_scale_factor_does_not_depend_on_the_output_rate():
    # 100 Hz and 20 kHz outputs share the 80 kHz internal step: the same S.
    assert scale_factor(P, 100.0) == scale_factor(P, 20_000.0)
    # 833 Hz has a slightly different step (97 steps per sample): S agrees to 1e-6.
    assert abs(scale_factor(P, 833.0) / scale_factor(P, 20_000.0) - 1) < 1e-6


def test_resting_channels_skip_the_integration_bit_exactly(monkeypatch):
    """Ω ≡ 0 (a constant-zero Stimulus) leaves the sense, platform and demodulator at exactly
    zero, so those channels are not integrated. The output, and the drive state integrated
    late when it is asked for, are the same bits as a run given Ω as a table (never skipped)."""
    import hil.model
    from hil.stimulus import Constant, Stimulus

    monkeypatch.setattr(hil.model, "CATCH_UP_STEPS", 300)  # the late drive in several chunks
    p = [GyroParams(), GyroParams().replace(w0=2 * math.pi * 2900.0)]  # two groups
    stim = Stimulus(z=Constant(0.0))
    fast = TruthModel(p, 1000.0, internal_rate=40_000.0, axis=np.array([2, 2]))
    slow = TruthModel(p, 1000.0, internal_rate=40_000.0, axis=np.array([2, 2]))
    z_fast = np.vstack([fast.advance(n, stim) for n in (3, 250, 1)])
    z_slow = np.vstack([slow.advance(n, lambda t: np.zeros((3, t.size))) for n in (254,)])
    assert np.array_equal(z_fast, z_slow) and not np.signbit(z_fast).any()
    assert np.array_equal(fast.states(), slow.states())  # the drive caught up, bit for bit
    # after a late catch-up the model carries on like the other one, states included
    zf, xf = fast.advance(7, stim, states=True)
    zs, xs = slow.advance(7, lambda t: np.zeros((3, t.size)), states=True)
    assert np.array_equal(zf, zs) and np.array_equal(xf, xs)
    # a non-zero rate afterwards needs the drive: it is integrated first, the same bits again
    fast.advance(5, stim)
    slow.advance(5, lambda t: np.zeros((3, t.size)))
    step = Stimulus(z=Constant(0.1))
    assert np.array_equal(fast.advance(20, step), slow.advance(20, lambda t: np.full((3, t.size), 0.1)))
