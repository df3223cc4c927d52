"""The robot and its tool: kinematics, the MuJoCo model, tool and cell files, joint limits.

- :mod:`.kinematics`: :class:`~.kinematics.RobotModel` (Pinocchio, URDF + tool file): tip pose
  and Jacobian into a :class:`~.blade.BladeState`.
- :mod:`.mjcf` and :mod:`.mujoco_kinematics`: the same robot in MuJoCo (the mink backend, the
  plants, the reference kinematics).
- :mod:`.blade`: :class:`~.blade.BladeState`, the only contract between kinematics and the
  virtual fixtures.
- :mod:`.tool`, :mod:`.cell`: the tool file and the cell file (``robots/``).
- :mod:`.joint_limits`: joint position and velocity limits as bounds on a joint step.

Nothing is imported here, so that importing :mod:`.blade` does not load Pinocchio or MuJoCo.
"""
