"""Random part colours of pretraining-house furniture (domain randomisation for the backbones' pretraining)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import cnav_sapien  # noqa: F401  (registers the env)
from cnav_sapien.envs.objectnav import EnvConfigError

ACTIONS = [2, 2, 2, 1, 3, 3, 3, 3, 3]


@pytest.fixture(scope="module")
def env():
    env = gym.make("CNavObjectNav-v1", preset="tiny", house_range="pretrain", stages=[1], image_size=64,
                   library="procedural")
    yield env
    env.close()


def _frames(env, recolor: float) -> tuple[np.ndarray, list[set[int]]]:
    """RGB frames and visible object ids along a fixed action sequence in a tiny pretraining house, the house
    rebuilt with `recolor` (what a fresh env with `recolor_objects=recolor` shows)."""
    env.unwrapped.recolor_objects = recolor
    obs, _ = env.reset(options={"episode_index": 0, "reconfigure": True})
    frames, visible = [obs["rgb"][0].numpy().copy()], [set(env.unwrapped.visible_objects(10))]
    for a in ACTIONS:
        obs, *_ = env.step(a)
        frames.append(obs["rgb"][0].numpy().copy())
        visible.append(set(env.unwrapped.visible_objects(10)))
    return np.stack(frames).astype(np.int32), visible


def test_recoloured_objects_change_colour_not_geometry_and_repeat(env):
    plain, plain_visible = _frames(env, 0.0)
    coloured, coloured_visible = _frames(env, 1.0)
    again, _ = _frames(env, 1.0)
    assert any(plain_visible), "the walk must see some furniture"
    assert coloured_visible == plain_visible  # same objects, same places: only their colours differ
    assert np.abs(coloured - plain).mean() > 1.0
    assert np.array_equal(coloured, again)  # seeded per house and object: a house looks the same each visit
    after, _ = _frames(env, 0.0)
    assert np.array_equal(after, plain)  # fresh materials: later houses keep the models' own colours


def test_rebuilt_shapes_with_their_own_colours_look_like_the_file(env, monkeypatch):
    """The recoloured path rebuilds each part from the parts SAPIEN loads from the GLB; with the parts' own
    colours the picture is the file's (up to rounding)."""
    import cnav_sapien.envs.house_builder as hb

    plain, _ = _frames(env, 0.0)
    rebuild = hb.recoloured_shapes
    monkeypatch.setattr(hb, "recoloured_shapes", lambda path, scale, rng: rebuild(path, scale, None))
    rebuilt, _ = _frames(env, 1.0)
    diff = np.abs(rebuilt - plain)
    assert diff.mean() < 0.5 and diff.max() <= 8


def test_recolor_out_of_range_is_refused():
    with pytest.raises(EnvConfigError, match="recolor_objects"):
        gym.make("CNavObjectNav-v1", preset="tiny", recolor_objects=1.5)


def test_frames_cache_of_another_recolor_is_rendered_again(tmp_path, monkeypatch):
    from agents import pretrain
    from cnav_sapien.splits import house_seed

    def fake(preset, frames, *, seed=0, houses=None, recolor=0.0, **_):
        calls.append(recolor)
        n = frames
        return {"rgb": torch.zeros(n, 4, 4, 3, dtype=torch.uint8), "depth": torch.zeros(n, 4, 4, 1),
                "visible": torch.zeros(n, 21, dtype=torch.bool), "distance": torch.full((n, 21), float("nan")),
                "columns": torch.zeros(n, 21, 4, dtype=torch.bool),
                "house_seed": torch.tensor([house_seed("pretrain", i % 2) for i in range(n)]),
                "recolor": torch.full((n,), float(recolor))}

    calls: list[float] = []
    monkeypatch.setattr("cnav_sapien.pretrain_frames.render_pretrain_frames", fake)
    cache = tmp_path / "frames.pt"
    pretrain.load_or_render_frames("tiny", 6, frames_cache=cache, recolor=0.5)
    pretrain.load_or_render_frames("tiny", 6, frames_cache=cache, recolor=0.5)
    assert calls == [0.5]  # reused
    data = pretrain.load_or_render_frames("tiny", 6, frames_cache=cache, recolor=0.0)
    assert calls == [0.5, 0.0] and float(data["recolor"].max()) == 0.0
    legacy = {k: v for k, v in torch.load(cache, weights_only=True).items() if k != "recolor"}
    torch.save(legacy, cache)  # written before `recolor` existed: counts as 0
    pretrain.load_or_render_frames("tiny", 6, frames_cache=cache, recolor=0.0)
    assert calls == [0.5, 0.0]
    with pytest.raises(ValueError, match="recolor"):
        pretrain.load_or_render_frames("tiny", 6, frames_cache=cache, recolor=-0.1)
