"""Heightmap sensors: an orthographic top-down sensor fused with a perspective RGB-D camera.

The orthographic sensor measures, for every heightmap pixel, the height of the
first surface hit by a vertical ray through the pixel centre (`rayTestBatch`).
PyBullet's TinyRenderer depth buffer is not linear under an orthographic
projection (it reads millimetres to centimetres off), so heights never come
from it.

Colour comes from an orthographic TinyRenderer image of the workspace whose
projection is set up so that image pixel (row, col) covers exactly heightmap
pixel (row, col) (the colour image of an orthographic render lands on the
right pixels; the tests check that an object's coloured pixels match its ray
heights). A rendered image, rather than each hit body's flat colour from
`getVisualShapeData`, is chosen because it is what a vision sensor sees:
faces are shaded by the light, textures and per-link colours show, and its
colours match those of the perspective camera that is fused in; rendering a
224 x 224 image costs a few milliseconds.

The perspective sensor (like the paper's angled camera) renders RGB-D from
`sim.perspective_eye`; its depth buffer decodes exactly as
`z = far * near / (far - (far - near) * d)`. Every pixel is back-projected to
a world point, moved to the workspace frame and dropped onto the heightmap
grid; where a point lies higher than the ray height by more than
`sim.perspective_fuse_margin` it wins the pixel's height and colour. This
fills pixels whose centre just misses an object edge that the angled camera
sees.

Pixel (row, col) follows the geometry contract: col grows with +x, row with +y
of the workspace frame; heights are metres above the belt surface, 0 where
nothing is above it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from gsctl.core.config import SimConfig, WorkspaceConfig
from gsctl.sim.bullet import p

RAY_BATCH = p.MAX_RAY_INTERSECTION_BATCH_SIZE - 1
"""Rays per rayTestBatch call (PyBullet answers at most MAX_RAY_INTERSECTION_BATCH_SIZE - 1)."""
SAMPLE_OFFSET_COL = 0.0
"""TinyRenderer samples image column j at raster x = j (not j + 0.5), in pixels."""
SAMPLE_OFFSET_ROW = 1.0
"""TinyRenderer samples image row i (0 = top) at raster y = i + 1 from the top, in pixels."""
RAY_DEPTH_BELOW_BELT = 0.01
"""Rays end this far below the belt surface, metres (a miss reads as height 0)."""
HEIGHT_FLOOR = 1e-4
"""Heights below this read 0, metres (the belt's own surface comes back with rounding noise)."""
ORTHO_NEAR = 0.01
"""Near plane of the orthographic colour render, metres below its eye."""
LIGHT_DIRECTION = (0.3, 0.4, 1.0)
"""Direction toward the light, shared by both renders so their colours agree."""
LIGHT_AMBIENT = 0.6
"""Ambient share of TinyRenderer's lighting."""
LIGHT_DIFFUSE = 0.35
"""Diffuse share of TinyRenderer's lighting."""
LIGHT_SPECULAR = 0.05
"""Specular share of TinyRenderer's lighting."""
_LIGHTING = {
    "lightDirection": LIGHT_DIRECTION,
    "lightAmbientCoeff": LIGHT_AMBIENT,
    "lightDiffuseCoeff": LIGHT_DIFFUSE,
    "lightSpecularCoeff": LIGHT_SPECULAR,
}
"""The lighting keywords of `getCameraImage`."""
UP_Y = (0.0, 1.0, 0.0)
"""Up vector of the top-down render: image rows grow with -y (flipped afterwards)."""
UP_Z = (0.0, 0.0, 1.0)
"""Up vector of the perspective camera."""
VIEW_PAD_PIXELS = 2
"""Padding of the sensors' footprint (`may_see`) and of the ray pre-selection, in heightmap
pixels: the colour render's view volume reaches half a pixel past the workspace's edge."""


def orthographic_matrix(
    left: float, right: float, bottom: float, top: float, near: float, far: float
) -> list[float]:
    """OpenGL orthographic projection matrix, column-major 16 floats (PyBullet's layout)."""
    m = np.zeros((4, 4))
    m[0, 0] = 2.0 / (right - left)
    m[1, 1] = 2.0 / (top - bottom)
    m[2, 2] = -2.0 / (far - near)
    m[0, 3] = -(right + left) / (right - left)
    m[1, 3] = -(top + bottom) / (top - bottom)
    m[2, 3] = -(far + near) / (far - near)
    m[3, 3] = 1.0
    return m.T.reshape(-1).tolist()


def tiny_orthographic_matrix(
    left: float, right: float, bottom: float, top: float, near: float, far: float
) -> list[float]:
    """Orthographic matrix whose view volume TinyRenderer clips at `near`..`far` (eye distance, m).

    TinyRenderer derives its clipping planes as if every projection were a perspective
    one (near = m[14] / (m[10] - 1), far = m[14] / (m[10] + 1)); with a plain OpenGL
    orthographic matrix those come out wrong and whole objects vanish. This picks the
    orthographic near/far values n, f whose derived planes are the wanted ones.
    """
    span = 2.0 * (far - near) / (far + near)
    total = near * (2.0 + span)
    return orthographic_matrix(left, right, bottom, top, (total - span) / 2.0, (total + span) / 2.0)


def _floor_heights(heights: np.ndarray) -> np.ndarray:
    """Heights (metres) with everything below HEIGHT_FLOOR, negatives included, set to 0."""
    return np.where(heights < HEIGHT_FLOOR, 0.0, heights)


def decode_depth(depth_buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """Eye-space distance along the view axis (metres) from a perspective depth buffer in 0..1."""
    return far * near / (far - (far - near) * depth_buffer)


class HeightmapSensor:
    """Top-down colour + height heightmaps of the workspace.

    Only the vertical rays that can hit something other than the ground are cast: a ray
    whose column meets no other body's bounding box can only hit the ground's top (the belt
    surface, height 0) or nothing (read as 0 as well), so its answer is known without the
    ray test that dominates a capture's cost.

    Args:
        client: PyBullet client id.
        ws: workspace and heightmap grid (ws.pixels x ws.pixels, ws.pixel_size metres).
        sim: sensor settings (ray start height, perspective camera pose and intrinsics).
        ground: bodies whose top face is the belt surface (the belt): their hits read 0.
    """

    def __init__(
        self, client: int, ws: WorkspaceConfig, sim: SimConfig, ground: Sequence[int] = ()
    ) -> None:
        self.client = client
        self.ws = ws
        self.sim = sim
        self.ground = frozenset(int(b) for b in ground)
        self._origin = np.asarray(ws.origin_world, dtype=np.float64)
        self._belt_z = float(ws.origin_world[2])
        n = ws.pixels
        centers = -ws.half + (np.arange(n) + 0.5) * ws.pixel_size
        # Row-major (row = y, col = x) so a flat index reshapes straight to (H, W).
        yy, xx = np.meshgrid(centers, centers, indexing="ij")
        top = self._belt_z + sim.camera_ray_top
        bottom = self._belt_z - RAY_DEPTH_BELOW_BELT
        xs = xx.reshape(-1) + self._origin[0]
        ys = yy.reshape(-1) + self._origin[1]
        ray_from = np.stack([xs, ys, np.full_like(xs, top)], axis=1)
        ray_to = np.stack([xs, ys, np.full_like(xs, bottom)], axis=1)
        # Python lists built once: converting 50k rays per capture costs half as much again
        # as testing them.
        self._ray_from = ray_from.tolist()
        self._ray_to = ray_to.tolist()
        self._ray_count = len(ray_from)
        self._ray_top = top
        self._ray_bottom = bottom
        self._ray_length = top - bottom
        # World x of the grid's columns and y of its rows, for the ray pre-selection.
        self._col_x = centers + self._origin[0]
        self._row_y = centers + self._origin[1]
        pad = VIEW_PAD_PIXELS * ws.pixel_size
        low = self._origin[:2] - ws.half - pad
        high = self._origin[:2] + ws.half + pad
        if sim.perspective_camera:
            # A body can hide part of the workspace from the angled camera only on the way
            # from its eye to the workspace: inside the hull of the eye and the workspace.
            eye_xy = (self._origin + np.asarray(sim.perspective_eye))[:2]
            low, high = np.minimum(low, eye_xy), np.maximum(high, eye_xy)
        self._footprint = (low, high)

        eye = (self._origin[0], self._origin[1], top)
        self._ortho_view = p.computeViewMatrix(
            eye, (self._origin[0], self._origin[1], self._belt_z), UP_Y, physicsClientId=client
        )
        # Shift the view volume by the renderer's sampling offsets so that image pixel
        # (row, col) is sampled at heightmap pixel centre (row, col).
        left = -ws.half + (0.5 - SAMPLE_OFFSET_COL) * ws.pixel_size
        bottom_edge = -ws.half + (SAMPLE_OFFSET_ROW - 0.5) * ws.pixel_size
        self._ortho_proj = tiny_orthographic_matrix(
            left,
            left + ws.size_m,
            bottom_edge,
            bottom_edge + ws.size_m,
            ORTHO_NEAR,
            self._ray_length,
        )

        eye_w = tuple(self._origin + np.asarray(sim.perspective_eye))
        target_w = tuple(self._origin + np.asarray(sim.perspective_target))
        self._persp_view = p.computeViewMatrix(eye_w, target_w, UP_Z, physicsClientId=client)
        width, height = sim.perspective_resolution
        self._persp_size = (int(width), int(height))
        self._persp_proj = self._perspective_projection(width, height)
        # Per-pixel rays through the eye-space plane z = -1, turned into the workspace frame
        # once: a point is then eye + ray * (its eye-space depth).
        view = np.asarray(self._persp_view, dtype=np.float64).reshape(4, 4).T
        cam_to_world = np.linalg.inv(view)
        tan_y = math.tan(math.radians(sim.perspective_fov_deg) / 2.0)
        tan_x = tan_y * width / height
        u = (2.0 * (np.arange(width) + SAMPLE_OFFSET_COL) / width - 1.0) * tan_x
        v = (1.0 - 2.0 * (np.arange(height) + SAMPLE_OFFSET_ROW) / height) * tan_y
        uu, vv = np.meshgrid(u, v)
        eye_rays = np.stack([uu.reshape(-1), vv.reshape(-1), -np.ones(uu.size)], axis=1)
        self._rays_ws = np.ascontiguousarray(np.einsum("ij,kj->ik", eye_rays, cam_to_world[:3, :3]))
        self._eye_ws = cam_to_world[:3, 3] - self._origin

    def _perspective_projection(self, width: int, height: int) -> list[float]:
        return p.computeProjectionMatrixFOV(
            self.sim.perspective_fov_deg,
            width / height,
            self.sim.camera_near,
            self.sim.camera_far,
            physicsClientId=self.client,
        )

    def _render(
        self, width: int, height: int, view: list[float], proj: list[float], depth: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """RGB (h, w, 3) uint8 and, when `depth`, the raw depth buffer (h, w) in 0..1."""
        flags = p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, depth_buffer, _ = p.getCameraImage(
            width,
            height,
            viewMatrix=view,
            projectionMatrix=proj,
            **_LIGHTING,
            shadow=0,
            renderer=p.ER_TINY_RENDERER,
            flags=flags,
            physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
        if not depth:
            return rgb, None
        return rgb, np.asarray(depth_buffer, dtype=np.float64).reshape(height, width)

    def may_see(self, low: Sequence[float], high: Sequence[float]) -> bool:
        """Whether a body within the world box `low`..`high` can show in `capture`.

        The rays and the colour render look only straight down on the workspace, and the
        angled camera's points count only where they fall on the workspace, so a body
        outside the footprint of the workspace and the perspective eye together (padded by
        VIEW_PAD_PIXELS) changes no pixel: adding, moving or removing it leaves the
        heightmaps as they are.
        """
        f_low, f_high = self._footprint
        return bool(
            low[0] <= f_high[0]
            and f_low[0] <= high[0]
            and low[1] <= f_high[1]
            and f_low[1] <= high[1]
        )

    def _rays_to_cast(self) -> np.ndarray:
        """Flat indices of the rays whose column meets a non-ground body's bounding box."""
        c = self.client
        n = self.ws.pixels
        pad = VIEW_PAD_PIXELS * self.ws.pixel_size
        mask = np.zeros((n, n), dtype=bool)
        for index in range(p.getNumBodies(physicsClientId=c)):
            body = p.getBodyUniqueId(index, physicsClientId=c)
            if body in self.ground:
                continue
            for link in range(-1, p.getNumJoints(body, physicsClientId=c)):
                low, high = p.getAABB(body, link, physicsClientId=c)
                if high[2] < self._ray_bottom or low[2] > self._ray_top:
                    continue
                cols = (self._col_x >= low[0] - pad) & (self._col_x <= high[0] + pad)
                rows = (self._row_y >= low[1] - pad) & (self._row_y <= high[1] + pad)
                if cols.any() and rows.any():
                    mask[np.ix_(rows, cols)] = True
        return np.flatnonzero(mask.reshape(-1))

    def ray_heights(self) -> np.ndarray:
        """Orthographic heights: (H, W) float32, metres above the belt (0 where nothing is hit)."""
        # A miss reports fraction 1.0, i.e. the ray's end below the belt; so do the rays left
        # out, over which only the ground lies: both read 0.
        fractions = np.ones(self._ray_count, dtype=np.float64)
        cast = self._rays_to_cast() if self.ground else np.arange(self._ray_count)
        for start in range(0, len(cast), RAY_BATCH):
            chosen = cast[start : start + RAY_BATCH].tolist()
            ray_from = [self._ray_from[i] for i in chosen]
            ray_to = [self._ray_to[i] for i in chosen]
            hits = p.rayTestBatch(ray_from, ray_to, physicsClientId=self.client)
            if len(hits) != len(ray_from):
                raise RuntimeError(f"rayTestBatch answered {len(hits)} of {len(ray_from)} rays")
            fractions[chosen] = [hit[2] for hit in hits]
        heights = self._ray_top - fractions * self._ray_length - self._belt_z
        n = self.ws.pixels
        return _floor_heights(heights).astype(np.float32).reshape(n, n)

    def orthographic_color(self) -> np.ndarray:
        """Top-down colour image aligned with the heightmap grid: (H, W, 3) uint8."""
        n = self.ws.pixels
        rgb, _ = self._render(n, n, self._ortho_view, self._ortho_proj, depth=False)
        # The render's top row looks at +y; heightmap rows grow with +y.
        return np.ascontiguousarray(rgb[::-1])

    def point_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Perspective camera's points in the workspace frame.

        Returns:
            points (N, 3) float64 metres (workspace frame; z above the belt) and their
            colours (N, 3) uint8, background pixels (no surface) left out.
        """
        width, height = self._persp_size
        rgb, depth_buffer = self._render(
            width, height, self._persp_view, self._persp_proj, depth=True
        )
        flat_depth = depth_buffer.reshape(-1)
        valid = flat_depth < 1.0
        z = decode_depth(flat_depth[valid], self.sim.camera_near, self.sim.camera_far)
        points = self._rays_ws[valid] * z[:, None] + self._eye_ws
        return points, rgb.reshape(-1, 3)[valid]

    def perspective_heightmap(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The perspective camera's points dropped onto the grid, highest point per pixel.

        Returns:
            color (H, W, 3) uint8, height (H, W) float32 metres (clipped at 0), and a
            (H, W) bool mask of the pixels that received at least one point.
        """
        points, colors = self.point_cloud()
        ws = self.ws
        n = ws.pixels
        cols = np.floor((points[:, 0] + ws.half) / ws.pixel_size).astype(np.int64)
        rows = np.floor((points[:, 1] + ws.half) / ws.pixel_size).astype(np.int64)
        inside = (cols >= 0) & (cols < n) & (rows >= 0) & (rows < n)
        flat = rows[inside] * n + cols[inside]
        z = points[inside, 2]
        top = np.full(n * n, -np.inf)
        np.maximum.at(top, flat, z)
        # The colour of a pixel is that of (one of) its highest points.
        winners = z >= top[flat]
        color = np.zeros((n * n, 3), dtype=np.uint8)
        color[flat[winners]] = colors[inside][winners]
        mask = np.isfinite(top)
        height = np.where(mask, _floor_heights(top), 0.0).astype(np.float32)
        return color.reshape(n, n, 3), height.reshape(n, n), mask.reshape(n, n)

    def capture(self) -> tuple[np.ndarray, np.ndarray]:
        """Fused heightmaps of the workspace (the arm must be out of view).

        Returns:
            color (H, W, 3) uint8 and height (H, W) float32 metres above the belt surface
            (highest point wins, empty pixels 0), H = W = ws.pixels.
        """
        height = self.ray_heights()
        color = self.orthographic_color()
        if self.sim.perspective_camera:
            p_color, p_height, p_mask = self.perspective_heightmap()
            wins = p_mask & (p_height > height + self.sim.perspective_fuse_margin)
            height = np.where(wins, p_height, height).astype(np.float32)
            color = np.where(wins[:, :, None], p_color, color)
        return color, height

    def overview_image(self, width: int = 480, height: int = 360) -> np.ndarray:
        """The overview camera's view (robot, belt, basket) for videos: (height, width, 3) uint8."""
        eye = tuple(self._origin + np.asarray(self.sim.overview_eye))
        target = tuple(self._origin + np.asarray(self.sim.overview_target))
        view = p.computeViewMatrix(eye, target, UP_Z, physicsClientId=self.client)
        proj = p.computeProjectionMatrixFOV(
            self.sim.overview_fov_deg,
            width / height,
            self.sim.camera_near,
            self.sim.camera_far + 1.0,
            physicsClientId=self.client,
        )
        rgb, _ = self._render(width, height, view, proj, depth=False)
        return np.ascontiguousarray(rgb)

    def perspective_image(self, width: int = 320, height: int = 240) -> np.ndarray:
        """The perspective camera's view of the cell: (height, width, 3) uint8."""
        proj = self._perspective_projection(width, height)
        rgb, _ = self._render(width, height, self._persp_view, proj, depth=False)
        return np.ascontiguousarray(rgb)
