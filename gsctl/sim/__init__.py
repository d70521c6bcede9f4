"""PyBullet work cell: UR5, gripper, belt, basket, shapes, sensors, planner, primitives, env.

Nothing here imports torch.
"""
