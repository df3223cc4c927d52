"""3D Slicer interoperability: markups files, image-to-robot registration, planning from the
image, and review exports in image coordinates.

- :mod:`.markups`: read and write Slicer ``.mrk.json`` files (RAS/LPS; usoctl uses LPS).
- :mod:`.registration`: paired-point rigid registration (FRE, leave-one-out error, outliers)
  and the registration file.
- :mod:`.planning`: a Line markup (+ normal), or a Curve markup (on a plane or a surface
  model) -> a constraint set in the robot base frame.
- :mod:`.export`: a run's planned line, tip path, depth profile and kerf in image coordinates;
  a constraint set's planned cut, floor and kerf volume before cutting; the tool's model.
"""
