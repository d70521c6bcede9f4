"""PyBullet work cell: UR5, gripper, belt, basket, shapes, sensors, planner, primitives, env.

Nothing here imports torch. `kinematics` (UR5 DH kinematics and IK) and `shape_geometry`
(shape sizes, masses, footprints) are pure numpy and import no PyBullet either.
"""
