"""Scenario checks and pictures, settled in the environment's own work cell.

A scenario file (docs/formats.md, "Scenario files") is first checked statically by
`gsctl.scenes.scenarios.load_scenario`. `check_scenario` then builds the scene in a `Cell`, the
world `GraspSlideEnv` runs (same gravity, floor, belt, rail, basket and robot at home, same
time step and solver settings, all from SimConfig and WorkspaceConfig): it places the
objects where the environment's reset places them (`Cell.place`), refuses two objects that
start interpenetrating, lets the scene come in and settle exactly as a reset does
(`Cell.bring_in`, the cell's one at-rest rule), and refuses any object the reset would
remove as lost: one that ends outside the workspace, off the belt or in the shoulder's
sweep. So a file that passes starts every episode with all its objects, at the poses the
check saw. Errors are `ScenarioError`s naming the file and the object; objects are
numbered from 1 in file order.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from gsctl.core.config import Config, SimConfig, WorkspaceConfig
from gsctl.scenes.scenario_files import Scenario, ScenarioError, load_scenario, object_label
from gsctl.sim.bullet import p
from gsctl.sim.cell import Cell
from gsctl.sim.env import GraspSlideEnv
from gsctl.sim.shapes import ObjectSpec

PANEL_PIXELS = 320
"""Height of each panel of a scenario picture, pixels."""
PANEL_GAP = 8
"""White gap between the panels of a scenario picture, pixels."""
MIN_HEIGHT_SCALE = 0.05
"""Smallest height range of the colour-mapped heightmap panel, metres."""
CLOSEST_POINT_DISTANCE = 8
"""Index of the signed distance (negative: penetration) in a PyBullet closest-point tuple."""


def _check_start(
    where: str, cell: Cell, bodies: list[int], specs: tuple[ObjectSpec, ...], tol: float
) -> None:
    """Refuse two objects that interpenetrate by more than `tol` metres before any step."""
    for i, a in enumerate(bodies):
        for j in range(i + 1, len(bodies)):
            points = p.getClosestPoints(a, bodies[j], 0.0, physicsClientId=cell.client)
            depth = -min((pt[CLOSEST_POINT_DISTANCE] for pt in points), default=0.0)
            if depth > tol:
                raise ScenarioError(
                    f"{where}: object {i + 1} ({specs[i].label}) and object {j + 1} "
                    f"({specs[j].label}) interpenetrate by {depth * 1000:.1f} mm at the start"
                )


def _check_end(where: str, cell: Cell, bodies: list[int], specs: tuple[ObjectSpec, ...]) -> None:
    """Refuse any object that the environment's reset would remove as lost (Cell.remove_lost)."""
    for index, (body, spec) in enumerate(zip(bodies, specs, strict=True), start=1):
        label = object_label(where, index, spec.label)
        x, y, z = cell.to_workspace(cell.object_center(body))
        if not cell.in_workspace(body):
            # The belt is wider and longer than the workspace, so a centre below the belt
            # surface means the object left the belt.
            if z < 0.0:
                raise ScenarioError(
                    f"{label}: fell off the belt while settling (its centre ended "
                    f"{-z:.3f} m below the belt surface)"
                )
            raise ScenarioError(
                f"{label}: ended outside the workspace at ({x:.3f}, {y:.3f}) m after settling"
            )
        if cell.in_shoulder_sweep(body):
            raise ScenarioError(
                f"{label}: came to rest in the circle the UR5's shoulder sweeps at "
                f"({x:.3f}, {y:.3f}) m, where no swing to the basket would be free"
            )


@contextlib.contextmanager
def settled_cell(scenario: Scenario, ws: WorkspaceConfig, sim: SimConfig) -> Iterator[Cell]:
    """A work cell holding the scenario's objects, settled as the environment's reset does.

    Args:
        scenario: a statically valid scenario (`load_scenario`).
        ws: workspace and heightmap grid.
        sim: cell settings (feed, settling, penetration tolerance, ...).

    Yields:
        The cell, closed on exit; `cell.objects()` are the scenario's objects in file order.

    Raises:
        ScenarioError: two objects interpenetrate by more than sim.scenario_penetration_tol
            at the start; an object ends outside the workspace, off the belt or in the
            shoulder's sweep after settling.
    """
    with Cell(sim, ws) as cell:
        bodies = cell.place(scenario.objects)
        _check_start(scenario.path, cell, bodies, scenario.objects, sim.scenario_penetration_tol)
        cell.bring_in()
        _check_end(scenario.path, cell, bodies, scenario.objects)
        yield cell


def check_scenario(path: str | Path, ws: WorkspaceConfig, sim: SimConfig) -> Scenario:
    """Load a scenario and settle it in the environment's work cell (see module docstring).

    Args:
        path: the scenario TOML file.
        ws: workspace whose bounds the objects must respect.
        sim: cell settings.

    Returns:
        The validated scenario.

    Raises:
        ScenarioError: any `load_scenario` error (before any physics), or any of
            `settled_cell`'s refusals.
    """
    scenario = load_scenario(path, ws)
    with settled_cell(scenario, ws, sim):
        pass
    return scenario


def _height_panel(height: np.ndarray) -> np.ndarray:
    scale = max(float(height.max()), MIN_HEIGHT_SCALE)
    levels = np.clip(height / scale * 255.0, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(levels, cv2.COLORMAP_VIRIDIS)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def cell_picture(cell: Cell, sim: SimConfig) -> np.ndarray:
    """(H, W, 3) RGB picture of a cell's scene: left to right, the perspective camera's
    view, the colour heightmap and the height heightmap, which maps
    0..max(height, MIN_HEIGHT_SCALE) metres onto the viridis colour map. The heightmaps
    are the observation a decision would see."""
    color, height = cell.observe()
    width = round(PANEL_PIXELS * sim.perspective_resolution[0] / sim.perspective_resolution[1])
    view = cell.sensor.perspective_image(width, PANEL_PIXELS)
    size = (PANEL_PIXELS, PANEL_PIXELS)
    panels = [
        view,
        cv2.resize(color, size, interpolation=cv2.INTER_NEAREST),
        cv2.resize(_height_panel(height), size, interpolation=cv2.INTER_NEAREST),
    ]
    gap = np.full((PANEL_PIXELS, PANEL_GAP, 3), 255, dtype=np.uint8)
    return np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)


def write_picture(picture: np.ndarray, out_png: str | Path) -> None:
    """Write an RGB picture as PNG (its folder is created).

    Raises:
        ScenarioError: the picture cannot be written.
    """
    out = Path(out_png)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        written = cv2.imwrite(str(out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    except (OSError, cv2.error) as error:
        raise ScenarioError(f"{out}: cannot write the picture: {error}") from None
    if not written:
        raise ScenarioError(f"{out}: cannot write the picture (unsupported extension or path)")


def render_scenario(
    path: str | Path, out_png: str | Path, ws: WorkspaceConfig, sim: SimConfig
) -> None:
    """Settle a scenario as `check_scenario` does and write a picture of it (`cell_picture`).

    Args:
        path: the scenario TOML file.
        out_png: picture to write (its folder is created).
        ws: workspace and heightmap grid.
        sim: cell and camera settings.

    Raises:
        ScenarioError: the file fails `check_scenario`, or the picture cannot be written.
    """
    scenario = load_scenario(path, ws)
    with settled_cell(scenario, ws, sim) as cell:
        picture = cell_picture(cell, sim)
    write_picture(picture, out_png)


def render_category(config: Config, category: str, seed: int, out_png: str | Path) -> int:
    """Write a picture (`cell_picture`) of the scene an episode of `category` starts from
    when its scene seed is `seed`: built, fed in and settled by the environment's reset.

    Args:
        config: the environment's configuration.
        category: what `GraspSlideEnv.reset` takes as a density (`min`, `random-min`, ...).
        seed: the scene seed.
        out_png: picture to write.

    Returns:
        The objects in the workspace.

    Raises:
        GsctlError: an unknown category, a mesh that cannot be used, a jammed feed, or a
            picture that cannot be written.
    """
    env = GraspSlideEnv(config)
    try:
        env.reset(seed=seed, options={"density": category})
        picture = cell_picture(env.cell, config.sim)
        objects = len(env.cell.objects())
    finally:
        env.close()
    write_picture(picture, out_png)
    return objects
