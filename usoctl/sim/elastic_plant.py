r"""Elastic-joint LBR Med 14 in MuJoCo: the bench's realistic plant (issue 6).

Every joint is a motor-side angle :math:`\theta_i` coupled to the link angle :math:`q_i` by a
spring-damper (harmonic drive), modelled explicitly, not as a lag:

- **motor side**: a load-independent 2nd-order position servo (Drake's ``sim_iiwa_driver``):
  :math:`\ddot\theta = k_p (u - \theta) - 2\zeta\sqrt{k_p}\,\dot\theta`, integrated exactly
  per physics step (zero-order hold on :math:`u`);
- **link side**: the rigid MuJoCo model of the robot (the project's MJCF + the tool, tool mass
  from the bench cell) with the joint torque
  :math:`\tau_s = k(\theta - q) + d(\dot\theta - \dot q)`: the spring is MuJoCo's joint
  stiffness with its reference ``qpos_spring`` set to :math:`\theta` every step, the damping
  MuJoCo's (implicit) joint damping on :math:`\dot q` plus :math:`d\dot\theta` applied;
- **gravity**: the robot controller compensates its own gravity sag: the servo set point is
  :math:`u = q_{cmd} + k^{-1} g(q)` and the reported position is :math:`\theta - k^{-1} g(q)`
  (the motor-side encoder corrected for the modelled sag; :math:`g` updated once per FRI
  cycle), so without an external load the link sits at the command;
- **FRI**: a command takes effect ``delay_cycles`` periods after it was sent, plus a seeded
  uniform jitter; the plant reports ``measured`` (motor side, as above) and the external joint
  torques :math:`\tau_{ext} = \tau_s - (M(q)\ddot q + C(q, \dot q)\dot q + g(q))` (the
  joint torque sensors minus the robot's own rigid-body model: what FRI's estimate sees of the
  blade force, :math:`\tau_{ext} = -J^T f`; the simulated estimate is exact, up to one
  physics step of staleness: a real one is noisier);
- **cutting force**: :class:`~usoctl.sim.cutting_force.CuttingForce` on the blade tip every
  physics step, from the true tip position and its (low-passed) velocity;
- the **true stiffness** is the nominal one times a seeded factor in ``1 +- spread`` per joint;
  :meth:`ElasticPlant.true_tip` gives the link-side (true) blade tip pose.

Stability: the stiffest mode (A7 with the tool, about 4000 rad/s at 5e3 Nm/rad) stays below
the semi-implicit Euler limit 2/h at the default step h = 0.25 ms.

Speed: the physics steps of a cycle run in one compiled call
(:func:`usoctl.sim.plant_kernel.substeps`: the same steps and arithmetic, no coarser step; the
Python loop, kept for curved paths and as the reference, is about 4x slower per cycle), so
that a bench run is dominated by the controller, not by the plant (issue 14).
"""

from __future__ import annotations

import collections
import dataclasses
import math

import mujoco
import numpy as np
import scipy.linalg

from ..drivers.base import RobotDriver
from ..errors import DriverFault
from ..geometry.path import SurfacePath
from ..model.mjcf import TIP_SITE, build_model
from ..model.tool import ToolSpec
from . import plant_kernel
from .bench_cell import BenchCell
from .cutting_force import CuttingForce

#: Blade geom mass of :func:`usoctl.model.mjcf.build_model` [kg].
_BLADE_MASS = 0.005
#: Time constant of the tip-velocity low-pass feeding the cutting force [s].
VELOCITY_FILTER_S = 2e-3


def true_stiffness(bench: BenchCell, seed: int) -> np.ndarray:
    """The plant's true joint stiffness (7,) [Nm/rad]: nominal x U(1 - spread, 1 + spread)."""
    rng = np.random.default_rng([int(seed), 0x571F])
    j = bench.joints
    return j.stiffness * (1.0 + j.stiffness_spread * rng.uniform(-1.0, 1.0, j.stiffness.size))


class ElasticPlant(RobotDriver):
    """Simulated elastic-joint robot (see the module docstring).

    Args:
        bench: The bench cell (FRI timing, servo, joints, tool mass, cutting force).
        tool: The osteotome (geometry; its mass is replaced by the bench cell's).
        plan_frame: (4, 4) plan frame [m] for the cutting force (``None``: no cutting force).
        path: A curved cut's path: the cutting force acts by the depth below the local
            surface (:class:`~usoctl.sim.cutting_force.CuttingForce`).
        seed: Seed of the true stiffness, the jitter and the cutting force.
        physics_dt: Physics step [s].
        record: Keep a per-tick history (:meth:`history`).
        compiled: Run each cycle's physics steps in one compiled call
            (:mod:`usoctl.sim.plant_kernel`: the same steps, about 5x faster) when it can (no
            curved path); ``False``: the Python loop.
    """

    name = "elastic"

    def __init__(
        self,
        bench: BenchCell,
        tool: ToolSpec,
        plan_frame: np.ndarray | None = None,
        path: SurfacePath | None = None,
        seed: int = 0,
        physics_dt: float = 2.5e-4,
        record: bool = True,
        compiled: bool = True,
    ):
        self.bench = bench
        hp_mass = max(bench.tool_mass - _BLADE_MASS, 1e-3)
        self.model = build_model(bench.cell.mjcf, dataclasses.replace(tool, handpiece_mass=hp_mass))
        m = self.model
        m.opt.timestep = physics_dt
        self.h = physics_dt
        self.data = mujoco.MjData(m)
        n = m.nv
        self.n = n
        self.site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, TIP_SITE)
        self.body = int(m.site_bodyid[self.site])
        self.seed = int(seed)
        self.k = true_stiffness(bench, seed)
        self.k_nominal = bench.joints.stiffness.copy()
        self.torque_limit = bench.joints.torque_limit.copy()
        # Link inertia about each joint (home pose) -> spring damping d = 2 zeta sqrt(k I).
        d = self.data
        d.qpos[:] = bench.cell.home
        mujoco.mj_forward(m, d)
        M = np.zeros((n, n))
        mujoco.mj_fullM(m, d, M)
        self.d = 2.0 * bench.joints.damping_ratio * np.sqrt(self.k * np.diag(M))
        m.jnt_stiffness[:] = self.k
        m.dof_damping[:] = self.d
        m.jnt_limited[:] = 0  # the supervisor guards the limits; no limit constraints here
        # Exact discretisation of the motor servo (per joint, zero-order hold on u).
        kp, zeta = bench.servo.kp, bench.servo.zeta
        self.Phi = np.zeros((2 * n, 2 * n))
        self.Gam = np.zeros((2 * n, n))
        for i in range(n):
            w = math.sqrt(kp[i])
            A = np.array([[0.0, 1.0], [-kp[i], -2.0 * zeta * w]])
            B = np.array([0.0, kp[i]])
            Ad = scipy.linalg.expm(A * physics_dt)
            Bd = np.linalg.solve(A, (Ad - np.eye(2)) @ B)
            self.Phi[np.ix_([i, n + i], [i, n + i])] = Ad
            self.Gam[[i, n + i], i] = Bd
        self.period = bench.fri.period
        self.delay = bench.fri.delay_cycles * bench.fri.period
        self.jitter = bench.fri.jitter
        self._rng = np.random.default_rng([self.seed, 0x717])
        self.force_model = (
            CuttingForce(bench.cutting, plan_frame, seed, path=path)
            if plan_frame is not None
            else None
        )
        #: Constant extra force on the blade tip (3,) [N], base frame (tests, calibration).
        self.extra_force = np.zeros(3)
        self.record = record
        self.t = 0.0
        self._x = np.zeros(2 * n)  # motor [theta, theta_dot]
        self._u = np.zeros(n)
        self._active = np.zeros(n)
        self._queue: collections.deque = collections.deque()
        self._offset = np.zeros(n)
        self._force = np.zeros(3)
        self._ftot = np.zeros(3)
        self._zero3 = np.zeros(3)
        self._p_prev = np.zeros(3)
        self._v = np.zeros(3)
        self._hist: dict[str, list] = {}
        self._M = np.zeros((n, n))
        self._compiled = (
            _CompiledSteps(self) if compiled and plant_kernel.AVAILABLE and path is None else None
        )

    # -- RobotDriver -------------------------------------------------------------------------

    def start(self, q0: np.ndarray) -> np.ndarray:
        m, d = self.model, self.data
        q0 = np.asarray(q0, dtype=float)
        mujoco.mj_resetData(m, d)
        d.qpos[:] = q0
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        self.t = 0.0
        self._offset[:] = d.qfrc_bias / self.k
        self._x[: self.n] = q0 + self._offset
        self._x[self.n :] = 0.0
        m.qpos_spring[:] = self._x[: self.n]
        self._active[:] = q0
        self._queue.clear()
        self._p_prev[:] = d.site_xpos[self.site]
        self._v[:] = 0.0
        self._force[:] = 0.0
        self._hist = {k: [] for k in ("t", "tip", "rot", "q_cmd", "force", "tau_ext")}
        self._record(q0)
        return self.measured(np.zeros(self.n))

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        t_act = self.t + self.delay
        if self.jitter > 0.0:
            t_act += self._rng.uniform(-self.jitter, self.jitter)
        if self._queue:
            t_act = max(t_act, self._queue[-1][0])
        self._queue.append((max(t_act, self.t), np.array(q_cmd, dtype=float)))
        m, d, n, h = self.model, self.data, self.n, self.h
        steps = max(1, round(dt / h))
        # Gravity sag compensation of the robot controller (updated once per cycle).
        self._offset[:] = d.qfrc_bias / self.k
        x = self._x
        if self._compiled is not None:
            self._substeps_compiled(self._compiled, steps)
        else:
            self._substeps_python(steps)
        f = self._ftot
        self._force[:] = f
        mujoco.mj_kinematics(m, d)
        spring = self.k * (x[:n] - d.qpos)
        over = np.abs(spring) > self.torque_limit
        if np.any(over):
            j = int(np.argmax(over))
            raise DriverFault(
                f"joint A{j + 1} torque {spring[j]:.1f} Nm beyond its limit "
                f"{self.torque_limit[j]:.0f} Nm"
            )
        if self.record:
            self._record(q_cmd)

    def _substeps_python(self, steps: int) -> None:
        """``steps`` physics steps driven from Python (the reference loop; curved paths)."""
        m, d, n, h = self.model, self.data, self.n, self.h
        x, u, q_spring = self._x, self._u, m.qpos_spring
        site_pos = d.site_xpos[self.site]
        fm = self.force_model
        alpha = h / (VELOCITY_FILTER_S + h)
        extra = self.extra_force.any()
        gu = self.Gam @ np.add(self._active, self._offset, out=u)
        f = self._ftot
        for _ in range(steps):
            if self._queue and self._queue[0][0] <= self.t + 1e-9:
                while self._queue and self._queue[0][0] <= self.t + 1e-9:
                    self._active[:] = self._queue.popleft()[1]
                gu = self.Gam @ np.add(self._active, self._offset, out=u)
            # Motor state over this step (exact, zero-order hold on u).
            x[:] = self.Phi @ x
            x += gu
            q_spring[:] = x[:n]
            np.multiply(self.d, x[n:], out=d.qfrc_applied)
            # Cutting force from the true tip (kinematics of the previous step's end).
            p = site_pos
            self._v += alpha * ((p - self._p_prev) / h - self._v)
            self._p_prev[:] = p
            if fm is not None:
                fm.force(self.t, p, self._v, f)
            else:
                f[:] = 0.0
            if extra:
                f += self.extra_force
            if f.any():
                mujoco.mj_applyFT(m, d, f, self._zero3, p, self.body, d.qfrc_applied)
            mujoco.mj_step(m, d)
            self.t += h

    def _substeps_compiled(self, c: _CompiledSteps, steps: int) -> None:
        """The same steps in :func:`usoctl.sim.plant_kernel.substeps` (one call per command
        switch: once per cycle at a whole-cycle delay without jitter)."""
        h = self.h
        u = self._u
        if self.force_model is not None:
            c.params[plant_kernel.P_ENABLED] = 1.0 if self.force_model.enabled else 0.0
        gu = self.Gam @ np.add(self._active, self._offset, out=u)
        alpha = h / (VELOCITY_FILTER_S + h)
        while steps > 0:
            if self._queue and self._queue[0][0] <= self.t + 1e-9:
                while self._queue and self._queue[0][0] <= self.t + 1e-9:
                    self._active[:] = self._queue.popleft()[1]
                gu = self.Gam @ np.add(self._active, self._offset, out=u)
            t_act = self._queue[0][0] if self._queue else math.inf
            done, self.t = self._kernel(c, steps, t_act, gu, alpha)
            steps -= done

    def _kernel(
        self, c: _CompiledSteps, steps: int, t_act: float, gu: np.ndarray, alpha: float
    ) -> tuple[int, float]:
        """:func:`usoctl.sim.plant_kernel.substeps` on this plant's state."""
        m, d = self.model, self.data
        return plant_kernel.substeps(
            c.m_addr,
            c.d_addr,
            steps,
            self.t,
            self.h,
            t_act,
            self._x,
            self.Phi,
            gu,
            self.d,
            m.qpos_spring,
            d.qfrc_applied,
            d.site_xpos,
            self.site,
            self.body,
            self._p_prev,
            self._v,
            alpha,
            c.has_force,
            c.origin,
            c.R,
            c.params,
            c.freq,
            c.phase,
            c.density,
            self.extra_force,
            self._ftot,
            c.tmp2n,
            self._zero3,
            c.p,
        )

    def warm(self) -> None:
        """Load the compiled physics step (from numba's cache, or compile it) with no step
        taken, so that a run's first command is an ordinary tick: nothing moves."""
        if self._compiled is not None:
            gu = np.zeros_like(self._x)
            alpha = self.h / (VELOCITY_FILTER_S + self.h)
            self._kernel(self._compiled, 0, math.inf, gu, alpha)

    def measured(self, out: np.ndarray) -> np.ndarray:
        np.subtract(self._x[: self.n], self._offset, out=out)
        return out

    def external_torque(self, out: np.ndarray) -> bool:
        m, d, n = self.model, self.data, self.n
        # Measured (spring + damper) torque minus the full rigid-body model of the robot,
        # M(q) qdd + C(q, qd) qd + g(q), as FRI's estimate subtracts its dynamic model.
        mujoco.mj_fullM(m, d, self._M)
        out[:] = self.k * (self._x[:n] - d.qpos) + self.d * (self._x[n:] - d.qvel)
        out -= self._M @ d.qacc
        out -= d.qfrc_bias
        return True

    def deflecting_torque(self, out: np.ndarray) -> bool:
        # The joint torque sensors read the spring torque k (theta - q); the controller's sag
        # compensation takes k x offset of it (the reported position is theta - offset), so the
        # link is off the reported position by -(k (theta - q) - k offset) / k.
        n = self.n
        np.subtract(self._x[:n], self.data.qpos, out=out)
        out -= self._offset
        out *= self.k
        return True

    # -- bench access ------------------------------------------------------------------------

    def true_tip(self, out: np.ndarray | None = None) -> np.ndarray:
        """The link-side (true) blade tip pose (4, 4) [m], base frame."""
        out = np.eye(4) if out is None else out
        d = self.data
        out[:3, :3] = d.site_xmat[self.site].reshape(3, 3)
        out[:3, 3] = d.site_xpos[self.site]
        out[3] = (0.0, 0.0, 0.0, 1.0)
        return out

    def link_positions(self) -> np.ndarray:
        """True link-side joint angles (7,) [rad]."""
        return self.data.qpos.copy()

    def _record(self, q_cmd: np.ndarray) -> None:
        d, hist = self.data, self._hist
        hist["t"].append(self.t)
        hist["tip"].append(d.site_xpos[self.site].copy())
        hist["rot"].append(d.site_xmat[self.site].reshape(3, 3).copy())
        hist["q_cmd"].append(np.array(q_cmd, dtype=float))
        hist["force"].append(self._force.copy())

    def history(self) -> dict[str, np.ndarray]:
        """Per-tick history: ``t`` (N,) [s], ``tip`` (N, 3) [m], ``rot`` (N, 3, 3),
        ``q_cmd`` (N, 7) [rad] (the command sent at that tick), ``force`` (N, 3) [N]."""
        return {k: np.asarray(v) for k, v in self._hist.items() if k != "tau_ext"}


class _CompiledSteps:
    """What :func:`usoctl.sim.plant_kernel.substeps` needs beyond the plant's own state: the
    MuJoCo struct addresses, the cutting force's parameters and scratch buffers."""

    def __init__(self, plant: ElasticPlant):
        self.m_addr = int(plant.model._address)
        self.d_addr = int(plant.data._address)
        fm = plant.force_model
        self.has_force = fm is not None
        if fm is not None:
            self.origin, self.R = fm.origin, fm.R
            self.params = plant_kernel.force_params(fm)
            self.freq, self.phase, _ = fm.noise_terms
            self.density = fm.density_factors
        else:
            self.origin, self.R = np.zeros(3), np.eye(3)
            self.params = np.zeros(plant_kernel.N_PARAMS)
            self.freq = self.phase = np.zeros(plant_kernel.NOISE_COMPONENTS)
            self.density = np.ones(plant_kernel.PATCHES)
        self.tmp2n = np.zeros(2 * plant.n)
        self.p = np.zeros(3)
