"""Novel objects: meshes from pybullet_data (or a file), made the blocks' size, as mesh objects.

A novel object starts from a *source*, a URDF or an OBJ file: pybullet_data's mug, duck,
teddy bear, soccer ball, Lego brick and Jenga block, its 1,000 procedurally generated
objects (random_urdfs/000..999), or a file a scenario names. `NovelObject.prepare`
turns it into the two files a mesh object (gsctl.scenes.mesh_geometry) is built from,
written once into the cache (`cache_root()`) and used as they are afterwards:

- `<name>.obj`: the visual mesh, in the URDF link's frame (the visual's origin and scale
  applied), scaled by `gsctl.scenes.object_fit.fit_scale`, triangles only;
- `<name>_vhacd.obj`: its collision geometry, one OBJ object per convex part, scaled
  alike. It is the URDF's own collision element, as PyBullet reads it: a collision OBJ is
  a compound of one convex hull per object in it (the procedural objects and the mug,
  duck, teddy bear come so decomposed), a box, sphere or cylinder is that solid (as a
  polyhedron). A bare OBJ source collides as the decomposition stored beside it
  (`<stem>_vhacd.obj`), else as one hull per object in it.

Like every mesh object it is wood-like (650 kg/m^3 times the volume its visual mesh
encloses) with the blocks' friction. A `source.json` beside the files records what they
were made from (the source files' SHA-256, the fit's limits), so a changed source or rule
makes them anew.

Pure numpy and the standard library: no PyBullet.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
import math
import os
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsctl.core.results import atomic_write_text
from gsctl.scenes import object_fit
from gsctl.scenes.mesh_geometry import DECOMPOSITION_SUFFIX, MeshError, face_index
from gsctl.scenes.object_fit import Fit, fit_scale
from gsctl.scenes.shape_geometry import rotation_matrix

CACHE_ENV = "GSCTL_CACHE_DIR"
"""Environment variable naming gsctl's cache folder (default: the user's cache folder)."""
FORMAT = 1
"""Version of the prepared files' layout; another version makes them anew."""
SPHERE_RINGS = 12
"""Rings of latitude of the polyhedron that stands for a URDF sphere."""
SPHERE_SEGMENTS = 24
"""Segments of longitude of that polyhedron (and of a URDF cylinder's polygon)."""

Part = tuple[np.ndarray, np.ndarray]
"""One piece of a mesh: vertices (V, 3) metres and triangles (F, 3) indexing them."""


def cache_root() -> Path:
    """gsctl's cache folder: $GSCTL_CACHE_DIR, else $XDG_CACHE_HOME/gsctl, else
    ~/.cache/gsctl."""
    chosen = os.environ.get(CACHE_ENV)
    if chosen:
        return Path(chosen)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gsctl"


def pybullet_data_root() -> Path:
    """pybullet_data's folder (installed with pybullet), found without importing pybullet.

    Raises:
        MeshError: pybullet_data is not installed.
    """
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:
        raise MeshError("pybullet_data: not installed (it comes with pybullet)")
    return Path(next(iter(spec.submodule_search_locations)))


# --------------------------------------------------------------------------- reading sources


def read_obj_parts(path: Path) -> list[Part]:
    """The objects (`o` statements) of an OBJ file, each with its own vertices and
    triangles; a file without `o` lines is one part.

    Raises:
        MeshError: unreadable, not text, a malformed `v` or `f` line, or no face.
    """
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise MeshError(f"{path}: not an OBJ file (not text)") from None
    except OSError as error:
        raise MeshError(f"{path}: cannot read the mesh: {error.strerror or error}") from None
    vertices: list[list[float]] = []
    groups: list[list[list[int]]] = [[]]
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if fields[0] == "o" and groups[-1]:
            groups.append([])
        elif fields[0] == "v":
            try:
                values = [float(v) for v in fields[1:4]]
            except ValueError:
                raise MeshError(
                    f"{path}: line {number}: vertex coordinates are not numbers"
                ) from None
            if len(values) != 3 or not all(math.isfinite(v) for v in values):
                raise MeshError(f"{path}: line {number}: a vertex needs three finite coordinates")
            vertices.append(values)
        elif fields[0] == "f":
            corners = [
                face_index(token, len(vertices), f"{path}: line {number}") for token in fields[1:]
            ]
            if len(corners) < 3:
                raise MeshError(f"{path}: line {number}: a face needs at least three vertices")
            groups[-1].extend(
                [corners[0], corners[k], corners[k + 1]] for k in range(1, len(corners) - 1)
            )
    every = np.asarray(vertices, dtype=float).reshape(-1, 3)
    parts = []
    for faces in groups:
        if not faces:
            continue
        index = np.asarray(faces, dtype=np.int64)
        used, local = np.unique(index, return_inverse=True)
        parts.append((every[used], local.reshape(-1, 3)))
    if not parts:
        raise MeshError(f"{path}: not a mesh: no face ('f') lines")
    return parts


def _numbers(text: str | None, count: int, default: float, where: str) -> np.ndarray:
    if text is None:
        return np.full(count, default)
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        raise MeshError(f"{where}: {text!r} is not {count} numbers") from None
    if len(values) == 1 and count == 3:
        values = values * 3
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise MeshError(f"{where}: {text!r} is not {count} numbers")
    return np.asarray(values)


def _box(size: np.ndarray) -> Part:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]  # fmt: skip
    return corners * size / 2.0, np.asarray(faces, dtype=np.int64)


def _sphere(radius: float) -> Part:
    """A closed polyhedron inscribed in a sphere: poles and SPHERE_RINGS - 1 rings."""
    points = [(0.0, 0.0, radius)]
    for i in range(1, SPHERE_RINGS):
        polar = math.pi * i / SPHERE_RINGS
        for j in range(SPHERE_SEGMENTS):
            azimuth = 2.0 * math.pi * j / SPHERE_SEGMENTS
            ring = radius * math.sin(polar)
            points.append(
                (ring * math.cos(azimuth), ring * math.sin(azimuth), radius * math.cos(polar))
            )
    points.append((0.0, 0.0, -radius))
    n, bottom = SPHERE_SEGMENTS, len(points) - 1

    def ring(i: int, j: int) -> int:
        return 1 + (i - 1) * n + j % n

    faces = [(0, ring(1, j), ring(1, j + 1)) for j in range(n)]
    for i in range(1, SPHERE_RINGS - 1):
        for j in range(n):
            faces += [(ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)),
                      (ring(i, j), ring(i + 1, j + 1), ring(i, j + 1))]  # fmt: skip
    faces += [(bottom, ring(SPHERE_RINGS - 1, j + 1), ring(SPHERE_RINGS - 1, j)) for j in range(n)]
    return np.asarray(points), np.asarray(faces, dtype=np.int64)


def _cylinder(radius: float, length: float) -> Part:
    """A closed prism of SPHERE_SEGMENTS sides along z, centred on the origin."""
    n = SPHERE_SEGMENTS
    ring = [
        (radius * math.cos(2 * math.pi * j / n), radius * math.sin(2 * math.pi * j / n))
        for j in range(n)
    ]
    points = [(x, y, -length / 2) for x, y in ring] + [(x, y, length / 2) for x, y in ring]
    faces = []
    for j in range(n):
        k = (j + 1) % n
        faces += [(j, k, n + k), (j, n + k, n + j)]
    faces += [(0, k + 1, k) for k in range(1, n - 1)]
    faces += [(n, n + k, n + k + 1) for k in range(1, n - 1)]
    return np.asarray(points), np.asarray(faces, dtype=np.int64)


def _geometry(element: ElementTree.Element, urdf: Path, where: str, read: list[Path]) -> list[Part]:
    """The parts of a URDF <visual> or <collision>, in the link frame (origin and scale);
    a mesh file it reads is added to `read`."""
    geometry = element.find("geometry")
    shape = None if geometry is None else next(iter(geometry), None)
    if shape is None:
        raise MeshError(f"{where}: no geometry")
    if shape.tag == "mesh":
        filename = shape.get("filename", "")
        if not filename:
            raise MeshError(f"{where}: a mesh without a filename")
        mesh = urdf.parent / filename.removeprefix("package://")
        if mesh.suffix.lower() != ".obj":
            raise MeshError(
                f"{mesh}: only OBJ meshes can be read (not {mesh.suffix or 'no suffix'})"
            )
        scale = _numbers(shape.get("scale"), 3, 1.0, f"{where}: mesh scale")
        read.append(mesh)
        parts = [(vertices * scale, faces) for vertices, faces in read_obj_parts(mesh)]
    elif shape.tag == "box":
        parts = [_box(_numbers(shape.get("size"), 3, math.nan, f"{where}: box size"))]
    elif shape.tag == "sphere":
        parts = [_sphere(float(_numbers(shape.get("radius"), 1, math.nan, f"{where}: radius")[0]))]
    elif shape.tag == "cylinder":
        radius = float(_numbers(shape.get("radius"), 1, math.nan, f"{where}: radius")[0])
        length = float(_numbers(shape.get("length"), 1, math.nan, f"{where}: length")[0])
        parts = [_cylinder(radius, length)]
    else:
        raise MeshError(f"{where}: unsupported geometry <{shape.tag}>")
    origin = element.find("origin")
    xyz = _numbers(None if origin is None else origin.get("xyz"), 3, 0.0, f"{where}: origin xyz")
    rpy = _numbers(None if origin is None else origin.get("rpy"), 3, 0.0, f"{where}: origin rpy")
    rotation = rotation_matrix(*np.degrees(rpy))
    return [(vertices @ rotation.T + xyz, faces) for vertices, faces in parts]


def read_source(path: Path) -> tuple[list[Part], list[Part], list[Path]]:
    """The visual parts and the collision parts of a URDF's first link with a visual, or
    of an OBJ file, and every file read for them (the source first).

    Raises:
        MeshError: the file or a mesh it names cannot be read, or the URDF has no visual.
    """
    if path.suffix.lower() == ".obj":
        stored = path.with_name(path.stem + DECOMPOSITION_SUFFIX)
        visual = read_obj_parts(path)
        if stored.is_file():
            return visual, read_obj_parts(stored), [path, stored]
        return visual, visual, [path]
    if path.suffix.lower() != ".urdf":
        raise MeshError(f"{path}: not an object file (expected .urdf or .obj)")
    try:
        root = ElementTree.parse(path).getroot()
    except OSError as error:
        raise MeshError(f"{path}: cannot read the file: {error.strerror or error}") from None
    except ElementTree.ParseError as error:
        raise MeshError(f"{path}: not a URDF file: {error}") from None
    link = next((link for link in root.iter("link") if link.find("visual") is not None), None)
    if link is None:
        raise MeshError(f"{path}: no link with a <visual>")
    read = [path]
    visual = [part for element in link.findall("visual")
              for part in _geometry(element, path, f"{path}: visual", read)]  # fmt: skip
    collision = [part for element in link.findall("collision")
                 for part in _geometry(element, path, f"{path}: collision", read)]  # fmt: skip
    return visual, collision or visual, read


def _merged(parts: list[Part]) -> Part:
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    vertices = np.concatenate([v for v, _ in parts])
    faces = np.concatenate([f + offset for (_, f), offset in zip(parts, offsets, strict=True)])
    return vertices, faces


def _obj_text(parts: list[Part], objects: bool) -> str:
    """OBJ text of the parts, one `o` object per part when `objects`."""
    lines: list[str] = []
    base = 1
    for k, (vertices, faces) in enumerate(parts):
        if objects:
            lines.append(f"o part_{k}")
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
        lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in faces]
        base += len(vertices)
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- the objects


@dataclass(frozen=True)
class NovelObject:
    """One novel object: where it comes from and where its prepared files go."""

    name: str
    """How scenario files and messages name it: `daily/mug`, `random/903`, or a file."""
    source: Path
    """The URDF or OBJ file it is made from."""
    folder: str
    """Its folder under the cache's objects/: `daily/mug`, `random/903`, or
    `files/<digest>/<stem>` for a file."""

    def prepare(self) -> str:
        """The prepared mesh file (metres, fitted), written into the cache when missing or
        made from another source or rule.

        Raises:
            MeshError: the source or a mesh it names cannot be read; GraspFitError: no
                scale makes it graspable (gsctl.scenes.object_fit).
        """
        return str(_prepared(self.source, self.folder, cache_root())[0])

    def fit(self) -> Fit:
        """The fit of its source (its scale, extents and rest poses, after scaling).

        Raises:
            MeshError: as `prepare`.
        """
        return _prepared(self.source, self.folder, cache_root())[1]


def _rule() -> dict[str, float | int]:
    """What the prepared files depend on besides their source."""
    return {
        "format": FORMAT,
        "target_middle_m": object_fit.TARGET_MIDDLE_M,
        "max_longest_m": object_fit.MAX_LONGEST_M,
        "min_thinnest_m": object_fit.MIN_THINNEST_M,
        "max_grasp_width_m": object_fit.MAX_GRASP_WIDTH_M,
    }


@functools.lru_cache(maxsize=2048)
def _prepared(source: Path, folder: str, root: Path) -> tuple[Path, Fit]:
    """Fit a source and write its files into the cache folder `root`, unless the files
    there were made from the same source files under the same rule (once per process)."""
    visual, collision, read = read_source(source)
    digest = hashlib.sha256()
    for path in read:
        digest.update(path.read_bytes())
    vertices, faces = _merged(visual)
    fit = fit_scale(vertices, faces, str(source))
    out = root / "objects" / folder
    stem = Path(folder).name
    mesh, parts = out / f"{stem}.obj", out / f"{stem}{DECOMPOSITION_SUFFIX}"
    stamp = {"source": str(source), "sha256": digest.hexdigest(), **_rule(), "scale": fit.scale}
    record = out / "source.json"
    try:
        current = json.loads(record.read_text(encoding="utf-8")) == stamp
    except (OSError, ValueError):
        current = False
    if not (current and mesh.is_file() and parts.is_file()):
        s = fit.scale
        try:
            # The record last: files a stopped process left half made are made again.
            atomic_write_text(mesh, _obj_text([(vertices * s, faces)], objects=False))
            atomic_write_text(parts, _obj_text([(v * s, f) for v, f in collision], objects=True))
            atomic_write_text(record, json.dumps(stamp, indent=2) + "\n")
        except OSError as error:
            raise MeshError(f"{out}: cannot write the prepared object: {error}") from None
    return mesh, fit


def file_object(path: Path) -> NovelObject:
    """A novel object made from a URDF or OBJ file (a scenario's `object = "FILE"`), its
    prepared files in a cache folder of their own (named by the file's absolute path)."""
    resolved = path.resolve()
    digest = hashlib.sha256(str(resolved).encode("utf-8")).hexdigest()[:16]
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in resolved.stem) or "object"
    return NovelObject(name=str(path), source=resolved, folder=f"files/{digest}/{stem}")
