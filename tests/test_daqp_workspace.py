"""DAQP's C workspace of the compiled step solves as ``daqp.Model`` does, bit for bit.

:mod:`usoctl.control.compiled.daqp_workspace` sets up DAQP's own C workspace on the QP's
buffers and calls the C functions ``daqp.Model`` calls. These tests hold the two together on
sequences of random QPs of the controller's shape (hot-started from each other's working set),
through an infeasible QP and the reset after it, and check the fallback to ``daqp.Model`` for a
DAQP whose layout is not known. Along whole cuts ``tests/test_compiled.py`` compares the ticks.
"""

from __future__ import annotations

import importlib.metadata

import daqp
import numpy as np
import pytest

from usoctl.control.backends.daqp_backend import DAQP_PRIMAL_TOL
from usoctl.control.compiled import daqp_workspace
from usoctl.control.compiled.daqp_workspace import LAYOUTS, DaqpWorkspace, workspace_for
from usoctl.control.qp import INF, QPProblem

N, ROWS = 7, 63
KNOWN = importlib.metadata.version("daqp") in LAYOUTS
needs_layout = pytest.mark.skipif(not KNOWN, reason="no struct layout for this DAQP version")


def random_qp(qp: QPProblem, rng: np.random.Generator, active: int, infeasible=False) -> None:
    """A random strictly convex QP in ``qp``'s buffers: a step box, ``active`` random rows
    (the rest zero rows with an infinite bound, as the controller's rows not armed)."""
    J = rng.normal(size=(6, N))
    qp.H[:] = J.T @ J + 1e-4 * np.eye(N)
    qp.c[:] = rng.normal(size=N) * 0.1
    qp.upper[:N] = rng.uniform(0.005, 0.02, N)
    qp.lower[:N] = -rng.uniform(0.005, 0.02, N)
    qp.G[:] = 0.0
    qp.G[:active] = rng.normal(size=(active, N))
    qp.upper[N:] = INF
    qp.upper[N : N + active] = rng.uniform(0.0, 0.01, active)  # x = 0 is feasible
    if infeasible:  # a x <= -1 and -a x <= -1 cannot both hold
        qp.G[1] = -qp.G[0]
        qp.upper[N : N + 2] = -1.0


def model_on() -> daqp.Model:
    """``daqp.Model`` set up as the compiled tick sets it up."""
    model = daqp.Model()
    flag, _ = model.setup(
        np.eye(N), np.zeros(N), np.zeros((ROWS, N)), np.full(N + ROWS, 1.0),
        np.full(N + ROWS, -1.0), np.zeros(N + ROWS, dtype=np.int32),
    )  # fmt: skip
    assert flag >= 0
    settings = model.settings
    settings["primal_tol"] = DAQP_PRIMAL_TOL
    model.settings = settings
    return model


@needs_layout
def test_the_c_workspace_solves_a_sequence_of_qps_as_daqp_model_bit_for_bit():
    rng = np.random.default_rng(7)
    ours, theirs = QPProblem(N, ROWS), QPProblem(N, ROWS)
    workspace = workspace_for(ours, DAQP_PRIMAL_TOL)
    assert workspace is not None and workspace.valid
    model = model_on()
    infeasible_seen = 0
    for k in range(400):
        infeasible = k % 97 == 50
        seed = int(rng.integers(1 << 31))
        active = int(rng.integers(0, ROWS + 1))
        for b in (ours, theirs):
            random_qp(b, np.random.default_rng(seed), active, infeasible)
        flag = workspace.solve()
        update = model.update(H=theirs.H, f=theirs.c, A=theirs.G, bupper=theirs.upper,
                              blower=theirs.lower)  # fmt: skip
        x, _, exitflag, _ = model.solve()
        expected = update if update < 0 else exitflag
        assert flag == expected, f"QP {k}"
        if flag < 1:  # both reset their working set, as the compiled tick does on a failure
            assert infeasible
            infeasible_seen += 1
            workspace.reset_working_set()
            model.update(sense=np.zeros(N + ROWS, dtype=np.int32))
            continue
        assert np.array_equal(workspace.x, x), f"QP {k}"
        assert np.all(workspace.x <= ours.upper[:N] + 1e-9)
    assert infeasible_seen == 4


@needs_layout
def test_an_infeasible_qp_fails_in_the_c_workspace_and_the_reset_recovers():
    b = QPProblem(N, ROWS)
    workspace = workspace_for(b, DAQP_PRIMAL_TOL)
    assert workspace is not None
    b.H[:] = np.eye(N)
    b.upper[:N], b.lower[:N] = 1.0, -1.0
    b.G[0, 0], b.G[1, 0] = 1.0, -1.0  # x0 <= -0.5 and x0 >= 0.5
    b.upper[N : N + 2] = -0.5
    b.upper[N + 2 :] = INF
    assert workspace.solve() == -1
    workspace.reset_working_set()
    b.upper[N : N + 2] = 0.5  # feasible: the minimum at 0
    assert workspace.solve() == 1
    np.testing.assert_allclose(workspace.x, 0.0, atol=1e-12)


def test_a_daqp_without_a_known_layout_keeps_daqp_model(monkeypatch):
    from usoctl.control.controller import StepStatus
    from usoctl.motion import Phase
    from usoctl.plan import load_plan
    from usoctl.runtime.cut import build_cut

    monkeypatch.setattr(daqp_workspace.importlib.metadata, "version", lambda name: "0.0.1")
    assert workspace_for(QPProblem(N, ROWS), DAQP_PRIMAL_TOL) is None
    setup = build_cut(load_plan())
    ctrl, robot = setup.controller, setup.robot
    assert ctrl.tick_path == "compiled" and ctrl.qp_solver == "daqp.Model"  # (in the summary)
    state, q_next, target = robot.state(setup.cell.home), np.zeros(robot.nq), np.eye(4)
    insertion = next(s for s in setup.program.segments if s.phase == Phase.INSERT)
    for k in range(int(np.ceil(insertion.t0 / ctrl.dt)) + 200):  # into the insertion
        phase, _ = setup.program.sample((k + 1) * ctrl.dt, target)
        ctrl.armed = phase >= Phase.INSERT
        assert ctrl.update(state, target, q_next) == StepStatus.OK
        robot.update(q_next, state)
    assert ctrl.armed


@needs_layout
def test_a_workspace_that_does_not_read_back_as_its_layout_is_not_used():
    # A wrong layout (the dimensions looked for elsewhere) fails the read-back check before
    # any pointer of the workspace is followed.
    b = QPProblem(N, ROWS)
    layout = LAYOUTS[importlib.metadata.version("daqp")]
    wrong = layout._replace(work_dims=layout.work_dims + 4)
    workspace = DaqpWorkspace(b, DAQP_PRIMAL_TOL, wrong)
    assert not workspace.valid
    assert not workspace.layout_holds({}, DAQP_PRIMAL_TOL)
    right = DaqpWorkspace(b, DAQP_PRIMAL_TOL, layout)
    defaults = {k: v for k, v in daqp.Model().settings.items() if isinstance(v, float)}
    assert right.valid and right.layout_holds(defaults, DAQP_PRIMAL_TOL)
    assert right.settings()["primal_tol"] == DAQP_PRIMAL_TOL
    assert not right.layout_holds(dict(defaults, dual_tol=defaults["dual_tol"] * 2), 1e-10)
