"""Per-run performance metrics: the paper's Table 5 indices with the Table 6 thresholds, and Tables 7–9 rows.

Inputs are plain arrays sampled on the plant cycle (10 ms): time t [s], CG position x, y [m] in the course
frame, longitudinal speed v_x [m/s], sideslip β [rad], lateral acceleration a_y [m/s²], steering-wheel rate
δ̇_sw [rad/s], yaw rate ω_r and its reference ω_r,ref [rad/s], and the reference line y_ref(x) of the course.
Everything is pure numpy; no clock, no I/O.

Table 5 indices (∫ over the whole logged run, trapezoidal rule):

* J_path  = ∫ ((f(t) − y(t)) / E_th)² dt, f(t) = y_ref(x(t)) the reference line at the car's x;
* J_β     = ∫ (v_x β / B_th)² dt;
* J_ay    = ∫ (a_y / a_y,th)² dt;
* J_drive = ∫ (δ̇_sw / δ̇_sw,th)² dt;
* J_ewr   = ∫ ((ω_r − ω_r,ref) / ω_r,th)² dt.

Table 6 gives the thresholds without units. Our reading (`Thresholds`): E_th = 0.4 m; B_th = 1.2 m/s (v_x β is
a lateral velocity); δ̇_sw,th = 2 rad/s (≈115 °/s, a brisk but ordinary steering rate); a_y,th = 0.23 g (with
a_y in m/s² a 0.23 m/s² threshold would make any manoeuvre score in the thousands); ω_r,th = 1 °/s (the
yaw-rate errors of Tables 7–9 are quoted in °/s; in rad/s the index would be ~3000× smaller than the others).
With this reading the five indices of a typical lane change are of the same order (0.1–100), which is what a
radar chart of them needs.

The paper's tables are in degrees, °/s and g; `RunMetrics` stores those display units in its field names.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass

import numpy as np

STANDARD_GRAVITY_MPS2 = 9.80665

INDEX_NAMES = ("J_path", "J_beta", "J_ay", "J_drive", "J_ewr")
INDEX_LABELS = {
    "J_path": "path tracking",
    "J_beta": "heading (v_x β)",
    "J_ay": "lateral stability (a_y)",
    "J_drive": "driver workload (δ̇_sw)",
    "J_ewr": "yaw-rate tracking",
}


@dataclass(frozen=True, kw_only=True)
class Thresholds:
    """Table 6 thresholds, in the units of our reading (see the module docstring)."""

    path_error_m: float = 0.4
    lateral_velocity_mps: float = 1.2
    steer_rate_radps: float = 2.0
    lateral_accel_g: float = 0.23
    yaw_rate_error_degps: float = 1.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"Thresholds.{name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class RunMetrics:
    """Everything the report tabulates for one run (display units in the names)."""

    J_path: float
    J_beta: float
    J_ay: float
    J_drive: float
    J_ewr: float
    max_abs_beta_deg: float
    rms_beta_deg: float
    max_abs_yaw_rate_error_degps: float
    rms_yaw_rate_error_degps: float
    max_abs_yaw_rate_degps: float
    max_abs_lateral_accel_g: float
    max_abs_path_error_m: float
    duration_s: float
    cone_strikes: int
    spun: bool
    completed: bool
    passed: bool

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> RunMetrics:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})

    @property
    def indices(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in INDEX_NAMES}


def integral(t_s: np.ndarray, y: np.ndarray) -> float:
    """Trapezoidal ∫ y dt over the samples (0 for fewer than two)."""
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape:
        raise ValueError(f"integral: t and y differ in shape {t.shape} vs {y.shape}")
    if t.size < 2:
        return 0.0
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def normalised_square_integral(t_s: np.ndarray, signal: np.ndarray, threshold: float) -> float:
    """∫ (signal / threshold)² dt, the common form of every Table 5 index."""
    if not threshold > 0.0:
        raise ValueError(f"threshold must be > 0, got {threshold!r}")
    s = np.asarray(signal, dtype=float) / threshold
    return integral(t_s, s * s)


def rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else 0.0


def max_abs(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.max(np.abs(x))) if x.size else 0.0


def path_error_m(x_m: np.ndarray, y_m: np.ndarray, y_ref: Callable[[float], float]) -> np.ndarray:
    """f(t) − y(t): the reference line at the car's x minus the car's y."""
    f = np.fromiter((y_ref(float(x)) for x in np.asarray(x_m, dtype=float)), dtype=float, count=len(x_m))
    return f - np.asarray(y_m, dtype=float)


def compute_metrics(
    *,
    t_s: np.ndarray,
    x_m: np.ndarray,
    y_m: np.ndarray,
    v_x_mps: np.ndarray,
    beta_rad: np.ndarray,
    a_y_mps2: np.ndarray,
    delta_sw_rate_radps: np.ndarray,
    yaw_rate_radps: np.ndarray,
    yaw_rate_ref_radps: np.ndarray,
    y_ref: Callable[[float], float],
    cone_strikes: int = 0,
    spun: bool = False,
    completed: bool = True,
    passed: bool | None = None,
    thresholds: Thresholds = Thresholds(),
) -> RunMetrics:
    """All metrics of one run from its signals (see the module docstring for definitions and units)."""
    t = np.asarray(t_s, dtype=float)
    n = t.size
    arrays = dict(x_m=x_m, y_m=y_m, v_x_mps=v_x_mps, beta_rad=beta_rad, a_y_mps2=a_y_mps2,
                  delta_sw_rate_radps=delta_sw_rate_radps, yaw_rate_radps=yaw_rate_radps,
                  yaw_rate_ref_radps=yaw_rate_ref_radps)
    for name, a in arrays.items():
        if np.shape(a) != (n,):
            raise ValueError(f"compute_metrics: {name} has shape {np.shape(a)}, expected ({n},) like t_s")
    beta = np.asarray(beta_rad, dtype=float)
    a_y_g = np.asarray(a_y_mps2, dtype=float) / STANDARD_GRAVITY_MPS2
    yaw_err_degps = np.degrees(np.asarray(yaw_rate_radps, dtype=float) - np.asarray(yaw_rate_ref_radps, dtype=float))
    e_path = path_error_m(x_m, y_m, y_ref)
    th = thresholds
    return RunMetrics(
        J_path=normalised_square_integral(t, e_path, th.path_error_m),
        J_beta=normalised_square_integral(t, np.asarray(v_x_mps, dtype=float) * beta, th.lateral_velocity_mps),
        J_ay=normalised_square_integral(t, a_y_g, th.lateral_accel_g),
        J_drive=normalised_square_integral(t, delta_sw_rate_radps, th.steer_rate_radps),
        J_ewr=normalised_square_integral(t, yaw_err_degps, th.yaw_rate_error_degps),
        max_abs_beta_deg=math.degrees(max_abs(beta)),
        rms_beta_deg=math.degrees(rms(beta)),
        max_abs_yaw_rate_error_degps=max_abs(yaw_err_degps),
        rms_yaw_rate_error_degps=rms(yaw_err_degps),
        max_abs_yaw_rate_degps=math.degrees(max_abs(yaw_rate_radps)),
        max_abs_lateral_accel_g=max_abs(a_y_g),
        max_abs_path_error_m=max_abs(e_path),
        duration_s=float(t[-1] - t[0]) if n else 0.0,
        cone_strikes=int(cone_strikes),
        spun=bool(spun),
        completed=bool(completed),
        passed=bool(completed and not spun and cone_strikes == 0) if passed is None else bool(passed),
    )


def metrics_from_result(result, thresholds: Thresholds = Thresholds()) -> RunMetrics:
    """Metrics of an `evaluation.runner.RunResult` (plant log + controller log)."""
    log, ctl = result.log, result.controller
    n = len(log["t_s"])
    ref = np.asarray(ctl["omega_r_ref_radps"], dtype=float)[:n]
    return compute_metrics(
        t_s=log["t_s"], x_m=log["x_m"], y_m=log["y_m"], v_x_mps=log["v_x_mps"], beta_rad=log["beta_rad"],
        a_y_mps2=log["a_y_mps2"], delta_sw_rate_radps=log["delta_sw_rate_radps"],
        yaw_rate_radps=log["yaw_rate_radps"], yaw_rate_ref_radps=ref,
        y_ref=result.config.scenario.course.y_ref, cone_strikes=result.cone_strikes, spun=result.spun,
        completed=result.completed, passed=result.passed, thresholds=thresholds,
    )
