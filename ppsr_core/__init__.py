"""ppsr_core: the domain model of the percutaneous puncture surgical robot (PPSR).

Pure numpy + pinocchio: the 7-DOF robot, physiology (breathing, heartbeat, laser sensor),
CT-marker registration, two-scan puncture planning, the dual-channel ILC and the synchronizer.
No web code lives here; ``server/`` builds the API and dashboard on top of it.

Units: SI (metres, radians, seconds) everywhere; names carry the unit where it is not SI
(``error_mm``, ``period_s``). Transforms are named by their frames: ``T_robot_ct`` maps CT
coordinates into the robot frame, so ``T_robot_marker @ T_marker_ct == T_robot_ct``.
"""

__version__ = "0.1.0"
