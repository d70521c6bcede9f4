"""Novel objects in the work cell (slow: PyBullet worlds, every pybullet_data object read,
and `gsctl test-novel` run): each set's objects come to rest in the workspace with a
footprint the jaws fit, the listed procedural objects are exactly those that do not fit,
and test-novel writes an evaluation folder of the same scenes for every policy."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from gsctl.core.config import DENSITIES, OBJECT_SETS
from gsctl.core.presets import lite
from gsctl.scenes import novel_objects, object_fit
from gsctl.scenes.mesh_geometry import MeshError, load_mesh
from gsctl.scenes.object_sets import (
    DAILY_SOURCES,
    RANDOM_TEST,
    RANDOM_TRAINING,
    UNUSABLE_RANDOM,
    daily_object,
    object_set,
    random_object,
)
from gsctl.scenes.shape_geometry import MESH, ObjectSpec

pytestmark = pytest.mark.slow

REST_TOLERANCE_M = 0.002
"""Slack of the settled measures against the fit's limits, metres (4 mm pixels are not used
here; this covers the collision margin and the 1-degree width directions)."""


@pytest.fixture(autouse=True)
def cache(tmp_path_factory, monkeypatch) -> Path:
    root = tmp_path_factory.getbasetemp() / "novel-cache"
    monkeypatch.setenv(novel_objects.CACHE_ENV, str(root))
    return root


def settled_footprint(spec: ObjectSpec) -> tuple[bool, float, float]:
    """Drop one object at the workspace's centre in the lite cell and let it settle: whether
    it came to rest in the workspace, its footprint's narrowest width and its height, metres."""
    from gsctl.sim.bullet import p
    from gsctl.sim.cell import Cell

    config = lite().with_overrides(sim={"planner": "straight"})
    placed = dataclasses.replace(spec, position=(0.0, 0.0, 0.03))
    with Cell(config.sim, config.workspace) as cell:
        (body,) = cell.load([placed])
        inside = cell.in_workspace(body) and cell.at_rest()
        if spec.shape == MESH:
            position, orientation = p.getBasePositionAndOrientation(
                body, physicsClientId=cell.client
            )
            turn = np.asarray(p.getMatrixFromQuaternion(orientation)).reshape(3, 3)
            mesh = load_mesh(spec.mesh)
            # The body's frame sits at the mesh's centre of mass (gsctl.sim.shapes).
            points = (mesh.vertices - mesh.center_of_mass) @ turn.T + np.asarray(position)
        else:
            low, high = p.getAABB(body, physicsClientId=cell.client)
            points = np.array([low, high])
        width, _, _ = object_fit._widths(points[:, :2], np.zeros(0))
        height = float(points[:, 2].max() - cell.belt_z)
    return inside, width, height


@pytest.mark.parametrize("name", OBJECT_SETS)
def test_an_object_of_each_set_rests_in_the_workspace_and_the_jaws_fit_it(name):
    for seed in range(2):
        spec = object_set(name).draw(np.random.default_rng(seed))
        inside, width, height = settled_footprint(spec)
        assert inside, (name, spec)
        assert width <= object_fit.MAX_GRASP_WIDTH_M + REST_TOLERANCE_M, (name, spec, width)
        if spec.shape == MESH:
            assert height >= object_fit.MIN_THINNEST_M - REST_TOLERANCE_M, (name, spec, height)


@pytest.mark.parametrize("name", DAILY_SOURCES)
def test_every_household_object_rests_graspable_whatever_way_it_falls(name):
    mesh = daily_object(name).prepare()
    for roll, pitch in ((0.0, 0.0), (90.0, 0.0), (37.0, 118.0)):
        spec = ObjectSpec(MESH, (0.0, 0.0, 0.0), yaw=20.0, roll=roll, pitch=pitch, mesh=mesh)
        inside, width, height = settled_footprint(spec)
        assert inside, (name, roll, pitch)
        assert width <= object_fit.MAX_GRASP_WIDTH_M + REST_TOLERANCE_M, (name, width)
        assert height >= object_fit.MIN_THINNEST_M - REST_TOLERANCE_M, (name, height)


def test_every_test_object_fits_and_only_the_listed_training_objects_do_not():
    unfit = []
    for index in (*RANDOM_TEST, *RANDOM_TRAINING):
        try:
            fit = random_object(index).fit()
        except MeshError:
            unfit.append(index)
            continue
        assert fit.grasp_width <= object_fit.MAX_GRASP_WIDTH_M
        assert fit.extents[0] <= object_fit.MAX_LONGEST_M * (1 + 1e-9)
        assert fit.extents[2] >= object_fit.MIN_THINNEST_M * (1 - 1e-9)
    assert sorted(unfit) == sorted(UNUSABLE_RANDOM)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_test_novel_writes_its_files_on_the_same_scenes_for_every_policy(tmp_path):
    from gsctl.cli import app

    runner = CliRunner()
    seen = {}
    for policy in ("heuristic", "random"):
        out = tmp_path / policy
        result = runner.invoke(app, ["test-novel", "--episodes", "1", "--policy", policy,
                                     "--preset", "smoke", "--object-set", "daily", "--workers",
                                     "1", "--quiet", "--out", str(out)])  # fmt: skip
        assert result.exit_code == 0, result.output
        assert {p.name for p in out.iterdir()} == {
            "episodes.csv", "summary.csv", "steps.csv", "run.json"
        }  # fmt: skip
        summary = _rows(out / "summary.csv")
        assert [row["category"] for row in summary] == [f"daily-{d}" for d in DENSITIES]
        assert all(row["success_rate_ci95"] == "" for row in summary)  # one episode each
        steps = _rows(out / "steps.csv")
        assert steps and all(row["target"] == "" or row["target"].startswith("mesh ")
                             for row in steps)  # fmt: skip
        assert json.loads((out / "run.json").read_text())["policy"] == policy
        seen[policy] = [
            (r["category"], r["seed"], r["objects"]) for r in _rows(out / "episodes.csv")
        ]
        assert "daily-min" in result.output
    assert seen["heuristic"] == seen["random"]
