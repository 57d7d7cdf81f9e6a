"""Fixed-step integration of the plant's ODE, ẏ = f(y).

The caller closes over the inputs, which it holds constant over the step (a zero-order
hold, as the motors' torques are between two physics ticks). `rk4_floats` is the hot path
of every run; `rk4_step` is the same step on arrays, and `solve_ivp_step` the adaptive
reference they are checked against.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

Derivative = Callable[[np.ndarray], np.ndarray]
Rates = Callable[[Sequence[float]], Sequence[float]]


def rk4_floats(f: Rates, y: Sequence[float], dt: float) -> tuple[float, ...]:
    """One classic fourth-order Runge–Kutta step of length dt on plain floats.

    The hot path of every run: at six states numpy's per-call overhead is most of the cost
    of an array expression. Every element goes through the same IEEE operations in the
    same order as `rk4_step`'s ``y + (dt / 6) * (k1 + 2 (k2 + k3) + k4)`` on arrays, so the
    two give the same result to the last bit.
    """
    half = 0.5 * dt
    k1 = f(y)
    k2 = f([a + half * k for a, k in zip(y, k1, strict=True)])
    k3 = f([a + half * k for a, k in zip(y, k2, strict=True)])
    k4 = f([a + dt * k for a, k in zip(y, k3, strict=True)])
    sixth = dt / 6.0
    return tuple(
        a + sixth * (p + 2.0 * (q + r) + s) for a, p, q, r, s in zip(y, k1, k2, k3, k4, strict=True)
    )


def rk4_step(f: Derivative, y: np.ndarray, dt: float) -> np.ndarray:
    """One classic fourth-order Runge–Kutta step of length dt on arrays; returns a new one."""
    # Fresh arrays throughout: f may return a buffer it reuses, so it is never written to
    # (in-place updates measured no faster at this size).
    half = 0.5 * dt
    k1 = f(y)
    k2 = f(y + half * k1)
    k3 = f(y + half * k2)
    k4 = f(y + dt * k3)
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
