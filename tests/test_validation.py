"""Reduction of results to the study's flight quantities."""

import numpy as np
import pytest

from csisynth.runtime.results import Result, read_result
from csisynth.study.validation import CASES, case_arguments, displacements, dominant_frequency, sad_start


def test_displacements_counts_forward_and_return_motions():
    t = np.linspace(0, 10, 10001)
    # three forward ramps and one return ramp, with rests between
    angle = np.interp(t, [0, 1, 2, 3, 4, 5, 6, 7, 8, 10], [0, 0, 1, 1, 2, 2, 3, 3, 0, 0])
    assert displacements(t, angle, period=10.0) == (3, 1)
    assert displacements(t, angle, period=5.0) == (2, 0)  # only the first cycle counts


def test_dominant_frequency_finds_a_tone_in_its_band():

    t = np.arange(0, 400, 0.032)
    y = np.sin(2 * np.pi * 0.25 * t) + 3 * np.sin(2 * np.pi * 4.0 * t)  # the stronger tone is out of band
    # Welch segments of 40 s resolve 0.025 Hz
    assert abs(dominant_frequency(t, y, (0.1, 2.0)) - 0.25) <= 0.025


def test_a_run_ending_before_the_array_drive_starts_says_so():
    """`csi validate --duration 2`: sad-start's drive starts at 10 s, so there is no rise to read (it
    raised an IndexError on the empty record after the start)."""
    t = np.arange(0, 2.0, 0.032)
    (check,) = sad_start(Result(t, {"bus.rate.roll": np.zeros_like(t)}, {}, {}))
    assert check.quantity.endswith("the run ends before 10 s") and np.isnan(check.simulated)
    t = np.arange(0, 60.0, 0.032)  # a run past the start reads it
    rise = sad_start(Result(t, {"bus.rate.roll": np.where(t > 10, 1e-4 * (t - 10), 0.0)}, {}, {}))[0]
    assert rise.simulated == pytest.approx(1e-4 * (t[-1] - t[t > 10][0]) * 180 / np.pi * 3600)


@pytest.mark.parametrize("case", ["mls-scan", "haloe-sunrise"])
def test_flight_values_of_the_study_within_30_percent(uars_plant, uars_result, case):
    """Full-length runs of the study's MLS and HALOE cases against the flight values (the
    issue's +-30 %). The two array-drive cases are not reached; DATASHEET.md says why."""

    checks = CASES[case](*case_arguments(case, read_result(uars_result(case)), uars_plant.blocks))
    assert len(checks) >= 1
    for c in checks:
        assert abs(c.ratio - 1) <= 0.3, f"{c.quantity}: {c.simulated:.3g} {c.unit} against {c.flight:g}"
