"""shared.geometry.accuracy against hand-worked values."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry.accuracy import floor_cov_per_axis, horizontal_accuracy_m


def test_horizontal_accuracy_is_the_drms_of_the_first_two_axes():
    assert horizontal_accuracy_m(np.diag([9.0, 16.0])) == pytest.approx(5.0)  # sqrt(9 + 16)
    assert horizontal_accuracy_m(np.diag([1.0, 3.0, 100.0])) == pytest.approx(2.0)  # the vertical left out
    assert horizontal_accuracy_m(np.diag([-1e-18, 0.0])) == 0.0  # rounded below zero: 0, not a ValueError


def test_the_floor_raises_each_axis_to_at_least_its_own_and_keeps_the_rest():
    cov = np.array([[1.0, 0.5], [0.5, 4.0]])
    floor = np.array([[2.25, 9.9], [9.9, 1.0]])  # N 1.5^2 above, E 1.0^2 below; its off-diagonal unused
    got = floor_cov_per_axis(cov, floor)
    np.testing.assert_array_equal(got, [[2.25, 0.5], [0.5, 4.0]])
    np.testing.assert_array_equal(cov, [[1.0, 0.5], [0.5, 4.0]])  # not changed in place
    np.testing.assert_array_equal(floor_cov_per_axis(cov, np.zeros((2, 2))), cov)  # no floor: the same
