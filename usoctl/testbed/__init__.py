"""The test bed: the bench cell's simulated robot, its true-blade estimates and the simulated
identification, assembled once for ``usoctl run --robot elastic``, ``usoctl identify`` and
``bench/`` (which import no ``usoctl.cli``).

- :mod:`.elastic_robot`: the elastic-joint plant of a cut, the compensator of each mode, the
  true blade's figures;
- :mod:`.identification`: the compliance identification on the simulated rig.
"""
