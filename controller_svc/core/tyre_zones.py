"""The controller's Magic Formula and the tyre slip zones, eqs. (46)-(48) and Table 1.

    F_y0(alpha) = tan(alpha)/sqrt(s^2 + tan^2(alpha)) * D_y * sin(C atan(B alpha - E (B alpha - atan(B alpha))))  (46)
    D_y = a0 F_z^2 + a1 F_z,  F_z in kN, D_y in N                                                              (47)
    F_y(alpha) = mu F_y0(alpha / mu)                                                                           (48)

alpha in rad, s the longitudinal slip ratio (-), mu the adhesion estimate (-). The sine part is evaluated
on |alpha| so that the factor tan(alpha)/sqrt(...) alone carries the sign: as printed, (46) at s = 0 is
sgn(alpha) times an odd function, i.e. even in alpha (found by the symmetry property test). Because of (48) the zone
boundaries scale with mu: alpha_i(mu) = mu * alpha_i(1). At mu = 1:
  * alpha_2 is the peak of the curve (saturation boundary): d/dalpha sin(C atan(phi(alpha))) = 0;
  * alpha_1 is where the slope falls to ``linear_zone_threshold`` (0.8) of the slope at the origin.
With B, C, E of the paper these give alpha_1 = 1.834 deg and alpha_2 = 9.381 deg at mu = 1, within 0.1 deg
of Table 1 at every tabulated mu (tests/controller/test_tyre_zones.py). The axle stiffness implied by the
curve (~154 / 132 kN/rad) differs from Table 2 (127.8 / 109.2): the two beliefs are kept deliberately separate.
"""

from __future__ import annotations

import math

from controller_svc.core.config import TyreModelParams


def _shape(tp: TyreModelParams, alpha: float) -> float:
    ba = tp.mf_b * alpha
    return math.sin(tp.mf_c * math.atan(ba - tp.mf_e * (ba - math.atan(ba))))


def _slope(tp: TyreModelParams, alpha: float) -> float:
    h = 1e-7
    return (_shape(tp, alpha + h) - _shape(tp, alpha - h)) / (2.0 * h)


def _bisect(fn, lo: float, hi: float, iters: int = 80) -> float:
    flo = fn(lo)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        fm = fn(mid)
        if (fm > 0.0) == (flo > 0.0):
            lo, flo = mid, fm
        else:
            hi = mid
    return 0.5 * (lo + hi)


def peak_load_n(tp: TyreModelParams, fz_n: float) -> float:
    """D_y of eq. (47), floored at 0 (F_z converted to kN)."""
    fz_kn = (0.0 if fz_n < 0.0 else fz_n) * 1e-3  # max(fz_n, 0.0), the builtin's comparison spelled out
    d = tp.mf_a0_n_per_kn2 * fz_kn * fz_kn + tp.mf_a1_n_per_kn * fz_kn
    return 0.0 if d < 0.0 else d


def lateral_force(tp: TyreModelParams, alpha: float, slip: float, fz_n: float, mu: float) -> float:
    """F_y of eqs. (46)-(48), N, sign of alpha."""
    t, shape = slip_angle_terms(tp, alpha, mu)
    return lateral_force_from(t, shape, slip, peak_load_n(tp, fz_n), mu)


def slip_angle_terms(tp: TyreModelParams, alpha: float, mu: float) -> tuple[float, float]:
    """The parts of (46)-(48) that depend on alpha and mu only: tan(alpha/mu) and the sine shape."""
    am = alpha / mu
    return math.tan(am), _shape(tp, abs(am))


def lateral_force_from(t: float, shape: float, slip: float, peak_n: float, mu: float) -> float:
    """``lateral_force`` from its ``slip_angle_terms`` and ``peak_load_n``."""
    den = math.sqrt(slip * slip + t * t)
    combined = (t / den) if den > 0.0 else 0.0
    return mu * combined * peak_n * shape


class TyreZones:
    """Slip-zone boundaries alpha_1, alpha_2 of Table 1, computed once per parameter set."""

    __slots__ = ("_terms", "_terms_key", "alpha1_unit_rad", "alpha2_unit_rad", "params")

    def __init__(self, tp: TyreModelParams) -> None:
        self.params = tp
        upper = 1.2
        peak = upper if _slope(tp, upper) >= 0.0 else _bisect(lambda a: _slope(tp, a), 1e-05, upper)
        slope0 = tp.mf_b * tp.mf_c
        self.alpha2_unit_rad = peak
        self.alpha1_unit_rad = _bisect(
            lambda a: _slope(tp, a) / slope0 - tp.linear_zone_threshold, 1e-6, peak
        )
        self._terms_key: tuple[TyreModelParams, float] | None = None
        self._terms: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def alpha1(self, mu: float) -> float:
        return mu * self.alpha1_unit_rad

    def alpha2(self, mu: float) -> float:
        return mu * self.alpha2_unit_rad

    def boundary_terms(self, tp: TyreModelParams, mu: float) -> tuple[float, float, float, float]:
        """``slip_angle_terms`` at alpha_1(mu) and alpha_2(mu): (t1, shape1, t2, shape2).

        Remembered for the last (tp, mu): mu is the clamped estimate, constant over long stretches, and these
        are four transcendental calls each. A zero mu is never remembered (0.0 == -0.0, but the sign matters)."""
        key = self._terms_key
        if key is not None and key[0] is tp and key[1] == mu and mu != 0.0:
            return self._terms
        t1, shape1 = slip_angle_terms(tp, self.alpha1(mu), mu)
        t2, shape2 = slip_angle_terms(tp, self.alpha2(mu), mu)
        self._terms_key, self._terms = (tp, mu), (t1, shape1, t2, shape2)
        return self._terms
