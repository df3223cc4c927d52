"""The compiled control tick: the reference tick's maths in numba kernels (issue: fast tick).

- :mod:`.layout`: the controller's fixtures as flat row tables (:class:`KernelLayout`).
- :mod:`.kernels`: the compiled step (build, DAQP's solve, finish) and check, the SE(3) log.
- :mod:`.daqp_workspace`: DAQP's C workspace over the QP's buffers, called from the step.
- :mod:`.tick`: :class:`CompiledTick`, the buffers, the DAQP workspace and the calls.
- :mod:`.minima`: each fixture's smallest margin, compiled (the supervisor's check).
"""

from __future__ import annotations

from .layout import KernelLayout, KernelUnsupported
from .minima import CompiledMinima, fixture_minima
from .tick import CompiledTick

__all__ = [
    "CompiledMinima",
    "CompiledTick",
    "KernelLayout",
    "KernelUnsupported",
    "fixture_minima",
]
