"""`CNavObjectNav-v1` as a torchrl environment (`EnvBase`) with flat, documented keys.

Why a `GymWrapper` subclass: torchrl's `GymWrapper` reads `num_envs` off the unwrapped ManiSkill env and
adds a batch dimension that ManiSkill's `CPUGymWrapper` has already removed; `_get_batch_size` returning
`self.batch_size` keeps the env unbatched (`batch_size=[]`). ManiSkill's info values are Python scalars,
which torchrl's default info reader cannot type, so `ObjectNavInfoReader` writes the metrics and the
episode bookkeeping with fixed specs.

Keys of a reset / step tensordict (root = the observation at time t, `"next"` = after the action):

| key                         | spec                      | meaning                                                 |
|-----------------------------|---------------------------|---------------------------------------------------------|
| `rgb`                       | uint8 `[H, W, 3]`         | head camera colour                                      |
| `depth`                     | float32 `[H, W, 1]`       | head camera depth, metres, clamped to [0, 10]           |
| `gps`                       | float32 `[2]`             | (forward, left) metres in the start frame               |
| `compass`                   | float32 `[1]`             | heading relative to the start heading, radians          |
| `tilt`                      | float32 `[1]`             | camera tilt, radians (up is positive)                   |
| `objectgoal`                | int64 `[1]`               | goal category id (`constants.CATEGORIES`)               |
| `prev_action`               | int64 `[1]`               | previous action id (6 = none yet)                       |
| `expert_action`             | int64 `[1]`               | shortest-path expert's action (`expert_observation`)    |
| `episode_index`             | int64 `[1]`               | index of the episode in the env's episode list          |
| `scene_id`                  | int64 `[1]`               | house seed of the episode                               |
| `step`                      | int64 `[1]`               | steps taken in the episode (0 at reset)                 |
| `success`, `spl`, `soft_spl`| bool / float32 `[1]`      | the env's metrics (`info`) at this time                 |
| `distance_to_goal`          | float32 `[1]`             | geodesic metres to the goal region                      |
| `action`                    | int64 `[]`, Categorical(6)| the action taken (categorical, not one-hot)             |
| `("next", "reward")`        | float32 `[1]`             | the env's reward                                        |
| `("next", "done")`, `("next", "terminated")`, `("next", "truncated")` | bool `[1]` | episode end signals      |

Episode schedule: `env.set_seed(s)` (done by `make_torchrl_env(seed=s)`) makes plain resets play episodes
s, s + 1, ... (mod the number of episodes); `env.reset(options={"episode_index": i})` plays episode i.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from mani_skill.utils.wrappers import CPUGymWrapper
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, GymWrapper
from torchrl.envs.gym_like import BaseInfoDictReader

from .constants import ENV_ID

FLOAT_INFO_KEYS = ("spl", "soft_spl", "distance_to_goal")
# keys the info reader adds next to the observations (all [1])
INFO_KEYS = ("success", *FLOAT_INFO_KEYS, "episode_index", "scene_id", "step")


class ObjectNavInfoReader(BaseInfoDictReader):
    """Writes the env's metrics and the episode bookkeeping (`episode_index`, `scene_id`, `step`) as [1] tensors."""

    def __init__(self, base_env):
        self._base = base_env
        self._spec = Composite(
            success=Categorical(2, shape=(1,), dtype=torch.bool),
            **{k: Unbounded(shape=(1,), dtype=torch.float32) for k in FLOAT_INFO_KEYS},
            episode_index=Unbounded(shape=(1,), dtype=torch.int64),
            scene_id=Unbounded(shape=(1,), dtype=torch.int64),
            step=Unbounded(shape=(1,), dtype=torch.int64),
            shape=(),
        )

    def __call__(self, info_dict: dict, tensordict: TensorDictBase) -> TensorDictBase:
        base = self._base
        tensordict.set("success", torch.tensor([bool(info_dict["success"])]))
        for key in FLOAT_INFO_KEYS:
            tensordict.set(key, torch.tensor([float(info_dict[key])], dtype=torch.float32))
        tensordict.set("episode_index", torch.tensor([base.episode_index], dtype=torch.int64))
        tensordict.set("scene_id", torch.tensor([base.episode.house_seed], dtype=torch.int64))
        tensordict.set("step", torch.tensor([int(info_dict["elapsed_steps"])], dtype=torch.int64))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return self._spec


class ManiSkillGymWrapper(GymWrapper):
    """`GymWrapper` over ManiSkill's `CPUGymWrapper`: unbatched, categorical actions, seed = first episode.

    Examples:
        >>> import cnav_sapien
        >>> from mani_skill.utils.wrappers import CPUGymWrapper
        >>> import gymnasium as gym
        >>> env = ManiSkillGymWrapper(CPUGymWrapper(gym.make("CNavObjectNav-v1", house_range="train")))
        >>> env.reset()["rgb"].shape
        torch.Size([128, 128, 3])
    """

    def __init__(self, env: CPUGymWrapper, **kwargs):
        kwargs.setdefault("categorical_action_encoding", True)
        super().__init__(env, **kwargs)
        self._next_episode: int | None = None

    def _get_batch_size(self, env):
        return self.batch_size

    def _set_seed(self, seed: int | None) -> None:
        self._next_episode = None if seed is None else int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self._next_episode is not None and kwargs.get("seed") is None and not kwargs.get("options"):
            kwargs["options"] = {"episode_index": self._next_episode % len(self._env.unwrapped.episodes)}
            self._next_episode += 1
        return super()._reset(tensordict, **kwargs)


def make_torchrl_env(split: str = "hm3d", preset: str = "tiny", house_range: str = "train",
                     stages: tuple[int, ...] = (1,), categories: tuple[str, ...] | None = None,
                     image_size: int | None = None, expert_observation: bool = True, seed: int = 0,
                     **env_kwargs) -> EnvBase:
    """`CNavObjectNav-v1` wrapped for torchrl (keys in this module's docstring); `env_kwargs` go to `gym.make`.

    Examples:
        >>> from cnav_sapien import make_torchrl_env
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_torchrl_env(stages=(1,), house_range="train")
        >>> check_env_specs(env)
        >>> td = env.rollout(3, lambda td: td.set("action", td["expert_action"][0]))
        >>> td["next", "done"].shape
        torch.Size([3, 1])
    """
    from . import envs  # noqa: F401  (registers the env)

    base = gym.make(ENV_ID, split=split, preset=preset, house_range=house_range, stages=tuple(stages),
                    categories=None if categories is None else tuple(categories), image_size=image_size,
                    expert_observation=expert_observation, **env_kwargs)
    env = ManiSkillGymWrapper(CPUGymWrapper(base))
    env.set_info_dict_reader(ObjectNavInfoReader(base.unwrapped))
    env.set_seed(seed)
    return env
