"""Fixtures shared by the test modules.

Nothing here imports torch or pybullet at collection time: each fixture imports what it needs
when a test asks for it.

Tests that build a PyBullet world, run an episode, train, or run a gsctl command that does are
marked `slow`; `pytest -m "not slow"` is the fast suite of pure code.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from gsctl.core.config import Config
from gsctl.core.presets import lite


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """Torch on one thread for the module's tests, restored afterwards.

    Smoke-sized networks run as fast on one thread, and a shared machine does not thrash.
    Use it with `pytestmark = pytest.mark.usefixtures("one_thread")`.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def assert_one_line_error(result: Any, *needles: str) -> None:
    """A CliRunner result is one `error:` line (no traceback), exit code 1, holding every
    needle."""
    assert result.exit_code == 1, result.output
    text = result.output.strip()
    assert text.startswith("error:") and "Traceback" not in text, text
    assert "\n" not in text, text
    for needle in needles:
        assert needle in text, text


@pytest.fixture(scope="session")
def one_line_error() -> Callable[..., None]:
    """`one_line_error(result, *needles)`: the result is one error line holding the needles."""
    return assert_one_line_error


@pytest.fixture(scope="session")
def write_checkpoint() -> Callable[..., Path]:
    """`write_checkpoint(path, config, qnet=None, seed=0) -> path`: a gsctl checkpoint file.

    It holds `qnet`'s weights, or those of a new, untrained QNetwork of `config` made after
    `torch.manual_seed(seed)`, with empty learner and progress state.
    """

    def write(path: Path, config: Config, qnet: Any = None, seed: int = 0) -> Path:
        import torch

        from gsctl.model.qnet import QNetwork
        from gsctl.train.checkpoints import checkpoint_payload, save_torch

        if qnet is None:
            torch.manual_seed(seed)
            qnet = QNetwork(config.model, config.workspace.pixels)
        save_torch(checkpoint_payload(config, qnet.state_dict(), {}, {}), path)
        return path

    return write


@pytest.fixture(scope="session")
def straight_lite() -> Config:
    """The lite preset with the straight-line planner: fast, deterministic cell motions."""
    return lite().with_overrides(sim={"planner": "straight"})


@pytest.fixture(scope="session")
def write_trunk() -> Callable[..., Path]:
    """`write_trunk(path, backbone, width, seed=0, extra=None) -> path`: a trunk state-dict
    file as `--pretrained` loads it (random weights of a fresh trunk, `extra` keys added)."""

    def write(
        path: Path, backbone: str, width: int, seed: int = 0, extra: dict | None = None
    ) -> Path:
        import torch

        from gsctl.model.backbones import build_trunk

        torch.manual_seed(seed)
        trunk = build_trunk(backbone, width)
        with torch.no_grad():
            for parameter in trunk.parameters():
                parameter.uniform_(-1.0, 1.0)
        torch.save({**trunk.state_dict(), **(extra or {})}, path)
        return path

    return write


@pytest.fixture(scope="session")
def transition_chain() -> Callable[[int], list[Any]]:
    """`transition_chain(n)`: n consecutive 8 x 8 replay transitions, each one's state the
    previous one's next state, transition i with reward i (the same for every call)."""

    def chain(n: int) -> list[Any]:
        import numpy as np

        from gsctl.agents.replay import Transition
        from gsctl.core.actions import GRASP, Action

        rng = np.random.default_rng(7)
        states = [
            (
                rng.integers(0, 256, (8, 8, 3), dtype=np.uint8),
                rng.uniform(0.0, 0.1, (8, 8)).astype(np.float32),
            )
            for _ in range(n + 1)
        ]
        return [
            Transition(*states[i], Action(GRASP, 0, 1, 2), float(i), *states[i + 1], done=False)
            for i in range(n)
        ]

    return chain


def _box_heightmaps(pixels: int, seed: int, batch: int | None = None) -> tuple[Any, Any]:
    import numpy as np

    rng = np.random.default_rng(seed)
    shape = (pixels, pixels) if batch is None else (batch, pixels, pixels)
    color = np.full((*shape, 3), 30, np.uint8)
    height = np.zeros(shape, np.float32)
    for _ in range(6):
        r, c = rng.integers(0, pixels - pixels // 4, 2)
        size = rng.integers(pixels // 10 + 1, pixels // 4, 2)
        height[..., r : r + size[0], c : c + size[1]] = rng.uniform(0.02, 0.1)
        color[..., r : r + size[0], c : c + size[1], :] = rng.integers(0, 256, 3)
    return color, height


@pytest.fixture(scope="session")
def heightmaps() -> Callable[..., tuple[Any, Any]]:
    """`heightmaps(pixels, seed, batch=None) -> (color, height)`: six random boxes on the belt.

    Colour (.., H, W, 3) uint8 and height (.., H, W) float32 metres, the same for the same
    seed; `batch` adds a leading axis of that many scenes drawn together.
    """
    return _box_heightmaps


@pytest.fixture(scope="module")
def ur5_world() -> Iterator[tuple[int, Any]]:
    """(client, robot): a DIRECT PyBullet world with the work cell's gravity, time step and
    solver iterations and a UR5 with its gripper, nothing else; one per test module."""
    import pybullet as p

    from gsctl.core.config import SimConfig, WorkspaceConfig
    from gsctl.sim.cell import GRAVITY
    from gsctl.sim.ur5 import Robot

    sim = SimConfig()
    client = p.connect(p.DIRECT)
    p.setGravity(0, 0, GRAVITY, physicsClientId=client)
    p.setTimeStep(sim.time_step, physicsClientId=client)
    p.setPhysicsEngineParameter(numSolverIterations=sim.solver_iterations, physicsClientId=client)
    yield client, Robot(client, sim, WorkspaceConfig())
    p.disconnect(physicsClientId=client)


@pytest.fixture
def robot(ur5_world: tuple[int, Any]) -> Any:
    """The module's UR5 at its home configuration with the gripper fully open."""
    from gsctl.sim.gripper import MAX_OPENING

    _, robot = ur5_world
    robot.reset_q(robot.home_q)
    robot.gripper.set_opening(MAX_OPENING)
    return robot
