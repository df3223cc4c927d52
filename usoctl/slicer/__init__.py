"""3D Slicer interoperability: markups files, image-to-robot registration, planning from the
image, and review exports in image coordinates.

- :mod:`.markups`: read and write Slicer ``.mrk.json`` files (RAS/LPS; usoctl uses LPS).
- :mod:`.registration`: paired-point rigid registration (FRE, leave-one-out error, outliers)
  and the registration file.
- :mod:`.planning`: a Line markup (+ normal) -> a constraint set in the robot base frame.
- :mod:`.export`: a run's planned line, tip path, depth profile and kerf in image coordinates.
"""
