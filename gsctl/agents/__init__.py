"""Policies and learners over heightmaps (no pybullet)."""
