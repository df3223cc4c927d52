"""Supervision: the faults and their reactions, the thresholds, the checks of every command
and measurement (:mod:`.supervisor`, its compiled guards :mod:`.guard_kernels`), and the
fixture schedule that arms the fixtures by phase (:mod:`.arming`).
"""
