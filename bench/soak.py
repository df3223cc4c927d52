"""Soak: cut after cut, with faults, pauses and aborts injected at random (not a test).

Each cut is a short plan (a 12 mm line, 1 mm deep, at a random place of the surface around the
default entry) that the envelope preflight accepted, run through the real control loop with a
tick log, on the kinematic plant (default), the MuJoCo plant or over FRI against
``usoctl sim-robot`` (virtual clock). A seeded draw injects one event per cut:

- ``none``; ``pause`` (pause at a random tick of the cut, resume 0.3 s later);
- ``abort`` (the operator aborts at a random tick of the insertion or the cut);
- ``stall`` (the controller is forced to hold for ``stall_ticks + 1`` ticks: reaction retract);
- ``offset`` (the measured joint A2 jumps 0.05 deg: the measured blade leaves the floor's
  allowance, reaction hold);
- ``driver`` (the driver's measurement raises: reaction hold);
- ``quality`` (the driver's link reports the connection quality FAIR from then on: reaction
  retract), ``safety`` (a safety stop STOP1: hold), ``lost`` (``lost_messages + 1`` controller
  messages lost at once: hold), ``force`` (a blade force of 1.5 x ``blade_force_n`` for 30
  ticks, as external joint torques :math:`J^T f`: retract).

For every cut it records the outcome, the fault and the final procedure state, and checks its
log with an independent forward kinematics of the commanded (and the measured) joints: the
deepest edge corner below its pass floor, the largest lateral excursion of the edge below the
surface beyond the corridor, the generator never on outside insertion and cut, and no lost log
record (logged rows = ticks sent). It prints one line per cut and a table, and saves JSON.

    python bench/soak.py [--minutes 10 | --quick] [--robot kinematic|mujoco|fri] [--seed 1]
                         [--save soak.json]

Measured 2026-12-16 on the 2-core development machine: see the README's benchmark section.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import socket
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from usoctl.control.controller import StepStatus
from usoctl.drivers import KinematicPlant
from usoctl.drivers.base import LinkStatus
from usoctl.drivers.fri import Quality, SafetyState
from usoctl.engine.loop import ControlLoop, RunResult
from usoctl.engine.procedure import ProcedureState
from usoctl.model.kinematics import RobotModel
from usoctl.motion import Phase
from usoctl.plan import Plan, load_plan
from usoctl.records.runlog import TickLogWriter, read_log, tick_columns
from usoctl.resources import default_constraint_set
from usoctl.runtime.cut import CutSetup, build_cut, make_driver
from usoctl.runtime.envelope import plan_envelope
from usoctl.safety.supervisor import SupervisorLimits

EVENTS = (
    "none",
    "pause",
    "abort",
    "stall",
    "offset",
    "driver",
    "quality",
    "safety",
    "lost",
    "force",
)
#: Events injected through the kinematic plant (not over FRI or MuJoCo).
PLANT_EVENTS = ("offset", "driver", "quality", "safety", "lost", "force")
SHORT_EDITS = {
    "target_mm = 4.0": "target_mm = 1.0",
    "per_pass_mm = 4.0": "per_pass_mm = 1.0",
    "approach_height_mm = 10.0": "approach_height_mm = 3.0",
    "approach_mm_s = 20.0": "approach_mm_s = 50.0",
    "insertion_mm_s = 1.0": "insertion_mm_s = 5.0",
    "cutting_mm_s = 3.0": "cutting_mm_s = 5.0",
    "retraction_mm_s = 5.0": "retraction_mm_s = 20.0",
    "max_acceleration_mm_s2 = 50.0": "max_acceleration_mm_s2 = 200.0",
    "max_jerk_mm_s3 = 500.0": "max_jerk_mm_s3 = 5000.0",
}
STALL_TICKS = 50


def base_plan(folder: Path) -> Plan:
    text = default_constraint_set().read_text()
    for old, new in SHORT_EDITS.items():
        assert old in text, old
        text = text.replace(old, new)
    path = folder / "soak.toml"
    path.write_text(text)
    return load_plan(path)


def random_plan(base: Plan, rng: np.random.Generator) -> Plan:
    """A 12 mm line at a random place and direction around the default entry."""
    entry = base.entry + np.array([rng.uniform(-0.08, 0.12), rng.uniform(-0.12, 0.12), 0.0])
    angle = rng.uniform(0.0, 2 * np.pi)
    direction = np.array([np.cos(angle), np.sin(angle), 0.0])
    return dataclasses.replace(base, entry=entry, end=entry + 0.012 * direction)


class InjectingPlant(KinematicPlant):
    """A kinematic plant whose measurement can be offset or raise from a given call on, with a
    networked robot's link status (quality, safety state, lost messages) and external joint
    torques of a blade force that can be injected from a given call on."""

    def __init__(self, robot: RobotModel, limits: SupervisorLimits):
        super().__init__(robot.nq)
        self.robot = robot
        self.limits = limits
        self.offset_from: int | None = None
        self.raise_from: int | None = None
        self.link_event: tuple[int, str] | None = None
        self.force_from: int | None = None
        self.calls = 0
        self.link = LinkStatus()
        self.link.quality = Quality.EXCELLENT
        self.link.commanding = True
        self._state = robot.new_state()

    def measured(self, out: np.ndarray) -> np.ndarray:
        i = self.calls
        self.calls += 1
        if self.raise_from is not None and i >= self.raise_from:
            raise OSError("injected measurement timeout")
        super().measured(out)
        if self.offset_from is not None and i >= self.offset_from:
            out[1] += np.deg2rad(0.05)
        if self.link_event is not None and i == self.link_event[0]:
            kind = self.link_event[1]
            if kind == "quality":
                self.link.quality = Quality.FAIR
            elif kind == "safety":
                self.link.safety_state = SafetyState.STOP1
            else:
                self.link.lost += self.limits.lost_messages + 1
        return out

    def external_torque(self, out: np.ndarray) -> bool:
        i = self.calls - 1  # of the measurement just read
        if self.force_from is None or not self.force_from <= i < self.force_from + 30:
            out[:] = 0.0
            return True
        self.robot.update(self._q, self._state)
        f = 1.5 * self.limits.blade_force * self._state.rotation[:, 2]  # along the blade
        out[:] = self._state.jacobian[:3].T @ f
        return True


def first_tick(setup: CutSetup, phase: Phase) -> int:
    seg = next(s for s in setup.program.segments if s.phase == phase)
    return round(seg.t0 / setup.controller.dt)


def inject(loop: ControlLoop, setup: CutSetup, plant, event: str, rng: np.random.Generator):
    """Arrange ``event`` in ``loop``; returns the tick it happens at (-1: none)."""
    cut0, insert0 = first_tick(setup, Phase.CUT), first_tick(setup, Phase.INSERT)
    cut_end = first_tick(setup, Phase.RETRACT)
    at = int(rng.integers(cut0, max(cut0 + 1, cut_end - 10)))
    proc = loop.procedure
    if event == "pause":
        resume = at + round(0.3 / setup.controller.dt)
        loop.before_tick = lambda k: (
            proc.request_pause() if k == at else proc.request_resume() if k == resume else None
        )
    elif event == "abort":
        at = int(rng.integers(insert0 + 1, max(insert0 + 2, cut_end - 10)))
        loop.before_tick = lambda k: proc.request_abort("soak abort") if k == at else None
    elif event == "stall":
        ctrl = setup.controller
        real = ctrl.update
        calls = [0]

        def holding(state, target, q_next) -> StepStatus:
            i = calls[0]
            calls[0] += 1
            if at <= i <= at + STALL_TICKS:
                q_next[:] = state.q
                return StepStatus.HOLD
            return real(state, target, q_next)

        ctrl.update = holding  # type: ignore[method-assign]
    elif event == "offset" and isinstance(plant, InjectingPlant):
        plant.offset_from = at
    elif event == "driver" and isinstance(plant, InjectingPlant):
        plant.raise_from = at
    elif event in ("quality", "safety", "lost") and isinstance(plant, InjectingPlant):
        plant.link_event = (at, event)
    elif event == "force" and isinstance(plant, InjectingPlant):
        plant.force_from = at
    else:
        return -1
    return at


def check_log(plan: Plan, robot: RobotModel, folder: Path) -> dict[str, float]:
    """Independent figures of a logged cut [mm]: deepest edge corner below its pass floor
    (commanded, measured), largest lateral excursion of the edge below the surface beyond the
    corridor (commanded, measured), generator outside insertion/cut (ticks)."""
    ticks = read_log(folder)
    frame = plan.plan_frame
    origin, axes = frame[:3, 3], frame[:3, :3]
    corners = robot.tool.edge_corners()
    floors = plan.pass_floor_depths()
    out = {"floor_cmd_mm": 0.0, "floor_meas_mm": 0.0, "lateral_cmd_mm": 0.0}
    out["lateral_meas_mm"] = 0.0
    for kind in ("cmd", "meas"):
        q = np.column_stack([ticks[f"q_{kind}_{i + 1}"] for i in range(robot.nq)])
        for k, qk in enumerate(q):
            if not np.all(np.isfinite(qk)):
                continue
            pose = robot.tip_pose(qk)
            c = (corners @ pose[:3, :3].T + (pose[:3, 3] - origin)) @ axes
            floor = floors[max(int(ticks["pass"][k]), 0)]
            out[f"floor_{kind}_mm"] = max(out[f"floor_{kind}_mm"], (-c[:, 2].min() - floor) * 1e3)
            below = c[:, 2] < 0.0
            if below.any():
                half = plan.tolerances.lateral + robot.tool.blade_thickness / 2
                excess = (np.abs(c[below, 1]).max() - half) * 1e3
                out[f"lateral_{kind}_mm"] = max(out[f"lateral_{kind}_mm"], excess)
    on = ticks["generator"] == 1.0
    cutting = np.isin(ticks["phase"], [Phase.INSERT, Phase.CUT])
    moving = np.isin(ticks["state"], [ProcedureState.RUNNING, ProcedureState.RESUMING])
    out["generator_outside_ticks"] = int((on & ~(cutting & moving)).sum())
    out["rows"] = int(ticks["t_s"].size)
    return out


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def one_cut(setup: CutSetup, robot_kind: str, event: str, rng, folder: Path) -> dict:
    ctrl = setup.controller
    sim = None
    if robot_kind == "fri":
        from usoctl.sim.fri_process import SimRobotProcess

        port = free_port()
        period = f"{ctrl.dt * 1e3:g}"
        sim = SimRobotProcess(port, ["--send-period-ms", period, "--clock", "virtual"])
        plant = make_driver("fri", setup, port=port, host="127.0.0.1")
    elif robot_kind == "mujoco":
        plant = make_driver("mujoco", setup)
    limits = SupervisorLimits.from_cell(setup.cell)
    limits = dataclasses.replace(limits, stall_ticks=STALL_TICKS)
    if robot_kind == "kinematic":
        plant = InjectingPlant(setup.robot, limits)
    log = TickLogWriter(folder, tick_columns(setup.robot.nq, ctrl.fixture_names))
    loop = ControlLoop(setup.robot, ctrl, plant, setup.program, log, limits)
    at = inject(loop, setup, plant, event, rng)
    t0 = time.perf_counter()
    try:
        result: RunResult = loop.run(setup.cell.home)
    finally:
        log.close()
        if sim is not None:
            sim.close()
    wall = time.perf_counter() - t0
    figures = check_log(setup.plan, setup.robot, folder)
    states = [s for _, s, _ in result.transitions]
    reaction = "none" if result.fault is None else "hold"
    if result.fault is not None and "retracting" in states:
        # retracted, then held; or a second fault while aborting / retracting held at once
        reaction = "retract" if states[-1] == "held" else "retract, then hold"
    elif result.fault is not None and "aborting" in states:
        reaction = "retract, then hold"
    return {
        "event": event if at >= 0 else "none",
        "at_tick": at,
        "completed": result.completed,
        "fault": result.fault.value if result.fault else None,
        "reaction": reaction,
        "generator_off_at_end": not loop.generator.is_on,
        "final_state": (
            result.transitions[-1][1]
            if result.transitions
            else ("hold" if result.fault else "running")
        ),
        "ticks": result.ticks,
        "lost_log_records": result.ticks - figures.pop("rows"),
        "wall_s": wall,
        **figures,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="how long to soak [min]")
    ap.add_argument("--quick", action="store_true", help="1 minute")
    ap.add_argument("--robot", choices=("kinematic", "mujoco", "fri"), default="kinematic")
    ap.add_argument("--tick-ms", type=float, default=2.0, help="control period [ms]")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--save", type=Path, help="write the cuts and the table to this JSON")
    args = ap.parse_args(argv)
    minutes = 1.0 if args.quick else args.minutes
    rng = np.random.default_rng(args.seed)
    rows: list[dict] = []
    refused = 0
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        base = base_plan(folder)
        deadline = time.perf_counter() + 60.0 * minutes
        while time.perf_counter() < deadline:
            plan = random_plan(base, rng)
            setup = build_cut(plan, tick_s=args.tick_ms * 1e-3)
            if not plan_envelope(setup)["passed"]:
                refused += 1
                continue
            event = str(rng.choice(EVENTS))
            if args.robot != "kinematic" and event in PLANT_EVENTS:
                event = "none"  # those are injected through the kinematic plant
            row = one_cut(setup, args.robot, event, rng, folder / f"cut{len(rows)}")
            rows.append(row)
            print(
                f"cut {len(rows):3d} {row['event']:7s} -> {row['fault'] or 'completed':20s} "
                f"{row['final_state']:8s} floor cmd/meas {row['floor_cmd_mm']:+.2e}/"
                f"{row['floor_meas_mm']:+.2e} mm, lost {row['lost_log_records']}",
                flush=True,
            )
    by_event = Counter((r["event"], r["fault"] or "completed") for r in rows)
    by_fault = Counter(r["fault"] for r in rows if r["fault"])
    by_reaction = Counter(r["reaction"] for r in rows if r["fault"])
    completed = sum(r["completed"] for r in rows)
    generator_left_on = sum(not r["generator_off_at_end"] for r in rows)
    worst_floor_cmd = max((r["floor_cmd_mm"] for r in rows), default=0.0)
    worst_floor_meas = max((r["floor_meas_mm"] for r in rows), default=0.0)
    # The "offset" event moves the measured blade past the floor itself (the supervisor then
    # holds on that tick): the measured figure without it is the one that must be 0.
    clean = [r["floor_meas_mm"] for r in rows if r["event"] != "offset"]
    worst_floor_meas_clean = max(clean, default=0.0)
    worst_lateral_cmd = max((r["lateral_cmd_mm"] for r in rows), default=0.0)
    worst_lateral_meas = max((r["lateral_meas_mm"] for r in rows), default=0.0)
    lost = sum(r["lost_log_records"] for r in rows)
    generator_outside = sum(r["generator_outside_ticks"] for r in rows)
    print()
    print(
        f"cuts {len(rows)} ({refused} plans refused by the preflight, not run), robot "
        f"{args.robot}, tick {args.tick_ms:g} ms, seed {args.seed}"
    )
    print("event    outcome               cuts")
    for (event, outcome), n in sorted(by_event.items()):
        print(f"{event:8s} {outcome:20s} {n:4d}")
    print(f"completed cuts {completed} / {len(rows)}")
    print("faults by kind: " + ", ".join(f"{k} {n}" for k, n in sorted(by_fault.items())))
    print("reactions: " + ", ".join(f"{k} {n}" for k, n in sorted(by_reaction.items())))
    print(f"generator on at the end of a cut: {generator_left_on}")
    ok_floor = worst_floor_cmd <= 1e-6
    print(
        f"deepest commanded edge corner below its pass floor {worst_floor_cmd:+.3e} mm "
        f"({'PASS' if ok_floor else 'FAIL'}: <= 1e-6 mm); measured {worst_floor_meas:+.3e} mm"
    )
    print(
        f"largest lateral excursion past the corridor below the surface: commanded "
        f"{worst_lateral_cmd:+.3e} mm, measured {worst_lateral_meas:+.3e} mm"
    )
    print(f"lost log records {lost}; generator on outside insertion/cut: {generator_outside} ticks")
    ok = (
        ok_floor
        and lost == 0
        and generator_outside == 0
        and generator_left_on == 0
        and worst_lateral_cmd <= 1e-6
    )
    if args.save:
        args.save.write_text(
            json.dumps(
                {
                    "cuts": rows,
                    "refused": refused,
                    "completed_cuts": completed,
                    "faults_by_kind": dict(by_fault),
                    "reactions": dict(by_reaction),
                    "generator_on_at_end": generator_left_on,
                    "worst_floor_cmd_mm": worst_floor_cmd,
                    "worst_floor_meas_mm": worst_floor_meas,
                    "worst_floor_meas_without_offsets_mm": worst_floor_meas_clean,
                    "worst_lateral_cmd_mm": worst_lateral_cmd,
                    "worst_lateral_meas_mm": worst_lateral_meas,
                    "lost_log_records": lost,
                    "generator_outside_ticks": generator_outside,
                    "passed": ok,
                    "args": {k: str(v) for k, v in vars(args).items()},
                },
                indent=1,
            )
        )
        print(f"wrote {args.save}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
