"""Mesh objects: reading Wavefront OBJ files, their volume, centre of mass and extents.

A scenario object with `shape = "mesh"` is a closed triangle mesh in metres, read from an
OBJ file. Its own frame is the file's: the object's pose rotates and moves the file's
coordinates. Like the built-in shapes it is wood-like (`DENSITY_KG_M3`), so its mass is
the density times the volume the mesh encloses.

Collision geometry (built by gsctl.sim.shapes): a convex mesh collides as its convex hull.
A concave one collides as the convex parts stored beside it in `<stem>_vhacd.obj`
(`decomposition_path`), one OBJ object per part, so its openings stay open; without that
file it would collide as its hull. `gsctl scenario import-vpg` writes the file for the
meshes that need one.

Pure numpy: scenario files are checked against mesh extents without PyBullet.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsctl.core.errors import GsctlError

DECOMPOSITION_SUFFIX = "_vhacd.obj"
"""Name ending of a mesh's stored convex decomposition, beside the mesh (`N.obj` ->
`N_vhacd.obj`)."""
MIN_VOLUME_M3 = 1e-9
"""Smallest volume a mesh must enclose, m^3 (a cube of 1 mm): less is no solid."""


class MeshError(GsctlError):
    """A mesh file that cannot be used (missing, not OBJ, no faces); the message names it."""


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh read from an OBJ file, in the file's frame, metres."""

    path: str
    """The OBJ file."""
    vertices: np.ndarray
    """(V, 3) float vertex positions."""
    faces: np.ndarray
    """(F, 3) int vertex indices of the triangles (polygons split into fans)."""
    volume: float
    """Volume the surface encloses, m^3."""
    center_of_mass: np.ndarray
    """(3,) centroid of that volume (uniform density)."""


def decomposition_path(mesh_path: str | Path) -> Path:
    """Where the convex decomposition of a mesh is stored: `<stem>_vhacd.obj` beside it."""
    path = Path(mesh_path)
    return path.with_name(path.stem + DECOMPOSITION_SUFFIX)


def face_index(token: str, count: int, where: str) -> int:
    """0-based vertex index of one `f` token (`7`, `7/2`, `7//3`, `-1`)."""
    head = token.split("/", 1)[0]
    try:
        index = int(head)
    except ValueError:
        raise MeshError(f"{where}: face index {token!r} is not a number") from None
    # OBJ indices start at 1; negative ones count back from the latest vertex.
    resolved = index - 1 if index > 0 else count + index
    if index == 0 or not 0 <= resolved < count:
        raise MeshError(f"{where}: face index {index} names no vertex (there are {count})")
    return resolved


def parse_obj(text: str, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of OBJ text; other statements are ignored.

    Raises:
        MeshError: a malformed `v` or `f` line (named by line number), no vertex or no face.
    """
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0] not in ("v", "f"):
            continue
        at = f"{where}: line {number}"
        if fields[0] == "v":
            try:
                values = [float(v) for v in fields[1:4]]
            except ValueError:
                raise MeshError(f"{at}: vertex coordinates are not numbers") from None
            if len(values) != 3 or not all(np.isfinite(values)):
                raise MeshError(f"{at}: a vertex needs three finite coordinates")
            vertices.append(values)
        else:
            corners = [face_index(t, len(vertices), at) for t in fields[1:]]
            if len(corners) < 3:
                raise MeshError(f"{at}: a face needs at least three vertices")
            fan = range(1, len(corners) - 1)
            faces.extend([corners[0], corners[k], corners[k + 1]] for k in fan)
    if not vertices:
        raise MeshError(f"{where}: not a mesh: no vertex ('v') lines")
    if not faces:
        raise MeshError(f"{where}: not a mesh: no face ('f') lines")
    return np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)


def volume_and_centroid(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, np.ndarray]:
    """Signed volume (m^3) and volume centroid (3,) of a closed triangle mesh.

    Each triangle and the origin span a tetrahedron whose signed volume counts positive
    for outward (counter-clockwise seen from outside) winding; their sum is the enclosed
    volume, whatever the origin.
    """
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    signed = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    total = float(signed.sum())
    if total == 0.0:
        return 0.0, vertices.mean(axis=0)
    centroid = ((a + b + c) / 4.0 * signed[:, None]).sum(axis=0) / total
    return total, centroid


@functools.lru_cache(maxsize=64)
def _load(path: str, stamp: tuple[int, int]) -> Mesh:
    try:
        text = Path(path).read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise MeshError(f"{path}: not an OBJ file (not text)") from None
    except OSError as error:
        raise MeshError(f"{path}: cannot read the mesh: {error}") from None
    vertices, faces = parse_obj(text, path)
    volume, centroid = volume_and_centroid(vertices, faces)
    if volume < 0.0:
        # Inward winding throughout: the same surface, the other way round.
        faces = faces[:, ::-1].copy()
        volume = -volume
    if volume < MIN_VOLUME_M3:
        raise MeshError(
            f"{path}: the mesh encloses no volume ({volume:.3g} m^3); "
            "it must be a closed surface in metres"
        )
    vertices.setflags(write=False)
    faces.setflags(write=False)
    centroid.setflags(write=False)
    return Mesh(path=path, vertices=vertices, faces=faces, volume=volume, center_of_mass=centroid)


def load_mesh(path: str | Path) -> Mesh:
    """Read an OBJ mesh (cached until the file changes).

    Raises:
        MeshError: the file is missing or unreadable, is not OBJ, has no vertex or face,
            or encloses no volume; the message names the file (and the line).
    """
    where = str(path)
    try:
        info = os.stat(where)
    except OSError as error:
        raise MeshError(f"{where}: cannot read the mesh: {error.strerror or error}") from None
    if not Path(where).is_file():
        raise MeshError(f"{where}: cannot read the mesh: not a file")
    return _load(where, (info.st_mtime_ns, info.st_size))
