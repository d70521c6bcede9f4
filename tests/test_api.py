"""The Python API exported by `gsctl`: load_policy, make_env, evaluate, and the docs' example."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import gsctl
from gsctl.agents.rules import parse_rules
from gsctl.core.actions import Action
from gsctl.core.errors import GsctlError
from gsctl.train.checkpoints import DEFAULT_CHECKPOINT, CheckpointError

API_DOC = Path(__file__).resolve().parent.parent / "docs" / "api.md"

pytestmark = pytest.mark.usefixtures("one_thread")


def _first_python_block(markdown: str) -> str:
    match = re.search(r"```python\n(.*?)```", markdown, re.DOTALL)
    assert match, "no python block"
    return match.group(1)


@pytest.fixture(scope="module")
def shipped():
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped checkpoint")
    return gsctl.load_policy()


def test_the_shipped_policy_acts_on_an_observation_of_its_size(shipped):
    n = shipped.config.workspace.pixels
    assert shipped.checkpoint == DEFAULT_CHECKPOINT and shipped.rules == parse_rules("gsctl").spec
    obs = {"color": np.zeros((n, n, 3), np.uint8), "height": np.zeros((n, n), np.float32)}
    shipped.reset()
    action = shipped.act(obs)
    assert isinstance(action, Action) and 0 <= action.row < n and 0 <= action.col < n
    assert shipped.last_q.shape == (3, shipped.config.model.rotations, n, n)
    shipped.observe({"grasped": False, "placed": False, "dropped": False, "changed": False})


def test_a_policy_refuses_an_observation_of_another_size_and_observe_before_act(shipped):
    small = {"color": np.zeros((32, 32, 3), np.uint8), "height": np.zeros((32, 32), np.float32)}
    with pytest.raises(GsctlError, match=r"obs: expected color \(112, 112, 3\).*config=policy"):
        shipped.act(small)
    shipped.reset()
    with pytest.raises(GsctlError, match="observe: no action"):
        shipped.observe({})


def test_load_policy_of_a_missing_file_or_bad_rules(tmp_path, shipped):
    with pytest.raises(CheckpointError, match="none.pt"):
        gsctl.load_policy(tmp_path / "none.pt")
    with pytest.raises(GsctlError):
        gsctl.load_policy(rules="no-such-rule")
    assert gsctl.load_policy(rules="paper").rules == "paper"


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"episodes": 0}, "episodes"),
        ({"workers": 0}, "workers"),
        ({"densities": "dense"}, "dense"),
        ({"policy": "oracle", "densities": "min"}, "oracle"),
    ],
)
def test_evaluate_refuses_bad_arguments_before_any_episode(kwargs, needle):
    with pytest.raises(GsctlError, match=needle):
        gsctl.evaluate(**kwargs)


@pytest.mark.slow
def test_evaluate_returns_the_summary_and_writes_the_folder_when_asked(tmp_path):
    summary = gsctl.evaluate("random", densities=["min"], episodes=1, preset="smoke",
                             out=tmp_path / "out")  # fmt: skip
    (row,) = summary
    assert row["category"] == "min" and row["episodes"] == 1 and row["rules"] == "paper"
    assert {p.name for p in (tmp_path / "out").iterdir()} == {
        "episodes.csv", "summary.csv", "steps.csv", "run.json"
    }  # fmt: skip
    again = gsctl.evaluate("random", densities="min", episodes=1, preset="smoke")
    assert again[0]["success_rate"] == row["success_rate"]  # the same episode


@pytest.mark.slow
def test_the_example_of_docs_api_runs(capsys, monkeypatch):
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped checkpoint")
    monkeypatch.chdir(API_DOC.parent.parent)
    exec(compile(_first_python_block(API_DOC.read_text()), str(API_DOC), "exec"), {})
    out = capsys.readouterr().out
    assert re.search(r"placed \d+ of \d+ objects", out), out
    stored = re.escape(parse_rules("gsctl").spec)  # the rules as stored, every value written
    assert re.search(rf"^min \d\.\d+ {stored}$", out, re.MULTILINE), out
