"""The self-balancing controller of Section 3.2: adaptive integral backstepping, eqs. (36)–(61).

The design model (35) is g(x1) ẋ2 = C_θ − h(x1, x2), x1 = θ, x2 = θ̇, with g = A/C1 < 0 and
h = −B1/C1 (`firmware.design_model`). With θ_ref and its derivatives given:

    e1 = θ_ref − θ                                            (36)
    z1 = ∫₀ᵗ e1 dτ
    α  = k1 e1 + c1 z1 + θ̇_ref                                (37)
    e2 = α − θ̇                                                (40)
    V1 = c1/2 z1² + ½ e1²,   V2 = V1 + ½ e2²                   (38), (45)
    ε  = (1 + c1 − k1²) e1 − k1 c1 z1 + (k1 + k2) e2 + θ̈_ref   (50)

Case 1 (g, h known): C_θ = g (ε + τ), τ = h/g (51), makes ė1 = −k1 e1 − c1 z1 + e2,
ė2 = −e1 − k2 e2 and V̇2 = −k1 e1² − k2 e2² (49).

Case 2 (g, h unknown), the law implemented here:

    C_θa = ĝ (ε + τ̂)                                          (52)
    dτ̂/dt = k4 e2,   dĝ/dt = k5 (ε + τ̂) e2,   k4 > 0, k5 < 0   (61)

k5 stands for k3/g with k3 > 0 of V3 = V2 + g̃²/(2 k3) + τ̃²/(2 k4) (57): only the sign of g is
known. The corrections to the printed equations are those of the README ("Reading the paper").

Two variants:

* ``"paper"``: (52) and (61) exactly, integrated by forward Euler at the control period.
* ``"robust"``: the same law with the standard remedies for what a sampled, delayed,
  saturated loop does to (61) (ĝ drifts without bound; docs/adaptation.md):
  projection of ĝ onto [g_min, g_max] < 0 and of τ̂ onto [−τ_max, τ_max]; adaptation and
  the integrator z1 frozen while the wheels were saturated (their torque was not the one
  asked for, so e2 says nothing about ĝ); a dead-zone |e2| ≤ e2_dead in which (61) is
  off, because there e2 is sensor noise: e2_dead is set from the noise the pitch filter
  leaves on θ̂, θ̇̂ and the k1 in use (`e2_noise_dead_zone`); and a slow leak of ĝ towards
  ĝ0 that acts only outside the dead-zone, so what (61) has learnt is kept while the loop
  is quiet (`RobustOptions` says why a leak is still needed while it works).

What the adaptation does in practice (docs/adaptation.md has the figures): with the paper's
k4 = 0.001 τ̂ is inert (±1e-3 over a ride, against τ ≈ −25.5 θ); ĝ moves whenever e2
persists, which in a ride is mostly the rider's lean (an offset (61) has no term for), and
nearly always towards a more negative ĝ. And τ depends on the state, so the V̇3 of
(58)–(60), derived with τ̇ = 0, gains the terms τ̃ τ̇ / k4 and g̃ ġ / k3: it no longer proves
that V3 falls along a real trajectory (docs/adaptation.md, "The theory gap").
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from firmware.design_model import PendulumParams, check_positive, g_of, tau_of

log = logging.getLogger(__name__)

VARIANTS = ("paper", "robust")


@dataclass(frozen=True)
class BacksteppingGains:
    """k1, k2 > 0 (error-dynamics poles ≈ −k1, −k2), c1 ≥ 0 (integral), k4 > 0, k5 < 0 (61)."""

    k1: float
    k2: float
    c1: float
    k4: float
    k5: float

    def __post_init__(self) -> None:
        check_positive("BacksteppingGains", k1=self.k1, k2=self.k2, k4=self.k4)
        for name in ("c1", "k5"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"BacksteppingGains.{name} must be a finite number, got {value!r}")
        if self.c1 < 0.0:
            raise ValueError(f"BacksteppingGains.c1 must be >= 0, got {self.c1!r}")
        if self.k5 >= 0.0:
            # k5 = k3/g with k3 > 0 and g < 0 (eq. 61): a positive k5 makes V3 grow.
            raise ValueError(f"BacksteppingGains.k5 must be < 0, got {self.k5!r}")


# Section 5: "k1 = 118, k2 = 26.4, c1 = 0.001, c4 = 0.001, c5 = −0.95" (c4, c5 are k4, k5).
PAPER_GAINS = BacksteppingGains(k1=118.0, k2=26.4, c1=0.001, k4=0.001, k5=-0.95)


def epsilon(
    gains: BacksteppingGains, e1: float, e2: float, z1: float, theta_ddot_ref: float = 0.0
) -> float:
    """ε = (1 + c1 − k1²) e1 − k1 c1 z1 + (k1 + k2) e2 + θ̈_ref  (50, 51)."""
    k1, k2, c1 = gains.k1, gains.k2, gains.c1
    return (1.0 + c1 - k1 * k1) * e1 - k1 * c1 * z1 + (k1 + k2) * e2 + theta_ddot_ref


def adaptation_rates(
    gains: BacksteppingGains, e2: float, eps: float, tauhat: float
) -> tuple[float, float]:
    """(dτ̂/dt, dĝ/dt) = (k4 e2, k5 (ε + τ̂) e2)  (61)."""
    return gains.k4 * e2, gains.k5 * (eps + tauhat) * e2


# ---------------------------------------------------------------------------------------
# Gains from the control rate
# ---------------------------------------------------------------------------------------

# Phase a loop may lose to its delay at the fast pole: k1 · T_d ≤ PHASE_BUDGET_RAD.
# Why 0.36 rad. With perfect model inversion the pitch loop is the double integrator under
# the PD ε ≈ −(1 + k1 k2) θ − (k1 + k2) θ̇, whose crossover is ω_c ≈ k1 + k2 ≈ 1.4 k1 with
# ≈ 80° of phase margin before any delay. A delay T_d takes ω_c T_d ≈ 1.4 · 0.36 = 0.5 rad
# (29°) of it, leaving ≈ 50° — the classic target, and room for a light rider (ĝ0/g up to
# 1.8 raises ω_c) and for ĝ's own adaptation. It reproduces the prototype's findings: at
# 200 Hz with one period of delay, k1 = 40, k2 = 15 (clean, 50° left), where the paper's
# 118 / 26.4 keep only ≈ 6° (the saturated limit cycle). The paper's gains at 500 Hz keep
# ≈ 44°, which this rule would also accept; a budget linear in 1/T_d cannot return both 40
# at 200 Hz and 118 at 500 Hz (T_d only halves between them), so it gives 80 / 26.4 there.
PHASE_BUDGET_RAD = 0.36

# k2/k1 of the gains found clean at 200 Hz (15/40): the slow pole keeps pace with the fast one.
K2_OVER_K1 = 15.0 / 40.0


def loop_delay(rate_hz: float, delay_periods: int, extra_lag_s: float = 0.0015) -> float:
    """T_d = (delay_periods + ½)/rate + extra_lag: the zero-order hold's half period, the bus
    delay and the lags of the current loop and the filter, all as one pure delay [s]."""
    check_positive("loop_delay", rate_hz=rate_hz)
    if not isinstance(delay_periods, int) or isinstance(delay_periods, bool) or delay_periods < 0:
        raise ValueError(f"delay_periods must be a whole number >= 0, got {delay_periods!r}")
    if not math.isfinite(extra_lag_s) or extra_lag_s < 0.0:
        raise ValueError(f"extra_lag_s must be a finite number >= 0, got {extra_lag_s!r}")
    return (delay_periods + 0.5) / rate_hz + extra_lag_s


def gains_for_rate(
    rate_hz: float, delay_periods: int, extra_lag_s: float = 0.0015
) -> BacksteppingGains:
    """The robust controller's gains for its control rate and delay.

        T_d = (delay_periods + ½)/rate + extra_lag_s
        k1  = min(118, PHASE_BUDGET_RAD / T_d)
        k2  = min(26.4, K2_OVER_K1 · k1)
        c1, k4, k5 = the paper's

    The error dynamics ė1 = −k1 e1 + e2, ė2 = −e1 − k2 e2 have poles ≈ −k1, −k2; the fast
    one sets the crossover, so k1 is what the delay bounds (see PHASE_BUDGET_RAD), and the
    paper's values are a ceiling: more gain than it used buys nothing but noise. 200 Hz with
    one period of delay gives k1 = 40, k2 = 15; 500 Hz gives 80, 26.4.
    """
    t_d = loop_delay(rate_hz, delay_periods, extra_lag_s)
    k1 = min(PAPER_GAINS.k1, PHASE_BUDGET_RAD / t_d)
    k2 = min(PAPER_GAINS.k2, K2_OVER_K1 * k1)
    return BacksteppingGains(k1=k1, k2=k2, c1=PAPER_GAINS.c1, k4=PAPER_GAINS.k4, k5=PAPER_GAINS.k5)


def phase_margin(gains: BacksteppingGains, delay_s: float) -> float:
    """Phase margin [rad] of the pitch loop with exact model inversion and a pure delay.

    With C_θ = g(ε + τ) the plant is θ̈ = ε, and with θ_ref = 0 (e1 = −θ, z1 = −θ/s)

        ε = −[(k1 + k2) s + (1 + c1 + k1 k2) + k2 c1 / s] θ,
        L(s) = [(k1 + k2) s + (1 + c1 + k1 k2) + k2 c1 / s] e^(−s T_d) / s².

    The crossover |L(jω_c)| = 1 is found by bisection (|L| falls monotonically there);
    PM = π + arg L(jω_c). A tool for choosing PHASE_BUDGET_RAD, not used in the loop.
    """
    if not math.isfinite(delay_s) or delay_s < 0.0:
        raise ValueError(f"delay_s must be a finite number >= 0, got {delay_s!r}")
    k1, k2, c1 = gains.k1, gains.k2, gains.c1

    def controller(w: float) -> complex:
        s = 1j * w
        return (k1 + k2) * s + (1.0 + c1 + k1 * k2) + k2 * c1 / s

    lo, hi = 1e-3, 1e6
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        if abs(controller(mid)) / mid**2 > 1.0:
            lo = mid
        else:
            hi = mid
    w_c = math.sqrt(lo * hi)
    arg = np.angle(controller(w_c)) - math.pi - w_c * delay_s
    return float(math.pi + arg)


# ---------------------------------------------------------------------------------------
# Robust options
# ---------------------------------------------------------------------------------------


def g_bounds_for_riders(
    design: PendulumParams | None = None,
    rider_kg: tuple[float, float] = (40.0, 120.0),
    platform_kg: float = 20.0,
    L_m: tuple[float, float] = (0.65, 1.05),
    max_tilt_rad: float = math.radians(10.0),
    margin: float = 0.3,
) -> tuple[float, float]:
    """[g_min, g_max] for the projection of ĝ: g_of over the riders the scooter may carry.

    g = A/C1 (35) is evaluated over M_B = platform + rider in `rider_kg`, L in `L_m` and
    |θ| ≤ max_tilt_rad (g grows by ~7 % at 10°), with the wheel, radius, track and gravity of
    `design`; then widened by `margin` on each side: g_min = (1 + margin) min g,
    g_max = max g / (1 + margin). For the defaults: about [−15.5, −2.6] (the range itself is
    [−11.9, −3.4]; the nominal ĝ0 = −6.3).
    """
    design = design if design is not None else PendulumParams()
    check_positive(
        "g_bounds_for_riders",
        rider_kg_min=rider_kg[0],
        rider_kg_max=rider_kg[1],
        platform_kg=platform_kg,
        L_min=L_m[0],
        L_max=L_m[1],
    )
    if rider_kg[0] > rider_kg[1] or L_m[0] > L_m[1]:
        raise ValueError(f"g_bounds_for_riders: ranges must be (low, high), got {rider_kg}, {L_m}")
    if not math.isfinite(max_tilt_rad) or not 0.0 <= max_tilt_rad < math.pi / 2:
        raise ValueError(
            f"g_bounds_for_riders.max_tilt_rad must be in [0, π/2), got {max_tilt_rad}"
        )
    if not math.isfinite(margin) or margin < 0.0:
        raise ValueError(f"g_bounds_for_riders.margin must be >= 0, got {margin!r}")
    values = []
    for m, length, th in itertools.product(
        np.linspace(*rider_kg, 5), np.linspace(*L_m, 5), np.linspace(0.0, max_tilt_rad, 3)
    ):
        p = PendulumParams(
            M_W=design.M_W,
            M_B=platform_kg + float(m),
            R=design.R,
            L=float(length),
            D=design.D,
            g=design.g,
        )
        values.append(g_of(p, float(th)))
    # g < 0: "wider" means more negative below and closer to zero above.
    return min(values) * (1.0 + margin), max(values) / (1.0 + margin)


DEAD_ZONE_SIGMAS = 3.0  # e2 noise is slow (θ̂'s error is correlated over ~150 periods), so 3σ


def e2_noise_dead_zone(
    gains: BacksteppingGains,
    angle_noise_rad: float,
    rate_noise_rad_s: float,
    n_sigma: float = DEAD_ZONE_SIGMAS,
) -> float:
    """A dead-zone for e2 at n_sigma of its noise: e2 = k1 e1 + c1 z1 − θ̇ sees the filtered
    angle's noise times k1 plus the rate's, σ_e2 ≈ √((k1 σ_θ)² + σ_θ̇²) (the two are treated as
    independent). The noise figures are the pitch filter's (`PitchFilter.estimate_noise`).

    Why 3σ: (61)'s ĝ̇ = k5 (ε + τ̂) e2 with ε ≈ (k1 + k2) e2 + … has a part k5 (k1 + k2) e2²
    of one sign, so noise that escapes the dead-zone is not averaged away but drives ĝ
    more negative; at 3σ (0.3 % of Gaussian samples) that pumping is negligible."""
    check_positive(
        "e2_noise_dead_zone",
        angle_noise_rad=angle_noise_rad,
        rate_noise_rad_s=rate_noise_rad_s,
        n_sigma=n_sigma,
    )
    return n_sigma * math.hypot(gains.k1 * angle_noise_rad, rate_noise_rad_s)


def tau_bound_for_riders(
    design: PendulumParams | None = None, max_tilt_rad: float = math.radians(15.0)
) -> float:
    """τ_max for the projection of τ̂: |τ| of the design model at max_tilt_rad, doubled
    (τ ≈ −25.5 θ at the nominal body: about 11.7 rad/s² for the defaults)."""
    design = design if design is not None else PendulumParams()
    return 2.0 * abs(tau_of(design, max_tilt_rad, 0.0))


@dataclass(frozen=True)
class RobustOptions:
    """The remedies of the ``"robust"`` variant.

    g_bounds               [g_min, g_max], both < 0: ĝ is projected (clipped) onto it.
                           Default `g_bounds_for_riders()`: riders 40–120 kg + 20 kg
                           platform, L 0.65–1.05 m, |θ| ≤ 10°, 30 % margin.
    tau_bound              τ_max > 0: τ̂ is projected onto [−τ_max, τ_max]
                           (`tau_bound_for_riders`).
    freeze_when_saturated  hold ĝ, τ̂ (and z1) in a period after one whose wheel torque
                           was clipped.
    e2_dead_zone           |e2| [rad/s] at or below which (61) is off, or None: at
                           DEAD_ZONE_SIGMAS of the noise e2 gets from the pitch filter with the
                           gains in use (`e2_noise_dead_zone`; the controller is then given
                           the filter's `estimate_noise`). With the plant's default IMU that is
                           ≈ 0.034 rad/s at k1 = 40 and ≈ 0.099 rad/s at the paper's k1 = 118
                           (σ_θ̂ ≈ 0.016°, σ_θ̇̂ ≈ 0.05 °/s).

    sigma                  leak rate [1/s] towards ĝ0, acting only outside the dead-zone:
                           dĝ/dt = k5 (ε + τ̂) e2 − σ (ĝ − ĝ0) while |e2| > e2_dead,
                           dĝ/dt = 0 inside it.

    Why a leak only outside the dead-zone. The σ-modification this replaces leaked all the
    time, so whenever the loop was quiet ĝ went back to ĝ0 within 1/σ (0.5 /s: 2 s) and the
    law was fixed-gain backstepping. Here a quiet loop keeps ĝ exactly. A leak is still
    needed while the loop works: (61) cannot tell the rider's lean (an offset e2 it has no
    term for) from a gain deficit, and every manoeuvre pushes ĝ more negative by an amount
    that hardly depends on the true g (docs/adaptation.md). With projection alone ĝ walks to
    g_min over a few rides, where a light rider's loop gain is 3× its design and the loop
    chatters (measured). The leak bounds that walk: its fixed point, where drift and leak
    balance, is a few units from ĝ0 instead of g_min. 0.03 /s lets a 120 kg rider's ĝ
    close half its gap to g in one `ride` (0.1 /s does not); a 40 kg rider's still walks
    away from its g, more slowly (docs/adaptation.md).
    """

    g_bounds: tuple[float, float] = field(default_factory=g_bounds_for_riders)
    tau_bound: float = field(default_factory=tau_bound_for_riders)
    freeze_when_saturated: bool = True
    e2_dead_zone: float | None = None
    sigma: float = 0.03

    def __post_init__(self) -> None:
        lo, hi = self.g_bounds
        for name, value in (("g_bounds[0]", lo), ("g_bounds[1]", hi)):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value >= 0.0:
                raise ValueError(
                    f"RobustOptions.{name} must be a finite negative number, got {value!r}"
                )
        if lo >= hi:
            raise ValueError(
                "RobustOptions.g_bounds must be (g_min, g_max) with g_min < g_max, "
                f"got {self.g_bounds!r}"
            )
        check_positive("RobustOptions", tau_bound=self.tau_bound)
        for name in ("sigma", "e2_dead_zone"):
            value = getattr(self, name)
            if value is None and name == "e2_dead_zone":
                continue
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0.0:
                raise ValueError(
                    f"RobustOptions.{name} must be a finite number >= 0, got {value!r}"
                )


# ---------------------------------------------------------------------------------------
# The controller
# ---------------------------------------------------------------------------------------


class AdaptiveBackstepping:
    """C_θa of eq. (52) with the adaptation (61), one control period per `step`.

    ĝ(0) = g_of(design, 0) and τ̂(0) = tau_of(design, 0, 0) = 0: the paper gives no initial
    values, so the estimates start from the nominal model upright (README, "Reading the paper").
    """

    def __init__(
        self,
        design: PendulumParams,
        gains: BacksteppingGains,
        dt: float,
        variant: str = "robust",
        robust: RobustOptions | None = None,
        estimate_noise: tuple[float, float] | None = None,
    ) -> None:
        """estimate_noise: (σ_θ̂ [rad], σ_θ̇̂ [rad/s]) of the pitch estimates, which set the
        robust variant's dead-zone when RobustOptions.e2_dead_zone is None."""
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
        check_positive("AdaptiveBackstepping", dt=dt)
        self.design = design
        self.gains = gains
        self.dt = dt
        self.variant = variant
        if variant == "robust":
            self.robust: RobustOptions | None = robust if robust is not None else RobustOptions()
        else:
            if robust is not None:
                log.warning("RobustOptions are ignored by the 'paper' variant")
            self.robust = None
        self.g0 = g_of(design, 0.0)
        self.tau0 = tau_of(design, 0.0, 0.0)
        self.e2_dead_zone = 0.0
        if self.robust is not None:
            if self.robust.e2_dead_zone is not None:
                self.e2_dead_zone = self.robust.e2_dead_zone
            elif estimate_noise is not None:
                self.e2_dead_zone = e2_noise_dead_zone(gains, *estimate_noise)
            else:
                raise ValueError(
                    "the robust variant's dead-zone sits at the noise of the pitch estimates: "
                    "give estimate_noise=(σ_θ̂, σ_θ̇̂) (PitchFilter.estimate_noise) or "
                    "RobustOptions(e2_dead_zone=...)"
                )
            lo, hi = self.robust.g_bounds
            if not lo <= self.g0 <= hi:
                raise ValueError(
                    f"the nominal ĝ0 = {self.g0:.3f} lies outside "
                    f"RobustOptions.g_bounds {self.robust.g_bounds}"
                )
        self.reset()

    def reset(self) -> None:
        """Back to ĝ = ĝ0, τ̂ = τ0, z1 = 0."""
        self._ghat = self.g0
        self._tauhat = self.tau0
        self._z1 = 0.0
        self._e1 = 0.0
        self._e2 = 0.0
        self._eps = 0.0

    def step(
        self,
        theta: float,
        theta_dot: float,
        saturated_last: bool,
        theta_ref: float = 0.0,
        theta_dot_ref: float = 0.0,
        theta_ddot_ref: float = 0.0,
    ) -> float:
        """One period: (θ, θ̇) in, C_θa [N·m, both wheels together] out.

        saturated_last says whether the torque sent in the previous period was clipped.
        The output uses ĝ, τ̂ as they were; (61) is integrated afterwards (forward Euler).
        """
        for name, value in (
            ("theta", theta),
            ("theta_dot", theta_dot),
            ("theta_ref", theta_ref),
            ("theta_dot_ref", theta_dot_ref),
            ("theta_ddot_ref", theta_ddot_ref),
        ):
            if not math.isfinite(value):
                # A NaN would stay in z1 and ĝ for ever.
                raise ValueError(f"AdaptiveBackstepping.step: {name} must be finite, got {value!r}")
        g, dt, opts = self.gains, self.dt, self.robust
        frozen = opts is not None and opts.freeze_when_saturated and saturated_last

        e1 = theta_ref - theta  # (36)
        if not frozen:
            # Conditional integration: no wind-up of z1 while the torque is clipped.
            self._z1 += e1 * dt
        alpha = g.k1 * e1 + g.c1 * self._z1 + theta_dot_ref  # (37)
        e2 = alpha - theta_dot  # (40)
        eps = epsilon(g, e1, e2, self._z1, theta_ddot_ref)  # (50)
        C = self._ghat * (eps + self._tauhat)  # (52)

        tau_dot, g_dot = adaptation_rates(g, e2, eps, self._tauhat)  # (61)
        if opts is None:
            self._tauhat += tau_dot * dt
            self._ghat += g_dot * dt
        elif not frozen and abs(e2) > self.e2_dead_zone:
            # For a scalar, projection onto [lo, hi] is clipping the Euler step.
            g_dot -= opts.sigma * (self._ghat - self.g0)
            tau_max = opts.tau_bound
            self._tauhat = min(tau_max, max(-tau_max, self._tauhat + tau_dot * dt))
            lo, hi = opts.g_bounds
            self._ghat = min(hi, max(lo, self._ghat + g_dot * dt))

        self._e1, self._e2, self._eps = e1, e2, eps
        return C

    def V2(self) -> float:
        """V2 = c1/2 z1² + ½ e1² + ½ e2² (38, 45), at the last step."""
        return 0.5 * self.gains.c1 * self._z1**2 + 0.5 * self._e1**2 + 0.5 * self._e2**2

    @property
    def ghat(self) -> float:
        return self._ghat

    @property
    def tauhat(self) -> float:
        return self._tauhat

    @property
    def hhat(self) -> float:
        """ĥ = ĝ τ̂ (τ = h/g)."""
        return self._ghat * self._tauhat

    @property
    def e1(self) -> float:
        return self._e1

    @property
    def e2(self) -> float:
        return self._e2

    @property
    def z1(self) -> float:
        return self._z1

    @property
    def eps(self) -> float:
        """ε of the last step (50)."""
        return self._eps
