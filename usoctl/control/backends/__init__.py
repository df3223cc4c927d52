"""QP backends of the controller, one module each, behind :class:`~.base.QPBackend`.

- ``compiled`` (:class:`.daqp_backend.CompiledBackend`): the compiled tick
  (:mod:`usoctl.control.compiled`: the QP built, solved in a persistent DAQP workspace and
  verified in numba kernels); the default.
- ``daqp`` (:mod:`.daqp_backend`): the reference tick in Python and numpy, DAQP called on the
  controller's buffers.
- ``mink`` (:mod:`.mink_backend`): the same tasks and fixtures through mink on the MJCF; the
  reference.
- ``qpsolvers`` (:mod:`.qpsolvers_backend`): any solver qpsolvers has installed (``osqp``,
  ``daqp``, ...), on the controller's QP.

The backend is chosen where the cut is built (:func:`make_backend`); the mink and qpsolvers
modules are imported only when asked for.
"""

from __future__ import annotations

from ...errors import ConfigError
from .base import QPBackend
from .daqp_backend import CompiledBackend, DaqpBackend

#: Backend names accepted by :func:`make_backend` (and ``usoctl run --backend``).
BACKENDS = ("compiled", "daqp", "mink", "qpsolvers")

__all__ = ["BACKENDS", "CompiledBackend", "DaqpBackend", "QPBackend", "make_backend"]


def make_backend(name: str = "compiled", solver: str | None = None) -> QPBackend:
    """A new backend by name.

    Args:
        name: One of :data:`BACKENDS`.
        solver: The qpsolvers solver (``name == "qpsolvers"`` only; default ``"osqp"``).

    Raises:
        ConfigError: unknown name, a solver given to a backend that takes none, or a solver
            that is not installed.
    """
    if solver is not None and name != "qpsolvers":
        raise ConfigError(f"a solver ({solver!r}) is only chosen with the 'qpsolvers' backend")
    if name == "compiled":
        return CompiledBackend()
    if name == "daqp":
        return DaqpBackend()
    if name == "mink":
        from .mink_backend import MinkBackend

        return MinkBackend()
    if name == "qpsolvers":
        from .qpsolvers_backend import QpsolversBackend

        return QpsolversBackend(solver or "osqp")
    raise ConfigError(f"unknown controller backend {name!r}; allowed: {', '.join(BACKENDS)}")
