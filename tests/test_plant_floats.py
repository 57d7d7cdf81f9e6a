"""The plant's hot path on plain floats gives the array code's numbers to the last bit."""

from __future__ import annotations

import numpy as np
import pytest

from plant.dynamics import Inputs, PaperModel, RigorousModel
from plant.integrator import rk4_floats, rk4_step
from plant.params import VehicleParams

STATES = [
    np.zeros(6),
    np.array([0.1, 0.05, -0.01, 0.3, -0.2, 0.1]),
    np.array([-3.0, -0.6, 2.0, -4.0, 1.5, -0.7]),
]
INPUTS = [Inputs(0.0, 0.0), Inputs(12.5, -3.25, 40.0, 1.1, 0.05)]


@pytest.mark.parametrize("model_type", [RigorousModel, PaperModel])
def test_rates_are_the_derivatives(model_type: type) -> None:
    model = model_type(VehicleParams())
    for state in STATES:
        for inputs in INPUTS:
            rates = model.rates(state.tolist(), inputs)
            assert type(rates) is tuple and all(type(x) is float for x in rates)
            assert np.array_equal(np.array(rates), model.derivatives(state, inputs))


@pytest.mark.parametrize("model_type", [RigorousModel, PaperModel])
def test_rk4_on_floats_is_rk4_on_arrays_bit_for_bit(model_type: type) -> None:
    model = model_type(VehicleParams())
    for inputs in INPUTS:
        by_arrays = STATES[1]
        by_floats: tuple[float, ...] = tuple(STATES[1].tolist())
        for _ in range(200):
            by_arrays = rk4_step(lambda y, u=inputs: model.derivatives(y, u), by_arrays, 1e-3)
            by_floats = rk4_floats(lambda y, u=inputs: model.rates(y, u), by_floats, 1e-3)
        assert by_arrays.tolist() == list(by_floats)  # exact, not approximate


def test_rk4_on_floats_takes_any_length() -> None:
    # y' = -y, one step: the classic RK4 polynomial 1 - h + h²/2 - h³/6 + h⁴/24.
    h = 0.1
    (y,) = rk4_floats(lambda s: [-s[0]], [1.0], h)
    assert y == pytest.approx(1 - h + h**2 / 2 - h**3 / 6 + h**4 / 24, rel=1e-15)
