"""Real-time scheduling of the calling thread: SCHED_FIFO priority and CPU affinity.

Both are asked for, never required: on Linux a process needs ``CAP_SYS_NICE`` (root, or
``ulimit -r`` / ``/etc/security/limits.conf`` ``rtprio``) for SCHED_FIFO; CPU affinity is
allowed to any process but only to CPUs of its cpuset. When the OS refuses, the thread keeps
its normal priority and CPUs, and :attr:`RealtimeGrant.notes` says what was refused and why;
the FRI timing preflight then measures whether the PC answers in time anyway.

A grant is undone with :meth:`RealtimeGrant.restore` (the loop restores the scheduling it
found when the run ends).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field


@dataclass
class RealtimeGrant:
    """What :func:`request_realtime` obtained, and how to undo it.

    Attributes:
        priority: SCHED_FIFO priority granted (0: none asked or refused).
        cpus: CPUs the thread is pinned to (empty: none asked or refused).
        notes: One line per request: granted, or refused with the OS's reason.
    """

    priority: int = 0
    cpus: tuple[int, ...] = ()
    notes: list[str] = field(default_factory=list)
    _old_scheduler: tuple | None = None
    _old_cpus: set[int] | None = None

    def restore(self) -> None:
        """Put back the scheduling policy and CPU set found before the request."""
        if self._old_scheduler is not None:
            try:
                os.sched_setscheduler(0, *self._old_scheduler)
            except OSError:
                pass
            self._old_scheduler = None
        if self._old_cpus is not None:
            try:
                os.sched_setaffinity(0, self._old_cpus)
            except OSError:
                pass
            self._old_cpus = None


def request_realtime(priority: int = 0, cpus: Iterable[int] | None = None) -> RealtimeGrant:
    """Ask for SCHED_FIFO ``priority`` and the CPUs ``cpus`` for the calling thread.

    Args:
        priority: SCHED_FIFO priority 1..99; 0 asks for none.
        cpus: CPU indices to pin to; ``None`` or empty asks for none.

    Returns:
        The grant (see :class:`RealtimeGrant`); never raises for a refusal.
    """
    grant = RealtimeGrant()
    wanted = sorted(set(cpus or ()))
    if wanted:
        try:
            old = os.sched_getaffinity(0)
            os.sched_setaffinity(0, wanted)
        except (AttributeError, OSError, ValueError) as e:
            grant.notes.append(f"CPU affinity {wanted} not granted ({e}); running on any CPU")
        else:
            grant._old_cpus = old
            grant.cpus = tuple(wanted)
            grant.notes.append(f"pinned to CPU {', '.join(map(str, wanted))}")
    if priority:
        try:
            old_sched = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (AttributeError, OSError, ValueError) as e:
            grant.notes.append(
                f"real-time priority {priority} not granted ({e}); running at normal priority"
            )
        else:
            grant._old_scheduler = old_sched
            grant.priority = priority
            grant.notes.append(f"SCHED_FIFO priority {priority}")
    return grant


def pin_process(pid: int, cpus: Iterable[int]) -> bool:
    """Pin process ``pid`` (0: the calling thread) to ``cpus``, if the machine has them.

    For benchmarks and load generators that place other processes. Returns False (and leaves
    the process where it is) when the OS refuses or a CPU does not exist.
    """
    wanted = set(cpus)
    if not wanted or max(wanted) >= (os.cpu_count() or 1):
        return False
    try:
        os.sched_setaffinity(pid, wanted)
    except (AttributeError, OSError, ValueError):
        return False
    return True
