"""The status banner of fixed height over the tabs (they never move): what is wrong now, where counters count the
last 10 s (``dashboard.model.RECENT_S``), so a finding clears when its condition does; and the Status tab: the bus
load (measured by the broker of a timed local bus where one answers, else the services' worst-case figure from
their frame counts), per service its CAN node (error-active, error-passive or bus-off, with TEC and REC), every
counter over the last 10 s and since start, the loop's figures, and the latest events."""

from __future__ import annotations

import html
from collections.abc import Callable
from pathlib import PurePath

from dashboard.model import CAN_STATES, COUNTERS, RECENT_S, PageLag, assess
from dashboard.panels import COLOURS, REPLAY_COLOUR, PanelContext
from hil.core.numbers import fmt
from hil.telemetry import payloads as p

LINE_EM = 1.4
BANNER_LINES = 3  # findings the status banner shows; its height is fixed for them
ONE_LINE = "white-space:nowrap;overflow:hidden;text-overflow:ellipsis"


def _sev_colour(sev: p.Severity) -> str:
    return COLOURS["error"] if sev >= p.Severity.ERROR else COLOURS["warn"] if sev >= p.Severity.WARNING else "#333"


class StatusPanel:
    """The banner, in the GUI container it is created in; ``build_tab`` adds the Status tab's content."""

    def __init__(self, ctx: PanelContext, *, page_lag: PageLag, push_hz: Callable[[], float]) -> None:
        self.ctx = ctx
        self.model = ctx.model
        self.page_lag = page_lag
        self.push_hz = push_hz
        self.banner = ctx.server.gui.add_html(self.banner_html(ctx.clock.monotonic_ns()))
        self.health = None
        self.events = None

    def build_tab(self) -> None:
        gui = self.ctx.server.gui
        self.health = gui.add_html("<i>no health yet</i>")
        self.events = gui.add_html("")

    def update(self) -> None:
        now = self.ctx.clock.monotonic_ns()
        self.banner.content = self.banner_html(now)
        if self.model.health:
            self.health.content = self.health_html(now)
        if self.model.events:
            ev = list(self.model.events)[-8:][::-1]
            self.events.content = "<div style='font-size:0.75em'>" + "".join(
                f"<div style='color:{_sev_colour(e.severity)}'>[{e.service}] {e.severity.name}: "
                f"{html.escape(e.message)}</div>" for e in ev) + "</div>"

    def _findings_html(self, now: int) -> tuple[str, int, str]:
        """(worst level, number of findings, the banner's upper lines)."""
        findings = assess(self.model, now)
        if not findings and self.model.plant is None and not self.model.health:
            return "waiting", 0, f'<div style="color:#555;{ONE_LINE}">waiting for telemetry...</div>'
        if not findings:
            return "ok", 0, f'<div style="color:{COLOURS["ok"]};{ONE_LINE}">● all nominal</div>'
        # BANNER_LINES lines in all: when more are wrong, the last line says how many more.
        shown = findings if len(findings) <= BANNER_LINES else findings[:BANNER_LINES - 1]
        more = len(findings) - len(shown)
        head = "".join(f'<div class="hil-finding" data-level="{f.level}" style="color:{COLOURS[f.level]};'
                       f'{ONE_LINE}">⚠ {html.escape(f.what)}</div>' for f in shown)
        if more:
            head += f'<div style="color:#555;{ONE_LINE}">… and {more} more on the Status tab</div>'
        return findings[0].level, len(findings), head

    def _where_html(self, now: int, page: float | None) -> str:
        """The banner's lower three lines: a replay's note, where the run is, the controller, the lags."""
        st, ctrl = self.model.plant, self.model.ctrl
        parts = []
        rp = self.model.replay(now)
        if rp is not None:
            parts.append(f'<b style="color:{REPLAY_COLOUR}">REPLAY of {html.escape(PurePath(rp.path).name)}: '
                         "not live</b>")
        if st is not None:
            parts.append(f"{html.escape(st.scenario or st.manoeuvre.name)} · {st.plant_mode.name} · "
                         f"v {st.v_x_mps * 3.6:.0f} km/h · progress {st.progress * 100:.0f} % · "
                         f"cones {st.cone_strikes}")
        if ctrl is not None:
            parts.append(f"controller {ctrl.mode.name} · {ctrl.strategy.name} · params v{ctrl.param_version}")
        lag50, lag95 = self.model.lag.percentile_ms(50), self.model.lag.percentile_ms(95)
        page_text = "–" if page is None else f"{page * 1000:.0f} ms"
        parts.append(f"telemetry lag p50 {lag50:.1f} ms, p95 {lag95:.1f} ms · page lag {page_text} · "
                     f"push {self.push_hz():.1f} Hz")
        if len(parts) > 3:  # three lines: the replay note stays first, the last two share a line
            parts = [*parts[:2], " · ".join(parts[2:])]
        return "".join(f'<div style="{ONE_LINE}">{x}</div>' for x in parts)

    def banner_html(self, now: int) -> str:
        """The banner over the tabs: a fixed height whatever it says (the tabs never move when warnings come
        and go); the worst BANNER_LINES findings, then where the run is."""
        worst, count, head = self._findings_html(now)
        page = self.page_lag.slowest_s(now)
        info = self._where_html(now, page)
        st = self.model.plant
        # For a test's (or a curious user's) look from the page: when this was pushed and when the newest plant
        # state in it was published, both in wall-clock ms (the page's Date.now()).
        wall_off_ns = self.ctx.clock.time_ns() - now
        pub_ms = "" if st is None else f"{(st.timestamp_ns + wall_off_ns) / 1e6:.1f}"
        return (f'<div id="hil-status" data-level="{worst}" data-findings="{count}" '
                f'data-push-ms="{(now + wall_off_ns) / 1e6:.1f}" data-pub-ms="{pub_ms}" '
                f'data-page-lag-ms="{"" if page is None else f"{page * 1000:.0f}"}" '
                f'data-push-hz="{self.push_hz():.2f}" '
                f'style="border-left:6px solid {COLOURS.get(worst, "#adb5bd")};padding-left:6px;font-size:0.85em;'
                f'line-height:{LINE_EM}em;height:{(BANNER_LINES + 3) * LINE_EM:.2f}em;overflow:hidden;'
                f'box-sizing:content-box">'
                f'<div style="height:{BANNER_LINES * LINE_EM:.2f}em;overflow:hidden">{head}</div>'
                f'<div style="height:{3 * LINE_EM:.2f}em;overflow:hidden">{info}</div></div>')

    def bus_html(self, now: int) -> str:
        """The bus's load: the broker's measurement where a timed broker answers, else the highest of the
        services' own figures (their frames x 135 bits, the worst case: hil.telemetry.health.bus_load_pct)."""
        bus = self.model.bus(now)
        if bus is not None:
            colour = COLOURS["warn"] if bus.load_pct > 70.0 else "inherit"
            return (f'<div id="hil-bus" data-source="broker" data-load-pct="{bus.load_pct:.3f}" '
                    f'style="color:{colour}"><b>bus</b> {html.escape(bus.channel)}: load {bus.load_pct:.1f} % over '
                    f"the last {bus.window_ns / 1e9:.1f} s ({bus.window_bits} bits at {bus.bitrate_bps / 1000:g} "
                    f"kbit/s, measured by the broker; busy {bus.busy_pct:.1f} %) · error frames {bus.error_frames}"
                    "</div>")
        loads = [(h.bus_load_pct, s) for s, (h, _) in self.model.health.items() if h.bus_load_pct == h.bus_load_pct]
        if not loads:
            return '<div id="hil-bus" data-source="none"><b>bus</b>: load not measured</div>'
        pct, service = max(loads)
        return (f'<div id="hil-bus" data-source="health" data-load-pct="{pct:.3f}"><b>bus</b>: load {pct:.1f} % '
                f"(worst case from the {html.escape(service)}'s frame count; no timed broker answers)</div>")

    @staticmethod
    def can_html(h: p.Health) -> str:
        """A service's CAN node from its Health: state, TEC and REC ("" : its bus keeps no node state)."""
        if not h.can_state:
            return '<div class="hil-can" data-can-state="">CAN node: not reported by its bus</div>'
        level, words = CAN_STATES.get(h.can_state, ("warn", h.can_state))
        colour = "inherit" if level == "ok" else COLOURS[level]
        return (f'<div class="hil-can" data-can-state="{html.escape(h.can_state)}" data-tec="{h.can_tec}" '
                f'data-rec="{h.can_rec}" style="color:{colour}">CAN node: {html.escape(words)} · TEC {h.can_tec} · '
                f"REC {h.can_rec}</div>")

    def health_html(self, now: int) -> str:
        """Per service: the loop's figures of the last 1 s window, then every counter over the last 10 s and
        since start (health counts are cumulative since the service started; the 10 s deltas come from the
        model). Three narrow columns: the table fits the panel."""
        blocks = []
        for service, (h, rx) in sorted(self.model.health.items()):
            age = (now - rx) / 1e9
            counters = self.model.counters.get(service)
            rows = []
            for c in COUNTERS:
                recent = counters.recent(c.field, now) if counters else 0
                total = counters.total(c.field) if counters else 0
                colour = COLOURS[c.level] if (c.level and recent) else "inherit"
                rows.append(f'<tr data-counter="{c.field}" style="color:{colour}"><td>{html.escape(c.label)}</td>'
                            f'<td data-recent="{recent}" style="text-align:right">{recent}</td>'
                            f'<td data-total="{total}" style="text-align:right">{total}</td></tr>')
            loop = (f"period {h.period_mean_us / 1000:.2f} ms · jitter {h.period_jitter_us / 1000:.2f} ms · "
                    f"latency {fmt(h.latency_us / 1000, 1)} ms · bus {fmt(h.bus_load_pct, 1)} % · "
                    f"rx/tx {fmt(h.frames_rx_per_s, 0)}/{fmt(h.frames_tx_per_s, 0)} fps · "
                    f"health {age:.1f} s ago")
            blocks.append(
                f'<div class="hil-health" data-service="{html.escape(service)}" style="margin-bottom:0.5em">'
                f'<b>{html.escape(service)}</b> <span style="color:#555">(last {h.window_s:.0f} s window: '
                f'{loop})</span>' + self.can_html(h) +
                '<table style="width:100%;table-layout:fixed;border-collapse:collapse">'
                '<colgroup><col style="width:56%"><col style="width:22%"><col style="width:22%"></colgroup>'
                f'<tr><th style="text-align:left">counter</th><th style="text-align:right">last {RECENT_S:.0f} s</th>'
                '<th style="text-align:right">since start</th></tr>' + "".join(rows) + "</table></div>")
        return ('<div id="hil-health" style="font-size:0.75em;max-width:100%;overflow-wrap:anywhere">'
                + self.bus_html(now) + "".join(blocks) + "</div>")


__all__ = ["StatusPanel"]
