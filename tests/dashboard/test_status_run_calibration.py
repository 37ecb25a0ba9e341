"""The parameter table, status that says "now" and "since start", run control that
validates and says how a run ended.

Model level (no viser, no Zenoh): counters split into the last 10 s and since start, findings that clear, the run
verdict from the plant's state, the run fields' ranges, the parameter table's rows, symbols, units and parsing.
Dashboard level (a FakeStack over loopback Zenoh, no browser): the same through the GUI handles. The browser
scenario (``tests/dashboard/status_run_calibration_browser.py``, run in ``unshare -n``) drives it in Chromium.
"""

from __future__ import annotations

import math

import pytest

from controller_svc.params.store import ParameterStore
from dashboard.model import (
    COUNTERS,
    RECENT_S,
    SPEED_MAX_KMH,
    CounterHistory,
    DashboardModel,
    assess,
    parse_run_inputs,
    run_outcome_of,
)
from dashboard.param_table import PARAM_SYMBOLS, READ_ONLY_PARAMS, param_table_rows, parse_param_text
from hil.core.types import PlantFlags, PlantMode
from hil.telemetry import payloads as p
from tests.dashboard.dashlib import fake_dashboard, wait_for
from tests.telemetry.test_payloads_topics import _plant

LAMBDA = "smc.reaching_gain_lambda_1ps"
S = 1_000_000_000


def _health(**kw):
    base = dict(timestamp_ns=0, service="plant", window_s=1.0, cycle=1, period_mean_us=10_000.0,
                period_jitter_us=100.0, period_max_us=10_500.0, late_cycles=0, overruns=0, latency_us=500.0,
                bus_load_pct=30.0, frames_rx_per_s=800.0, frames_tx_per_s=800.0, e2e_errors=0, timeouts=0)
    base.update(kw)
    return p.Health(**base)


def _infos():
    return [p.ParamInfo(index=s.index, name=s.name, block=s.block, type=s.type, unit=s.unit, default=s.default,
                        min=s.min, max=s.max, step=s.step, description=s.description, working=s.default,
                        reference=s.default) for s in ParameterStore.specs()]


# --- A: counters over the last 10 s and since start ---------------------------------------------------------


def test_counters_split_recent_and_since_start():
    c = CounterHistory()
    c.add(_health(e2e_errors=5, late_cycles=2), 0)  # 5 before we listened: since start, not "recent"
    assert c.total("e2e_errors") == 5 and c.recent("e2e_errors", 0) == 0
    assert c.total("late_cycles") == 2 and c.recent("late_cycles", 0) == 2  # a window count: this window's
    for k in range(1, 4):
        c.add(_health(e2e_errors=5 + 3 * k, late_cycles=1), k * S)
    assert c.recent("e2e_errors", 3 * S) == 9 and c.total("e2e_errors") == 14
    assert c.recent("late_cycles", 3 * S) == 5 and c.total("late_cycles") == 5
    for k in range(4, 16):  # quiet for 12 s
        c.add(_health(e2e_errors=14), k * S)
    assert c.recent("e2e_errors", 15 * S) == 0 and c.total("e2e_errors") == 14
    assert c.recent("late_cycles", 15 * S) == 0 and c.total("late_cycles") == 5
    # The plant's E2E counters restart with each run: a drop is a restart of the counter, not a negative count.
    c.add(_health(e2e_errors=2), 16 * S)
    assert c.total("e2e_errors") == 16 and c.recent("e2e_errors", 16 * S) == 2
    # Health that stops coming: nothing new in the last 10 s.
    assert c.recent("e2e_errors", 40 * S) == 0
    assert len(c.samples) <= RECENT_S + 3  # bounded: the window and its baseline


def test_assess_flags_recent_counters_and_clears():
    m = DashboardModel()
    m.ingest_health(_health(), 0)
    m.ingest_health(_health(e2e_errors=3, timeouts=1, overruns=2, cycle=2), 1 * S)
    found = {f.what: f.level for f in assess(m, 1 * S)}
    assert found == {"plant: 3 E2E errors in the last 10 s": "error", "plant: 1 timeouts in the last 10 s": "error",
                     "plant: 2 overruns in the last 10 s": "warn"}
    for k in range(2, 13):  # the counts stay (cumulative) but nothing new comes
        m.ingest_health(_health(e2e_errors=3, timeouts=1, overruns=2, cycle=k), k * S)
    assert assess(m, 12 * S) == []
    assert m.counters["plant"].total("e2e_errors") == 3  # ... and stays on the Status tab since start
    m.ingest_health(_health(e2e_errors=3, timeouts=1, overruns=2, degraded_cycles=7, cycle=13), 13 * S)
    assert [f.what for f in assess(m, 13 * S)] == ["plant: 7 degraded cycles in the last 10 s"]


def test_every_counter_is_a_health_field():
    fields = set(p.Health.__struct_fields__)
    assert {c.field for c in COUNTERS} <= fields
    assert "overruns" in {c.field for c in COUNTERS}


# --- B: run verdicts and the run fields' ranges --------------------------------------------------------------


def test_run_outcome_from_the_plants_state():
    kind, text = run_outcome_of(_plant(progress=0.43, t_ns=12_300_000_000, plant_mode=PlantMode.FINISHED),
                                stopped=False)
    assert kind == "timed_out" and text.startswith("timed out at 43 % of the course after 12.3 s")
    kind, text = run_outcome_of(_plant(progress=1.0, cone_strikes=2, flags=int(PlantFlags.SPIN),
                                       plant_mode=PlantMode.FINISHED), stopped=False)
    assert kind == "failed" and "2 cone strikes" in text and "spun" in text
    assert run_outcome_of(_plant(progress=1.0, plant_mode=PlantMode.FINISHED), stopped=False)[0] == "finished"
    kind, text = run_outcome_of(_plant(progress=0.2, t_ns=3 * S), stopped=True)
    assert kind == "stopped" and "at 20 %" in text


def test_model_tracks_how_the_run_ended():
    m = DashboardModel()
    m.ingest_plant(_plant(t_ns=0, plant_mode=PlantMode.RUNNING), 1)
    assert m.run_outcome.kind == "running"
    m.ingest_plant(_plant(t_ns=10_000_000, progress=0.5, plant_mode=PlantMode.RUNNING), 2)
    m.ingest_plant(_plant(t_ns=10_000_000, progress=0.5, plant_mode=PlantMode.FINISHED), 3)
    assert m.run_outcome.kind == "timed_out"
    m.ingest_plant(_plant(t_ns=10_000_000, progress=0.5, plant_mode=PlantMode.FINISHED), 4)  # parked: unchanged
    assert m.run_outcome.kind == "timed_out" and m.run_outcome.receive_ns == 3
    m.ingest_plant(_plant(t_ns=0, plant_mode=PlantMode.RUNNING), 5)
    m.ingest_plant(_plant(t_ns=20_000_000, progress=0.1, plant_mode=PlantMode.IDLE), 6)
    assert m.run_outcome.kind == "stopped"
    m.ingest_event(p.Event(timestamp_ns=0, service="plant", severity=p.Severity.INFO, code="run_stop",
                           message="run 2 stopped"))
    assert m.run_event.message == "run 2 stopped"


@pytest.mark.parametrize("speed, mu, expect", [
    ("90", "0.85", (25.0, 0.85)),
    (SPEED_MAX_KMH, 1.2, (80.0, 1.2)),          # the limits themselves are accepted, exactly (80 m/s)
    ("288.5", "0.85", "out of range (0, 288] km/h"),
    (0, "0.85", "out of range (0, 288] km/h"),
    (-5, "0.85", "out of range"),
    ("fast", "0.85", "not a number"),
    ("nan", "0.85", "out of range"),
    ("90", "1.25", "road mu 1.25 out of range [0.05, 1.2]"),
    ("90", "0", "out of range [0.05, 1.2]"),
    ("90", "0.04", "out of range [0.05, 1.2]"),
])
def test_run_inputs_use_the_plants_ranges(speed, mu, expect):
    from hil.telemetry.run import check_run_request

    got = parse_run_inputs(speed, mu)
    if isinstance(expect, str):
        assert isinstance(got, str) and expect in got
        return
    assert got == pytest.approx(expect)
    req = p.RunRequest(timestamp_ns=0, action=p.RunAction.START, manoeuvre="hdlc", speed_mps=got[0], mu=got[1])
    assert check_run_request(req, {"hdlc"}) is None  # what the dashboard accepts, the plant accepts


# --- C: the parameter table ----------------------------------------------------------------------------------


def test_every_parameter_has_a_symbol_and_a_readable_name():
    names = {s.name for s in ParameterStore.specs()}
    assert names == set(PARAM_SYMBOLS), names ^ set(PARAM_SYMBOLS)
    sym = {n: PARAM_SYMBOLS[n][0] for n in names}
    assert sym[LAMBDA] == "λ" and sym["smc.switching_gain_epsilon_1ps"] == "ε"
    assert sym["smc.c_yaw_rate_weight_s_per_deg"] == "c" and sym["smc.d_sideslip_weight_per_rad"] == "d"
    assert sym["smc.boundary_layer_phi"] == "Φ" and sym["feedforward.rho1"] == "ρ₁"
    assert set(READ_ONLY_PARAMS) <= names


def test_param_table_rows_group_search_diff_and_degrees():
    infos = _infos()
    working = {i.name: i.working for i in infos}
    reference = dict(working)
    working[LAMBDA] = 12.5
    rows = param_table_rows(infos, working, reference)
    assert len(rows) == len(infos)
    blocks = [r.block for r in rows]
    assert blocks == sorted(blocks, key=blocks.index)  # grouped: each block's rows together
    lam = next(r for r in rows if r.name == LAMBDA)
    assert (lam.symbol, lam.readable, lam.unit, lam.working, lam.reference, lam.min, lam.max, lam.default) == (
        "λ", "reaching gain", "1/s", "12.5", "10", "0", "99", "10")
    assert lam.changed
    front = next(r for r in rows if r.name == "limits.front_steer_limit_rad")
    assert (front.unit, front.working, front.max) == ("deg", "30", "30")  # the store says 0.5236 rad
    tran = next(r for r in rows if r.name == "feedforward.yaw_rate_transition_radps")
    assert tran.unit == "deg/s" and float(tran.working) == pytest.approx(math.degrees(0.25), rel=1e-5)
    ts = next(r for r in rows if r.name == "smc.sample_time_s")
    assert "10 ms" in ts.read_only
    assert [r.name for r in param_table_rows(infos, working, reference, only_changed=True)] == [LAMBDA]
    assert [r.name for r in param_table_rows(infos, working, reference, search="LAMBDA")] == [LAMBDA]
    assert [r.name for r in param_table_rows(infos, working, reference, search="ε")] == [
        "smc.switching_gain_epsilon_1ps"]
    assert {r.name for r in param_table_rows(infos, working, reference, search="reaching")} == {LAMBDA}
    assert param_table_rows(infos, working, reference, search="no such thing") == []


def test_param_text_parsing_in_display_units():
    by = {i.name: i for i in _infos()}
    assert parse_param_text(" 12.5 ", by[LAMBDA]) == 12.5
    assert parse_param_text("25", by["limits.front_steer_limit_rad"]) == pytest.approx(math.radians(25))
    assert parse_param_text("1e-3", by["smc.boundary_layer_phi"]) == 0.001
    assert "not a number" in parse_param_text("abc", by[LAMBDA])
    assert "not a number" in parse_param_text("", by[LAMBDA])
    assert "not a finite number" in parse_param_text("inf", by[LAMBDA])
    assert "not a whole number" in parse_param_text("2.5", by["mpc.prediction_horizon"])
    assert parse_param_text("20", by["mpc.prediction_horizon"]) == 20


# --- the dashboard over a fake stack (no browser) ------------------------------------------------------------


@pytest.fixture(scope="module")
def stack():
    with fake_dashboard(loop_runs=False) as (fake, dash, _server):
        yield fake, dash


def test_sync_inputs_survives_a_parameter_list_arriving_meanwhile(stack):
    """A race seen before: refresh_params (a worker) iterated ``params`` while the calibration thread
    added rows. A row whose label setter adds a row reproduces it deterministically."""
    from dashboard.panels.calibration import ParamRow

    _, dash = stack
    calibration = dash.panels.calibration
    info = _infos()[0]

    class Grows:
        value = "0"

        @property
        def label(self):
            return ""

        @label.setter
        def label(self, _text):
            dash.params.setdefault("zz.added", ParamRow(info=info, handle=Grows()))

    dash.params["zz.grows"] = ParamRow(info=info, handle=Grows())
    try:
        with calibration.lock:
            w, r = dict(calibration.working), dict(calibration.reference)
            w["zz.grows"] = r["zz.grows"] = 0.0
            calibration.sync_inputs(w, r)  # RuntimeError: dictionary changed size during iteration, before the fix
    finally:
        with calibration.lock:
            dash.params.pop("zz.grows", None)
            dash.params.pop("zz.added", None)
    dash.refresh_params()


def test_calibration_refuses_bad_text_and_read_only_and_restores_the_field(stack):
    fake, dash = stack
    lam = dash.params[LAMBDA].handle
    lam.value = "abc"
    assert dash.apply_changes() is None
    assert "not a number" in dash.last_calib_error and "restored" in dash.calib_status.content
    assert lam.value == "10" and fake.store.get(LAMBDA) == 10.0
    ts = dash.params["smc.sample_time_s"].handle
    assert ts.disabled and "🔒" in ts.label
    ts.value = "0.02"
    assert dash.apply_changes() is None and "read-only" in dash.last_calib_error
    assert ts.value == "0.01" and fake.store.get("smc.sample_time_s") == 0.01
    # Degrees in, radians in the store; degrees in the table and the input.
    front = dash.params["limits.front_steer_limit_rad"].handle
    assert front.value == "30" and front.label.endswith("[deg]")
    front.value = "25"
    reply = dash.apply_changes()
    assert reply is not None and fake.store.get("limits.front_steer_limit_rad") == pytest.approx(math.radians(25))
    assert front.value == "25" and front.label.startswith("● ")
    table = dash.calib_table.content
    assert 'data-name="limits.front_steer_limit_rad" data-changed="true"' in table and 'data-working="25"' in table
    dash.calib_diff.value = True
    wait_for(lambda: 'data-rows="1"' in dash.calib_table.content, what="diff view")
    dash.calib_diff.value = False
    dash.calib_search.value = "lambda"
    wait_for(lambda: 'data-rows="1"' in dash.calib_table.content and "λ" in dash.calib_table.content,
             what="search")
    dash.calib_search.value = ""
    dash.panels.calibration.action("revert", lambda: dash.calib.revert())
    assert fake.store.get("limits.front_steer_limit_rad") == pytest.approx(math.radians(30))
    wait_for(lambda: 'data-changed="0"' in dash.calib_table.content, what="no changes after revert")


def test_wide_panel_switch_widens_the_control_panel_for_the_table(stack, monkeypatch):
    """The Calibration tab's "Wide panel" switch gives viser's control panel a width at which every column of the
    parameter table shows in full, and back (the browser scenario measures the cells at that width)."""
    import viser

    from dashboard.panels.calibration import NARROW_PANEL_PX, WIDE_PANEL_PX

    _, dash = stack
    widths = []
    monkeypatch.setattr(viser.MainPanelHandle, "set_width", lambda self, width: widths.append(width))
    wide = dash.panels.calibration.wide
    assert wide.value is False
    wide.value = True
    wide.value = False
    assert widths == [WIDE_PANEL_PX, NARROW_PANEL_PX]
    assert WIDE_PANEL_PX >= 480 and NARROW_PANEL_PX == 24 * 16  # viser's "large": 24 em


def test_run_fields_validate_and_the_reply_reports_the_mode_after(stack):
    fake, dash = stack
    dash.run_speed.value = 300.0
    assert dash.send_run("Start") is None
    assert "out of range (0, 288] km/h" in dash.last_run_reply and "not sent" in dash.run_reply.content
    dash.run_speed.value = 90.0
    dash.run_mu.value = 1.3
    assert dash.send_run("Start") is None and "road mu 1.3 out of range" in dash.last_run_reply
    dash.run_mu.value = 0.85
    if fake.mode is PlantMode.RUNNING:
        assert dash.send_run("Stop").accepted
    reply = dash.send_run("Start")
    assert reply.accepted and "plant now RUNNING" in dash.last_run_reply
    assert fake.speed_mps == pytest.approx(25.0)
    reply = dash.send_run("Stop")
    assert reply.accepted and "plant now IDLE" in dash.last_run_reply
    wait_for(lambda: dash.model.run_outcome is not None and dash.model.run_outcome.kind == "stopped",
             what="the stopped outcome")
    wait_for(lambda: 'data-kind="stopped"' in dash.run_outcome_html.content, what="stopped on the panel")
    assert "run_stop" in dash.run_outcome_html.content


def test_a_timed_out_run_says_so(stack):
    fake, dash = stack
    if fake.mode is PlantMode.RUNNING:   # the module's stack starts with a run; another test may have stopped it
        assert dash.send_run("Stop").accepted
    fake.time_budget_s = 1.0
    try:
        assert dash.send_run("Start").accepted
        wait_for(lambda: 'data-kind="timed_out"' in dash.run_outcome_html.content, what="timed out on the panel")
    finally:
        fake.time_budget_s = None
    content = dash.run_outcome_html.content
    assert "Last run: timed out at" in content
    wait_for(lambda: "timed out at" in dash.run_outcome_html.content.split("plant:", 1)[-1],
             what="the run_end event")


def test_status_counts_recent_and_since_start_and_the_warning_clears(stack):
    fake, dash = stack
    wait_for(lambda: {"plant", "controller"} <= set(dash.model.counters), what="health")
    fake.add_counts("plant", e2e_errors=4, overruns=2)
    wait_for(lambda: 'data-counter="e2e_errors"' in dash.health_html.content
             and 'data-recent="4"' in dash.health_html.content.split('data-service="plant"', 1)[1],
             what="4 E2E errors in the last 10 s")
    wait_for(lambda: "E2E errors in the last 10 s" in dash.status_html.content, what="the finding")
    assert 'data-level="error"' in dash.status_html.content
    wait_for(lambda: "E2E errors" not in dash.status_html.content, timeout_s=RECENT_S + 10, what="it clears")

    def row(counter: str) -> str:
        plant = dash.health_html.content.split('data-service="plant"', 1)[1].split('data-service=', 1)[0]
        return plant.split(f'data-counter="{counter}"', 1)[1].split("</tr>", 1)[0]

    # the health table is its own panel, rendered on its own tick: wait for it to show the same
    wait_for(lambda: 'data-recent="0"' in row("e2e_errors"), what="the health table's recent count back to 0")
    assert 'data-total="4"' in row("e2e_errors")
    assert 'data-total="2"' in row("overruns")
