"""Every bad input of docs/errors.md: one line naming what is wrong, exit code 1, nothing
written. The table in docs/errors.md is rendered from CASES, so the page and the behaviour
cannot drift apart."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from typer.testing import CliRunner

from gsctl.cli import app

DOC = Path(__file__).resolve().parents[1] / "docs" / "errors.md"
BEGIN, END = "<!-- cases: begin -->", "<!-- cases: end -->"
runner = CliRunner()


def _nothing(folder: Path) -> None:
    """No files needed."""


def _garbage_checkpoint(folder: Path) -> None:
    (folder / "model.pt").write_bytes(b"\x00\x01 not a checkpoint")


def _smoke_checkpoint(folder: Path) -> None:
    import torch

    from gsctl.core.presets import smoke
    from gsctl.model.qnet import QNetwork
    from gsctl.train.checkpoints import checkpoint_payload, save_torch

    torch.manual_seed(0)
    config = smoke()
    qnet = QNetwork(config.model, config.workspace.pixels)
    save_torch(checkpoint_payload(config, qnet.state_dict(), {}, {}), folder / "c.pt")


def _bad_scenario(folder: Path) -> None:
    (folder / "bad.toml").write_text(
        'name = "bad"\n[[objects]]\nshape = "sphere"\nposition = [0.0, 0.0]\n'
    )


def _novel_scenario(folder: Path, name: str, obj: str) -> None:
    (folder / f"{name}.toml").write_text(
        f'name = "{name}"\n[[objects]]\nshape = "object"\nobject = "{obj}"\nposition = [0.0, 0.0]\n'
    )


def _broken_object(folder: Path) -> None:
    (folder / "broken.obj").write_text("v nan nan nan\nv 0 0 0.05\nv 0 0.05 0\nf 1 2 3\n")
    _novel_scenario(folder, "broken", "broken.obj")


def _flat_object(folder: Path) -> None:
    # A 60 x 60 x 1 mm plate: 15 mm thick, the least a grasp can hold, it would be 0.9 m wide.
    corners = [(x, y, z) for x in (0, 0.06) for y in (0, 0.06) for z in (0, 0.001)]
    faces = ((1, 2, 4), (1, 4, 3), (5, 7, 8), (5, 8, 6), (1, 5, 6), (1, 6, 2),
             (3, 4, 8), (3, 8, 7), (1, 3, 7), (1, 7, 5), (2, 6, 8), (2, 8, 4))  # fmt: skip
    lines = [f"v {x} {y} {z}" for x, y, z in corners] + [f"f {a} {b} {c}" for a, b, c in faces]
    (folder / "flat.obj").write_text("\n".join(lines) + "\n")
    _novel_scenario(folder, "flat", "flat.obj")


def _unknown_object(folder: Path) -> None:
    _novel_scenario(folder, "spoon", "daily/spoon")


def _empty_run(folder: Path) -> None:
    (folder / "run").mkdir()


def _shipped_run(folder: Path) -> None:
    """A run folder whose latest.pt holds weights only, as `gsctl ship` without --full."""
    import torch

    from gsctl.core.presets import smoke
    from gsctl.model.qnet import QNetwork
    from gsctl.train.checkpoints import checkpoint_payload, save_torch

    torch.manual_seed(0)
    config = smoke()
    (folder / "run" / "checkpoints").mkdir(parents=True)
    (folder / "run" / "config.json").write_text(config.to_json())
    qnet = QNetwork(config.model, config.workspace.pixels)
    payload = checkpoint_payload(config, qnet.state_dict(), {}, {"episode": 3})
    del payload["learner"]
    save_torch(payload, folder / "run" / "checkpoints" / "latest.pt")


def _foreign_unfinished(folder: Path) -> None:
    (folder / "o").mkdir()
    (folder / "o" / "unfinished.json").write_text('{"policy": "heuristic"}\n')


@dataclass(frozen=True)
class Case:
    """One bad input and what gsctl answers."""

    args: str
    """The command line after `gsctl`; DIR is a fresh folder."""
    says: str
    """The whole error line, with DIR for that folder."""
    setup: Callable[[Path], None] = field(default=_nothing)
    """Writes the files the command line names."""
    writes: str = "o"
    """A path under DIR that must not exist afterwards."""


CASES: tuple[Case, ...] = (
    Case("frobnicate", "error: gsctl: No such command 'frobnicate'. (see gsctl --help)"),
    Case(
        "train --threads 0 --run-dir DIR/o",
        "error: gsctl train: Invalid value for '--threads': Input should be greater than or "
        "equal to 1 (see gsctl train --help)",
    ),
    Case(
        "eval --density huge --out DIR/o",
        "error: gsctl eval: Invalid value for '--density': Value error, 'huge' is not one of "
        "'min', 'medium', 'max', 'complicated', 'packed', 'vpg-hard', 'vpg-random'. (see "
        "gsctl eval --help)",
    ),
    Case(
        "train --episodes 0 --run-dir DIR/o",
        "error: --episodes: expected at least 1, got '0'",
    ),
    Case(
        "train --preset smoke --backbone vgg --run-dir DIR/o",
        "error: --backbone: expected one of densenet121, resnet101, dense_lite, res_lite, "
        "got 'vgg'",
    ),
    Case(
        "train --preset smoke --pretrained DIR/nothing.pth --run-dir DIR/o",
        "error: --pretrained: file not found: DIR/nothing.pth",
    ),
    Case(
        "train --preset smoke --set train.gama=0.3 --run-dir DIR/o",
        "error: --set train.gama: train has no field 'gama'",
    ),
    Case(
        "train --preset smoke --set train.gamma=2 --run-dir DIR/o",
        "error: --set train.gamma: expected 0 to 1, got '2'",
    ),
    Case(
        "train --preset smoke --set train.null_target=zero --run-dir DIR/o",
        "error: --set train.null_target: expected one of bootstrap, reward, got 'zero'",
    ),
    Case(
        "bench --preset smoke --only train --set train.replay_targets=cached",
        "error: --set train.replay_targets: expected one of recompute, stored, got 'cached'",
    ),
    Case(
        "train --preset smoke --resume --run-dir DIR/run",
        "error: DIR/run: no config.json here; nothing to resume",
        _empty_run,
    ),
    Case(
        "train --resume --run-dir DIR/run",
        "error: DIR/run/checkpoints/latest.pt: weights only (no optimizer or counters), so the "
        "run cannot be resumed; start a new run from it with --init DIR/run/checkpoints/latest.pt",
        _shipped_run,
        "run/episodes.csv",
    ),
    Case(
        "train --resume --run-dir DIR/run --set train.gamma=0.3",
        "error: --set changes a run's configuration; it cannot be combined with --resume",
        _empty_run,
    ),
    Case(
        "eval --checkpoint DIR/none.pt --out DIR/o",
        "error: --checkpoint: DIR/none.pt not found",
    ),
    Case(
        "eval --checkpoint DIR/model.pt --out DIR/o",
        "error: DIR/model.pt: not a readable checkpoint (UnpicklingError)",
        _garbage_checkpoint,
    ),
    Case(
        "eval --checkpoint DIR/c.pt --set model.width=8 --out DIR/o",
        "error: --set model.width: a learned policy's network is its checkpoint's; set sim, "
        "rewards, train or eval fields",
        _smoke_checkpoint,
    ),
    Case(
        "eval --policy random --preset smoke --set sim.feed=air --out DIR/o",
        "error: --set sim.feed: expected one of drop, belt, got 'air'",
    ),
    Case(
        "eval --policy heuristic --preset smoke --scenario DIR/bad.toml --out DIR/o",
        "error: DIR/bad.toml: object 1 (sphere): unknown shape 'sphere'; expected one of cube, "
        "cuboid, plank, pillar, cylinder, half_cylinder, triangular_prism, arch, l_block, "
        "t_block, mesh or object",
        _bad_scenario,
    ),
    Case(
        "eval --policy random --preset smoke --object-set plastic --out DIR/o",
        "error: --object-set: expected one of blocks, random, daily, mixed, got 'plastic'",
    ),
    Case(
        "test-novel --policy random --preset smoke --object-set plastic --out DIR/o",
        "error: --object-set: expected one of blocks, random, daily, mixed, got 'plastic'",
    ),
    Case(
        "train --preset smoke --object-set plastic --run-dir DIR/o",
        "error: --object-set: expected one of blocks, random, daily, mixed, got 'plastic'",
    ),
    Case(
        "eval --policy heuristic --preset smoke --scenario DIR/spoon.toml --out DIR/o",
        "error: DIR/spoon.toml: object 1 (object daily/spoon): unknown object 'daily/spoon'; "
        "expected random/000 to random/999, daily/mug, daily/duck, daily/teddy, "
        "daily/soccerball, daily/lego, daily/jenga",
        _unknown_object,
    ),
    Case(
        "eval --policy heuristic --preset smoke --scenario DIR/broken.toml --out DIR/o",
        "error: DIR/broken.toml: object 1 (object broken.obj): DIR/broken.obj: line 1: a vertex "
        "needs three finite coordinates",
        _broken_object,
    ),
    Case(
        "eval --policy heuristic --preset smoke --scenario DIR/flat.toml --out DIR/o",
        "error: DIR/flat.toml: object 1 (object flat.obj): DIR/flat.obj: no scale fits a "
        "top-down grasp: 15 mm thick, the least the fingertips can close on, it would be 900 mm "
        "long (at most 100) and 900 mm across where narrowest (at most 80)",
        _flat_object,
    ),
    Case(
        "eval --policy random --preset smoke --density min --episodes 1 --out DIR/o",
        "error: --out DIR/o: holds an unfinished evaluation made with other settings (checkpoint, "
        "checkpoint_sha256, episodes, extra, feed, first_seed, jobs, policy, protocol, rules, "
        "settings); continue it with its own command, or choose another --out",
        _foreign_unfinished,
        writes="o/episodes.csv",
    ),
    Case(
        "test-clutter --policy heuristic --rules guard=x --out DIR/o",
        "error: --rules: guard=x: expected a number",
    ),
    Case(
        "compare dqn --preset smoke --out DIR/o",
        "error: unknown variant 'dqn'; expected some of: gs baseline resnet no-slide-rewards "
        "no-pretrained no-depth gs-gain gs-demo heuristic random, each optionally with "
        "@section.field=value settings",
    ),
    Case(
        "compare gs gs --preset smoke --out DIR/o",
        "error: variant 'gs' is given twice",
    ),
    Case(
        "compare gs@train.gamma=-1 --preset smoke --out DIR/o",
        "error: variant 'gs@train.gamma=-1': train.gamma: expected 0 to 1, got '-1'",
    ),
    Case(
        "paired DIR/a DIR/b --out DIR/o",
        "error: DIR/a: no episodes.csv (expected an evaluation folder)",
    ),
    Case(
        "ship DIR/none --out DIR/o",
        "error: DIR/none/checkpoints/latest.pt: checkpoint file not found",
    ),
    Case(
        "curve DIR/none --out DIR/o",
        "error: DIR/none: no episodes.csv here",
    ),
)


def _answer(case: Case, folder: Path) -> tuple[int, str]:
    case.setup(folder)
    args = case.args.replace("DIR", str(folder)).split()
    result = runner.invoke(app, args)
    return result.exit_code, result.output.strip().replace(str(folder), "DIR")


@pytest.mark.parametrize("case", CASES, ids=[c.args.split(" --out")[0] for c in CASES])
def test_a_bad_input_is_one_line_naming_it(tmp_path, case):
    code, text = _answer(case, tmp_path)
    assert code == 1, text
    assert "\n" not in text and "Traceback" not in text, text
    assert text.startswith(case.says), text
    assert not (tmp_path / case.writes).exists()


def table() -> str:
    """docs/errors.md's table of CASES."""
    lines = ["| input | what gsctl says (the line starts so) |", "|---|---|"]
    lines += [f"| `gsctl {case.args}` | `{case.says}` |" for case in CASES]
    return "\n".join(lines)


def test_the_documented_table_is_the_tested_one():
    text = DOC.read_text(encoding="utf-8")
    assert BEGIN in text and END in text
    documented = text.split(BEGIN, 1)[1].split(END, 1)[0].strip()
    assert documented == table(), "docs/errors.md: regenerate the table from tests.CASES"
