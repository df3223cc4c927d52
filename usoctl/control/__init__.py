"""Control: the differential-IK QP controller, its QP, its backends and the virtual fixtures.

- :mod:`.controller`: :class:`~.controller.DiffIKController`, one verified step per tick.
- :mod:`.qp`: the QP's weights and preallocated buffers.
- :mod:`.backends`: DAQP direct (default), mink (reference), any qpsolvers solver.
- :mod:`.virtual_fixtures`: corridor, floor, orientation, kerf: rows ``G dq <= h`` from the
  blade state.

Nothing is imported here: the fixtures can be used without loading the controller's libraries.
"""
