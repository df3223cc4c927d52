"""Analysis: the paper's metrics, tracker file readers and plots (numpy and matplotlib only).

- :mod:`.metrics`: the metric definitions (plan frame, RMSE, depth profile, length, time),
  group statistics and Table-I style tables.
- :mod:`.track_files`: plain CSV, NDI Track / ToolBox CSV and PLUS sequence metafiles.
- :mod:`.plots`: side / top views of a trial, group plots.
"""
