r"""DAQP's own C workspace over the controller's QP buffers, for the compiled step.

``daqp.Model`` (the Python interface's persistent workspace) costs about 9 us a tick in
``update`` and ``solve`` for a QP that DAQP's C code solves in 1-2 us: the arguments are checked
and re-wrapped on every call, and ``solve`` returns a copy of the solution and a dictionary
with a copy of the multipliers. This module sets up the same C workspace the ``Model`` does
(``allocate_daqp_settings``, ``setup_daqp_main``), on a problem struct that points at the
controller's QP buffers once and for all, so that :func:`.kernels.step` can call the two C
functions ``Model.update`` and ``Model.solve`` call, ``daqp_update_ldp`` and ``daqp_solve``,
from compiled code in the same call that builds the QP and finishes the step:

- ``daqp_update_ldp(mask, work, qp)`` with the mask ``Model.update(H, f, A, bupper, blower)``
  forms (:data:`UPDATE_ALL`: the Hessian's factor, the constraint matrix, the linear term, the
  bounds, and the constraint states taken from the workspace's own, i.e. the last working set:
  the hot start);
- ``daqp_solve(result, work)``, the solution written into :attr:`DaqpWorkspace.x`.

The same C functions on the same data: the commands are those of ``daqp.Model`` bit for bit
(``tests/test_compiled.py`` runs both along the cut). The structs' layouts are those of DAQP's
headers (``types.h``, ``api.h``) of the versions in :data:`LAYOUTS`, checked against the
installed library before use (:func:`workspace_for`): the dimensions the workspace reports,
the address of its problem, and every default setting against ``daqp.Model().settings``. With
any other DAQP version, or a failed check, the tick keeps ``daqp.Model`` (:attr:`CompiledTick.
solver` says which). The library is DAQP's Python extension module itself, whose C functions
are exported; it is loaded into the process for good with llvmlite (as MuJoCo's library is by
:mod:`usoctl.sim.plant_kernel`) so that the compiled code calls its functions by name and numba's
on-disk cache holds.
"""

from __future__ import annotations

import ctypes
import importlib.metadata
import weakref
from typing import NamedTuple

import daqp
import numpy as np

from ..qp import QPProblem
from . import kernels
from .kernels import PROBLEM, SENSE_AT, WORK, WORK_SENSE

#: ``DAQP_UPDATE_sense``: the constraint states alone (the reset after a failed solve).
UPDATE_SENSE = 16
#: Entries of :attr:`DaqpWorkspace.solver` before the problem and result structs
#: (:data:`.kernels.WORK` ... :data:`.kernels.SENSE_AT`).
HEADER = SENSE_AT + 1


class Layout(NamedTuple):
    """Sizes and offsets [bytes] of DAQP's structs in one version (from its headers)."""

    workspace: int  # sizeof(DAQPWorkspace)
    work_dims: int  # offsetof(DAQPWorkspace, n); m and ms follow (ints)
    work_sense: int  # offsetof(DAQPWorkspace, sense)
    work_settings: int  # offsetof(DAQPWorkspace, settings)
    problem: int  # sizeof(DAQPProblem): n, m, ms (ints), H, f, A, bupper, blower, sense,
    problem_pointers: int  # break_points (pointers from this offset), nh, problem_type (ints)
    result: int  # sizeof(DAQPResult): x, lam (pointers), ...
    result_exitflag: int  # offsetof(DAQPResult, exitflag)
    settings_floats: tuple[tuple[str, int], ...]  # the settings of type double and offsets


#: The layouts this module knows, by DAQP version (``gcc`` ``offsetof`` on the headers of the
#: version's source distribution).
LAYOUTS = {
    "0.11.0": Layout(
        workspace=328,
        work_dims=8,
        work_sense=64,
        work_settings=224,
        problem=80,
        problem_pointers=16,
        result=64,
        result_exitflag=32,
        settings_floats=(
            ("primal_tol", 0),
            ("dual_tol", 8),
            ("zero_tol", 16),
            ("pivot_tol", 24),
            ("progress_tol", 32),
            ("fval_bound", 48),
            ("eps_prox", 56),
            ("eta_prox", 64),
            ("rho_soft", 72),
            ("rel_subopt", 80),
            ("abs_subopt", 88),
            ("sing_tol", 96),
            ("refactor_tol", 104),
            ("time_limit", 112),
            ("w_soft", 120),
        ),
    ),
}

_library: ctypes.CDLL | None = None


def _load() -> ctypes.CDLL:
    """DAQP's extension module as a C library, loaded for compiled code too (once)."""
    global _library
    if _library is None:
        import llvmlite.binding as llvm

        llvm.load_library_permanently(daqp.__file__)
        _library = ctypes.CDLL(daqp.__file__)
        for name in ("allocate_daqp_settings", "free_daqp_workspace", "free_daqp_ldp"):
            getattr(_library, name).argtypes = [ctypes.c_void_p]
            getattr(_library, name).restype = None
        setup = _library.setup_daqp_main
        setup.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        setup.restype = ctypes.c_int
        update = _library.daqp_update_ldp
        update.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
        update.restype = ctypes.c_int
    return _library


def _free(library: ctypes.CDLL, work: np.ndarray) -> None:
    """What ``Model``'s deallocation frees (the struct itself is ``work``'s memory)."""
    library.free_daqp_workspace(work.ctypes.data)
    library.free_daqp_ldp(work.ctypes.data)


class DaqpWorkspace:
    """DAQP's C workspace set up on a QP's buffers (module docstring).

    Args:
        qp: The controller's QP: its buffers ``H`` (n, n), ``c`` (n,), ``G`` (rows, n),
            ``upper`` and ``lower`` (n + rows,), the first n simple bounds, C-contiguous
            float64, are DAQP's problem, read at every update (kept alive here).
        primal_tol: DAQP's feasibility tolerance.
        layout: The structs' layout of the installed DAQP.

    Attributes:
        solver: uint64: the entries :data:`WORK` ... :data:`SENSE_AT`, then the problem and
            the result structs (one array: one argument of :func:`.kernels.step`).
        exitflag: (1,) int32 view of the result's exit flag (of the setup, until a solve).
        x: (n,) the solution of the last solve.
        valid: The setup succeeded and the workspace reads back as the layout says (else
            nothing more is set and it must not be used).

    Raises:
        ValueError: a buffer that is not C-contiguous float64.
    """

    def __init__(self, qp: QPProblem, primal_tol: float, layout: Layout):
        arrays = (qp.H, qp.c, qp.G, qp.upper, qp.lower)
        if not all(a.dtype == np.float64 and a.flags.c_contiguous for a in arrays):
            raise ValueError("DAQP's workspace needs C-contiguous float64 QP buffers")
        n, m = qp.c.size, qp.upper.size
        self.layout, self._arrays, self._library = layout, arrays, _load()
        self.x, self._lam = np.zeros(n), np.zeros(m)
        self._zero_sense = np.zeros(m, dtype=np.int32)
        # The structs, in numpy memory (8-byte aligned, zeroed as calloc does).
        self._work = np.zeros(2 * layout.workspace // 8, dtype=np.uint64)  # (room to spare)
        problem, result = HEADER, HEADER + layout.problem // 8
        self.solver = np.zeros(result + layout.result // 8, dtype=np.uint64)
        self._problem = self.solver[problem:result]
        self._result = self.solver[result:]
        self._problem.view(np.int32)[:3] = (n, m, n)
        pointers = layout.problem_pointers // 8
        self._problem[pointers : pointers + 6] = [a.ctypes.data for a in arrays] + [
            self._zero_sense.ctypes.data
        ]
        self._sense_at = problem + pointers + 5
        self._result[:2] = (self.x.ctypes.data, self._lam.ctypes.data)
        flag = layout.result_exitflag
        self.exitflag = self._result.view(np.uint8)[flag : flag + 4].view(np.int32)
        work = self._work.ctypes.data
        self.solver[:SENSE_AT + 1] = (work, self._problem.ctypes.data, self._result.ctypes.data,
                                      0, self._sense_at)  # fmt: skip
        self.exitflag[0] = self._setup()
        #: Whether the workspace reads back as the layout says (dimensions, problem address).
        self.valid = self.exitflag[0] >= 0 and self._reads_back()
        if not self.valid:
            return
        weakref.finalize(self, _free, self._library, self._work)
        self._settings = self._word(layout.work_settings)
        self._set_setting("primal_tol", primal_tol)
        # Until the first solve Model.update gives the setup's constraint states (zeros),
        # after it the workspace's own: each solve sets the problem's pointer to them.
        self.solver[WORK_SENSE] = self._word(layout.work_sense)

    def _setup(self) -> int:
        """``allocate_daqp_settings`` and ``setup_daqp_main`` on the data the tick's
        ``daqp.Model`` is set up with (identity Hessian, zero linear term and rows, bounds
        +-1), written into the QP's buffers for the setup and their contents put back."""
        H, f, A, upper, lower = self._arrays
        saved = [a.copy() for a in self._arrays]
        H[:] = np.eye(f.size)
        f[:], A[:], upper[:], lower[:] = 0.0, 0.0, 1.0, -1.0
        work = int(self.solver[WORK])
        self._library.allocate_daqp_settings(work)
        setup_time = ctypes.c_double(0.0)
        flag = int(self._library.setup_daqp_main(
            int(self.solver[PROBLEM]), work, ctypes.byref(setup_time), 0
        ))  # fmt: skip
        for a, before in zip(self._arrays, saved, strict=True):
            a[:] = before
        if flag < 0:
            self._library.free_daqp_ldp(work)  # (setup_daqp freed its settings)
        return flag

    def _reads_back(self) -> bool:
        """The workspace's dimensions and problem address, where the layout puts them."""
        at = self.layout.work_dims
        dims = self._work.view(np.uint8)[at : at + 12].view(np.int32)
        n, m = self.x.size, self._lam.size
        return tuple(int(d) for d in dims) == (n, m, n) and self._word(0) == int(
            self.solver[PROBLEM]
        )

    def _word(self, offset: int) -> int:
        return int(self._work.view(np.uint8)[offset : offset + 8].view(np.uint64)[0])

    def _set_setting(self, name: str, value: float) -> None:
        offset = dict(self.layout.settings_floats)[name]
        ctypes.c_double.from_address(self._settings + offset).value = value

    def settings(self) -> dict[str, float]:
        """The float settings as the workspace holds them (the layout check)."""
        return {
            name: ctypes.c_double.from_address(self._settings + offset).value
            for name, offset in self.layout.settings_floats
        }

    def layout_holds(self, defaults: dict[str, float], primal_tol: float) -> bool:
        """Whether the workspace reads as the layout says: :attr:`valid`, and the float
        settings (``defaults``: ``daqp.Model().settings``, with ``primal_tol`` set)."""
        expected = dict(defaults, primal_tol=primal_tol)
        return self.valid and all(expected.get(k) == v for k, v in self.settings().items())

    def solve(self) -> int:
        """:func:`.kernels.step`'s solve (:func:`.kernels.solve_in`) on its own: the exit
        flag (that of the update when it failed)."""
        return int(kernels.solve_in(self.solver, self.exitflag))

    def reset_working_set(self) -> None:
        """All constraints inactive again (``Model.update(sense=zeros)``): a failed working
        set must not seed the next solve."""
        self.solver[self._sense_at] = self._zero_sense.ctypes.data
        self._library.daqp_update_ldp(UPDATE_SENSE, int(self.solver[WORK]),
                                      int(self.solver[PROBLEM]))  # fmt: skip
        self.solver[self._sense_at] = self.solver[WORK_SENSE]


def workspace_for(qp: QPProblem, primal_tol: float) -> DaqpWorkspace | None:
    """A checked C workspace on the QP's buffers, or ``None``: DAQP's version has no known
    layout, its setup failed, or the workspace does not read as the layout says (the caller
    then keeps ``daqp.Model``)."""
    layout = LAYOUTS.get(importlib.metadata.version("daqp"))
    if layout is None:
        return None
    defaults = {k: float(v) for k, v in daqp.Model().settings.items() if isinstance(v, float)}
    try:
        workspace = DaqpWorkspace(qp, primal_tol, layout)
    except (OSError, AttributeError, RuntimeError):  # no such library or symbol
        return None
    if not workspace.layout_holds(defaults, primal_tol):
        return None
    return workspace
