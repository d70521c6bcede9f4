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
