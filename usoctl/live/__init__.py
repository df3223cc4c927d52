"""Watching a run live: the hand-over of the loop's tick rows to a streaming thread, and the
OpenIGTLink stream of the blade tip and the run's status (for 3D Slicer's OpenIGTLinkIF).

- :mod:`.handover`: :class:`~.handover.LatestRow`, a lock-free latest-value buffer the loop
  writes once per tick (a copy into preallocated memory) and a reader thread samples.
- :mod:`.igtl`: :class:`~.igtl.IgtlStreamer`, the OpenIGTLink server thread (pyigtl messages).
"""
