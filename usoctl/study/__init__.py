"""Monte-Carlo safety studies (``usoctl study``): seeded cases of plans, cells and faults,
run through the public API on a local Dask cluster or any Dask scheduler, each audited from
its tick log.

- :mod:`.spec`: the study file (the distributions, the fault mix, runs, seed);
- :mod:`.cases`: case N as a pure function of (seed, N), and its plan as a constraint set;
- :mod:`.faults`: the faults injected around a robot driver and in the tick's callback;
- :mod:`.runner`: one case through :meth:`usoctl.Cut.run`, its audit and its row;
- :mod:`.audit`: the independent audit of a tick log, and its comparison with the summary;
- :mod:`.store`: the results table (SQLite, one committed row per case);
- :mod:`.engine`: the cases on Dask ``distributed``, resumable, with a progress line;
- :mod:`.report`: violations with Wilson intervals, refusals, accuracy, worst cases.
"""
