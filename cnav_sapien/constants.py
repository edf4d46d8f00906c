"""Every constant of the simulator and the benchmark task, in one place.

Why one module: the task's constants (actions, step sizes, success radius, camera, episode length, the
searching expert) are referred to by the simulator, the agents and the continual strategies; keeping them here
means a single edit changes them everywhere, and results can log them verbatim. The paper's *training*
hyper-parameters (learning rates, epochs, loss weights, LoRA, replay, LOF) live in `agents.hyperparams`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

# --- actions (ids are the order of the paper's action tokens) ---------------------------------------
ACTIONS: tuple[str, ...] = ("stop", "move_forward", "turn_left", "turn_right", "look_up", "look_down")
ACTION_IDS: dict[str, int] = {name: i for i, name in enumerate(ACTIONS)}
STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, LOOK_UP, LOOK_DOWN = range(6)
NUM_ACTIONS = len(ACTIONS)
ACTION_TOKENS: tuple[str, ...] = tuple(f"<{a.upper()}>" for a in ACTIONS)
OBSERVATION_TOKEN = "<|observation|>"
# "no previous action" at t = 0 is encoded as an extra id
NO_PREV_ACTION = NUM_ACTIONS

# --- benchmark categories (union of the MP3D split; HM3D uses a subset) -----------------------------
CATEGORIES: tuple[str, ...] = (
    "bed", "cabinet", "chair", "chest_of_drawers", "cushion", "picture", "plant", "sink", "sofa", "stool",
    "table", "toilet", "shower", "towel", "tv_monitor", "bathtub", "counter", "fireplace", "clothes",
    "gym_equipment", "seating",
)
CATEGORY_IDS: dict[str, int] = {name: i for i, name in enumerate(CATEGORIES)}
NUM_CATEGORIES = len(CATEGORIES)


ENV_ID = "CNavObjectNav-v1"
"""the gymnasium id the env registers under (`gym.make(ENV_ID, ...)` after `import cnav_sapien`)"""


@dataclass(frozen=True)
class NavConstants:
    """Embodiment and task constants of the paper (Habitat ObjectNav conventions)."""

    forward_step_m: float = 0.25
    turn_angle_deg: float = 30.0
    tilt_angle_deg: float = 30.0
    tilt_limit_deg: float = 30.0  # camera tilt is clamped to [-30, +30] degrees
    camera_height_m: float = 0.88
    hfov_deg: float = 79.0
    robot_radius_m: float = 0.18
    robot_height_m: float = 1.0
    floor_clearance_m: float = 0.1  # what lies lower than this (rugs, thresholds) never blocks the robot
    success_distance_m: float = 1.0
    # Not the paper's: how close the shortest-path expert walks to the goal's footprint before it stops. An
    # expert that stops as soon as it enters the 1.0 m region puts every demonstrated `stop` on that region's
    # edge, so an imitating policy stops near the edge and misses by a few centimetres about as often as it
    # succeeds (measured for bev: 8 stops under 0.5 m short beside 14 successes in 75 episodes); stopping
    # 0.5 m inside leaves margin.
    expert_stop_distance_m: float = 0.5
    max_episode_steps: int = 500
    image_size: int = 128
    depth_min_m: float = 0.0
    depth_max_m: float = 10.0

    @property
    def body_band_m(self) -> tuple[float, float]:
        """Heights above the floor the robot's body occupies: what is inside blocks it (the simulator's
        collision grid, the bev map and the frontier agent's map all use this band)."""
        return (self.floor_clearance_m, self.robot_height_m)


@dataclass(frozen=True)
class SearchExpertConstants:
    """The searching expert (`cnav_sapien.expert.SearchExpert`); not the paper's (it trains on human
    demonstrations, which search: HM3D's average 127.5 steps, where a shortest path takes about 40)."""

    see_range_m: float = 4.0  # a goal instance counts as seen within this distance ...
    fov_margin_deg: float = 5.0  # ... and this far inside the camera's horizontal field of view
    scan_deg: float = 330.0  # look around on arriving in a room (11 turns of 30 deg; the fov covers the rest)
    waypoint_tolerance_m: float = 0.3  # a room's waypoint is reached this close


NAV = NavConstants()
SEARCH = SearchExpertConstants()


def constants_as_dict() -> dict:
    """The simulator's constant groups as plain dicts, for logging next to results (the training ones:
    `agents.hyperparams.PAPER`)."""
    return {"nav": asdict(NAV), "search_expert": asdict(SEARCH)}
