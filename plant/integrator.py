"""Fixed-step integration of the plant's ODE, ẏ = f(y).

The caller closes over the inputs, which it holds constant over the step (a zero-order
hold, as the motors' torques are between two physics ticks). `rk4_step` is the hot path of
every run; `solve_ivp_step` is the adaptive reference it is checked against.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Derivative = Callable[[np.ndarray], np.ndarray]


def rk4_step(f: Derivative, y: np.ndarray, dt: float) -> np.ndarray:
    """One classic fourth-order Runge–Kutta step of length dt; returns a new array."""
    half = 0.5 * dt
    k1 = f(y)
    k2 = f(y + half * k1)
    k3 = f(y + half * k2)
    k4 = f(y + dt * k3)
    # Fresh arrays throughout: f may return a buffer it reuses, so it is never written to
    # (in-place updates measured no faster at this size).
    return y + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def solve_ivp_step(
    f: Derivative,
    y: np.ndarray,
    dt: float,
    rtol: float = 1e-9,
    atol: float = 1e-12,
    method: str = "DOP853",
) -> np.ndarray:
    """Integrate over dt with scipy's adaptive `solve_ivp` (a reference, not the hot path).

    DOP853 by default: at tolerances near 1e-10 the 8th-order method takes far fewer steps
    than RK45.
    """
    try:
        from scipy.integrate import solve_ivp
    except ImportError as exc:  # scipy is only a dev dependency
        raise ImportError(
            "solve_ivp_step needs scipy; install the dev extras: pip install -e '.[dev]'"
        ) from exc

    solution = solve_ivp(
        lambda _t, state: f(state), (0.0, dt), y, method=method, rtol=rtol, atol=atol
    )
    if not solution.success:
        raise RuntimeError(f"solve_ivp failed over a step of {dt} s: {solution.message}")
    return solution.y[:, -1].copy()
