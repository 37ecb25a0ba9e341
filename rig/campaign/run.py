"""The campaign's runs: a bus fault (a fault proxy in front of one service), a process fault (a service or the bus
broker killed and restarted), a file fault (a command started on a malformed file); the services' faults are in
rig.campaign.services. Each run gets a fresh stack of its own (rig.campaign.stack) and is judged by
rig.campaign.judge; `run` runs the plan and writes the report (rig.campaign.report)."""

from __future__ import annotations

import itertools
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from controller_svc.params.store import FILE_FORMAT
from hil.core.numbers import fmt
from hil.telemetry.session import free_base_port
from rig.campaign import judge as fa
from rig.campaign.cases import CYCLES, KILL_AT, PROCESS_CYCLES, RESTARTS, Case, plan
from rig.campaign.judge import Result, judge, summarise
from rig.campaign.report import write_report
from rig.campaign.services import run_service_case
from rig.campaign.stack import Stack, own_timeline, ready, recording_valid, tracebacks
from rig.campaign.wire import run_wire_case

_FILES = itertools.count()


def run_bus_case(case: Case, mode: str, workdir: Path, *, rt: bool, seed: int = 0) -> tuple[Result, dict]:
    res = Result(case.name, mode, case.what, case.kind)
    st = Stack(workdir, mode, rt=rt)
    codec = st.codec
    log_path = workdir / f"{case.name}-{mode}.faults.jsonl"
    rec_dir = workdir / f"{case.name}-{mode}-rec"
    try:
        st.broker(st.main)
        st.broker(st.svc)
        main_obs = st.observer(st.main)
        svc_obs = st.observer(st.svc)
        ctrl_ch = st.svc if case.receiver == "controller" else st.main
        plant_ch = st.svc if case.receiver == "plant" else st.main
        faults = [a for spec in case.specs for a in ("--fault", spec)]
        st.start("proxy", ["hil_cli", "inject", *faults, "--service-channel", st.svc, "--seed", str(seed),
                           "--log", str(log_path), *st.bus_args(st.main), *(["--lockstep"] if st.lockstep else [])],
                 marker=None)
        st.start("recorder", ["hil_cli", "record", "--no-telemetry", "--out", str(rec_dir), "--flush-interval",
                              "0.2", *st.bus_args(st.main)], marker=None)
        st.start("controller", st.controller_argv(ctrl_ch), marker=None)
        for name in ("proxy", "recorder", "controller"):
            ready(st.services[name], "READY", 60)
        plant = st.start("plant", st.plant_argv(plant_ch, CYCLES), marker=None)
        res.error = st.run_out(plant, CYCLES)
        others = [st.services[n] for n in ("proxy", "recorder", "controller")]
        res.services_kept_running = all(s.alive for s in others) and plant.proc.returncode == 0
    except RuntimeError as exc:
        res.error = str(exc)
    finally:
        services = st.close()
    res.traceback = tracebacks(services)
    res.recording_valid = recording_valid(rec_dir) if rec_dir.exists() else False
    actions = [json.loads(line) for line in log_path.read_text().splitlines()] if log_path.exists() else []
    main_tl = fa.build_timeline(main_obs.frames, codec, lockstep=st.lockstep)
    recv_tl = fa.build_timeline(svc_obs.frames, codec, lockstep=st.lockstep)
    affected = sorted({a["cycle"] for a in actions})
    if case.sides and not affected and not res.error:
        res.error = "the fault altered no frame"
    onset = affected[0] if affected else case.window[0]
    clear = affected[-1] + 1 if affected else case.window[1]
    res.onset, res.clear = onset, clear
    res.sustained = fa.sustained_start(affected) is not None
    for side in ("controller", "plant"):
        s = fa.measure_side(main_tl, side, onset, clear, affected, stable=20 if st.lockstep else 10)
        res.sides[side] = fa.as_dict(s)
    summarise(res, case)
    exclude = (onset, clear + 1)
    lost = fa.lost_frames(main_tl, codec, exclude=exclude)
    lost += fa.lost_frames(recv_tl, codec, exclude=exclude, plant=case.receiver == "controller",
                           ctrl=case.receiver == "plant")
    res.lost_outside = lost
    judge(res, case)
    return res, {"main": main_tl, "actions": actions}


# ---------------------------------------------------------------------------------------------- process faults
def _kill_and_restart(case: Case, st: Stack, ctrl, plant):
    """The process fault itself; returns (controller, plant, the fault's clearing time in monotonic ns)."""
    if case.name == "kill-controller":
        ctrl.kill()
        st.services["controller-old"] = st.services.pop("controller")
        ctrl = st.start("controller", st.controller_argv(st.main))
        return ctrl, plant, time.monotonic_ns()
    if case.name == "kill-plant":
        plant.kill()
        st.services["plant-old"] = st.services.pop("plant")
        t_spawn = time.monotonic_ns()   # refined when measured: the new plant's first PLANT_STATUS
        plant = st.start("plant", st.plant_argv(st.main, PROCESS_CYCLES - KILL_AT), marker=None)
        return ctrl, plant, t_spawn
    if case.name in RESTARTS:
        broker = st.brokers.pop(st.main)
        broker.proc.kill()
        broker.proc.wait(10)
        broker.close()
        st.broker(st.main)
        return ctrl, plant, time.monotonic_ns()
    return ctrl, plant, None


def _measure_restart(res: Result, case: Case, tl: fa.Timeline, own_tl: fa.Timeline, codec, t_kill: int,
                     t_clear: int, kill_cycle: int, clear: int | None) -> None:
    """A restarted bus: without the broker the bus carries nothing, so the reaction inside the outage cannot be
    seen on it; it is judged on the services' own per-cycle records (own_timeline), the frames lost on the bus."""
    o_kill, o_clear = own_tl.cycle_at(t_kill), own_tl.cycle_at(t_clear)
    fa.judge_own_records(res, case, own_tl, o_kill + 1, max(o_clear, o_kill + 1))
    seen = sorted(tl.status_t_ns)
    back = [c for p, c in itertools.pairwise(seen) if c - p > 3 and tl.status_t_ns[c] >= t_kill]
    bus_back = back[0] if back else clear
    res.lost_outside = fa.lost_frames(tl, codec, exclude=(kill_cycle, bus_back + 1))


def _measure_kill(res: Result, case: Case, tl: fa.Timeline, codec, lockstep: bool, kill_cycle: int, onset: int,
                  clear: int) -> None:
    """A killed and restarted service, measured on the bus."""
    onset += 1   # the cycle running at the kill still got (most of) its frames
    clear = max(clear, onset)
    unanswered = {c for c in tl.status_t_ns if c >= kill_cycle and c not in tl.ctrl}
    if lockstep and unanswered:
        # A lockstep plant waits for each answer (its reply timeout; no simulated time passes), so the
        # outage is the cycles it ran without one, as seen on the bus, not the wall-clock window, which
        # the plant runs through at full speed once the new controller answers.
        onset = clear = min(unanswered)
        while clear in unanswered:
            clear += 1
    res.onset, res.clear = onset, clear
    affected = list(range(onset, clear))
    res.sustained = fa.sustained_start(affected) is not None
    for side in ("controller", "plant"):
        res.sides[side] = fa.as_dict(fa.measure_side(tl, side, onset, clear, affected,
                                                     stable=20 if lockstep else 10))
    summarise(res, case)
    res.lost_outside = fa.lost_frames(tl, codec, exclude=(min(onset, kill_cycle + 1) - 1, clear + 1))


def run_process_case(case: Case, mode: str, workdir: Path, *, rt: bool) -> tuple[Result, dict]:
    res = Result(case.name, mode, case.what, case.kind)
    st = Stack(workdir, mode, rt=rt, backend=case.backend)
    codec = st.codec
    rec_dir = workdir / f"{case.name}-{mode}-rec"
    own_dir = workdir / f"{case.name}-{mode}-own"
    t_kill = t_clear = None
    kept = True
    try:
        own = case.name in RESTARTS   # the services' own records of the outage (nothing is on the bus)
        _, ctrl, plant = st.start_loop(
            ["hil_cli", "record", "--no-telemetry", "--out", str(rec_dir), "--flush-interval", "0.2",
             *st.bus_args(st.main)],
            [*st.controller_argv(st.main), *(["--timing-out", str(own_dir)] if own else [])],
            [*st.plant_argv(st.main, PROCESS_CYCLES), *(["--out", str(own_dir)] if own else [])])
        t_kill = time.monotonic_ns()
        ctrl, plant, t_clear = _kill_and_restart(case, st, ctrl, plant)
        res.error = st.run_out(plant, PROCESS_CYCLES)
        kept = ctrl.alive and st.services["recorder"].alive and plant.proc.returncode == 0
    except RuntimeError as exc:
        res.error = str(exc)
    finally:
        services = st.close()
    res.services_kept_running = kept
    res.traceback = tracebacks([s for s in services if not s.name.endswith("-old")])
    res.recording_valid = recording_valid(rec_dir) if rec_dir.exists() else False
    tl = fa.build_timeline(st.observers[0].frames if st.observers else [], codec, lockstep=st.lockstep)
    own_tl = None
    if t_kill is not None and t_clear is not None:
        onset = kill_cycle = tl.cycle_at(t_kill)
        if case.name == "kill-plant":
            new = [c for c, t in tl.status_t_ns.items() if t >= t_clear]
            clear = min(new) if new else None
        else:
            clear = tl.cycle_at(t_clear)
        if case.name in RESTARTS and onset is not None:
            own_tl = own_timeline(own_dir)
            if own_tl is None:
                res.error = res.error or "the services' own records of the outage are missing"
            else:
                _measure_restart(res, case, tl, own_tl, codec, t_kill, t_clear, kill_cycle, clear)
        elif onset is not None and clear is not None:
            _measure_kill(res, case, tl, codec, st.lockstep, kill_cycle, onset, clear)
        else:
            res.error = res.error or "the fault's cycles could not be placed on the bus"
    judge(res, case)
    return res, {"main": own_tl if own_tl is not None else tl, "actions": []}


# ------------------------------------------------------------------------------------------------- file faults
def make_bad_files(d: Path) -> dict[str, str]:
    """The malformed files of the file cases, written into `d`; by placeholder name."""
    files = {
        "bad_json": d / "bad.json", "bad_types": d / "bad_types.json", "bad_unknown": d / "bad_unknown.json",
        "bad_huge": d / "bad_huge.json", "bad_mcap": d / "bad.mcap", "garbage": d / "garbage.mcap",
        "bad_dbc": d / "bad.dbc",
    }
    files["bad_json"].write_text("{ this is not json")
    files["bad_types"].write_text(json.dumps({"format": FILE_FORMAT,
                                              "parameters": {"smc.reaching_gain_lambda_1ps": "fast"}}))
    files["bad_unknown"].write_text(json.dumps({"format": FILE_FORMAT, "parameters": {"no.such_parameter": 1.0}}))
    with open(files["bad_huge"], "w") as f:
        f.write(json.dumps({"format": FILE_FORMAT})[:-1] + ', "parameters": {')
        f.write(",".join(f'"p{i}.x": {i}' for i in range(1_500_000)))
        f.write("}}")
    golden = Path(__file__).resolve().parents[2] / "tests" / "data" / "golden_session.mcap"
    if golden.exists():
        files["bad_mcap"].write_bytes(golden.read_bytes()[:40_000])
    else:
        files["bad_mcap"].write_bytes(b"\x89MCAP0\r\n" + os.urandom(4000))
    files["garbage"].write_bytes(os.urandom(5000))
    files["bad_dbc"].write_text('VERSION ""\n\nBO_ 256 STEER_CMD: 8 CONTROLLER\n SG_ broken : 0|8@1+ (1,0) [0|\n')
    return {k: str(v) for k, v in files.items()}


def run_file_case(case: Case, workdir: Path) -> tuple[Result, dict]:
    res = Result(case.name, "startup", case.what, case.kind)
    d = workdir / "files"
    d.mkdir(exist_ok=True)
    files = make_bad_files(d)
    argv = [a.format(**files) for a in case.argv]
    env = dict(os.environ)
    if case.name == "bad-dbc":
        env["HIL_DBC"] = files["bad_dbc"]
    tag = f"fc{os.getpid()}f{next(_FILES)}"
    if argv[0] == "controller_svc":
        argv += ["--bus", "virtual", "--channel", tag]
    try:
        p = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=120, env=env,
                           stdin=subprocess.DEVNULL)
        res.exit_code = p.returncode
        res.traceback = "Traceback" in p.stderr or "Traceback" in p.stdout
        res.message = p.stderr.strip().splitlines()[-1][:300] if p.stderr.strip() else ""
    except subprocess.TimeoutExpired:
        res.error = "did not end within 120 s"
    judge(res, case)
    return res, {}


# ------------------------------------------------------------------------------------------------- the campaign
def run_case(case: Case, mode: str, workdir: Path, *, rt: bool = True, seed: int = 0) -> tuple[Result, dict]:
    """One fault in one mode on a stack of its own: its result and what its timeline plot needs."""
    t0 = time.monotonic()
    if case.kind == "bus":
        res, extra = run_bus_case(case, mode, workdir, rt=rt, seed=seed)
    elif case.kind == "process":
        res, extra = run_process_case(case, mode, workdir, rt=rt)
    elif case.kind == "service":
        res, extra = run_service_case(case, mode, workdir, rt=rt)
    elif case.kind == "wire":
        res, extra = run_wire_case(case, mode, workdir, rt=rt, seed=seed)
    else:
        res, extra = run_file_case(case, workdir)
    res.wall_s = round(time.monotonic() - t0, 1)
    return res, extra


def run(only, mode: str, out: Path, *, seed: int = 0, rt: bool = True) -> int:
    """Every planned fault (`only` these names, in `mode`), a line per result on stderr, then the report in
    `out`; 0 when every one met its specified behaviour, else 1."""
    for name in ("hil.localbus", "hil.hubclient"):   # the observers' reconnect notices
        logging.getLogger(name).setLevel(logging.ERROR)
    console = Console(stderr=True)
    runs = plan(only, mode)
    results, extras = [], {}
    workdir = Path(tempfile.mkdtemp(prefix="hil-campaign-"))
    if os.environ.get("HIL_ZENOH_BASE_PORT") is None:
        os.environ["HIL_ZENOH_BASE_PORT"] = str(free_base_port())
    try:
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeElapsedColumn(), console=console, transient=False) as progress:
            task = progress.add_task("campaign", total=len(runs))
            for case, m in runs:
                progress.update(task, description=f"{case.name} ({m})")
                res, extra = run_case(case, m, workdir, rt=rt, seed=seed)
                results.append(res)
                extras[(case.name, m)] = extra
                progress.console.print(f"{res.name:20s} {res.mode:9s} detect {fmt(res.detect):>3s} safe "
                                       f"{fmt(res.safe):>3s} recover {fmt(res.recover):>3s} lost "
                                       f"{fmt(res.lost_outside):>3s}  {res.verdict}"
                                       + (f"  ({'; '.join(res.failures) or res.error})" if res.verdict != "met"
                                          else ""))
                progress.advance(task)
    except KeyboardInterrupt:
        console.print("hil campaign: interrupted; writing what was measured")
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    write_report(results, out, extras)
    met = sum(r.verdict == "met" for r in results)
    console.print(f"hil campaign: {met} of {len(results)} met; {out / 'campaign.md'}")
    return 0 if met == len(results) else 1
