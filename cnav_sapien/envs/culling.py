"""Frustum culling for the head camera: furniture wholly outside the view is taken out of the render scene
for the one picture, and put back right after.

Why: lavapipe (the CPU Vulkan driver) is triangle-bound, SAPIEN submits every render body to every camera,
and a 79° camera sees a fifth of a house's furniture on average: the rest costs render time and adds no
pixel. The houses are lit without shadows (`CNavObjectNavEnv._load_lighting`), so a body outside the view
frustum cannot change a pixel either; the pictures are the same bit for bit (tested against unculled
renders, `tests/test_env.py`). Measured here: 1.2–1.5x the head camera's frames/s in `small` eval houses
(`scripts/bench_env.py` reports both).

The test is the standard one in clip space: with `VP` the camera's projection times its view matrix, a
convex body is outside when all eight corners of its world AABB lie on the outer side of one of the six
planes (w ± x, w ± y, w ± z); conservative (a body is kept when in doubt), never culling anything visible.
Only the house's objects are culled (static, so their corners are computed once per house); the shell
(floors, walls, ceiling) and the robot always render.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import contextmanager

import numpy as np
import sapien


class FrustumCuller:
    """Hides the given render bodies that lie outside a camera's frustum while one picture is taken.

    Examples:
        >>> culler = FrustumCuller([])
        >>> culler.outside(np.eye(4)).shape
        (0,)
    """

    def __init__(self, bodies: Sequence[sapien.render.RenderBodyComponent]) -> None:
        self.bodies = list(bodies)
        self._corners: np.ndarray | None = None  # [N, 8, 4] homogeneous world corners, once per house
        self.culled_last = 0

    def _world_corners(self) -> np.ndarray:
        if self._corners is None:
            corners = []
            for body in self.bodies:
                lo, hi = (np.asarray(v, dtype=np.float64) for v in body.get_global_aabb_fast())
                corners.append([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                for z in (lo[2], hi[2])])
            self._corners = np.asarray(corners, dtype=np.float64).reshape(len(self.bodies), 8, 4)
        return self._corners

    def outside(self, view_projection: np.ndarray) -> np.ndarray:
        """bool [N]: which bodies lie wholly outside the frustum of `view_projection` (4x4, world -> clip)."""
        if not self.bodies:
            return np.zeros(0, dtype=bool)
        clip = self._world_corners() @ np.asarray(view_projection, dtype=np.float64).T  # [N, 8, 4]
        x, y, z, w = clip[..., 0], clip[..., 1], clip[..., 2], clip[..., 3]
        planes = np.stack([w - x, w + x, w - y, w + y, w - z, w + z])  # >= 0 inside, [6, N, 8]
        return (planes < 0).all(axis=2).any(axis=0)

    @contextmanager
    def culled_for(self, camera: sapien.render.RenderCameraComponent):
        """Within the block, the bodies outside `camera`'s frustum are disabled; they are enabled again on
        exit, whatever happens inside, so every other camera (and the next picture) sees the whole house."""
        view_projection = camera.get_projection_matrix() @ np.linalg.inv(camera.get_model_matrix())
        hidden = [b for b, out in zip(self.bodies, self.outside(view_projection), strict=True) if out]
        for body in hidden:
            body.disable()
        self.culled_last = len(hidden)
        try:
            yield
        finally:
            for body in hidden:
                body.enable()
