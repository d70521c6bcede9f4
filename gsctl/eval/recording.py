"""Episode hooks that picture what a policy does: a video (MP4 or WebM) and Q-map grids."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gsctl.agents.policy import Decision, Observation, Policy
from gsctl.core.actions import Action
from gsctl.core.config import ACTION_NAMES
from gsctl.core.plots import VideoRecorder, action_panel, beside, caption, q_grid, write_png
from gsctl.loop.rollout import EpisodeHook, Step
from gsctl.sim.env import GraspSlideEnv

PANEL_SIDE = 180
"""Side of each heightmap drawn beside the camera view in videos, pixels (half its height)."""


def action_caption(index: int, action: Action) -> str:
    """The caption line naming action `index` (0-based) of an episode."""
    return (
        f"step {index + 1}: {ACTION_NAMES[action.kind]} rot {action.rotation} "
        f"at ({action.row}, {action.col})"
    )


class EpisodeRecorder(EpisodeHook):
    """Writes a captioned video of an episode and/or one Q-map picture per decision.

    Frames come from the environment's overview camera, every `sim.video_frame_steps`
    physics steps while an action runs and once after it. While an action runs its
    frames are captioned with that action; the frame after it adds the outcome. Beside
    the camera view are the colour and height heightmaps the action was chosen on, the
    action drawn on them (gsctl.core.plots.action_panel). The Q maps are the policy's
    `last_q` (learned policies only) with the chosen action marked.

    Args:
        video: video file (.mp4 or .webm) to write on `close` (None: no video).
        heatmaps: folder for decision_NNN.png (None: no pictures).

    Raises:
        VideoError: a video that cannot be written (its folder, its suffix), before any
            episode runs.
    """

    def __init__(self, video: Path | None, heatmaps: Path | None) -> None:
        self.recorder = VideoRecorder(video) if video is not None else None
        self.heatmaps = heatmaps
        self.lines: list[str] = []
        self.env: GraspSlideEnv | None = None
        self.obs: Observation | None = None
        """The observation the running (or last) action was chosen on."""
        self.action: Action | None = None
        """The running (or last) action; None before the first."""

    def _add_frame(self) -> None:
        if self.recorder is not None and self.env is not None:
            self.recorder.add(caption(self._picture(self.env), self.lines))

    def _picture(self, env: GraspSlideEnv) -> np.ndarray:
        """The camera view with the heightmaps and the action beside it, (H, W, 3) uint8."""
        view = env.render_frame()
        if self.obs is None:
            return view
        config = env.config
        panel = action_panel(self.obs["color"], self.obs["height"], self.action,
                             config.model.rotations, config.workspace, PANEL_SIDE,
                             config.sim.slide_length)  # fmt: skip
        return beside(view, panel)

    def on_reset(self, env: GraspSlideEnv, policy: Policy, obs: Observation, info: Any) -> None:
        self.env = env
        self.obs, self.action = obs, None
        if self.recorder is not None:
            self.lines[:] = [f"start: {info['objects']} objects"]
            env.set_frame_hook(self._add_frame)
            self._add_frame()

    def on_decision(self, env: GraspSlideEnv, index: int, decision: Decision) -> None:
        self.lines[:] = [action_caption(index, decision.action), "running"]
        self.action = decision.action

    def on_step(self, env: GraspSlideEnv, policy: Policy, step: Step) -> None:
        action = step.decision.action
        number = step.index + 1
        if self.recorder is not None:
            self.lines[:] = [
                action_caption(step.index, action),
                f"reward {step.reward:.1f}  {step.info.get('reason', '')}".rstrip(),
            ]
            self._add_frame()
            if step.terminated or step.truncated:
                # The video is of this episode: the environment may go on to play others.
                env.set_frame_hook(None)
        # The next action is chosen on the scene this one left.
        self.obs, self.action = step.next_obs, None
        q = getattr(policy, "last_q", None)
        if self.heatmaps is not None and q is not None:
            chosen = (action.kind, action.rotation, action.row, action.col)
            write_png(
                self.heatmaps / f"decision_{number:03d}.png", q_grid(q, step.obs["color"], chosen)
            )

    def close(self) -> None:
        """Stop capturing frames and write the video."""
        if self.recorder is not None:
            if self.env is not None:
                self.env.set_frame_hook(None)
            self.recorder.close()
