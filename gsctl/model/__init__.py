"""Q-network: trunks, FCNs and the rotation-batched Q-network (torch only, no pybullet)."""
