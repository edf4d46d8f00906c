"""Presets: `small_x3` is `small` with more train houses and demonstrations, and the same eval episodes."""

from __future__ import annotations

from dataclasses import asdict, replace

import pytest

from cnav_sapien.episodes import generate_episodes
from cnav_sapien.presets import PresetError, get_preset

TRAINING_DATA_FIELDS = {"name", "train_houses", "demos_per_category"}


def test_small_x3_differs_from_small_only_in_its_training_data():
    small, x3 = asdict(get_preset("small")), asdict(get_preset("small_x3"))
    assert {k for k in small if small[k] != x3[k]} == TRAINING_DATA_FIELDS
    assert x3["train_houses"] == 3 * small["train_houses"]
    assert x3["demos_per_category"] == 3 * small["demos_per_category"]


def test_eval_and_val_episodes_do_not_depend_on_the_training_data_fields():
    """Why the SR of a `small_x3` policy compares with a `small` one: the episodes it is evaluated on are the
    same (checked on tiny houses, where generating them is cheap)."""
    tiny = get_preset("tiny")
    more = replace(tiny, name="tiny_more", train_houses=2 * tiny.train_houses,
                   demos_per_category=2 * tiny.demos_per_category)
    for house_range in ("eval", "val"):
        a = generate_episodes("hm3d", 1, house_range, tiny, 3, library=tiny.library)
        b = generate_episodes("hm3d", 1, house_range, more, 3, library=more.library)
        assert a == b and len(a) == 9


def test_episode_generation_builds_each_house_once(monkeypatch):
    """Sampling cycles through the houses holding a category; with more houses than `load_house`'s cache
    holds (`small`: 120 train houses) each draw used to regenerate its house. Now one build per house."""
    import cnav_sapien.episodes as episodes

    calls: dict[int, int] = {}
    real = episodes.load_house

    def counting(seed, *args, **kwargs):
        calls[seed] = calls.get(seed, 0) + 1
        return real(seed, *args, **kwargs)

    monkeypatch.setattr(episodes, "load_house", counting)
    tiny = get_preset("tiny")
    eps = generate_episodes("hm3d", 1, "train", tiny, 10, library=tiny.library)
    assert len(eps) == 30 and len({e.house_seed for e in eps}) == tiny.train_houses
    assert sorted(calls.values()) == [1] * tiny.train_houses


def test_unknown_preset_is_one_line():
    with pytest.raises(PresetError, match="unknown preset 'huge'.*small_x3"):
        get_preset("huge")


def test_every_preset_has_a_training_schedule_and_the_simulator_none():
    """How long a preset trains lives beside the agents (`agents.hyperparams`), not in the simulator's presets:
    every preset name has a schedule, and `Preset` carries no training field."""
    from agents.hyperparams import PAPER, SCHEDULES, TrainingSchedule, training_schedule
    from cnav_sapien.presets import PRESETS

    assert set(SCHEDULES) == set(PRESETS)
    training = {"epochs", "batch_size", "max_train_steps", "replay_per_category"}
    assert training == {f for f in TrainingSchedule.__dataclass_fields__}
    assert not training & set(asdict(get_preset("small")))
    assert training_schedule("small").batch_size == PAPER.batch_size and training_schedule("small").epochs == 25
    assert training_schedule("tiny").max_train_steps == 40
    with pytest.raises(ValueError, match="no training schedule for preset 'huge'"):
        training_schedule("huge")
