"""gsctl: Grasp & Slide deep Q-learning for pick-and-place in clutter."""

__version__ = "0.2.0"
