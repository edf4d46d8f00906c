"""Geodesic distances agree with hand-made layouts; goal regions follow the 1 m success radius."""

from __future__ import annotations

import math

import numpy as np

from cnav_sapien.constants import NAV
from cnav_sapien.geodesic import GeodesicMap, build_occupancy, object_footprints
from cnav_sapien.scenes.handmade import corridor_spec, l_room_spec


def test_corridor_distance_is_straight_line():
    spec = corridor_spec(length=6.0, width=1.2)
    geo = GeodesicMap(build_occupancy(spec))
    field = geo.point_distance_field(0.6, 0.6)
    for x in (1.5, 3.0, 4.0):
        assert abs(field[geo.grid.to_cell(x, 0.6)] - (x - 0.6)) < 0.08


def test_corridor_goal_region_and_distance():
    spec = corridor_spec(length=6.0, width=1.2)
    geo = GeodesicMap(build_occupancy(spec))
    _, hull = object_footprints(spec.objects[0], spec.library)
    front = hull[:, 0].min()
    region_start = front - NAV.success_distance_m
    assert geo.in_goal_region("toilet", region_start + 0.1, 0.6)
    assert not geo.in_goal_region("toilet", region_start - 0.1, 0.6)
    assert abs(geo.distance("toilet", 1.0, 0.6) - (region_start - 1.0)) < 0.1


def test_l_room_goes_round_the_corner():
    spec = l_room_spec()
    geo = GeodesicMap(build_occupancy(spec))
    start, end = (0.6, 0.6), (3.4, 4.0)
    d = float(geo.point_distance_field(*start)[geo.grid.to_cell(*end)])
    r = NAV.robot_radius_m
    corner = (2.85 + r / math.sqrt(2), 1.15 - r / math.sqrt(2))  # the inflated inner corner
    via_corner = math.dist(start, corner) + math.dist(corner, end)
    assert d > math.dist(start, end) + 0.2  # the straight line crosses the wall
    assert abs(d - via_corner) < 0.25


def test_walls_block_and_inflation():
    spec = corridor_spec(length=6.0, width=1.2)
    grid = build_occupancy(spec)
    assert not grid.is_navigable(3.0, 0.05)  # inside the wall's inflated band
    assert grid.is_navigable(3.0, 0.6)
    assert not grid.segment_free(3.0, 0.6, 3.0, -0.5)
    assert np.all(~grid.navigable[grid.obstacle])
