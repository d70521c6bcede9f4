"""Scenes: scenario files, clutter layouts, VPG's test cases and object geometry (no pybullet)."""
