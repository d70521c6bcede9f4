"""Episode hooks that picture what a policy does: an MP4 video and Q-map grids."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gsctl.agents.policy import Observation, Policy
from gsctl.config import ACTION_NAMES
from gsctl.rollout import EpisodeHook, Step
from gsctl.sim.env import GraspSlideEnv
from gsctl.visualize import VideoRecorder, caption, q_grid, write_png


class EpisodeRecorder(EpisodeHook):
    """Writes a captioned video of an episode and/or one Q-map picture per decision.

    Frames come from the environment's overview camera, every `sim.video_frame_steps`
    physics steps while an action runs and once after it; the Q maps are the policy's
    `last_q` (learned policies only) with the chosen action marked.

    Args:
        video: MP4 file to write on `close` (None: no video).
        heatmaps: folder for decision_NNN.png (None: no pictures).
    """

    def __init__(self, video: Path | None, heatmaps: Path | None) -> None:
        self.recorder = VideoRecorder(video) if video is not None else None
        self.heatmaps = heatmaps
        self.lines: list[str] = []
        self.env: GraspSlideEnv | None = None

    def _add_frame(self) -> None:
        if self.recorder is not None and self.env is not None:
            self.recorder.add(caption(self.env.render_frame(), self.lines))

    def on_reset(self, env: GraspSlideEnv, policy: Policy, obs: Observation, info: Any) -> None:
        self.env = env
        if self.recorder is not None:
            self.lines[:] = [f"start: {info['objects']} objects"]
            env.set_frame_hook(self._add_frame)
            self._add_frame()

    def on_step(self, env: GraspSlideEnv, policy: Policy, step: Step) -> None:
        action = step.decision.action
        number = step.index + 1
        if self.recorder is not None:
            self.lines[:] = [
                f"step {number}: {ACTION_NAMES[action.kind]} rot {action.rotation} "
                f"at ({action.row}, {action.col})",
                f"reward {step.reward:.1f}  {step.info.get('reason', '')}",
            ]
            self._add_frame()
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
