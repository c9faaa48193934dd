//! Geometry: SE(3), cameras, rendering, EDT, UR10 kinematics, collision wrappers.
