"""The columns of every CSV file gsctl writes, one tuple per kind of file.

Each tuple lists the contract's columns first and the later additions after them, in
file order; docs/formats.md describes every column. The modules that write a file take
its tuple from here, so one file kind has one schema.
"""

from __future__ import annotations


def _columns(names: str) -> tuple[str, ...]:
    """The column names of a white-space separated list, in file order."""
    return tuple(names.split())


STEP_FIELDS: tuple[str, ...] = _columns(
    """
    step action rotation row col q_value reward grasped placed changed reason outcome
    objects_before target
    """
)
"""The columns of one action that training's and evaluation's steps.csv share
(gsctl.loop.rollout.step_fields makes them)."""

# --- evaluation folders ---------------------------------------------------------------------

EVAL_EPISODE_COLUMNS: tuple[str, ...] = _columns(
    """
    category scenario episode seed objects placed actions grasps grasp_successes slides
    slide_changes completed success_rate grasp_success wall_s action_efficiency removed
    policy end rules node
    """
)
"""episodes.csv columns: the original contract first, then additions (docs/formats.md)."""

SUMMARY_COLUMNS: tuple[str, ...] = _columns(
    """
    category episodes success_rate grasp_success completion action_efficiency
    success_rate_ci95 grasp_success_ci95 completion_ci95 action_efficiency_ci95
    actions_mean wall_s_mean rules
    """
)
"""summary.csv columns: the original contract first, then additions (docs/formats.md)."""

EVAL_STEP_COLUMNS: tuple[str, ...] = _columns(
    """
    category scenario episode seed step objects_before action rotation row col q_value
    reward grasped placed changed outcome reason target
    """
)
"""steps.csv columns of an evaluation: one row per action (docs/formats.md)."""

PAIRED_COLUMNS: tuple[str, ...] = _columns(
    """
    category metric pairs a_mean b_mean difference difference_se difference_ci95 a_ahead
    b_ahead ties a b
    """
)
"""Columns of paired.csv, one row per category and metric (see docs/formats.md)."""

# --- training run folders ------------------------------------------------------------------

TRAIN_STEP_COLUMNS: tuple[str, ...] = _columns(
    """
    episode step action rotation row col q_value reward grasped placed changed epsilon
    loss explored iteration reason actor weights_version outcome objects_before target
    """
)
"""steps.csv columns: the original contract first, then additions (docs/formats.md)."""

TRAIN_EPISODE_COLUMNS: tuple[str, ...] = _columns(
    """
    episode objects placed actions grasps grasp_successes slides slide_changes
    success_rate grasp_success epsilon wall_s completed iterations loss_mean actor
    weights_version node
    """
)
"""Training episodes.csv columns: the contract first, then additions."""

DEMO_COLUMNS: tuple[str, ...] = _columns(
    """
    demo_episode seed objects placed actions grasps grasp_successes slides slide_changes
    success_rate grasp_success completed reward_sum wall_s
    """
)
"""demo.csv columns: one row per demonstration episode."""

# --- compare folders -----------------------------------------------------------------------

TRAINING_COLUMNS: tuple[str, ...] = _columns(
    """
    variant episodes window_first window_last success_rate grasp_success run
    """
)
"""training.csv columns."""

CURVE_COLUMNS: tuple[str, ...] = _columns(
    """
    variant episode success_rate grasp_success success_rate_raw grasp_success_raw
    """
)
"""curves.csv columns."""
