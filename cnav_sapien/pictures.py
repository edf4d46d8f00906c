"""Pictures of a house: a labelled top-down map and a strip of egocentric RGB-D frames along an expert path.

Why: a person checks a generated house, its goal regions and an episode faster by looking than by reading
JSON. The top-down map is drawn from the same `SceneSpec` and occupancy grid the simulator uses.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon as MplPolygon  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from .constants import ENV_ID, MOVE_FORWARD, NAV, STOP, TURN_LEFT, TURN_RIGHT  # noqa: E402
from .episodes import Episode  # noqa: E402
from .expert import ShortestPathExpert  # noqa: E402
from .geodesic import object_footprints  # noqa: E402
from .scenes.cache import House  # noqa: E402

ROOM_COLOURS = {"bedroom": "#cfe3f5", "bathroom": "#d8f0e6", "living_room": "#f7e8c8", "kitchen": "#f3d6d6",
                "office": "#e3dcf2", "gym": "#e6e6e6"}


def expert_path(house: House, episode: Episode, max_steps: int = NAV.max_episode_steps):
    """Poses (x, y, yaw) and actions of the expert from the episode start (exact motion, no rendering)."""
    expert = ShortestPathExpert(house, episode.goal_category)
    x, y, yaw = episode.start_x, episode.start_y, episode.start_yaw
    poses, actions = [(x, y, yaw)], []
    for _ in range(max_steps):
        a = expert.act((x, y, yaw, 0.0))
        actions.append(a)
        if a == STOP:
            break
        if a == MOVE_FORWARD:
            nx, ny = x + NAV.forward_step_m * math.cos(yaw), y + NAV.forward_step_m * math.sin(yaw)
            if house.geo.grid.segment_free(x, y, nx, ny):
                x, y = nx, ny
        elif a in (TURN_LEFT, TURN_RIGHT):
            yaw += math.radians(NAV.turn_angle_deg) * (1 if a == TURN_LEFT else -1)
        poses.append((x, y, yaw))
    return poses, actions


def draw_topdown(house: House, episode: Episode | None, path: Path, title: str | None = None) -> Path:
    spec, grid = house.spec, house.geo.grid
    fig, ax = plt.subplots(figsize=(8, 8 * spec.depth / spec.width + 0.5), dpi=110)
    for room in spec.rooms:
        ax.add_patch(Rectangle((room.x0, room.y0), room.x1 - room.x0, room.y1 - room.y0,
                               color=ROOM_COLOURS.get(room.room_type, "#eeeeee"), zorder=0))
        ax.text(room.x0 + 0.1, room.y1 - 0.25, room.room_type.replace("_", " "), fontsize=7, color="#555555")
    extent = (grid.x0, grid.x0 + grid.shape[1] * grid.cell, grid.y0, grid.y0 + grid.shape[0] * grid.cell)
    blocked = np.ma.masked_where(grid.navigable, np.ones(grid.shape))
    ax.imshow(blocked, origin="lower", extent=extent, cmap="Greys", alpha=0.15, zorder=1)
    if episode is not None:
        region = house.geo.goal_region(episode.goal_category)
        ax.imshow(np.ma.masked_where(~region, np.ones(grid.shape)), origin="lower", extent=extent, cmap="autumn",
                  alpha=0.35, zorder=2)
    for wall in spec.walls:
        ax.plot([wall.x0, wall.x1], [wall.y0, wall.y1], color="black", lw=2.5, solid_capstyle="butt", zorder=4)
    for obj in spec.objects:
        _, hull = object_footprints(obj, spec.library)
        if hull is None:
            continue
        goal = episode is not None and obj.category == episode.goal_category
        ax.add_patch(MplPolygon(hull, closed=True, fc="#d62728" if goal else "#8c6d46", ec="black", lw=0.5,
                                alpha=0.85 if obj.is_goal_candidate else 0.35, zorder=3))
        if obj.is_goal_candidate:
            ax.text(obj.x, obj.y, obj.category, fontsize=6, ha="center", va="center", zorder=5,
                    bbox=dict(boxstyle="round,pad=0.1", fc="white", alpha=0.7, lw=0))
    if episode is not None:
        poses, _ = expert_path(house, episode)
        xs, ys = [p[0] for p in poses], [p[1] for p in poses]
        ax.plot(xs, ys, color="#1f77b4", lw=2, zorder=6, label="expert path")
        ax.plot(xs[0], ys[0], "o", color="#2ca02c", ms=8, zorder=7, label="start")
        ax.arrow(xs[0], ys[0], 0.4 * math.cos(episode.start_yaw), 0.4 * math.sin(episode.start_yaw), width=0.04,
                 color="#2ca02c", zorder=7)
        ax.legend(loc="lower right", fontsize=7)
    ax.set_xlim(-0.3, spec.width + 0.3)
    ax.set_ylim(-0.3, spec.depth + 0.3)
    ax.set_aspect("equal")
    ax.set_title(title or f"{spec.scene_id}" + (f": find a {episode.goal_category}" if episode else ""), fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def frame_strip(rgbs: list[np.ndarray], depths: list[np.ndarray], path: Path, max_depth: float = 5.0) -> Path:
    """RGB frames above depth frames (depth shown as grey, near = dark)."""
    import imageio.v2 as imageio

    top = np.concatenate(rgbs, axis=1)
    d = np.concatenate(depths, axis=1)[..., 0]
    bottom = np.repeat((np.clip(d / max_depth, 0, 1) * 255).astype(np.uint8)[..., None], 3, axis=-1)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, np.concatenate([top, bottom], axis=0))
    return path


def render_scene_pictures(seed: int, out_dir: Path, preset: str = "tiny", split: str = "hm3d", frames: int = 6,
                          image_size: int | None = None, library: str = "sh3d") -> dict[str, Path]:
    """Top-down map of house `seed` with one episode, and an egocentric strip along the expert's path."""
    import gymnasium as gym

    from .episodes import sample_start, save_episodes
    from .presets import get_preset
    from .scenes.cache import load_house
    from .splits import house_range_of, split_categories

    p = get_preset(preset)
    house_range = house_range_of(seed)
    house = load_house(seed, p.house, library)
    cats = [c for c in split_categories(split) if c in house.spec.categories()]
    if not cats:
        raise ValueError(f"house {seed} holds none of the {split} categories")
    rng = np.random.default_rng(seed)
    start = None
    for category in cats:
        start = sample_start(house, category, rng, p.geodesic_range_m)
        if start is not None:
            break
    if start is None:
        raise ValueError(f"no start in house {seed} within {p.geodesic_range_m} m of a goal")
    episode = Episode(f"picture-{seed}", seed, start[0], start[1], start[2], category, start[3], split, 1, house_range)
    out_dir = Path(out_dir)
    top = draw_topdown(house, episode, out_dir / f"house_{seed}_topdown.png")
    episodes_file = out_dir / f".episode_{seed}.json"
    save_episodes(episodes_file, [episode])
    env = gym.make(ENV_ID, split=split, preset=preset, house_range=house_range,
                   episodes_path=str(episodes_file), image_size=image_size, library=library, expert_observation=True)
    obs, _ = env.reset(seed=0)
    rgbs, depths = [obs["rgb"][0].numpy()], [obs["depth"][0].numpy()]
    trajectory_rgb, trajectory_depth = list(rgbs), list(depths)
    for _ in range(NAV.max_episode_steps):
        obs, _, term, trunc, _ = env.step(int(obs["expert_action"][0, 0]))
        trajectory_rgb.append(obs["rgb"][0].numpy())
        trajectory_depth.append(obs["depth"][0].numpy())
        if bool(term) or bool(trunc):
            break
    env.close()
    idx = np.linspace(0, len(trajectory_rgb) - 1, frames).round().astype(int)
    strip = frame_strip([trajectory_rgb[i] for i in idx], [trajectory_depth[i] for i in idx],
                        out_dir / f"house_{seed}_frames.png")
    rooms = room_view_episodes(house, split, house_range)
    save_episodes(episodes_file, rooms)
    env = gym.make(ENV_ID, split=split, preset=preset, house_range=house_range,
                   episodes_path=str(episodes_file), image_size=image_size, library=library)
    views = [env.reset(options={"episode_index": i})[0] for i in range(len(rooms))]
    env.close()
    episodes_file.unlink(missing_ok=True)
    room_strip = frame_strip([v["rgb"][0].numpy() for v in views], [v["depth"][0].numpy() for v in views],
                             out_dir / f"house_{seed}_rooms.png")
    return {"topdown": top, "frames": strip, "rooms": room_strip}


ROOM_VIEW_TYPES = ("bedroom", "bathroom", "kitchen", "living_room")


def _standing_point(house: House, target, distance_m: float, within=None) -> tuple[float, float] | None:
    """The navigable cell (optionally inside the box `within` = (x0, y0, x1, y1)) whose distance to `target`'s
    centre is closest to `distance_m`, or None."""
    grid = house.geo.grid
    cells = np.argwhere(grid.navigable)
    xy = np.stack([grid.x0 + (cells[:, 1] + 0.5) * grid.cell, grid.y0 + (cells[:, 0] + 0.5) * grid.cell], 1)
    if within is not None:
        x0, y0, x1, y1 = within
        xy = xy[(xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1)]
    if not len(xy):
        return None
    far = np.hypot(xy[:, 0] - target.x, xy[:, 1] - target.y)
    x, y = xy[int(np.argmin(np.abs(far - distance_m)))]
    return float(x), float(y)


def _facing_episode(house: House, target, x: float, y: float, episode_id: str, split: str,
                    house_range: str) -> Episode:
    yaw = math.atan2(target.y - y, target.x - x)
    d0 = house.geo.distance(target.category, x, y)
    return Episode(episode_id, house.spec.seed, x, y, yaw, target.category, float(d0 if math.isfinite(d0) else 0.0),
                   split, 1, house_range)


def object_view_episodes(house: House, categories: tuple[str, ...], split: str, house_range: str,
                         distance_m: float = 1.8) -> list[Episode]:
    """One ad-hoc episode per goal object of `categories`: standing about `distance_m` from its centre (in its
    room), facing it; close-ups for checking what a backbone makes of the furniture (the view may still be
    blocked: check visibility in the frame)."""
    episodes = []
    for obj in house.spec.objects:
        if obj.category not in categories or not obj.is_goal_candidate:
            continue
        room = next((r for r in house.spec.rooms if r.room_id == obj.room_id), None)
        box = None if room is None else (room.x0, room.y0, room.x1, room.y1)
        point = _standing_point(house, obj, distance_m, box)
        if point is not None:
            episodes.append(_facing_episode(house, obj, *point, f"object-{obj.category}-{len(episodes)}", split,
                                            house_range))
    return episodes


def room_view_episodes(house: House, split: str, house_range: str,
                       room_types: tuple[str, ...] = ROOM_VIEW_TYPES) -> list[Episode]:
    """One ad-hoc episode per room type: standing in the room about 2.6 m from its largest goal object,
    facing it."""
    spec = house.spec
    episodes = []
    for room_type in room_types:
        room = next((r for r in spec.rooms if r.room_type == room_type), None)
        if room is None:
            continue
        objects = [o for o in spec.objects if o.room_id == room.room_id and o.is_goal_candidate]
        if not objects:
            continue
        target = max(objects, key=lambda o: o.size[0] * o.size[1])
        point = _standing_point(house, target, 2.6, (room.x0, room.y0, room.x1, room.y1))
        if point is not None:
            episodes.append(_facing_episode(house, target, *point, f"room-{room_type}", split, house_range))
    return episodes


def render_object_views(preset: str, house_range: str, categories: tuple[str, ...], *, houses: int | None = None,
                        distance_m: float = 1.8, min_share: float = 0.05, split: str = "hm3d",
                        library: str | None = None) -> tuple[np.ndarray, list[str]]:
    """Close-ups of every goal object of `categories` in the first `houses` houses of `house_range` (all the
    preset's by default): rgb uint8 [N, H, W, 3] and each frame's category. Views where the object covers
    less than `min_share` of the image (blocked by a wall or another object) are dropped."""
    import gymnasium as gym

    from .episodes import house_seeds, save_episodes
    from .presets import get_preset
    from .scenes.cache import load_house

    p = get_preset(preset)
    library = library or p.library
    episodes = []
    for seed in house_seeds(p, house_range)[:houses]:
        episodes += object_view_episodes(load_house(seed, p.house, library), categories, split, house_range,
                                         distance_m)
    if not episodes:
        return np.zeros((0, p.image_size, p.image_size, 3), np.uint8), []
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "views.json"
        save_episodes(path, episodes)
        env = gym.make(ENV_ID, split=split, preset=preset, house_range=house_range,
                       episodes_path=str(path), library=library)
        base = env.unwrapped
        frames, names = [], []
        for i, episode in enumerate(episodes):
            obs, _ = env.reset(options={"episode_index": i})
            min_pixels = int(min_share * obs["rgb"].shape[1] * obs["rgb"].shape[2])
            seen = base.visible_object_columns(min_pixels)
            if any(base.house.spec.objects[o].category == episode.goal_category for o in seen):
                frames.append(obs["rgb"][0].numpy().copy())
                names.append(episode.goal_category)
        env.close()
    return (np.stack(frames) if frames else np.zeros((0, p.image_size, p.image_size, 3), np.uint8)), names
