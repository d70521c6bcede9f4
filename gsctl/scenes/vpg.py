"""VPG's simulation benchmark: its test-case files as gsctl scenarios, and its published figures.

VPG (Zeng et al. 2018) tests in V-REP on 11 hand-designed arrangements of its block meshes
(Table II) and on random clutter of 30 blocks (Table I). A test case is a text file, one
object per line:

    mesh r g b x y z rx ry rz

mesh file name, colour (0..1), position (m) and Euler angles (rad) in VPG's world frame,
whose workspace is x in [-0.724, -0.276], y in [-0.224, 0.224] (centre (-0.5, 0)), z up
from the table. `import_cases` turns such files into gsctl scenario files.

The conversion, as worked out from the 11 files:

- Angles: V-REP's convention, R = Rx(rx) Ry(ry) Rz(rz) (rotations about the moving axes,
  x first). It rotates V-REP's frame of the imported shape, not the OBJ file's own frame:
  V-REP re-frames a mesh when it imports it. `SHAPE_FRAMES` holds that frame for each of
  VPG's meshes, found from the files (docs/vpg.md): with it, 104 of the 105 objects that
  lie on or beside the table have their lowest point 1.0 +- 0.6 mm above it (most likely
  V-REP's contact margin), and the one that does not lies in an upturned arch.
- Position: the workspace frame's origin is VPG's workspace centre, axes parallel, so a
  point moves by (+0.5, 0, 0) m. gsctl's z is an object's lowest point above the belt;
  VPG's 1 mm rest gap (`REST_GAP_M`) is taken off, so resting objects start on the belt.
- Orientation: a rest pose within `FLAT_SNAP_DEG` of lying on a face of the shape frame
  is made exact, so a saved 0.3-degree tilt does not start the object on an edge. The
  rotation becomes gsctl's roll, pitch and yaw (R = Rz(yaw) Ry(pitch) Rx(roll)).
- Lines outside VPG's workspace bounds (beside the table, or fallen far below it) are
  dropped, each with a note.

Pure numpy (no torch, no PyBullet): the convex decompositions of concave meshes are made
by the `decompose` function the caller passes (gsctl.sim.shapes.write_decomposition).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gsctl.core.config import WorkspaceConfig
from gsctl.core.errors import GsctlError
from gsctl.scenes.mesh_geometry import MeshError, decomposition_path, load_mesh
from gsctl.scenes.shape_geometry import (
    MESH,
    ObjectSpec,
    base_offset,
    object_corners,
    rotation_matrix,
)

VPG_WORKSPACE_M: tuple[tuple[float, float], ...] = (
    (-0.724, -0.276),
    (-0.224, 0.224),
    (-0.0001, 0.4),
)
"""VPG's workspace limits in its world frame, metres: x, y, z (its `workspace_limits`)."""
VPG_CENTER_M: tuple[float, float, float] = (-0.5, 0.0, 0.0)
"""VPG's workspace centre on its table, world frame, metres: the workspace frame's origin."""
REST_GAP_M = 0.001
"""Height of a resting object's lowest point above VPG's table in its files, metres."""
FLAT_SNAP_DEG = 5.0
"""A shape-frame axis this close to vertical is made vertical, degrees."""
LINE_FIELDS = ("mesh", "r", "g", "b", "x", "y", "z", "rx", "ry", "rz")
"""The fields of one test-case line."""
POSITION_DIGITS = 4
"""Decimals of the positions written, metres (0.1 mm)."""
ANGLE_DIGITS = 2
"""Decimals of the angles written, degrees."""
COLOR_DIGITS = 4
"""Decimals of the colours written."""
GIMBAL_COS = 1e-6
"""Below this |cos(pitch)| roll and yaw are one turn and roll is written as 0."""
MESH_FOLDER = "blocks"
"""Sub-folder of the output that receives the meshes (and their decompositions)."""


_CYCLE = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

SHAPE_FRAMES: dict[str, np.ndarray] = {
    "0.obj": rotation_matrix(0.0, 90.0, 0.0),
    "1.obj": rotation_matrix(0.0, 90.0, 0.0),
    "2.obj": rotation_matrix(-15.39, 0.0, 0.0),
    "3.obj": rotation_matrix(0.0, 90.0, 0.0),
    "4.obj": np.eye(3),
    "6.obj": np.eye(3),
    "7.obj": _CYCLE,
    "8.obj": rotation_matrix(0.0, 90.0, 0.0),
}
"""For each of VPG's meshes, F with v_frame = F v_file: the frame VPG's angles rotate.

Found from the test cases (docs/vpg.md). Its z axis is the mesh's axis of least inertia
and its x axis that of most (the cylinder 8.obj aside, whose axis is its frame's x); the
square slab 2.obj is turned 15.39 degrees about x in its file, and its frame follows its
sides. 3.obj is in no test case and takes the rule."""

PUBLISHED: tuple[tuple[str, str, float | None, float | None, float | None], ...] = (
    ("VPG, Table I (30 random blocks)", "vpg-random", 1.000, 0.677, 0.609),
    ("VPG, Table II (11 hard cases)", "vpg-hard", 0.827, 0.772, 0.601),
    ("SPOT (Hundt et al. 2020), hard cases", "vpg-hard", 0.95, None, None),
)
"""Published figures: (source, category, completion, grasp success, action efficiency) as
fractions; None where the source gives none here."""


class VpgImportError(GsctlError):
    """A VPG test-case file or mesh that cannot be converted; the message names file and line."""


@dataclass(frozen=True)
class CaseObject:
    """One object line of a test case, in VPG's frame."""

    line: int
    """Line number in the file, from 1."""
    mesh: str
    """Mesh file name."""
    color: tuple[float, float, float]
    """RGB, 0..1."""
    position: tuple[float, float, float]
    """VPG world frame, metres: the shape frame's origin."""
    euler: tuple[float, float, float]
    """V-REP Euler angles rx, ry, rz, radians."""


def vpg_rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """V-REP's rotation of Euler angles (radians): Rx(rx) Ry(ry) Rz(rz), (3, 3)."""
    ax, ay, az = (math.degrees(a) for a in (rx, ry, rz))
    return (
        rotation_matrix(ax, 0.0, 0.0)
        @ rotation_matrix(0.0, ay, 0.0)
        @ rotation_matrix(0.0, 0.0, az)
    )


def roll_pitch_yaw(rot: np.ndarray) -> tuple[float, float, float]:
    """Degrees (roll, pitch, yaw) with rot = Rz(yaw) Ry(pitch) Rx(roll); pitch in
    [-90, 90]. At pitch +-90 (roll and yaw turn about the same axis) roll is 0."""
    pitch = math.asin(max(-1.0, min(1.0, -rot[2, 0])))
    if abs(math.cos(pitch)) > GIMBAL_COS:
        roll = math.atan2(rot[2, 1], rot[2, 2])
        yaw = math.atan2(rot[1, 0], rot[0, 0])
    else:
        roll = 0.0
        yaw = math.atan2(-rot[0, 1], rot[1, 1])
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def _snap_flat(frame_axes: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """`rot` turned by the least rotation that makes the most vertical shape-frame axis
    vertical, when that axis is within FLAT_SNAP_DEG of it; else `rot` itself.

    Args:
        frame_axes: (3, 3) the shape frame's axes in the world, as columns.
        rot: (3, 3) the mesh file's rotation into the world.
    """
    k = int(np.argmax(np.abs(frame_axes[2])))
    axis = frame_axes[:, k] * math.copysign(1.0, frame_axes[2, k])
    tilt = math.degrees(math.acos(min(1.0, axis[2])))
    if tilt == 0.0 or tilt > FLAT_SNAP_DEG:
        return rot
    # Rodrigues: the rotation about axis x z that takes `axis` onto z.
    turn = np.cross(axis, [0.0, 0.0, 1.0])
    s, c = float(np.linalg.norm(turn)), float(axis[2])
    k_mat = np.array([[0.0, -turn[2], turn[1]], [turn[2], 0.0, -turn[0]], [-turn[1], turn[0], 0.0]])
    fix = np.eye(3) + k_mat + k_mat @ k_mat * ((1.0 - c) / (s * s))
    return fix @ rot


def parse_case(path: Path) -> list[CaseObject]:
    """The object lines of one test-case file.

    Raises:
        VpgImportError: unreadable file, a line without exactly 10 fields, a field that is
            not a number, a colour outside 0..1; the message names the file and line.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise VpgImportError(f"{path}: cannot read the test case: {error}") from None
    objects = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        where = f"{path}: line {number}"
        if len(fields) != len(LINE_FIELDS):
            raise VpgImportError(
                f"{where}: expected {len(LINE_FIELDS)} fields ({' '.join(LINE_FIELDS)}), "
                f"got {len(fields)}"
            )
        try:
            values = [float(v) for v in fields[1:]]
        except ValueError:
            raise VpgImportError(f"{where}: fields 2-10 must be numbers") from None
        if not all(math.isfinite(v) for v in values):
            raise VpgImportError(f"{where}: fields 2-10 must be finite numbers")
        r, g, b, x, y, z, rx, ry, rz = values
        if not all(0.0 <= c <= 1.0 for c in (r, g, b)):
            raise VpgImportError(f"{where}: colour (r g b) must lie in 0..1")
        objects.append(CaseObject(number, fields[0], (r, g, b), (x, y, z), (rx, ry, rz)))
    if not objects:
        raise VpgImportError(f"{path}: no object lines")
    return objects


def in_vpg_workspace(position: Sequence[float]) -> bool:
    """Whether a VPG world point lies inside VPG's workspace limits."""
    return all(low <= v <= high for v, (low, high) in zip(position, VPG_WORKSPACE_M, strict=True))


def convert_object(obj: CaseObject, mesh_path: str) -> ObjectSpec:
    """The gsctl object of one in-workspace VPG object (workspace frame, see module docstring).

    Args:
        obj: the object line.
        mesh_path: the mesh file the spec names (its vertices give the lowest point and the
            footprint).

    Raises:
        MeshError: the mesh cannot be used.
        KeyError: the mesh has no entry in SHAPE_FRAMES.
    """
    frame = SHAPE_FRAMES[obj.mesh]
    euler = vpg_rotation(*obj.euler)
    rot = _snap_flat(euler, euler @ frame)
    roll, pitch, yaw = (round(a, ANGLE_DIGITS) + 0.0 for a in roll_pitch_yaw(rot))
    spec = ObjectSpec(
        shape=MESH,
        position=(0.0, 0.0, 0.0),
        yaw=yaw,
        color=tuple(round(c, COLOR_DIGITS) for c in obj.color),  # type: ignore[arg-type]
        roll=roll,
        pitch=pitch,
        mesh=mesh_path,
    )
    # The base point (footprint centre on the lowest point) after roll and pitch, then yawed.
    base = base_offset(spec)
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    x = obj.position[0] + c * base[0] - s * base[1] - VPG_CENTER_M[0]
    y = obj.position[1] + s * base[0] + c * base[1] - VPG_CENTER_M[1]
    z = max(0.0, obj.position[2] + base[2] - REST_GAP_M - VPG_CENTER_M[2])
    position = tuple(round(float(v), POSITION_DIGITS) + 0.0 for v in (x, y, z))
    return dataclasses.replace(spec, position=position)


def default_mesh_folder(case: Path) -> Path:
    """Where VPG keeps the meshes of a case file: `blocks/` beside its folder (VPG's
    simulation/test-cases and simulation/blocks), else beside the file."""
    beside_folder = case.resolve().parent.parent / MESH_FOLDER
    return beside_folder if beside_folder.is_dir() else case.resolve().parent / MESH_FOLDER


@dataclass(frozen=True)
class ImportedCase:
    """One converted test case."""

    source: Path
    """The test-case file."""
    name: str
    """Scenario name (the file's stem)."""
    objects: tuple[ObjectSpec, ...]
    """The kept objects, in file order; `mesh` is the mesh's path relative to the output."""
    lines: tuple[int, ...]
    """The line of each kept object."""
    notes: tuple[str, ...]
    """One note per dropped line."""


def convert_case(
    path: Path, meshes: Path, ws: WorkspaceConfig | None = None
) -> tuple[ImportedCase, dict[str, Path]]:
    """Convert one test case without writing anything.

    Args:
        path: the test-case file.
        meshes: the folder of its mesh files.
        ws: the workspace the footprints must fit (default WorkspaceConfig()).

    Returns:
        The case (objects name their meshes as `blocks/<file>`) and the mesh files it uses,
        by file name.

    Raises:
        VpgImportError: a bad line, a missing or unusable mesh, a mesh without a known VPG
            frame, no object left inside the workspace; the message names file and line.
    """
    ws = ws or WorkspaceConfig()
    used: dict[str, Path] = {}
    kept, lines, notes = [], [], []
    for obj in parse_case(path):
        where = f"{path}: line {obj.line} ({obj.mesh})"
        if obj.mesh not in SHAPE_FRAMES:
            raise VpgImportError(
                f"{where}: no known VPG frame for mesh {obj.mesh!r}; "
                f"expected one of {', '.join(SHAPE_FRAMES)}"
            )
        source = meshes / obj.mesh
        try:
            load_mesh(source)
        except MeshError as error:
            raise VpgImportError(f"{where}: {error}") from None
        x, y, z = obj.position
        if not in_vpg_workspace(obj.position):
            notes.append(
                f"{path}: line {obj.line} ({obj.mesh} at ({x:.3f}, {y:.3f}, {z:.3f}) m) lies "
                "outside VPG's workspace; dropped"
            )
            continue
        spec = convert_object(obj, str(source))
        reach = float(np.abs(object_corners(spec, *spec.position[:2])).max())
        if reach > ws.half:
            notes.append(
                f"{path}: line {obj.line} ({obj.mesh}): its footprint reaches {reach:.3f} m "
                f"from the centre, beyond the workspace's {ws.half:.3f} m; dropped"
            )
            continue
        used[obj.mesh] = source
        kept.append(spec)
        lines.append(obj.line)
    if not kept:
        raise VpgImportError(f"{path}: no object inside VPG's workspace")
    relative = tuple(
        dataclasses.replace(spec, mesh=f"{MESH_FOLDER}/{Path(spec.mesh).name}") for spec in kept
    )
    case = ImportedCase(path, path.stem, relative, tuple(lines), tuple(notes))
    return case, used


def _number(value: float, digits: int) -> str:
    text = f"{value:.{digits}f}".rstrip("0")
    return text + "0" if text.endswith(".") else text


def scenario_text(case: ImportedCase) -> str:
    """The scenario TOML of a converted case (docs/formats.md, "Scenario files")."""
    meshes = ", ".join(sorted({Path(o.mesh).name for o in case.objects}))
    out = [
        f"# VPG's test case {case.source.name} (Zeng et al. 2018, BSD 2-Clause: LICENSE),",
        "# converted by `gsctl scenario import-vpg`; each object names its line there.",
        "",
        f'name = "{case.name}"',
        f'description = "VPG test case {case.name}: {len(case.objects)} objects ({meshes})"',
    ]
    for spec, line in zip(case.objects, case.lines, strict=True):
        position = ", ".join(_number(v, POSITION_DIGITS) for v in spec.position)
        color = ", ".join(_number(v, COLOR_DIGITS) for v in spec.color or ())
        out += [
            "",
            f"# line {line}",
            "[[objects]]",
            f'shape = "{MESH}"',
            f'mesh = "{spec.mesh}"',
            f"position = [{position}]",
        ]
        out += [
            f"{key} = {_number(value, ANGLE_DIGITS)}"
            for key, value in (("roll", spec.roll), ("pitch", spec.pitch), ("yaw", spec.yaw))
            if value != 0.0
        ]
        out.append(f"color = [{color}]")
    return "\n".join(out) + "\n"


Decompose = Callable[[Path, Path, Path], int]
"""Writes the convex decomposition of a mesh (mesh, output OBJ, log) and returns its part
count (gsctl.sim.shapes.write_decomposition)."""


def import_cases(
    cases: Sequence[Path],
    out: Path,
    meshes: Path | None = None,
    decompose: Decompose | None = None,
    ws: WorkspaceConfig | None = None,
) -> list[ImportedCase]:
    """Convert VPG test cases into scenario files in `out`, with the meshes they use.

    Every input is read and checked before anything is written. The files are made in a
    temporary folder beside `out` and then moved into it, each one whole: `out/<case>.toml`,
    `out/blocks/<mesh>.obj` for the meshes the cases use and the other VPG meshes beside
    them and, for a mesh `decompose` splits into more than one convex part,
    `out/blocks/<mesh>_vhacd.obj`.

    Args:
        cases: test-case files.
        out: output folder (created when missing; files of the same name are replaced).
        meshes: folder of the meshes (default: `default_mesh_folder` of each case).
        decompose: makes the convex decompositions; None writes none (every mesh then
            collides as its convex hull).
        ws: the workspace the footprints must fit.

    Returns:
        The converted cases, in the order given; their notes name the dropped lines.

    Raises:
        VpgImportError: a bad or missing input (see `convert_case`), no case given, two
            cases with the same name, or files that cannot be written.
    """
    if not cases:
        raise VpgImportError("import-vpg: no test-case file given")
    converted: list[ImportedCase] = []
    sources: dict[str, Path] = {}
    for path in cases:
        case, used = convert_case(Path(path), meshes or default_mesh_folder(Path(path)), ws)
        if any(c.name == case.name for c in converted):
            raise VpgImportError(f"{path}: a second case named {case.name!r}")
        for name, source in used.items():
            if name in sources and sources[name].resolve() != source.resolve():
                raise VpgImportError(
                    f"{path}: mesh {name} comes from {source} and from {sources[name]}"
                )
            sources[name] = source
        converted.append(case)
    # Every VPG mesh beside the ones used goes along too: `vpg-random` draws from them all.
    for folder in {source.parent for source in sources.values()}:
        for name in SHAPE_FRAMES:
            if name not in sources and (folder / name).is_file():
                try:
                    load_mesh(folder / name)
                except MeshError as error:
                    raise VpgImportError(str(error)) from None
                sources[name] = folder / name
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
        # mkdtemp's folder is private; the output is an ordinary folder.
        staging.chmod(0o755)
    except OSError as error:
        raise VpgImportError(f"{out}: cannot create the output folder: {error}") from None
    try:
        _stage(staging, converted, sources, decompose)
        _move_in(staging, out)
    except OSError as error:
        raise VpgImportError(f"{out}: cannot write the scenarios: {error}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return converted


def _stage(
    staging: Path,
    cases: Sequence[ImportedCase],
    sources: dict[str, Path],
    decompose: Decompose | None,
) -> None:
    folder = staging / MESH_FOLDER
    folder.mkdir()
    for name, source in sorted(sources.items()):
        shutil.copyfile(source, folder / name)
        if decompose is None:
            continue
        target = decomposition_path(folder / name)
        log = staging / f"{name}.vhacd.log"
        if decompose(folder / name, target, log) <= 1:
            # Convex: its hull is its shape; a one-part file would only blur it.
            target.unlink(missing_ok=True)
        log.unlink(missing_ok=True)
    for case in cases:
        (staging / f"{case.name}.toml").write_text(scenario_text(case), encoding="utf-8")


def _move_in(staging: Path, out: Path) -> None:
    """Move the staged files into `out`, each with one rename."""
    if not out.exists():
        os.replace(staging, out)
        staging.mkdir()  # for the caller's clean-up
        return
    for source in sorted(staging.rglob("*")):
        if source.is_dir():
            continue
        target = out / source.relative_to(staging)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(source, target)


TABLE_HEADERS = ("", "category", "episodes", "completion %", "grasp success %",
                 "action efficiency %")  # fmt: skip
"""Headers of the VPG table (`vpg_table`): VPG's Tables I and II columns, in percent."""


def _percent(value: float | None, ci: float | None = None) -> str:
    if value is None or math.isnan(value):
        return "-"
    text = f"{100.0 * value:.1f}"
    return text if ci is None or math.isnan(ci) else f"{text} ± {100.0 * ci:.1f}"


def vpg_table(summary: Sequence[Mapping[str, Any]], label: str) -> list[tuple[str, ...]]:
    """Rows of VPG's Table I / II columns: the measured summary rows, then PUBLISHED.

    Args:
        summary: summary.csv rows (gsctl.eval.evaluation.summarize) of vpg-random / vpg-hard.
        label: what measured them (e.g. "gsctl learned, rules gsctl").

    Returns:
        Rows of TABLE_HEADERS strings; metrics in percent with their 95% half-widths.
    """
    rows = [
        (
            label,
            row["category"],
            str(row["episodes"]),
            _percent(row["completion"], row.get("completion_ci95")),
            _percent(row["grasp_success"], row.get("grasp_success_ci95")),
            _percent(row["action_efficiency"], row.get("action_efficiency_ci95")),
        )
        for row in summary
    ]
    rows += [
        (source, category, "-", _percent(completion), _percent(grasp), _percent(efficiency))
        for source, category, completion, grasp, efficiency in PUBLISHED
    ]
    return rows
