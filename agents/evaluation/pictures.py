"""Pictures of evaluation episodes: an mp4 of the frames (RGB | depth) and a top-down map of the path."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cnav_sapien.episodes import Episode

from .records import EpisodeRecord

VIDEO_FPS = 10
VIDEO_MAX_DEPTH_M = 5.0


def video_frame(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    grey = (np.clip(depth[..., 0] / VIDEO_MAX_DEPTH_M, 0.0, 1.0) * 255).astype(np.uint8)
    return np.concatenate([rgb, np.repeat(grey[..., None], 3, axis=-1)], axis=1)


def write_video(path: Path, frames: Sequence[np.ndarray], fps: int = VIDEO_FPS) -> Path:
    """An mp4 (H.264 through imageio-ffmpeg) of `frames`, written to a temporary name and renamed."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    with imageio.get_writer(tmp, fps=fps, codec="libx264", macro_block_size=1, quality=7) as writer:
        for frame in frames:
            writer.append_data(frame)
    os.replace(tmp, path)
    return path


def draw_episode_topdown(house, episode: Episode, poses: Sequence[tuple[float, float]], record: EpisodeRecord,
                         path: Path) -> Path:
    """Top-down picture of one evaluation episode: navigable area, goal region and objects, walls, the
    policy's path (blue, start green, end red or green on success) and the expert's shortest path (dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as MplPolygon

    from cnav_sapien.geodesic import object_footprints
    from cnav_sapien.pictures import expert_path

    spec, grid = house.spec, house.geo.grid
    fig, ax = plt.subplots(figsize=(6, 6 * spec.depth / max(spec.width, 1e-6) + 0.6), dpi=100)
    extent = (grid.x0, grid.x0 + grid.shape[1] * grid.cell, grid.y0, grid.y0 + grid.shape[0] * grid.cell)
    ax.imshow(np.where(grid.navigable, 1.0, 0.55), origin="lower", extent=extent, cmap="Greys_r", vmin=0, vmax=1,
              zorder=0)
    region = house.geo.goal_region(episode.goal_category)
    ax.imshow(np.ma.masked_where(~region, np.ones(grid.shape)), origin="lower", extent=extent, cmap="autumn",
              alpha=0.35, zorder=1)
    for wall in spec.walls:
        ax.plot([wall.x0, wall.x1], [wall.y0, wall.y1], color="black", lw=2, zorder=3)
    for obj in spec.objects:
        if obj.category != episode.goal_category:
            continue
        _, hull = object_footprints(obj, spec.library)
        if hull is not None:
            ax.add_patch(MplPolygon(hull, closed=True, fc="#d62728", ec="black", lw=0.5, zorder=2))
    expert, _ = expert_path(house, episode)
    ax.plot([p[0] for p in expert], [p[1] for p in expert], "--", color="#555555", lw=1.2, zorder=4,
            label="expert")
    xs, ys = [p[0] for p in poses], [p[1] for p in poses]
    ax.plot(xs, ys, color="#1f77b4", lw=2, zorder=5, label="policy")
    ax.plot(xs[0], ys[0], "o", color="#2ca02c", ms=7, zorder=6, label="start")
    ax.plot(xs[-1], ys[-1], "*" if record.success else "X", color="#2ca02c" if record.success else "#d62728",
            ms=11, zorder=6, label="end")
    ax.set_aspect("equal")
    ax.set_xlim(-0.3, spec.width + 0.3)
    ax.set_ylim(-0.3, spec.depth + 0.3)
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title(f"{episode.episode_id}: {'success' if record.success else 'failure'}, {record.steps} steps, "
                 f"SPL {record.spl:.2f}", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    fig.tight_layout()
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path
