"""The dynamics study's measures (launcher/experiments/dynamics.py)."""
import numpy as np
import pytest

from launcher.experiments.dynamics import first_second_mean, largest_step_v, settling_step


def test_settling_step_is_the_first_step_that_stays_in_the_band():
    rms = np.r_[150.0, 100.0, 40.0, 29.5, 27.0, 28.8, 27.5, np.full(30, 27.6)]
    # final 27.6, band ±1.38: 29.5 (step 3) is outside, 28.8 (step 5) is inside
    assert settling_step(rms) == 4
    assert settling_step(rms, band=0.01) == 6          # ±0.276: 27.0 and 28.8 leave it
    assert settling_step(np.full(10, 5.0)) == 0


def test_settling_step_sees_late_ringing_and_rejects_empty():
    rms = np.r_[np.full(50, 27.6), 35.0, np.full(30, 27.6)]
    assert settling_step(rms) == 51
    with pytest.raises(ValueError):
        settling_step([])


def test_first_second_mean_and_largest_step():
    t = np.arange(0, 2.0001, 0.02)
    rms = np.where(t <= 1.0, 2.0, 10.0)
    assert first_second_mean(t, rms) == pytest.approx(2.0)
    assert t[t <= 1.0 + 1e-12].size == 51                # t = 1.00 s counts
    u = np.array([[0.0, 0.0], [150.0, 20.0], [140.0, 25.0]])
    assert largest_step_v(u) == 150.0
