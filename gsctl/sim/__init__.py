"""PyBullet work cell: UR5, gripper, belt, basket, shapes, sensors, planner, primitives, env,
and the gymnasium wrapper of the env.

Nothing here imports torch. `kinematics` (UR5 DH kinematics and IK) is pure numpy and imports
no PyBullet either; the objects' geometry (shape sizes, masses, footprints, meshes) is
gsctl.scenes'.
"""
