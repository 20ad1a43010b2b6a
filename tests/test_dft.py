"""DFT harmonic picking against signals whose Fourier coefficients are known in
closed form, and the zero-order-hold factor against scipy's exact ZOH discretisation."""

import numpy as np
import pytest
from scipy import signal

from pservo.analysis.dft import odd_harmonics, periodic_response, whole_periods, zoh_factor
from pservo.errors import BadInput

TS = 1e-3
N_PER = 1000  # 1 s period


def _square(periods, amplitude=1.0):
    k = np.arange(periods * N_PER)
    return np.where((k % N_PER) < N_PER // 2, amplitude, -amplitude)


def test_sum_of_odd_sines_gives_back_amplitudes_and_phases_exactly():
    t = np.arange(6 * N_PER) * TS
    amps = {1: 0.5, 3: 0.2, 7: 0.05}
    phases = {1: 0.3, 3: -1.1, 7: 2.0}
    u = sum(a * np.cos(2 * np.pi * k * t + phases[k]) for k, a in amps.items())
    y = 2.0 * u + 0.01  # a pure gain and an offset (bin 0 is never used)
    h = odd_harmonics(u, y, TS, N_PER)
    assert h.n_periods == 6
    assert list(h.k) == [1, 3, 7]  # even bins and the empty odd ones are not picked
    for i, k in enumerate(h.k):
        assert h.u[i] == pytest.approx(amps[k] * np.exp(1j * phases[k]), abs=1e-12)
        assert h.ratio[i] == pytest.approx(2.0, abs=1e-12)
    assert h.w == pytest.approx(2 * np.pi * np.array([1, 3, 7]))


def test_square_wave_harmonics_are_the_fourier_series():
    # A sampled square wave of an even number of samples per period: the DFT
    # coefficient at odd k is (2/N) * sum, known exactly: 4/(pi k) in the continuous
    # limit; on the grid: (2 / n) * 2 S, S = (1 - e^{-j pi k}) / (1 - e^{-j 2 pi k / n}) the
    # geometric sum over the first half period (the second half adds S again for odd k).
    u = _square(4)
    h = odd_harmonics(u, u, TS, N_PER, rel_floor=0.0)
    k = h.k
    exact = (2.0 / N_PER) * 2 * (1 - np.exp(-1j * np.pi * k)) / (1 - np.exp(-2j * np.pi * k / N_PER))
    assert np.max(np.abs(h.u - exact)) < 1e-12
    assert abs(h.u[0]) == pytest.approx(4 / np.pi, rel=1e-5)


def test_settling_periods_at_the_start_are_dropped():
    u = _square(5)
    y = u.copy()
    y[:N_PER] += 7.0  # a first period spoiled: not analysed when 4 periods are asked
    h = odd_harmonics(u, y, TS, N_PER, n_periods=4)
    assert np.allclose(h.ratio, 1.0, atol=1e-12)
    assert len(whole_periods(np.arange(2500.0), N_PER)) == 2000


def test_bad_records_are_bad_input():
    with pytest.raises(BadInput, match="too few whole periods"):
        odd_harmonics(_square(1), _square(1), TS, N_PER)
    with pytest.raises(BadInput, match="no non-zero odd harmonic"):
        odd_harmonics(np.zeros(4 * N_PER), np.zeros(4 * N_PER), TS, N_PER)
    with pytest.raises(BadInput, match="equal length"):
        odd_harmonics(np.zeros(10), np.zeros(11), TS, 5)
    with pytest.raises(BadInput, match="non-finite"):
        odd_harmonics(np.full(4 * N_PER, np.nan), np.zeros(4 * N_PER), TS, N_PER)


def test_zoh_factor_against_exact_zoh_discretisation():
    # A fast-decaying system, so that the aliases the factor neglects are tiny:
    # H = 1/(s/50 + 1)^3 at w up to 0.3 / ts.
    num, den = [1.0], np.polymul(np.polymul([0.02, 1], [0.02, 1]), [0.02, 1])
    numd, dend, _ = signal.cont2discrete((num, den), TS, method="zoh")
    w = np.array([1.0, 10.0, 60.0, 300.0])
    _, hd = signal.freqz(np.ravel(numd), dend, worN=w * TS)
    hc = 1.0 / (0.02j * w + 1) ** 3
    assert np.max(np.abs(hd / (hc * zoh_factor(w, TS)) - 1)) < 2e-3


def test_periodic_response_matches_a_long_simulation():
    # Steady state of 1/(0.05 s + 1) to a held square wave: simulate 20 periods
    # with the exact ZOH recursion (scipy) and compare the last one.
    u = _square(20)
    numd, dend, _ = signal.cont2discrete(([1.0], [0.05, 1.0]), TS, method="zoh")
    y = signal.lfilter(np.ravel(numd), dend, u)
    last = u[-2 * N_PER:]
    yp = periodic_response(lambda w: 1.0 / (0.05j * w + 1), last, TS, float(np.mean(y[-2 * N_PER:])))
    # error: the neglected aliases of a first-order system (slow roll-off): under 1 % of the swing
    assert np.max(np.abs(yp - y[-2 * N_PER:])) < 0.01 * 2
