r"""The elastic plant's physics substeps as one compiled loop (numba + MuJoCo's C API).

:meth:`usoctl.sim.elastic_plant.ElasticPlant.command` advances the plant by one FRI cycle: 20
physics steps of 0.25 ms at the default 5 ms period, each one the motor servo's exact update,
the spring reference and damper torque, the cutting force from the true tip and one
``mj_step``. Driven from Python, the per-step overhead of those few small calls was about 60 %
of a bench run's time (profile of one case, issue 14); :func:`substeps` runs the same steps,
in the same order and with the same arithmetic, in one call:

- motor: :math:`x \leftarrow \Phi x + \Gamma u` (the plant's exact zero-order-hold matrices);
- link: MuJoCo's joint spring reference ``qpos_spring`` :math:`= \theta`, the applied torque
  :math:`d\,\dot\theta` plus :math:`J^T f` of the cutting force (``mj_applyFT``);
- cutting force (:class:`~usoctl.sim.cutting_force.CuttingForce`, the plane of the plan frame):
  :math:`F = g\,\frac{d}{d_0}(\frac{s}{s_0})^a\,\rho(x)\,k(t)\,(1 + \sigma n(t))`, clipped at
  0, :math:`\mathbf f = -F\,v/|v| + rF\hat z`, on the low-passed tip velocity
  :math:`v \leftarrow v + \alpha((p - p_{prev})/h - v)`;
- ``mj_step`` through MuJoCo's C library (loaded into the process with llvmlite, its functions
  called by name), on the very ``mjModel``/``mjData`` of the Python bindings (their
  ``_address``); the numpy arrays passed in are views of those
  structs' buffers, so Python sees every step's result.

The loop stops early, before the step at which the next queued command becomes active
(time :math:`t_{act} \le t + 10^{-9}`), and returns the steps done: the caller switches the
command and calls again. A curved path's force (its closest-point query) is not compiled: the
plant keeps its Python loop for it. ``tests/test_sim_elastic.py`` holds the compiled and the
Python loop to the same trajectory.

All compiled functions of the plant live in this one module (numba's on-disk cache of a
function is invalidated only by a change of its own file); MuJoCo's functions are external
symbols, not ``ctypes`` addresses, so that the cache holds (compiling takes about 1.3 s).
"""

from __future__ import annotations

import glob
import math
import os

import llvmlite.binding as llvm
import mujoco
import numpy as np
from numba import njit, types

#: Constants of :class:`~usoctl.sim.cutting_force.CuttingForce` (kept in step with it; the
#: test compares the two).
NOISE_COMPONENTS = 24
PATCHES = 512

# Force-parameter vector layout (float64) of :func:`substeps`.
P_GAIN, P_REF_DEPTH, P_REF_SPEED, P_EXPONENT, P_NORMAL_RATIO = 0, 1, 2, 3, 4
P_NOISE, P_NOISE_SCALE, P_DENSITY_AMP, P_PATCH = 5, 6, 7, 8
P_SPIKE_RATE, P_SPIKE_DURATION, P_SPIKE_GAIN, P_SPIKE_PHASE, P_ENABLED = 9, 10, 11, 12, 13
N_PARAMS = 14


def _load_mujoco_c() -> bool:
    """Load MuJoCo's shared library of the installed bindings into the process for good, so that
    compiled code can call its functions by name; ``False``: not found (no compiled loop)."""
    folder = os.path.dirname(mujoco.__file__)
    names = sorted(glob.glob(os.path.join(folder, "libmujoco*.so*"))) + sorted(
        glob.glob(os.path.join(folder, "libmujoco*.dylib"))
    )
    for name in names:
        try:
            llvm.load_library_permanently(name)
        except RuntimeError:
            continue
        return True
    return False


AVAILABLE = _load_mujoco_c()
# MuJoCo's C functions by symbol name (resolved when the compiled code is linked, so that the
# compiled loop can be cached on disk), pointers passed as 64-bit integers (the same ABI on the
# 64-bit platforms numba runs on):
# void mj_step(const mjModel* m, mjData* d);
_mj_step = types.ExternalFunction("mj_step", types.void(types.uint64, types.uint64))
# void mj_applyFT(const mjModel* m, mjData* d, const mjtNum force[3], const mjtNum torque[3],
#                 const mjtNum point[3], int body, mjtNum* qfrc_target);
_mj_apply_ft = types.ExternalFunction(
    "mj_applyFT",
    types.void(
        types.uint64,
        types.uint64,
        types.uint64,
        types.uint64,
        types.uint64,
        types.int32,
        types.uint64,
    ),
)


def force_params(force_model) -> np.ndarray:
    """The (N_PARAMS,) parameter vector of a plane :class:`CuttingForce` (SI units)."""
    s = force_model.spec
    p = np.zeros(N_PARAMS)
    p[P_GAIN], p[P_REF_DEPTH], p[P_REF_SPEED] = s.gain, s.ref_depth, s.ref_speed
    p[P_EXPONENT], p[P_NORMAL_RATIO] = s.speed_exponent, s.normal_ratio
    p[P_NOISE], p[P_NOISE_SCALE] = s.noise, force_model.noise_terms[2]
    p[P_DENSITY_AMP], p[P_PATCH] = s.density_amplitude, s.density_patch
    p[P_SPIKE_RATE], p[P_SPIKE_DURATION] = s.spike_rate, s.spike_duration
    p[P_SPIKE_GAIN], p[P_SPIKE_PHASE] = s.spike_gain, force_model.spike_phase
    p[P_ENABLED] = 1.0 if force_model.enabled else 0.0
    return p


if AVAILABLE:

    @njit(cache=True, nogil=True)
    def _cutting_force(t, p, v, origin, R, params, freq, phase, density, out):  # pragma: no cover
        """:meth:`CuttingForce.force` on the plan frame's plane, into out (3,) [N]."""
        out[:] = 0.0
        if params[P_ENABLED] == 0.0:
            return
        rel0 = 0.0
        rel2 = 0.0
        for i in range(3):
            dp = p[i] - origin[i]
            rel0 += R[i, 0] * dp
            rel2 += R[i, 2] * dp
        depth = -rel2
        if depth <= 0.0:
            return
        speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        gain = params[P_GAIN]
        if speed <= 0.0 or gain == 0.0:
            return
        f = (
            gain
            * (depth / params[P_REF_DEPTH])
            * (speed / params[P_REF_SPEED]) ** params[P_EXPONENT]
        )
        dens = 1.0
        if params[P_DENSITY_AMP] != 0.0:
            j = math.floor(rel0 / params[P_PATCH]) % PATCHES
            dens = density[j]
        spike = 1.0
        rate, dur = params[P_SPIKE_RATE], params[P_SPIKE_DURATION]
        if rate > 0.0 and dur > 0.0:
            frac = (t * rate + params[P_SPIKE_PHASE]) % 1.0
            if frac < dur * rate:
                spike = params[P_SPIKE_GAIN]
        factor = dens * spike
        if params[P_NOISE] > 0.0:
            acc = 0.0
            for k in range(freq.size):
                acc += math.cos(freq[k] * t + phase[k])
            factor *= 1.0 + params[P_NOISE] * (params[P_NOISE_SCALE] * acc)
        f = f * max(factor, 0.0)
        if f == 0.0:
            return
        a = -f / speed
        b = params[P_NORMAL_RATIO] * f
        for i in range(3):
            out[i] = a * v[i] + b * R[i, 2]

    @njit(cache=True, nogil=True)
    def _apply_tip_force(m_addr, d_addr, f, zero3, p, body, qfrc_applied):  # pragma: no cover
        """Add :math:`J^T f` of the force ``f`` (3,) [N] at the tip ``p`` (3,) [m] on ``body``
        to ``qfrc_applied`` [Nm] (``mj_applyFT``, no torque: ``zero3``); nothing when f = 0."""
        if f[0] != 0.0 or f[1] != 0.0 or f[2] != 0.0:
            _mj_apply_ft(
                m_addr,
                d_addr,
                f.ctypes.data,
                zero3.ctypes.data,
                p.ctypes.data,
                body,
                qfrc_applied.ctypes.data,
            )

    @njit(cache=True, nogil=True)
    def substeps(  # pragma: no cover - compiled
        m_addr,
        d_addr,
        steps,
        t,
        h,
        t_act,
        x,
        phi,
        gu,
        damping,
        qpos_spring,
        qfrc_applied,
        site_xpos,
        site,
        body,
        p_prev,
        v,
        alpha,
        has_force,
        origin,
        R,
        params,
        freq,
        phase,
        density,
        extra,
        f,
        tmp2n,
        zero3,
        p,
    ):
        """Up to ``steps`` physics steps; stops before the step at which ``t_act`` is due.

        Returns:
            (steps done, the time after them [s]); ``x``, ``p_prev``, ``v``, ``f`` and the
            MuJoCo state are updated in place.
        """
        n = damping.size
        nx = x.size
        has_extra = extra[0] != 0.0 or extra[1] != 0.0 or extra[2] != 0.0
        done = 0
        for _ in range(steps):
            if t_act <= t + 1e-9:
                break
            # Motor state over this step (exact, zero-order hold on u).
            for i in range(nx):
                acc = 0.0
                for j in range(nx):
                    acc += phi[i, j] * x[j]
                tmp2n[i] = acc
            for i in range(nx):
                x[i] = tmp2n[i] + gu[i]
            for i in range(n):
                qpos_spring[i] = x[i]
                qfrc_applied[i] = damping[i] * x[n + i]
            # Cutting force from the true tip (kinematics of the previous step's end).
            for i in range(3):
                p[i] = site_xpos[site, i]
                v[i] += alpha * ((p[i] - p_prev[i]) / h - v[i])
                p_prev[i] = p[i]
            if has_force:
                _cutting_force(t, p, v, origin, R, params, freq, phase, density, f)
            else:
                f[:] = 0.0
            if has_extra:
                for i in range(3):
                    f[i] += extra[i]
            _apply_tip_force(m_addr, d_addr, f, zero3, p, body, qfrc_applied)
            _mj_step(m_addr, d_addr)
            t += h
            done += 1
        return done, t
