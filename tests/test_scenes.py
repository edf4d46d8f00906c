"""Houses: deterministic from a seed, JSON round trip, no overlaps, every goal object reachable."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cnav_sapien.geodesic import GeodesicMap, build_occupancy
from cnav_sapien.presets import get_preset
from cnav_sapien.scenes import SceneSpec, SceneSpecError, generate_house
from cnav_sapien.scenes.generator import ROOM_PRIORS, footprint_polygon
from cnav_sapien.splits import HOUSE_SEED_RANGES, SplitError, house_seed, seen_categories, stage_categories

SEEDS = (0, 7, 1_000_000, 2_000_003)


@pytest.fixture(scope="module")
def houses():
    return {s: generate_house(s) for s in SEEDS}


def test_same_seed_same_house(houses):
    assert generate_house(7).dumps() == houses[7].dumps()
    assert generate_house(8).dumps() != houses[7].dumps()


def test_json_round_trip(tmp_path, houses):
    path = tmp_path / "h.json"
    houses[0].save(path)
    assert SceneSpec.load(path).dumps() == houses[0].dumps()


def test_bad_scenespec_is_one_clear_error(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(SceneSpecError, match="not valid JSON"):
        SceneSpec.load(bad)
    bad.write_text(json.dumps({"version": 1, "seed": 0}))
    with pytest.raises(SceneSpecError, match="bad SceneSpec"):
        SceneSpec.load(bad)
    with pytest.raises(SceneSpecError, match="no SceneSpec file"):
        SceneSpec.load(tmp_path / "missing.json")


def test_room_types_and_priors(houses):
    for spec in houses.values():
        types = {r.room_type for r in spec.rooms}
        assert {"bedroom", "bathroom", "living_room", "kitchen"} <= types
        for obj in spec.objects:
            room = spec.rooms[obj.room_id]
            assert obj.category in {c for c, _, _ in ROOM_PRIORS[room.room_type]}
        bath = [o for o in spec.objects if o.category == "toilet"]
        assert all(spec.rooms[o.room_id].room_type == "bathroom" for o in bath)


def test_no_overlaps(houses):
    for spec in houses.values():
        polys = [(o, footprint_polygon(o.x, o.y, o.yaw, o.size[0], o.size[1])) for o in spec.objects
                 if o.category != "distractor:rug"]
        for i, (a, pa) in enumerate(polys):
            for b, pb in polys[i + 1:]:
                assert pa.intersection(pb).area < 1e-6, (spec.seed, a.category, b.category)


def test_every_goal_object_reachable(houses):
    for spec in houses.values():
        geo = GeodesicMap(build_occupancy(spec))
        for category in spec.categories():
            region = geo.goal_region(category)
            assert region.any(), (spec.seed, category)
            assert np.isfinite(geo.distance_field(category)[geo.grid.navigable]).all()


def test_seed_ranges_disjoint_and_instances_unseen():
    ranges = sorted(HOUSE_SEED_RANGES.values())
    assert all(a[1] <= b[0] for a, b in zip(ranges[:-1], ranges[1:], strict=True))
    train_models = {o.model_id for s in range(3) for o in generate_house(s).objects}
    eval_models = {o.model_id for s in range(3) for o in generate_house(house_seed("eval", s)).objects}
    assert not train_models & eval_models


def test_splits_and_errors():
    assert stage_categories("hm3d", 1) == ("bed", "chair", "plant")
    assert seen_categories("hm3d", 3) == ("bed", "chair", "plant", "toilet", "tv_monitor")
    assert len(stage_categories("mp3d", 1)) == 12
    with pytest.raises(SplitError, match=r"unknown split 'hm4d' \(expected one of: hm3d, mp3d\)"):
        stage_categories("hm4d", 1)
    with pytest.raises(SplitError, match="unknown stage 5"):
        stage_categories("hm3d", 5)
    with pytest.raises(SplitError, match="not a permutation"):
        seen_categories("hm3d", 1, (1, 1, 2, 3))
    with pytest.raises(SplitError, match="outside"):
        house_seed("eval", 10**9)


def test_tiny_preset_houses_hold_every_hm3d_category():
    p = get_preset("tiny")
    cats = set()
    for i in range(p.eval_houses):
        cats |= set(generate_house(house_seed("eval", i), p.house).categories())
    assert {"bed", "chair", "plant", "toilet", "tv_monitor", "sofa"} <= cats
