"""Metrics against closed forms: e = A exp(-t/tau) and a sine over whole periods."""

import math

import numpy as np
import pytest

from pservo.analysis.metrics import error_metrics, iae, ise, itae, lateness_stats, max_abs_error


def test_exponential_error_integrals_match_closed_forms():
    a, tau, t_end = 0.1, 0.2, 1.5
    t = np.linspace(0.0, t_end, 15001)
    e = a * np.exp(-t / tau)
    q = math.exp(-t_end / tau)
    # integral a^2 exp(-2t/tau) = a^2 tau / 2 (1 - q^2); |e| = a tau (1 - q);
    # integral t a exp(-t/tau) = a tau^2 (1 - (1 + T/tau) q)
    assert ise(t, e) == pytest.approx(a * a * tau / 2 * (1 - q * q), rel=1e-6)
    assert iae(t, e) == pytest.approx(a * tau * (1 - q), rel=1e-6)
    assert itae(t, e) == pytest.approx(a * tau * tau * (1 - (1 + t_end / tau) * q), rel=1e-6)
    assert max_abs_error(-e) == pytest.approx(a)


def test_sine_error_over_whole_periods_and_window():
    ts = 1e-3
    t = np.arange(0, 4001) * ts  # 0..4 s
    ref = 0.3 + 0.02 * np.sin(2 * math.pi * 0.5 * t)
    pos = np.full_like(t, 0.3)
    m = error_metrics(t, ref, pos, window=(1.0, 3.0))  # one whole period of 2 s
    assert m["ise"] == pytest.approx(0.02**2 * 2.0 / 2, rel=1e-6)  # A^2 T / 2
    assert m["iae"] == pytest.approx(2 * 0.02 * 2.0 / math.pi, rel=1e-5)  # 2 A T / pi
    assert m["max_abs_error"] == pytest.approx(0.02, rel=1e-6)


def test_non_finite_samples_are_left_out_and_empty_window_is_nan():
    t = np.arange(5.0)
    m = error_metrics(t, np.ones(5), np.array([1.0, 1.0, np.nan, 1.0, 1.0]))
    assert m["ise"] == 0.0 and m["max_abs_error"] == 0.0
    empty = error_metrics(t, np.ones(5), np.ones(5), window=(10.0, 11.0))
    assert empty["ise"] == 0.0 and math.isnan(empty["max_abs_error"])


def test_lateness_stats():
    ts = 1e-3
    x = np.concatenate([np.full(98, 10e-6), [50e-6, 2e-3], [np.nan] * 3])
    s = lateness_stats(x, ts)
    assert s["lateness_p50"] == pytest.approx(10e-6)
    # numpy's linear interpolation at rank 0.99 * 99 = 98.01 between 50 us and 2 ms
    assert s["lateness_p99"] == pytest.approx(50e-6 + 0.01 * (2e-3 - 50e-6))
    assert s["lateness_max"] == pytest.approx(2e-3)
    assert s["overruns"] == 1
    virtual = lateness_stats(np.full(10, np.nan), ts)
    assert math.isnan(virtual["lateness_p99"]) and virtual["overruns"] == 0
