"""The planned driver's line (manoeuvres.plan_driver_line): clearance, optimality, mirror, feasibility."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_svc.core.manoeuvres import (
    BODY_FRONT_M,
    BODY_REAR_M,
    BODY_WIDTH_M,
    Course,
    RefSegment,
    SegmentKind,
    get_scenario,
    plan_driver_line,
    with_driver_line,
)


def _body_clearance(line, cones, cone_r, front, rear, half_w, x_lo, x_hi, step=0.1):
    """Smallest distance from a cone's edge to the body rectangle (exact rotation, heading =
    atan of the line slope), over CG positions x_lo..x_hi. Written independently of the planner."""
    worst = math.inf
    n = int((x_hi - x_lo) / step)
    for k in range(n + 1):
        x = x_lo + k * step
        y = line.y(x)
        psi = math.atan2(line.y(x + 0.05) - line.y(x - 0.05), 0.1)
        c, s = math.cos(psi), math.sin(psi)
        for cx, cy in cones:
            lx = (cx - x) * c + (cy - y) * s
            if -rear - cone_r <= lx <= front + cone_r:
                ly = -(cx - x) * s + (cy - y) * c
                worst = min(worst, abs(ly) - half_w - cone_r)
    return worst


@pytest.mark.parametrize("name", ["hdlc", "iso3888_2", "slalom"])
def test_planned_line_keeps_the_body_clear_of_every_cone(name):
    course = get_scenario(name).course
    margin = 0.05
    line = plan_driver_line(course, margin_m=margin)
    clr = _body_clearance(
        line, course.cones, course.cone_radius_m, BODY_FRONT_M, BODY_REAR_M, 0.5 * BODY_WIDTH_M,
        -course.approach_m, course.end_x_m,
    )
    # The LP uses small-angle kinematics; at LDLC's ~17 deg heading that costs a few cm.
    assert clr > margin - 0.06, clr
    assert clr < margin + 0.15  # the line uses the slack: it is not simply the centre line


def test_three_gates_peak_curvature_matches_the_second_divided_difference():
    # Point-like gates (0, 0), (D, s), (2D, 0), each 2 cm wide, a tiny body and a long straight
    # approach. Any path through them has |y''| >= 2s/D^2 somewhere (second divided difference);
    # a parabola through them with a long gentle lead-in does barely more.
    d, s, half = 20.0, 2.0, 0.01
    gates = ((0.0, 0.0), (d, s), (2 * d, 0.0))
    cones = tuple(sorted((x, y + sgn * (half + 0.01)) for x, y in gates for sgn in (-1, 1)))
    ref = (
        RefSegment(kind=SegmentKind.CONSTANT, x0_m=-2000.0, x1_m=0.0),
        RefSegment(kind=SegmentKind.LINEAR, x0_m=0.0, x1_m=d, y0_m=0.0, y1_m=s),
        RefSegment(kind=SegmentKind.LINEAR, x0_m=d, x1_m=2 * d, y0_m=s, y1_m=0.0),
        RefSegment(kind=SegmentKind.CONSTANT, x0_m=2 * d, x1_m=3000.0),
    )
    course = Course(reference=ref, cones=cones, approach_m=400.0, end_x_m=2 * d + 1.0, cone_radius_m=0.0)
    line = plan_driver_line(course, margin_m=0.0, front_m=0.01, rear_m=0.01, half_width_m=0.005, tail_m=5.0)
    bound = 2.0 * s / (d * d)
    assert 0.9 * bound <= line.peak_curvature_1pm <= 1.15 * bound
    assert line.y(d) == pytest.approx(s, abs=0.03)
    assert line.y(0.0) == pytest.approx(0.0, abs=0.03)


def test_more_margin_needs_more_curvature_and_too_much_is_refused():
    course = get_scenario("hdlc").course
    k = [plan_driver_line(course, margin_m=m).peak_curvature_1pm for m in (0.0, 0.05, 0.1)]
    assert k[0] <= k[1] <= k[2]
    with pytest.raises(ValueError, match="clear of every cone"):
        plan_driver_line(course, margin_m=0.5)  # lane A leaves 0.12 m beside the body


def test_line_mirrors_and_y_ref_switches_to_it():
    course = with_driver_line(get_scenario("hdlc").course)
    mirrored = course.mirrored()
    for x in (-5.0, 10.0, 30.0, 57.5, 80.0, 100.0, 200.0):
        assert mirrored.y_ref(x) == pytest.approx(-course.y_ref(x))
        assert course.y_ref(x) == pytest.approx(course.line.y(x))
    plain = get_scenario("hdlc").course
    assert plain.line is None and plain.y_ref(57.5) == plain.y_centre(57.5)


def test_iso3888_2_at_50_kmh_on_mu_035_is_beyond_any_line():
    # Feasibility bound: the quasi-static peak lateral acceleration of the best line is v^2*kappa*.
    # Even with the whole friction circle (mu*g, no load transfer) 50 km/h would need more.
    kappa = plan_driver_line(get_scenario("iso3888_2").course, margin_m=0.0).peak_curvature_1pm
    v = 50.0 / 3.6
    assert v * v * kappa > 0.35 * 9.81 * 1.5
    hdlc = plan_driver_line(get_scenario("hdlc").course, margin_m=0.0).peak_curvature_1pm
    assert (90 / 3.6) ** 2 * hdlc < 0.85 * 9.81  # ISO 3888-1 at 90 km/h is not excluded by geometry


def test_clearance_line_buys_margin_with_bounded_extra_curvature():
    course = get_scenario("hdlc").course
    lines = [
        plan_driver_line(course, margin_m=0.0, curvature_slack=k, maximise_margin=True) for k in (0.1, 0.3, 0.5)
    ]
    margins = [ln.clearance_m for ln in lines]
    assert 0.0 < margins[0] < margins[1] < margins[2]
    # Lane A leaves (2.285 − 1.85 − 0.2) / 2 = 0.1175 m per side: no margin can exceed it.
    assert margins[2] < 0.1175
    for ln, k in zip(lines, (0.1, 0.3, 0.5), strict=True):
        y = np.asarray(ln.y_m)
        curv = np.abs(np.diff(y, 2)) / ln.step_m**2
        assert curv.max() <= (1.0 + k) * ln.peak_curvature_1pm * (1 + 1e-6) + 1e-9
        clr = _body_clearance(
            ln, course.cones, course.cone_radius_m, BODY_FRONT_M, BODY_REAR_M, 0.5 * BODY_WIDTH_M,
            -course.approach_m, course.end_x_m,
        )
        assert clr > ln.clearance_m - 0.02, (k, clr, ln.clearance_m)  # small-angle kinematics


def test_clearance_line_is_straight_where_no_gate_binds():
    # Stage 4 (least total curvature) keeps the run-up free of wander: in the 10 m before lane A the
    # line drifts by at most a few cm (the racing set-up to the right), and beyond the last gate it
    # is straight.
    course = get_scenario("hdlc").course
    ln = plan_driver_line(course, margin_m=0.0, curvature_slack=0.3, maximise_margin=True)
    run_up = [ln.y(x) for x in np.arange(-course.approach_m, 0.0, 0.5)]
    assert max(abs(v) for v in run_up) < 0.03
    assert np.all(np.diff(run_up) <= 1e-9)  # monotonic: no wiggle before the first gate
