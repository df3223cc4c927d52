"""The one tick: :class:`~.tick.TickEngine` (command, commit, supervise, react) and the
built-in loop around it (:class:`~.loop.ControlLoop`: robot I/O, clock, log, generator); the
measurement a tick takes (:class:`~.measurement.Measurement`), the step it returns, the
procedure (pause, resume, abort, retract) and the operator's requests.
"""
