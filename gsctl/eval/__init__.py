"""Evaluation: greedy episodes and their folders, paired differences, compare, videos."""
