"""The true blade: its deflection from the external joint torques (:mod:`.compensation`),
from the tracker (:mod:`.tracker_fusion`), and the guard of the true blade without
compensation (:mod:`.deflection_monitor`).
"""
