"""The envelope preflight: the whole program rehearsed on the kinematic model before any motion.

Before the first command of every run (kinematic, MuJoCo, FRI) the program is executed from
the cell's home on the kinematic model (measured = commanded) with the run's own controller
code, fixtures, fixture schedule and supervisor, at the run's tick. The run is refused, nothing
commanded, when any tick would

- fail the QP, or not follow the target (the tip farther than the cell's
  ``target_distance_mm`` from it for ``target_distance_ticks``),
- bring a joint within :data:`JOINT_CONTACT` of its limit minus margin,
- have the fixtures hold the blade (:data:`MAX_HOLDS`) or shorten more than
  :data:`MAX_SHORTENED_SHARE` of the steps,
- put the commanded blade past any armed fixture (the bone keep-out from the first tick),
  or arm a fixture the blade is outside of.

A line end farther from the robot's first joint than its kinematic chain is long is refused
at once ("out of reach"), so is a start pose with a body inside a mesh obstacle, and so is an
obstacle within its margin of the robot's base (which never moves: checked once, here).

With obstacles (the plan's scene) the rehearsal also keeps, for each obstacle, the smallest
clearance of the arm's bodies beyond its margin, which body and when
(:class:`ClearanceWatch`): a refusal while a body is within the influence distance of an
obstacle names the body, the obstacle, the phase and the time first.

The report names the phase, the time and the reason, and gives the smallest margin of each
fixture and the headroom of each joint over the rehearsal.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..control.virtual_fixtures import ObstacleClearance
from ..drivers.kinematic import KinematicPlant
from ..engine.loop import ControlLoop, RunResult
from ..engine.step import Step
from ..model.blade import BladeState
from ..model.collision import BASE_LINK
from ..motion import ANGULAR_ACCELERATION, ANGULAR_JERK, CutProgram, Phase, path_rate_limits
from ..safety.supervisor import SupervisorLimits
from .cut import CutSetup, build_cut

#: [rad] A commanded joint this close to its limit minus margin refuses the plan.
JOINT_CONTACT = 1e-3
#: Controller holds (the fixtures blocking the target) a plan may have.
MAX_HOLDS = 0
#: Share of the steps the controller may shorten.
MAX_SHORTENED_SHARE = 0.01


def _phase_words(program: CutProgram, phase: Phase | None, t: float) -> str:
    """``"2.10 s into the approach"`` / ``"0.52 s into the cut of pass 2"`` for time ``t``."""
    if phase is None:
        return f"at t = {t:.3f} s"
    for seg in program.segments:
        if seg.t0 <= t < seg.t0 + seg.duration or seg is program.segments[-1]:
            first = next(
                s
                for s in program.segments
                if s.phase == seg.phase and s.pass_index == seg.pass_index
            )
            where = seg.phase.name.lower()
            if seg.pass_index >= 0:
                where += f" of pass {seg.pass_index + 1}"
            return f"{t - first.t0:.2f} s into the {where} (t = {t:.3f} s)"
    return f"at t = {t:.3f} s"


def _out_of_reach(setup: CutSetup) -> str:
    robot, plan = setup.robot, setup.plan
    base = robot.frame_pose(setup.cell.home, 1)[:3, 3]  # the first joint's origin
    chain = robot.reach
    for name, point in (("entry", plan.entry), ("end", plan.end)):
        distance = float(np.linalg.norm(point - base))
        if distance > chain:
            return (
                f"{name} {distance:.3f} m from the robot's first joint: out of reach (the arm "
                f"with the tool is at most {chain:.3f} m long)"
            )
    return ""


def _start_in_obstacle(setup: CutSetup) -> str:
    """The robot's fixed base within an obstacle's margin (checked once: it never moves), or a
    body inside a mesh obstacle at the cell's home (its coal distance is to the surface, so
    only this check sees it): the refusal, or ``""``."""
    for fixture in setup.controller.fixtures:
        if isinstance(fixture, ObstacleClearance):
            scene = fixture.scene
            base = scene.base_intrusion()
            if base is not None:
                k, clearance = base
                margin = scene.margins[k] * 1e3
                where = (
                    "inside it (a closed mesh)"
                    if clearance == -np.inf
                    else f"{-clearance * 1e3:.4g} mm inside its {margin:g} mm margin"
                )
                return (
                    f"the robot's base ({BASE_LINK}, fixed) is within obstacle "
                    f"{scene.obstacle_names[k]!r}: {where}, before the approach (t = 0 s): move "
                    "the obstacle or check the scene [base_in_obstacle]"
                )
            inside = scene.inside_mesh(np.asarray(setup.cell.home, dtype=float))
            if inside is not None:
                k, b = inside
                return (
                    f"at the start the {scene.body_names[b]} is inside obstacle "
                    f"{scene.obstacle_names[k]!r} (a closed mesh): move the robot clear "
                    "of it or check the scene [start_in_obstacle]"
                )
            return ""
    return ""


class ClearanceWatch:
    """Per obstacle, the smallest clearance over a rehearsal: which body, when (``on_tick``).

    Args:
        fixtures: The rehearsal controller's fixtures (its :class:`ObstacleClearance` ones are
            watched).
        start: (nq,) the joints at the start [rad]: the report's pose when no tick ran (a
            program refused at its start).
    """

    def __init__(self, fixtures: list, start: np.ndarray):
        nq = len(start)
        self.watched = [(i, f) for i, f in enumerate(fixtures) if isinstance(f, ObstacleClearance)]
        self.lowest = np.full(len(self.watched), np.inf)
        self.at = [(0.0, Phase.APPROACH, -1, np.array(start, dtype=float)) for _ in self.watched]
        self.last: tuple[float, Phase, int, np.ndarray] | None = None
        self._last_q = np.zeros(nq)

    def __call__(self, step: Step) -> None:
        self._last_q[:] = step.command
        self.last = (step.t, step.phase, step.pass_index, self._last_q)
        for j, (i, _) in enumerate(self.watched):
            margin = step.margins[i]
            if margin < self.lowest[j]:
                self.lowest[j] = margin
                q = self.at[j][3]
                q[:] = step.command
                self.at[j] = (step.t, step.phase, step.pass_index, q)

    def report(self, program: CutProgram) -> dict:
        """``{obstacle: {"mm", "body", "t_s", "when"}}``: the smallest clearance of each."""
        out = {}
        state = BladeState(self._last_q.size)
        for j, (_, fixture) in enumerate(self.watched):
            t, phase, _, q = self.at[j]
            state.q[:] = q
            body, clearance = fixture.closest(state)
            out[fixture.obstacle_name] = {
                "mm": round(clearance * 1e3, 6),
                "margin_mm": round(fixture.safety_distance * 1e3, 6),
                "body": body,
                "t_s": round(t, 6),
                "when": _phase_words(program, phase, t),
            }
        return out

    def near(self, program: CutProgram) -> str:
        """At the last tick: the body nearest an obstacle within its influence distance, in
        words (``""`` when none is)."""
        if self.last is None:
            return ""
        t, phase, _, q = self.last
        state = BladeState(q.size)
        state.q[:] = q
        worst: tuple[float, str, ObstacleClearance] | None = None
        for _, fixture in self.watched:
            body, clearance = fixture.closest(state)
            if clearance < fixture.influence and (worst is None or clearance < worst[0]):
                worst = (clearance, body, fixture)
        if worst is None:
            return ""
        clearance, body, fixture = worst
        return (
            f"the {body} is held {clearance * 1e3:.3g} mm outside the "
            f"{fixture.safety_distance * 1e3:g} mm margin of obstacle {fixture.obstacle_name!r} "
            f"{_phase_words(program, phase, t)}: "
        )


def envelope_preflight(setup: CutSetup, limits: SupervisorLimits | None = None) -> dict:
    """Rehearse ``setup``'s program on the kinematic model; judge every tick.

    Args:
        setup: The cut about to run (its controller and fixtures are not touched: the
            rehearsal builds its own from the same plan, cell, robot and backend).
        limits: Supervisor thresholds (``None``: the cell's), with :data:`JOINT_CONTACT`.

    Returns:
        JSON-able report: ``passed``, ``refusal`` (one message naming the phase, time and
        reason; ``""`` when passed), ``min_fixture_margin`` (per fixture, mm or deg),
        ``joint_headroom_deg`` (per joint), ``holds``, ``shortened``, ``ticks``,
        ``program_duration_s``, ``preflight_s`` (wall time) and ``cost_ratio`` (the two).
    """
    t0 = time.perf_counter()
    refusal = _out_of_reach(setup) or _start_in_obstacle(setup)
    report: dict = {"passed": False, "refusal": refusal}
    watch: ClearanceWatch | None = None
    result: RunResult | None = None
    program = setup.program
    if not refusal:
        ctrl = setup.controller
        rehearsal = build_cut(
            setup.plan,
            setup.cell,
            ctrl.dt,
            ctrl.backend,
            robot=setup.robot,
            blade_turned=setup.program.blade_turned,
        )
        program = rehearsal.program
        base = limits if limits is not None else SupervisorLimits.from_cell(setup.cell)
        loop = ControlLoop(
            rehearsal.robot,
            rehearsal.controller,
            KinematicPlant(setup.robot.nq),
            program,
            log=None,
            limits=dataclasses.replace(base, joint_contact=JOINT_CONTACT),
        )
        watch = ClearanceWatch(rehearsal.controller.fixtures, np.asarray(setup.cell.home))
        if watch.watched:
            loop.on_tick = watch
        result = loop.run(setup.cell.home)
        refusal = _judge(result, program, ctrl.dt)
        if refusal and watch.watched:
            refusal = watch.near(program) + refusal
    report["passed"] = not refusal
    report["refusal"] = refusal
    if result is not None:
        fixtures = rehearsal.controller.fixtures
        units = {f.name: f.unit for f in fixtures}
        report["min_fixture_margin"] = {
            name: ({"sin": round(v, 9)} if units[name] == "sin" else {"mm": round(v * 1e3, 6)})
            for name, v in result.min_margins.items()
        }
        report["joint_headroom_deg"] = [
            round(float(v), 4) for v in np.rad2deg(result.joint_headroom)
        ]
        if watch is not None and watch.watched:
            report["min_clearance"] = watch.report(program)
        report["holds"] = result.holds
        report["shortened"] = result.shortened
        report["ticks"] = result.ticks
        report["controller_tick"] = (
            f"{rehearsal.controller.tick_path} ({rehearsal.controller.tick_note}), QP solved "
            f"in {rehearsal.controller.qp_solver}"
        )
    report["program_duration_s"] = program.duration
    elapsed = time.perf_counter() - t0
    report["preflight_s"] = elapsed
    report["cost_ratio"] = elapsed / program.duration if program.duration > 0 else None
    return report


def plan_envelope(setup: CutSetup, limits: SupervisorLimits | None = None) -> dict:
    """The envelope preflight, trying the blade turned 180 deg about its axis when refused.

    The turned blade cuts the same kerf (the blade and every fixture are symmetric under the
    turn) with the wrist on its other side: a plan refused because A7 (or another joint)
    reaches its limit may be accepted that way. When only the turned program is accepted,
    ``setup.program`` is replaced by it (nothing has moved yet).

    Returns:
        The accepted rehearsal's report (or the first refusal's, with the turned one's refusal
        under ``"turned_refusal"``), with ``"blade_turned"``.
    """
    report = envelope_preflight(setup, limits)
    report["blade_turned"] = setup.program.blade_turned
    if report["passed"] or report.get("ticks") is None:  # accepted, or out of reach
        return report
    turned = CutProgram(
        setup.plan,
        setup.robot.tip_pose(setup.cell.home),
        setup.robot.tool,
        blade_turned=not setup.program.blade_turned,
    )
    first = setup.program
    setup.program = turned
    second = envelope_preflight(setup, limits)
    if second["passed"]:
        second["blade_turned"] = turned.blade_turned
        second["note"] = "cut with the blade turned 180 deg about its axis: " + report["refusal"]
        second["preflight_s"] += report["preflight_s"]
        return second
    setup.program = first
    report["turned_refusal"] = second["refusal"]
    report["preflight_s"] += second["preflight_s"]
    return report


def _judge(result: RunResult, program: CutProgram, dt: float) -> str:
    """The refusal for a rehearsal's result (``""`` when it passes)."""
    when = _phase_words(program, result.fault_phase, result.fault_time)
    if result.fault is not None:
        hint = _speed_hint(program) if result.fault_phase == Phase.CUT else ""
        return f"{result.fault_message}, {when}{hint} [{result.fault.value}]"
    if not result.completed:
        return f"the rehearsal did not reach the end of the program, {when}"
    if result.holds > MAX_HOLDS:
        first = _phase_words(
            program, _phase_at(program, result.first_hold, dt), (result.first_hold + 1) * dt
        )
        return (
            f"the fixtures would hold the blade on {result.holds} ticks (allowed {MAX_HOLDS}), "
            f"first {first}: the program leads the blade against a fixture [held]"
        )
    if result.shortened > MAX_SHORTENED_SHARE * max(result.ticks, 1):
        t = (result.first_shortened + 1) * dt
        first = _phase_words(program, _phase_at(program, result.first_shortened, dt), t)
        return (
            f"the controller would shorten {result.shortened} of {result.ticks} steps (allowed "
            f"{MAX_SHORTENED_SHARE:.0%}), first {first}: the program leads the blade along a "
            "fixture's boundary [shortened]"
        )
    return ""


def _speed_hint(program: CutProgram) -> str:
    """For a cut along a curved path: the cutting speed at which the blade's orientation turns
    within the approach's rotation limits at the path's tightest bend
    (:func:`usoctl.motion.path_rate_limits`), when the plan's is faster (``""`` otherwise): the
    speed the user fixed, and one the arm can follow."""
    plan = program.plan
    if not plan.cut_path.curved:
        return ""
    sp = plan.speeds
    limits = (sp.cutting, sp.max_acceleration, sp.max_jerk)
    angular = (program.angular_speed, ANGULAR_ACCELERATION, ANGULAR_JERK)
    speed, _, _ = path_rate_limits(
        plan.cut_path, program.tip_start, program.tip_end, limits, angular
    )
    if not speed < sp.cutting:
        return ""
    return (
        f" (at the path's tightest bend the cutting speed {sp.cutting * 1e3:.3g} mm/s turns the "
        f"blade faster than the approach's {program.angular_speed:.3g} rad/s; a cutting speed "
        f"of at most {speed * 1e3:.3g} mm/s keeps it within that)"
    )


def _phase_at(program: CutProgram, tick: int, dt: float) -> Phase:
    out = np.eye(4)
    phase, _ = program.sample((tick + 1) * dt, out)
    return phase
