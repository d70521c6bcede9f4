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
    [[objects]]
    shape = "mesh"
    mesh = "blocks/1.obj"          # relative to the scenario file
    position = [0.05, 0.08, 0.0]
    roll = -90.0                   # about x, then pitch about y, then yaw about z
    [[objects]]
    shape = "object"               # a novel object, made the blocks' size (docs/novel.md)
    object = "daily/mug"           # random/NNN, daily/NAME, or a URDF or OBJ file
    position = [-0.08, 0.0]

`load_scenario` checks a file statically (no physics, no PyBullet); errors are
`ScenarioError`s naming the file and the object; objects are numbered from 1 in
file order. The settling check lives with the physics, in gsctl.sim.scenario_check;
gsctl.scenes.scenarios gathers both.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gsctl.core.config import COMPLICATED, SCENARIO_SETS, WorkspaceConfig
from gsctl.core.errors import GsctlError
from gsctl.scenes.mesh_geometry import MeshError, load_mesh
from gsctl.scenes.novel_objects import file_object
from gsctl.scenes.object_sets import ObjectSetError, catalogue_object
from gsctl.scenes.shape_geometry import MESH, SHAPE_NAMES, SHAPES, ObjectSpec, object_corners

TOP_KEYS = ("name", "description", "objects")
"""Keys allowed at the top level of a scenario file."""
OBJECT_KEYS = ("shape", "position", "yaw", "color", "roll", "pitch", "mesh", "object")
"""Keys allowed in an [[objects]] table (`mesh` only, and always, with shape "mesh";
`object` only, and always, with shape "object")."""
NOVEL = "object"
"""Shape name, in a scenario file, of a novel object (gsctl.scenes.object_sets): its
`object` key names it, and it becomes a MESH object of its prepared mesh."""
OBJECT_FILE_SUFFIXES = (".urdf", ".obj")
"""An `object` ending so is a file (relative to the scenario); else a catalogue name."""
MAX_ABS_YAW = 360.0
"""Largest accepted |yaw|, |roll| and |pitch|, degrees."""
ANGLE_KEYS = ("roll", "pitch", "yaw")
"""The orientation keys, degrees: about x, then y, then z (fixed axes)."""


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
    if shape not in SHAPES and shape not in (MESH, NOVEL):
        raise ScenarioError(
            f"{object_label(where, index, shape)}: unknown shape {shape!r}; "
            f"expected one of {', '.join(SHAPE_NAMES)}, {MESH} or {NOVEL}"
        )
    named = table.get(shape) if shape in (MESH, NOVEL) else None
    kind = f"{shape} {named}" if isinstance(named, str) else shape
    label = object_label(where, index, kind)
    unknown = sorted(set(table) - set(OBJECT_KEYS))
    if unknown:
        raise ScenarioError(
            f"{label}: unknown key(s) {', '.join(unknown)}; expected {', '.join(OBJECT_KEYS)}"
        )
    if shape != NOVEL and "object" in table:
        raise ScenarioError(f"{label}: 'object' is only for shape = \"{NOVEL}\"")
    if shape == NOVEL:
        if "mesh" in table:
            raise ScenarioError(f"{label}: 'mesh' is only for shape = \"{MESH}\"")
        mesh_path = _novel_mesh(where, label, table)
        shape = MESH
    else:
        mesh_path = _mesh_path(where, label, shape, table)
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
    angles = {key: table.get(key, 0.0) for key in ANGLE_KEYS}
    for key, value in angles.items():
        if not _is_number(value) or abs(value) > MAX_ABS_YAW:
            raise ScenarioError(
                f"{label}: '{key}' must be a number of degrees in [-360, 360], got {value!r}"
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
    spec = ObjectSpec(
        shape=shape,
        position=(x, y, z),
        yaw=float(angles["yaw"]),
        color=None if color is None else (float(color[0]), float(color[1]), float(color[2])),
        roll=float(angles["roll"]),
        pitch=float(angles["pitch"]),
        mesh=mesh_path,
    )
    try:
        corners = object_corners(spec, x, y)
    except MeshError as error:
        raise ScenarioError(f"{label}: {error}") from None
    reach = np.abs(corners).max(axis=0)
    for axis, extent in zip("xy", reach, strict=True):
        if extent > ws.half + 1e-9:
            raise ScenarioError(
                f"{label}: footprint reaches |{axis}| = {extent:.3f} m, outside the workspace "
                f"(|x|, |y| <= {ws.half:.3f} m)"
            )
    return spec


def _mesh_path(where: str, label: str, shape: str, table: dict[str, Any]) -> str:
    """The checked mesh file of a mesh object (relative paths from the scenario's folder),
    or "" for a built-in shape."""
    if shape != MESH:
        if "mesh" in table:
            raise ScenarioError(f"{label}: 'mesh' is only for shape = \"{MESH}\"")
        return ""
    mesh = table.get("mesh")
    if mesh is None:
        raise ScenarioError(f"{label}: missing required key 'mesh' (the OBJ file of the object)")
    if not isinstance(mesh, str) or not mesh.strip():
        raise ScenarioError(f"{label}: 'mesh' must be a file name, got {mesh!r}")
    path = (Path(where).parent / mesh).resolve()
    try:
        load_mesh(path)
    except MeshError as error:
        raise ScenarioError(f"{label}: {error}") from None
    return str(path)


def _novel_mesh(where: str, label: str, table: dict[str, Any]) -> str:
    """The prepared mesh of a novel object: a catalogue name (`daily/mug`, `random/903`)
    or a URDF or OBJ file relative to the scenario's folder, made the blocks' size."""
    name = table.get("object")
    if name is None:
        raise ScenarioError(
            f"{label}: missing required key 'object' (random/NNN, daily/NAME or a file)"
        )
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError(f"{label}: 'object' must be a name or a file, got {name!r}")
    try:
        if name.lower().endswith(OBJECT_FILE_SUFFIXES):
            return file_object(Path(where).parent / name).prepare()
        return catalogue_object(name).prepare()
    except (MeshError, ObjectSetError) as error:
        raise ScenarioError(f"{label}: {error}") from None


def load_scenario(path: str | Path, ws: WorkspaceConfig | None = None) -> Scenario:
    """Read and statically validate one scenario file.

    Args:
        path: the TOML file.
        ws: workspace whose bounds the footprints must respect (default WorkspaceConfig()).

    Raises:
        ScenarioError: unreadable or not TOML, missing or unknown keys, no objects,
            unknown shapes, ill-formed position / angles / colour, a mesh file that is
            missing, not OBJ or without faces, a novel object that is unknown, cannot
            be read or that no scale makes graspable, footprint outside the workspace.
            The message names the file and the object.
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
    return scenario_set_files(COMPLICATED, root)


def scenario_set_files(category: str, root: Path | None = None) -> list[Path]:
    """The scenario files of a scenario-set category (gsctl.core.config.SCENARIO_SETS), sorted
    by name.

    Args:
        category: e.g. "complicated" or "vpg-hard".
        root: folder of .toml files; default the category's folder under the repository's
            scenarios/.

    Raises:
        ScenarioError: an unknown category, or the folder does not exist or holds no .toml
            file.
    """
    if category not in SCENARIO_SETS:
        raise ScenarioError(
            f"unknown scenario set {category!r}; expected one of {', '.join(SCENARIO_SETS)}"
        )
    folder = Path(root) if root is not None else scenarios_root() / SCENARIO_SETS[category].folder
    if not folder.is_dir():
        raise ScenarioError(f"{folder}: no such scenario folder")
    files = sorted(folder.glob("*.toml"))
    if not files:
        raise ScenarioError(f"{folder}: no .toml scenario files")
    return files


def scenarios_root() -> Path:
    """The repository's scenarios/ folder."""
    return Path(__file__).resolve().parents[2] / "scenarios"
