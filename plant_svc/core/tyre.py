"""Combined-slip Magic Formula tyre (the plant's truth, not the controller's belief).

Inputs (wheel frame, ISO 8855): vertical load F_z [N] ≥ 0, longitudinal slip κ [-] (positive when
driving, κ = (ωR − v_cx)/v_den), slip angle α [rad] (positive when the contact patch moves to the
left of the wheel heading, α = atan(v_cy/v_den)), road friction μ [-].
Outputs: F_x [N] (along the wheel heading), F_y [N] (to the wheel's left) and the secant
longitudinal slip stiffness F_x/κ [N] used by the linearly-implicit wheel-spin update.

Sign convention: F_y = k·α near the origin with k < 0, as in the paper's Table 2.

Model (Pacejka, "Tyre and Vehicle Dynamics", simplified MF with MF-5.2 style combined weights):
  pure slip   F_y0 = μ·D·sin(C_y·atan(B_y·x − E_y·(B_y·x − atan(B_y·x)))),  x = α/μ   (eq. (48))
              F_x0 = μ·D·sin(C_x·atan(B_x·z − E_x·(B_x·z − atan(B_x·z)))),  z = κ/μ
  with D = F_z·(1 − k_μ·F_z/F_z0) the friction at μ = 1 (load sensitivity), B_y = K_y(F_z)/(C_y·D),
  K_y(F_z) = λ·p_Ky1·F_z0·sin(2·atan(F_z/(p_Ky2·F_z0))), B_x = K_x/(C_x·D), K_x = c_Kx·F_z.
  Scaling the slip axis by μ (eq. (48)) keeps the cornering stiffness independent of μ and makes
  the peak slip angle proportional to μ, which is how the paper's Table 1 α₂ row behaves
  (1.85° at μ = 0.2 … 9.30° at μ = 1): at the front static load our peak is 9.30°·μ.
  combined    F_x = G_xα·F_x0, G_xα = cos(C_xα·atan(B_xα·α/μ));
              F_y = G_yκ·F_y0, G_yκ = cos(C_yκ·atan(B_yκ·κ/μ));
  then a friction-ellipse clamp (F_x/μD)² + (F_y/μD)² ≤ 1, so |F| ≤ μ·D ≤ μ·F_z for every slip.
  For μ below 0.01 the slip axes are evaluated at μ = 0.01 and the forces scaled by μ/0.01, so the
  bound holds for every μ ≥ 0 (μ = 0: no force); the plant itself refuses μ outside [0.05, 1.2].
F_x and F_y are odd in κ and α respectively; F_x is even in α and F_y even in κ.
"""

from __future__ import annotations

import math

from plant_svc.core.params import TyreParams

_MIN_MU = 0.01
_MIN_LOAD_N = 1.0


class MagicFormulaTyre:
    """Stateless tyre force law; construct once per parameter set (it caches derived constants)."""

    __slots__ = (
        "_bxa",
        "_by_k",
        "_cx",
        "_cxa",
        "_cy",
        "_cy_k",
        "_ex",
        "_ey",
        "_fz0",
        "_kmu",
        "_kx_per_load",
        "_pky1",
        "_pky2_fz0",
        "params",
    )

    def __init__(self, params: TyreParams) -> None:
        self.params = params
        self._fz0 = params.nominal_load_n
        self._kmu = params.friction_load_sensitivity
        self._pky1 = params.cornering_stiffness_p_ky1
        self._pky2_fz0 = params.cornering_stiffness_p_ky2 * params.nominal_load_n
        self._cy = params.shape_c_lateral
        self._ey = params.curvature_e_lateral
        self._cx = params.shape_c_longitudinal
        self._ex = params.curvature_e_longitudinal
        self._kx_per_load = params.slip_stiffness_per_load
        self._bxa = params.combined_b_x_alpha
        self._cxa = params.combined_c_x_alpha
        self._by_k = params.combined_b_y_kappa
        self._cy_k = params.combined_c_y_kappa

    def friction_force_n(self, fz_n: float, mu: float) -> float:
        """Peak force μ·D(F_z): the radius of the friction ellipse."""
        if fz_n <= _MIN_LOAD_N:
            return 0.0
        return mu * fz_n * (1.0 - self._kmu * fz_n / self._fz0)

    def cornering_stiffness_npr(self, fz_n: float, scale: float = 1.0) -> float:
        """Linear-range cornering stiffness magnitude K_y(F_z) [N/rad] (independent of μ)."""
        if fz_n <= 0.0:
            return 0.0
        return scale * self._pky1 * self._fz0 * math.sin(2.0 * math.atan(fz_n / self._pky2_fz0))

    def forces(
        self, fz_n: float, kappa: float, alpha_rad: float, mu: float, stiffness_scale: float = 1.0
    ) -> tuple[float, float, float]:
        """(F_x, F_y, F_x/κ secant stiffness) for one tyre; see the module docstring."""
        if fz_n <= _MIN_LOAD_N:
            return 0.0, 0.0, 0.0
        if not mu >= 0.0:
            raise ValueError(f"MagicFormulaTyre.forces: mu {mu} must be >= 0")
        mu_scale = 1.0
        if mu < _MIN_MU:  # evaluate the μ-scaled slip axes at _MIN_MU, scale the forces: |F| <= μ·F_z still
            mu, mu_scale = _MIN_MU, mu / _MIN_MU
        d1 = fz_n * (1.0 - self._kmu * fz_n / self._fz0)
        atan = math.atan
        # Lateral, pure slip. F_y opposes α, hence the leading minus (k < 0 convention).
        ky = stiffness_scale * self._pky1 * self._fz0 * math.sin(2.0 * atan(fz_n / self._pky2_fz0))
        cy = self._cy
        by = ky / (cy * d1)
        ey = self._ey
        x = alpha_rad / mu
        bx_ = by * x
        fy0 = -mu * d1 * math.sin(cy * atan(bx_ - ey * (bx_ - atan(bx_))))
        # Longitudinal, pure slip.
        cx = self._cx
        bk = self._kx_per_load * fz_n / (cx * d1)
        ex = self._ex
        z = kappa / mu
        bz = bk * z
        fx0 = mu * d1 * math.sin(cx * atan(bz - ex * (bz - atan(bz))))
        # Combined-slip weights, with the slips on the same μ-scaled axes.
        gxa = math.cos(self._cxa * atan(self._bxa * x))
        gyk = math.cos(self._cy_k * atan(self._by_k * z))
        fx = gxa * fx0
        fy = gyk * fy0
        dmax = mu * d1
        ratio2 = (fx * fx + fy * fy) / (dmax * dmax)
        if ratio2 > 1.0:
            shrink = 1.0 / math.sqrt(ratio2)
            fx *= shrink
            fy *= shrink
        secant = fx / kappa if abs(kappa) > 1e-09 else gxa * self._kx_per_load * fz_n
        if mu_scale != 1.0:
            fx *= mu_scale
            fy *= mu_scale
            secant *= mu_scale
        return fx, fy, secant
