"""`CNavObjectNav-v1`: object-goal navigation in procedural houses, rendered off-screen by SAPIEN."""

from __future__ import annotations

import math
from functools import cached_property

import gymnasium as gym
import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.types import SimConfig

from ..constants import (
    ACTIONS,
    CATEGORY_IDS,
    ENV_ID,
    LOOK_DOWN,
    LOOK_UP,
    MOVE_FORWARD,
    NAV,
    NO_PREV_ACTION,
    NUM_ACTIONS,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
)
from ..episodes import Episode, get_episodes, load_episode_file
from ..expert import EXPERTS, SearchExpert, ShortestPathExpert, make_expert
from ..geometry import wrap_angle
from ..presets import get_preset
from ..robot import ROBOT_UID
from ..scenes.cache import House, load_house
from ..splits import HOUSE_SEED_RANGES, check_house_range, check_split, check_stage
from .culling import FrustumCuller
from .house_builder import build_house_actors

HOUSE_RANGES = tuple(HOUSE_SEED_RANGES)  # every seed range of `cnav_sapien.splits`


class EnvConfigError(ValueError):
    pass


@register_env(ENV_ID, max_episode_steps=NAV.max_episode_steps)
class CNavObjectNavEnv(BaseEnv):
    """**Task Description:**
    Find an object of the goal category in a procedural house and call `stop` within 1 m of it (ObjectNav).
    The agent is a camera on a holonomic base: RGB-D at 0.88 m, hfov 79 deg; six discrete actions
    (stop, move_forward 0.25 m, turn_left / turn_right 30 deg, look_up / look_down 30 deg, tilt clamped to
    +-30 deg). Motion is exact; a forward move that would collide is refused (the agent stays).

    **Observation** (batched; `CPUGymWrapper` removes the batch dimension): `rgb` uint8 [H, W, 3],
    `depth` float32 [H, W, 1] metres, `gps` float32 [2] (forward, left) metres in the start frame,
    `compass` float32 [1] radians relative to the start heading, `tilt` float32 [1] camera tilt (radians,
    up positive; proprioception, used by the BEV map), `objectgoal` int64 [1] (index into
    `cnav_sapien.constants.CATEGORIES`; `env.unwrapped.goal_name` gives the name), `prev_action` int64 [1]
    (6 = none yet); with `expert_observation=True` also `expert_action` int64 [1], the expert's action
    (privileged; used to collect demonstrations in worker processes): `expert="shortest"` the
    shortest-path expert, `expert="search"` the one that searches room by room until it sees the goal.

    **Houses:** generated from the episode's house seed (`cnav_sapien.scenes.generate_house`), or read from
    `<scene_dir>/house_<seed>.json` (a saved `SceneSpec`) when `scene_dir` is given and holds that file.
    `recolor_objects=p` gives each object, with probability p, random part colours (seeded per house and
    object; used for the backbones' pretraining frames, off elsewhere). `frustum_culling` (default on) leaves
    the furniture wholly outside the head camera's view out of its pictures (`cnav_sapien.envs.culling`): the
    same pixels, 1.2-1.5x the frames/s on lavapipe; off only to measure that.

    **Randomizations:** episodes (house seed, start pose, goal category) come from the episode JSON of the
    chosen split / stages / house range / preset; `reset(seed=s)` plays episode `s % len(episodes)`,
    `reset(options={"episode_index": i})` episode i, a plain `reset()` the next one.

    **Success Conditions:** `stop` issued inside the goal region (navigable cells within 1 m of an instance's
    footprint). `info` has success, spl = success * d0 / max(d0, path length), soft_spl, distance_to_goal
    (geodesic metres to the goal region). The episode terminates on `stop` (success or fail) and is truncated
    after 500 steps.
    """

    SUPPORTED_ROBOTS = [ROBOT_UID]
    SUPPORTED_REWARD_MODES = ["sparse", "dense", "none"]
    SUPPORTED_OBS_MODES = ("rgb+depth",)

    def __init__(self, *args, robot_uids: str = ROBOT_UID, split: str = "hm3d", preset: str = "tiny",
                 house_range: str = "eval", stages: tuple[int, ...] | list[int] = (1,),
                 categories: tuple[str, ...] | list[str] | None = None, episodes_path: str | None = None,
                 image_size: int | None = None, library: str | None = None, obs_mode: str = "rgb+depth",
                 expert_observation: bool = False, expert: str = "shortest", scene_dir: str | None = None,
                 recolor_objects: float = 0.0, frustum_culling: bool = True, **kwargs):
        self.split = check_split(split)
        self.preset = get_preset(preset)
        if house_range not in HOUSE_RANGES:
            raise EnvConfigError(f"unknown house_range {house_range!r} (expected one of: {', '.join(HOUSE_RANGES)})")
        self.house_range = check_house_range(house_range)
        self.library = library or self.preset.library
        self.scene_dir = None if scene_dir is None else str(scene_dir)
        if not 0.0 <= float(recolor_objects) <= 1.0:
            raise EnvConfigError(f"recolor_objects {recolor_objects} outside 0 .. 1")
        self.recolor_objects = float(recolor_objects)
        self.frustum_culling = bool(frustum_culling)
        self._culler = FrustumCuller([])
        self.expert_observation = bool(expert_observation)
        if expert not in EXPERTS:
            raise EnvConfigError(f"unknown expert {expert!r} (expected one of: {', '.join(EXPERTS)})")
        self.expert_kind = expert
        self.expert: ShortestPathExpert | SearchExpert | None = None
        self.image_size = int(image_size or self.preset.image_size)
        if not 16 <= self.image_size <= 1024:
            raise EnvConfigError(f"image_size {self.image_size} outside 16 .. 1024")
        if episodes_path is not None:
            episodes = load_episode_file(episodes_path)
        else:
            episodes = [e for s in stages for e in get_episodes(split, check_stage(int(s)), house_range, preset,
                                                                library=self.library)]
        if categories is not None:
            unknown = sorted(set(categories) - set(CATEGORY_IDS))
            if unknown:
                raise EnvConfigError(f"unknown category {unknown[0]!r} (expected one of: {', '.join(CATEGORY_IDS)})")
            episodes = [e for e in episodes if e.goal_category in set(categories)]
        if not episodes:
            raise EnvConfigError("no episodes for this split / stages / categories")
        self.episodes: list[Episode] = episodes
        self._episode_index = -1
        self._next_index = 0
        self._loaded_house_seed: int | None = None
        self.house: House | None = None
        self.episode: Episode | None = None
        self._pose = np.zeros(4)  # x, y, yaw, tilt
        self._prev_action = NO_PREV_ACTION
        self._path_length = 0.0
        self._called_stop = False
        self._d0 = 1.0
        self._prev_distance = 0.0  # geodesic distance before the step being rewarded; set per episode
        kwargs.setdefault("sensor_configs", {})
        kwargs["sensor_configs"] = {"width": self.image_size, "height": self.image_size, **kwargs["sensor_configs"]}
        if obs_mode not in self.SUPPORTED_OBS_MODES:
            allowed = ", ".join(self.SUPPORTED_OBS_MODES)
            raise EnvConfigError(f"unknown obs_mode {obs_mode!r} (expected one of: {allowed})")
        kwargs.setdefault("reconfiguration_freq", 0)
        kwargs.setdefault("sim_backend", "physx_cpu")
        kwargs.setdefault("render_backend", "cpu" if not torch.cuda.is_available() else "gpu")
        super().__init__(*args, robot_uids=robot_uids, obs_mode=obs_mode, **kwargs)
        self.action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self.single_action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self._orig_single_action_space = gym.spaces.Discrete(NUM_ACTIONS)

    # ---------------------------------------------------------------- configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=20, control_freq=20, spacing=0)

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([-1.6, 0.0, 2.4], [1.0, 0.0, 0.4])
        base = self.agent.robot.links_map["base_link"]
        return CameraConfig("third_person", pose, 256, 256, 1.3, 0.05, 30, mount=base)

    @cached_property
    def single_observation_space(self) -> gym.spaces.Dict:
        s = self.image_size
        return gym.spaces.Dict({
            "rgb": gym.spaces.Box(0, 255, (s, s, 3), np.uint8),
            "depth": gym.spaces.Box(0.0, NAV.depth_max_m, (s, s, 1), np.float32),
            "gps": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
            "compass": gym.spaces.Box(-math.pi, math.pi, (1,), np.float32),
            "tilt": gym.spaces.Box(-math.pi / 2, math.pi / 2, (1,), np.float32),
            "objectgoal": gym.spaces.Box(0, len(CATEGORY_IDS) - 1, (1,), np.int64),
            "prev_action": gym.spaces.Box(0, NO_PREV_ACTION, (1,), np.int64),
            **({"expert_action": gym.spaces.Box(0, NUM_ACTIONS - 1, (1,), np.int64)}
               if self.expert_observation else {}),
        })

    @cached_property
    def observation_space(self) -> gym.spaces.Dict:
        return gym.vector.utils.batch_space(self.single_observation_space, n=self.num_envs)

    # ---------------------------------------------------------------- episode selection
    def reset(self, seed=None, options=None):
        options = dict(options or {})
        if "episode_index" in options:
            index = int(options.pop("episode_index"))
        elif seed is not None:
            index = int(np.asarray(seed).reshape(-1)[0]) % len(self.episodes)
        else:
            index = self._next_index
        if not 0 <= index < len(self.episodes):
            raise EnvConfigError(f"episode_index {index} outside 0 .. {len(self.episodes) - 1}")
        self._episode_index = index
        self._next_index = (index + 1) % len(self.episodes)
        self.episode = self.episodes[index]
        if self.episode.house_seed != self._loaded_house_seed:
            options["reconfigure"] = True
        if seed is not None:  # gymnasium's seeding contract (np_random)
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(int(np.asarray(seed).reshape(-1)[0]))
        return super().reset(seed=seed, options=options)

    @property
    def goal_name(self) -> str:
        return self.episode.goal_category

    @property
    def episode_index(self) -> int:
        return self._episode_index

    # ---------------------------------------------------------------- scene
    def _setup_sensors(self, options: dict):
        super()._setup_sensors(options)
        self._head_shader = self._sensors["head"].config.shader_pack

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose())

    def _load_scene(self, options: dict):
        self.house = load_house(self.episode.house_seed, self.preset.house, self.library, self.scene_dir)
        self._loaded_house_seed = self.episode.house_seed
        self.house_actors = build_house_actors(self.scene, self.house.spec, recolor=self.recolor_objects)
        bodies = [entity.find_component_by_type(sapien.render.RenderBodyComponent)
                  for actor in self.house_actors["objects"] for entity in actor._objs]
        self._culler = FrustumCuller([b for b in bodies if b is not None] if self.frustum_culling else [])

    def _load_lighting(self, options: dict):
        self.scene.set_ambient_light([0.45, 0.45, 0.45])
        self.scene.add_directional_light([0.3, 0.2, -1.0], [0.6, 0.6, 0.6], shadow=False)
        self.scene.add_directional_light([-0.3, -0.4, -0.6], [0.25, 0.25, 0.3], shadow=False)
        for light in self.house.spec.lights:
            self.scene.add_point_light([light.x, light.y, light.z], [c * 1.5 for c in light.color], shadow=False)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        ep = self.episode
        self._pose = np.array([ep.start_x, ep.start_y, ep.start_yaw, 0.0])
        self._prev_action = NO_PREV_ACTION
        self._path_length = 0.0
        self._called_stop = False
        self._d0 = max(ep.geodesic_distance, 1e-6)
        self.expert = make_expert(self.expert_kind, self.house, ep.goal_category) if self.expert_observation else None
        self._apply_pose()
        self._prev_distance = self.distance_to_goal()

    def _apply_pose(self):
        self.agent.robot.set_qpos(torch.tensor(self._pose, dtype=torch.float32)[None])

    # ---------------------------------------------------------------- dynamics
    def _step_action(self, action):
        a = self._parse_action(action)
        x, y, yaw, tilt = self._pose
        if a == MOVE_FORWARD:
            nx, ny = x + NAV.forward_step_m * math.cos(yaw), y + NAV.forward_step_m * math.sin(yaw)
            if self.house.geo.grid.segment_free(x, y, nx, ny):
                self._pose[:2] = (nx, ny)
                self._path_length += NAV.forward_step_m
        elif a in (TURN_LEFT, TURN_RIGHT):
            sign = 1.0 if a == TURN_LEFT else -1.0
            self._pose[2] = wrap_angle(yaw + sign * math.radians(NAV.turn_angle_deg))
        elif a in (LOOK_UP, LOOK_DOWN):
            sign = 1.0 if a == LOOK_UP else -1.0
            limit = math.radians(NAV.tilt_limit_deg)
            self._pose[3] = float(np.clip(tilt + sign * math.radians(NAV.tilt_angle_deg), -limit, limit))
        elif a == STOP:
            self._called_stop = True
        self._prev_action = a
        self._apply_pose()
        return torch.tensor([a])

    @staticmethod
    def _parse_action(action) -> int:
        if isinstance(action, torch.Tensor):
            action = action.detach().cpu().numpy()
        arr = np.asarray(action).reshape(-1)
        if arr.size != 1 or not np.issubdtype(arr.dtype, np.number):
            raise ValueError(f"action {action!r} is not one discrete action id (expected 0 .. {NUM_ACTIONS - 1})")
        a = int(arr[0])
        if a != arr[0] or not 0 <= a < NUM_ACTIONS:
            raise ValueError(f"action {arr[0]!r} outside 0 .. {NUM_ACTIONS - 1} ({', '.join(ACTIONS)})")
        return a

    # ---------------------------------------------------------------- metrics
    def distance_to_goal(self) -> float:
        return self.house.geo.distance(self.episode.goal_category, self._pose[0], self._pose[1])

    def evaluate(self) -> dict:
        d = self.distance_to_goal()
        inside = self.house.geo.in_goal_region(self.episode.goal_category, self._pose[0], self._pose[1])
        success = bool(self._called_stop and inside)
        spl = float(success) * self._d0 / max(self._d0, self._path_length)
        progress = max(0.0, 1.0 - (d if math.isfinite(d) else self._d0) / self._d0)
        soft_spl = progress * self._d0 / max(self._d0, self._path_length)
        return dict(
            success=torch.tensor([success]),
            fail=torch.tensor([bool(self._called_stop and not success)]),
            spl=torch.tensor([spl], dtype=torch.float32),
            soft_spl=torch.tensor([soft_spl], dtype=torch.float32),
            distance_to_goal=torch.tensor([d], dtype=torch.float32),
            path_length=torch.tensor([self._path_length], dtype=torch.float32),
            called_stop=torch.tensor([self._called_stop]),
        )

    def compute_dense_reward(self, obs, action, info):
        d = float(info["distance_to_goal"][0])
        prev, self._prev_distance = self._prev_distance, d
        return torch.tensor([(prev - d) + 2.5 * float(info["success"][0]) - 0.01])

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info) / 2.5

    # ---------------------------------------------------------------- observations
    def _render_head(self) -> tuple[torch.Tensor, torch.Tensor]:
        """RGB uint8 [1, H, W, 3] and depth metres [1, H, W, 1] straight from the SAPIEN camera.

        Why not ManiSkill's sensor path: it copies every picture into a new tensor and handles hidden
        objects and GPU batches we do not have; reading the CPU pictures directly keeps the env within a
        few percent of the raw render loop (see scripts/bench_env.py).
        """
        camera = self._sensors["head"].camera._render_cameras[0]
        if self._head_shader == "minimal":
            self.scene.sub_scenes[0].update_render()  # first: the camera's pose the culling tests against
            with self._culler.culled_for(camera):
                camera.take_picture()
            # numpy, not torch: torch's intra-op threads contend with lavapipe's and slow small ops 10x
            rgb = np.ascontiguousarray(camera.get_picture("Color")[None, ..., :3])
            z_mm = camera.get_picture("PositionSegmentation")[None, ..., 2:3]
            depth = np.multiply(z_mm, -1e-3, dtype=np.float32)
            np.clip(depth, 0.0, NAV.depth_max_m, out=depth)
            return torch.from_numpy(rgb), torch.from_numpy(depth)
        sensor = self._get_obs_sensor_data()["head"]
        rgb = sensor["rgb"][..., :3]
        depth = sensor["depth"].to(torch.float32)
        if sensor["depth"].dtype == torch.int16:
            depth = depth / 1000.0
        return rgb, depth.clamp(0, NAV.depth_max_m)

    def get_obs(self, info=None, unflattened: bool = False):
        rgb, depth = self._render_head()
        ep = self.episode
        x, y, yaw, _ = self._pose
        dx, dy = x - ep.start_x, y - ep.start_y
        c, s = math.cos(ep.start_yaw), math.sin(ep.start_yaw)
        extra = {}
        if self.expert is not None:
            extra["expert_action"] = torch.tensor([[self.expert.optimal_action(self.agent_pose)]], dtype=torch.int64)
        return dict(
            rgb=rgb,
            depth=depth,
            gps=torch.tensor([[c * dx + s * dy, -s * dx + c * dy]], dtype=torch.float32),
            compass=torch.tensor([[wrap_angle(yaw - ep.start_yaw)]], dtype=torch.float32),
            tilt=torch.tensor([[self._pose[3]]], dtype=torch.float32),
            objectgoal=torch.tensor([[CATEGORY_IDS[ep.goal_category]]], dtype=torch.int64),
            prev_action=torch.tensor([[self._prev_action]], dtype=torch.int64),
            **extra,
        )

    # ---------------------------------------------------------------- state (for replay)
    def get_state_dict(self):
        state = super().get_state_dict()
        state["cnav"] = dict(
            episode_index=torch.tensor([self._episode_index]),
            pose=torch.tensor(self._pose, dtype=torch.float64)[None],
            prev_action=torch.tensor([self._prev_action]),
            path_length=torch.tensor([self._path_length], dtype=torch.float64),
            called_stop=torch.tensor([self._called_stop]),
            goal=torch.tensor([CATEGORY_IDS[self.episode.goal_category]]),
        )
        return state

    def set_state_dict(self, state: dict, env_idx=None):
        cnav = state.get("cnav")
        if cnav is not None:
            index = int(np.asarray(cnav["episode_index"]).reshape(-1)[0])
            if self.episodes[index].house_seed != self._loaded_house_seed:
                raise EnvConfigError(f"state of episode {index} is in house {self.episodes[index].house_seed}, "
                                     f"but house {self._loaded_house_seed} is loaded; reset to it first")
            self._episode_index = index
            self.episode = self.episodes[index]
            self._d0 = max(self.episode.geodesic_distance, 1e-6)
            self._pose = np.asarray(cnav["pose"], dtype=np.float64).reshape(-1)[:4].copy()
            self._prev_action = int(np.asarray(cnav["prev_action"]).reshape(-1)[0])
            self._path_length = float(np.asarray(cnav["path_length"]).reshape(-1)[0])
            self._called_stop = bool(np.asarray(cnav["called_stop"]).reshape(-1)[0])
        super().set_state_dict({k: v for k, v in state.items() if k != "cnav"}, env_idx)
        if cnav is not None:
            self._apply_pose()
            self._prev_distance = self.distance_to_goal()

    def visible_objects(self, min_pixels: int = 20) -> dict[int, tuple[int, float]]:
        """Objects in the last rendered frame: {object_id: (pixels, median depth m)} (segmentation labels)."""
        return {k: (n, d) for k, (n, d, _) in self.visible_object_columns(min_pixels, 1).items()}

    def visible_object_columns(self, min_pixels: int = 20, columns: int = 4
                               ) -> dict[int, tuple[int, float, np.ndarray]]:
        """Objects in the last rendered frame: {object_id: (pixels, median depth m, pixels per image column
        band [columns])}; the bands split the image width into `columns` equal vertical strips, left to right.

        Why the bands: labels of *where* an object is in view (left / ahead / right) teach pretrained
        backbones the bearing a navigation policy needs, not only the presence.
        """
        camera = self._sensors["head"].camera._render_cameras[0]
        picture = camera.get_picture("PositionSegmentation")
        seg, depth = picture[..., 3], -picture[..., 2].astype(np.float32) / 1000.0
        band = np.minimum(np.arange(seg.shape[1]) * columns // seg.shape[1], columns - 1)
        out = {}
        for obj, actor in zip(self.house.spec.objects, self.house_actors["objects"], strict=True):
            mask = seg == int(actor.per_scene_id[0])
            n = int(mask.sum())
            if n >= min_pixels:
                per_band = np.bincount(band, weights=mask.sum(axis=0), minlength=columns).astype(np.int64)
                out[obj.object_id] = (n, float(np.median(depth[mask])), per_band)
        return out

    # ---------------------------------------------------------------- helpers for the expert and tools
    @property
    def agent_pose(self) -> tuple[float, float, float, float]:
        """(x, y, yaw, tilt) in the house frame."""
        return tuple(float(v) for v in self._pose)
