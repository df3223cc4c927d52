"""Rendering a run offscreen with MuJoCo into an MP4 (``usoctl run/replay --video``).

- :mod:`.gl`: the offscreen OpenGL context (EGL or OSMesa), with a clear error without one.
- :mod:`.scene`: the frames: the arm and osteotome at the logged joints, the bone block, the
  planned line and the kerf cut so far; an overview and a close view of the blade.
- :mod:`.video`: the MP4 (imageio-ffmpeg) of a run log, with a progress bar.
"""
