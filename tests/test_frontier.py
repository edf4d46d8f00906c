"""The frontier agent's map (open3d fusion) and explorer: geometry against known scenes, exploration of a
handmade corridor, determinism, one-line errors, and the agent inside the real evaluation loop on `tiny`.

The handmade scenes are rendered by a small ray caster in this file (walls as a 1 cm bitmap, a floor and a
ceiling), with the env's camera model written out independently of `agents.point_map`: what the map must
recover is known exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.baselines import FrontierPolicy
from agents.frontier import FrontierConfig, FrontierExplorer, GoalCue
from agents.point_map import MapConfig, MapError, PointMap
from cnav_sapien.constants import MOVE_FORWARD, NAV, STOP, TURN_LEFT, TURN_RIGHT

WALL_HEIGHT_M = 2.6
BITMAP_M = 0.01


class ToyWorld:
    """Walls as a bitmap (True = wall, BITMAP_M per pixel, origin at the episode frame's (x0, y0)), rendered
    as the env renders: z-depth, hfov NAV.hfov_deg, camera NAV.camera_height_m above the floor, tilt 0."""

    def __init__(self, walls: np.ndarray, x0: float, y0: float, size: int = 128):
        self.walls, self.x0, self.y0, self.size = walls, x0, y0, size
        f = (size / 2) / math.tan(math.radians(NAV.hfov_deg) / 2)
        offsets = (np.arange(size) + 0.5 - size / 2) / f
        self.a = -offsets  # left per unit forward, by column
        self.b = -offsets  # up per unit forward, by row

    def wall_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i = np.floor((x - self.x0) / BITMAP_M).astype(int)
        j = np.floor((y - self.y0) / BITMAP_M).astype(int)
        out = (i < 0) | (j < 0) | (i >= self.walls.shape[0]) | (j >= self.walls.shape[1])
        return out | self.walls[np.clip(i, 0, self.walls.shape[0] - 1), np.clip(j, 0, self.walls.shape[1] - 1)]

    def depth(self, x: float, y: float, yaw: float) -> np.ndarray:
        angles = yaw + np.arctan(self.a)  # the column's horizontal bearing
        steps = np.arange(1, 1200) * BITMAP_M
        px = x + np.cos(angles)[:, None] * steps[None, :]
        py = y + np.sin(angles)[:, None] * steps[None, :]
        hit = self.wall_at(px, py)
        horizontal = steps[np.argmax(hit, axis=1)]  # metres to the wall along each column's bearing
        t_wall = horizontal / np.sqrt(1 + self.a ** 2)  # z-depth of the wall in that column
        b = self.b[:, None]
        with np.errstate(divide="ignore"):
            t_plane = np.where(b < 0, NAV.camera_height_m / -b, (WALL_HEIGHT_M - NAV.camera_height_m) / b)
        return np.minimum(t_wall[None, :], t_plane).astype(np.float32)

    def free_at(self, x: float, y: float) -> bool:
        a = np.linspace(0, 2 * math.pi, 24, endpoint=False)
        r = np.linspace(0, NAV.robot_radius_m, 4)
        return not bool(self.wall_at(x + np.outer(r, np.cos(a)), y + np.outer(r, np.sin(a))).any())


def box_room(lo=(-2.0, -2.5), hi=(4.0, 2.5)) -> ToyWorld:
    """A closed room [lo, hi] with 10 cm walls around it."""
    x0, y0 = lo[0] - 0.5, lo[1] - 0.5
    n_i, n_j = int((hi[0] - lo[0] + 1.0) / BITMAP_M), int((hi[1] - lo[1] + 1.0) / BITMAP_M)
    xs = x0 + (np.arange(n_i) + 0.5) * BITMAP_M
    ys = y0 + (np.arange(n_j) + 0.5) * BITMAP_M
    inside = ((xs[:, None] > lo[0]) & (xs[:, None] < hi[0])) & ((ys[None, :] > lo[1]) & (ys[None, :] < hi[1]))
    return ToyWorld(~inside, x0, y0)


def corridor(length_m: float = 8.0, width_m: float = 1.2) -> ToyWorld:
    """A straight corridor from x = -0.5 to `length_m`, `width_m` wide around y = 0, closed at both ends."""
    return box_room(lo=(-0.5, -width_m / 2), hi=(length_m, width_m / 2))


def play(world: ToyWorld, explorer: FrontierExplorer, steps: int, start=(0.0, 0.0, 0.0)) -> list[int]:
    x, y, yaw = start
    actions = []
    for _ in range(steps):
        action = explorer.step(world.depth(x, y, yaw), (x, y), yaw, 0.0)
        actions.append(action)
        if action == STOP:
            break
        if action == MOVE_FORWARD:
            nx, ny = x + NAV.forward_step_m * math.cos(yaw), y + NAV.forward_step_m * math.sin(yaw)
            if world.free_at(nx, ny):
                x, y = nx, ny
        elif action in (TURN_LEFT, TURN_RIGHT):
            yaw += math.radians(NAV.turn_angle_deg) * (1 if action == TURN_LEFT else -1)
            yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return actions


def test_fused_walls_lie_within_5_cm_of_the_true_ones():
    world = box_room()
    m = PointMap()
    for k in range(12):
        yaw = k * math.radians(30)
        m.integrate(world.depth(0.0, 0.0, yaw), (0.0, 0.0), yaw, 0.0)
        m.integrate(world.depth(1.0, 0.5, yaw), (1.0, 0.5), yaw, 0.0)
    pts = np.asarray(m.fused_cloud().points)
    wall = pts[(pts[:, 2] > 0.2) & (pts[:, 2] < WALL_HEIGHT_M - 0.2)]
    assert len(wall) > 1000
    # distance to the nearest of the four wall planes x = -2, x = 4, y = -2.5, y = 2.5
    d = np.min(np.abs(np.stack([wall[:, 0] + 2.0, wall[:, 0] - 4.0, wall[:, 1] + 2.5, wall[:, 1] - 2.5])), axis=0)
    assert np.percentile(d, 99) < 0.05, np.percentile(d, [50, 90, 99])
    # and the grid: the walls block, the room's inside is free, nothing outside is known
    assert m.obstacle[m.grid_cell(4.02, 0.0)] and m.obstacle[m.grid_cell(0.0, 2.52)]
    assert m.free[m.grid_cell(2.0, 0.0)] and not m.obstacle[m.grid_cell(2.0, 0.0)]
    assert not m.explored[m.grid_cell(5.5, 0.0)]


def test_explorer_uncovers_a_corridor_end_to_end():
    world = corridor(length_m=8.0)
    explorer = FrontierExplorer(FrontierConfig(scoring="nearest"))
    actions = play(world, explorer, steps=200)
    assert actions[-1] == STOP and explorer.outcome == "no_frontier"  # nothing left to explore
    assert max(x for x, _ in explorer.path) > 5.0  # it walked down the corridor
    m = explorer.map
    assert m.obstacle[m.grid_cell(8.03, 0.0)]  # the far end wall is mapped
    assert m.free[m.grid_cell(7.5, 0.0)]
    assert not m.explored[m.grid_cell(4.0, 1.5)]  # nothing behind the side walls


def test_explorer_goes_to_a_sighted_goal_and_stops_near_it():
    world = box_room()
    explorer = FrontierExplorer(FrontierConfig(scan_turns=0, detect_threshold=0.8, goal_evidence=1.6))
    x, y, yaw = 0.0, 0.0, 0.0
    goal = (3.0, 0.0)
    for _ in range(60):
        bearing = math.atan2(goal[1] - y, goal[0] - x) - yaw
        bearing = (bearing + math.pi) % (2 * math.pi) - math.pi
        in_view = abs(bearing) < math.radians(NAV.hfov_deg) / 2
        band = min(3, int((math.radians(NAV.hfov_deg) / 2 - bearing) / (math.radians(NAV.hfov_deg) / 4)))
        cue = GoalCue(0.95 if in_view else 0.05, math.hypot(goal[0] - x, goal[1] - y),
                      [1.0 if b == band else 0.0 for b in range(4)])
        action = explorer.step(world.depth(x, y, yaw), (x, y), yaw, 0.0, cue)
        if action == STOP:
            break
        if action == MOVE_FORWARD:
            x, y = x + 0.25 * math.cos(yaw), y + 0.25 * math.sin(yaw)
        elif action in (TURN_LEFT, TURN_RIGHT):
            yaw += math.radians(30) * (1 if action == TURN_LEFT else -1)
    assert action == STOP and explorer.outcome == "goal"
    assert math.hypot(goal[0] - x, goal[1] - y) <= NAV.success_distance_m


def test_same_inputs_same_episode():
    world = corridor(length_m=5.0)
    a = play(world, FrontierExplorer(), steps=80)
    b = play(world, FrontierExplorer(), steps=80)
    assert a == b and len(a) > 12


def test_bad_options_fail_in_one_line():
    from agents.baselines import BaselineError, make_baseline

    for bad in (lambda: FrontierConfig(scoring="best"), lambda: FrontierConfig(detect_threshold=1.5),
                lambda: MapConfig(cell_m=0), lambda: FrontierPolicy(detector=False, wings=2)):
        with pytest.raises(MapError) as e:
            bad()
        assert "\n" not in str(e.value)
    with pytest.raises(BaselineError, match="frontier"):
        make_baseline("frontier", detector=False, scoring="best")


def test_frontier_in_the_evaluation_loop_on_tiny_maps_the_house_as_it_is(tmp_path):
    """The agent inside `evaluate_policy` (real renders, the goal detector on the default backbones) writes its
    pictures, and its fused cloud agrees with the simulator's own occupancy grid of the house: the camera
    model of `agents.point_map` is the renderer's."""
    import open3d as o3d
    from scipy import ndimage

    from agents.evaluation import run_evaluation
    from agents.evaluation.episodes import eval_episodes
    from cnav_sapien.presets import get_preset
    from cnav_sapien.scenes.cache import load_house

    result = run_evaluation(baseline="frontier", baseline_kwargs={"pointcloud_dir": str(tmp_path)}, split="hm3d",
                            preset="tiny", stages=[1], categories=["bed"], episodes_limit=1, max_steps=24,
                            progress=False)
    record = result.episodes[0]
    assert record.steps <= 24
    assert (tmp_path / f"{record.episode_id}.png").stat().st_size > 1000
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / f"{record.episode_id}.ply")).points)
    (ep,) = [e for e in eval_episodes("hm3d", "tiny", [1], ["bed"], episodes_limit=1)
             if e.episode_id == record.episode_id]
    preset = get_preset("tiny")
    grid = load_house(ep.house_seed, preset.house, preset.library).geo.grid
    pts = pts[(pts[:, 2] > 0.2) & (pts[:, 2] < 0.9) & (np.hypot(pts[:, 0], pts[:, 1]) < 5.0)]
    c, s = math.cos(ep.start_yaw), math.sin(ep.start_yaw)
    hx, hy = ep.start_x + c * pts[:, 0] - s * pts[:, 1], ep.start_y + s * pts[:, 0] + c * pts[:, 1]
    solid = grid.obstacle | grid.walls
    to_solid = ndimage.distance_transform_edt(~solid) * grid.cell
    i = np.clip(np.floor((hy - grid.y0) / grid.cell).astype(int), 0, solid.shape[0] - 1)
    j = np.clip(np.floor((hx - grid.x0) / grid.cell).astype(int), 0, solid.shape[1] - 1)
    d = to_solid[i, j]  # metres from each mapped obstacle point to the nearest true wall or object
    assert len(d) > 300
    assert np.median(d) <= 0.05 and np.percentile(d, 90) <= 0.10, np.percentile(d, [50, 90, 99])
