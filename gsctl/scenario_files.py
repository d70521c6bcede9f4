"""Scenario files: the TOML format, its static validation and the `complicated` set.

A scenario file (docs/formats.md, "Scenario files") names a scene and lists its
objects; positions are in the workspace frame (x, y: footprint centre; z: the
lowest point's height above the belt, default 0):

    name = "wedged-row"
    description = "five cubes pressed into a row; one free cylinder"
    [[objects]]
    shape = "cube"
    position = [0.00, -0.05]
    yaw = 90.0
    color = [0.9, 0.2, 0.2]

`load_scenario` checks a file statically (no physics, no PyBullet); errors are
`ScenarioError`s naming the file and the object; objects are numbered from 1 in
file order. The settling check lives with the physics, in gsctl.sim.scenario_check;
gsctl.scenarios gathers both.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gsctl.config import WorkspaceConfig
from gsctl.errors import GsctlError
from gsctl.sim.shape_geometry import SHAPE_NAMES, SHAPES, ObjectSpec, footprint_corners

TOP_KEYS = ("name", "description", "objects")
"""Keys allowed at the top level of a scenario file."""
OBJECT_KEYS = ("shape", "position", "yaw", "color")
"""Keys allowed in an [[objects]] table."""
MAX_ABS_YAW = 360.0
"""Largest accepted |yaw|, degrees."""


class ScenarioError(GsctlError):
    """A scenario file or clutter request that cannot be used; the message names file and object."""


@dataclass(frozen=True)
class Scenario:
    """One validated scenario file."""

    name: str
    """The file's `name`."""
    description: str
    """The file's `description` (empty when absent)."""
    objects: tuple[ObjectSpec, ...]
    """The objects, in file order."""
    path: str
    """The file the scenario came from."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def object_label(where: str, index: int, shape: str | None) -> str:
    """How errors name an object: "<file>: object <index> (<shape>)", index from 1."""
    return f"{where}: object {index}" + (f" ({shape})" if shape else "")


def _parse_object(where: str, index: int, table: Any, ws: WorkspaceConfig) -> ObjectSpec:
    if not isinstance(table, dict):
        raise ScenarioError(f"{object_label(where, index, None)}: expected an [[objects]] table")
    shape = table.get("shape")
    if "shape" not in table:
        raise ScenarioError(f"{object_label(where, index, None)}: missing required key 'shape'")
    if not isinstance(shape, str):
        raise ScenarioError(
            f"{object_label(where, index, None)}: 'shape' must be a string, got {shape!r}"
        )
    if shape not in SHAPES:
        raise ScenarioError(
            f"{object_label(where, index, shape)}: unknown shape {shape!r}; "
            f"expected one of {', '.join(SHAPE_NAMES)}"
        )
    label = object_label(where, index, shape)
    unknown = sorted(set(table) - set(OBJECT_KEYS))
    if unknown:
        raise ScenarioError(
            f"{label}: unknown key(s) {', '.join(unknown)}; expected {', '.join(OBJECT_KEYS)}"
        )
    if "position" not in table:
        raise ScenarioError(f"{label}: missing required key 'position' ([x, y] or [x, y, z])")
    position = table["position"]
    if (
        not isinstance(position, list)
        or len(position) not in (2, 3)
        or not all(_is_number(v) for v in position)
    ):
        raise ScenarioError(
            f"{label}: 'position' must be [x, y] or [x, y, z] in metres, got {position!r}"
        )
    x, y = float(position[0]), float(position[1])
    z = float(position[2]) if len(position) == 3 else 0.0
    if z < 0.0:
        raise ScenarioError(f"{label}: position z = {z} m is below the belt (must be >= 0)")
    yaw = table.get("yaw", 0.0)
    if not _is_number(yaw) or abs(yaw) > MAX_ABS_YAW:
        raise ScenarioError(
            f"{label}: 'yaw' must be a number of degrees in [-360, 360], got {yaw!r}"
        )
    color = table.get("color")
    if color is not None and (
        not isinstance(color, list)
        or len(color) != 3
        or not all(_is_number(c) and 0.0 <= c <= 1.0 for c in color)
    ):
        raise ScenarioError(
            f"{label}: 'color' must be [r, g, b] with values in 0..1, got {color!r}"
        )
    corners = footprint_corners(shape, x, y, float(yaw))
    reach = np.abs(corners).max(axis=0)
    for axis, extent in zip("xy", reach, strict=True):
        if extent > ws.half + 1e-9:
            raise ScenarioError(
                f"{label}: footprint reaches |{axis}| = {extent:.3f} m, outside the workspace "
                f"(|x|, |y| <= {ws.half:.3f} m)"
            )
    return ObjectSpec(
        shape=shape,
        position=(x, y, z),
        yaw=float(yaw),
        color=None if color is None else (float(color[0]), float(color[1]), float(color[2])),
    )


def load_scenario(path: str | Path, ws: WorkspaceConfig | None = None) -> Scenario:
    """Read and statically validate one scenario file.

    Args:
        path: the TOML file.
        ws: workspace whose bounds the footprints must respect (default WorkspaceConfig()).

    Raises:
        ScenarioError: unreadable or not TOML, missing or unknown keys, no objects,
            unknown shapes, ill-formed position / yaw / colour, footprint outside the
            workspace. The message names the file and the object.
    """
    ws = ws or WorkspaceConfig()
    where = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise ScenarioError(f"{where}: cannot read the file: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{where}: not valid TOML: {error}") from None
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        raise ScenarioError(
            f"{where}: unknown key(s) {', '.join(unknown)}; expected {', '.join(TOP_KEYS)}"
        )
    if "name" not in data:
        raise ScenarioError(f"{where}: missing required key 'name'")
    name = data["name"]
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError(f"{where}: 'name' must be a non-empty string, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError(f"{where}: 'description' must be a string, got {description!r}")
    objects = data.get("objects")
    if not objects:
        raise ScenarioError(f"{where}: no objects (add at least one [[objects]] table)")
    if not isinstance(objects, list):
        raise ScenarioError(f"{where}: 'objects' must be a list of [[objects]] tables")
    specs = tuple(
        _parse_object(where, index, table, ws) for index, table in enumerate(objects, start=1)
    )
    return Scenario(name=name, description=description, objects=specs, path=where)


def complicated_scenarios(root: Path | None = None) -> list[Path]:
    """The scenario files of the `complicated` density, sorted by name.

    Args:
        root: folder of .toml files; default the repository's scenarios/complicated/.

    Raises:
        ScenarioError: the folder does not exist or holds no .toml file.
    """
    folder = Path(root) if root is not None else _default_complicated_root()
    if not folder.is_dir():
        raise ScenarioError(f"{folder}: no such scenario folder")
    files = sorted(folder.glob("*.toml"))
    if not files:
        raise ScenarioError(f"{folder}: no .toml scenario files")
    return files


def _default_complicated_root() -> Path:
    return Path(__file__).resolve().parent.parent / "scenarios" / "complicated"
