"""Expert and demonstration collection: hand-made layouts, stored trajectories, round trips, resume (also after
kill -9), one vs two workers, bad input. Procedural furniture and a temporary CNAV_DATA keep it fast and off data/."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import tyro
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from cnav_sapien.constants import MOVE_FORWARD, NAV, STOP, TURN_LEFT, TURN_RIGHT
from cnav_sapien.demos import ID_KEYS, NEXT_KEYS, DemoError, DemoNotFoundError, ExpertPolicy, collect_demos, load_stage
from cnav_sapien.demos.collect import partition
from cnav_sapien.demos.store import stage_dir
from cnav_sapien.episodes import get_episodes
from cnav_sapien.expert import SearchExpert, make_expert
from cnav_sapien.geodesic import GeodesicMap, build_occupancy
from cnav_sapien.presets import get_preset
from cnav_sapien.scenes.cache import House, load_house
from cnav_sapien.scenes.handmade import corridor_spec, l_room_spec

REPO = Path(__file__).resolve().parent.parent
LIB = "procedural"
STAGES = (2, 3)  # two short stages: one collector routes trajectories to two stores
OBSERVATIONS = ("rgb", "depth", "gps", "compass", "tilt", "objectgoal", "prev_action", "expert_action")
FAST = dict(library=LIB, progress=False, chunk_frames=40)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        root = tmp_path_factory.mktemp("cnav_data")
        mp.setenv("CNAV_DATA", str(root))
        mp.setenv("LP_NUM_THREADS", "1")
        yield root


@pytest.fixture(scope="module")
def reference(data_root):
    """Stages 2 and 3 of tiny, collected by one worker in one run."""
    summary = collect_demos("hm3d", "tiny", STAGES, data_root / "ref", workers=1, **FAST)
    return summary, {s: load_stage("hm3d", "tiny", s, data_root / "ref") for s in STAGES}


def assert_same(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


# ------------------------------------------------------------------ expert
def run_expert(house: House, category: str, pose: tuple[float, float, float], max_steps: int = 300,
               kind: str = "shortest", actions: list | None = None):
    """The env's motion rules (exact moves, refused collisions; the camera stays level) driven by the expert;
    `actions`, when given, receives every action taken."""
    expert = make_expert(kind, house, category)
    x, y, yaw = pose
    for step in range(max_steps):
        a = expert.act((x, y, yaw, 0.0))
        if actions is not None:
            actions.append(a)
        if a == STOP:
            return house.geo.in_goal_region(category, x, y), step + 1, (x, y)
        if a == MOVE_FORWARD:
            nx, ny = x + NAV.forward_step_m * math.cos(yaw), y + NAV.forward_step_m * math.sin(yaw)
            if house.geo.grid.segment_free(x, y, nx, ny):
                x, y = nx, ny
        elif a in (TURN_LEFT, TURN_RIGHT):
            turn = math.radians(NAV.turn_angle_deg) * (1 if a == TURN_LEFT else -1)
            yaw = (yaw + turn + math.pi) % (2 * math.pi) - math.pi
        else:
            raise AssertionError(f"unexpected action {a} with a level camera")
    return False, max_steps, None


@pytest.mark.parametrize("spec, category, start", [
    (corridor_spec(length=6.0, category="toilet"), "toilet", (0.5, 0.6, math.pi)),  # facing away from the goal
    (l_room_spec(category="plant"), "plant", (0.5, 0.6, 0.0)),  # around the corner
])
def test_expert_reaches_the_goal_in_hand_made_layouts(spec, category, start):
    house = House(spec, GeodesicMap(build_occupancy(spec)))
    d0 = house.geo.distance(category, start[0], start[1])
    assert math.isfinite(d0) and d0 > 1.0
    success, steps, stop_xy = run_expert(house, category, start)
    assert success
    assert steps <= (d0 + NAV.success_distance_m) / NAV.forward_step_m + 16  # about the shortest path + turns
    inner = house.geo.stop_region(category, NAV.expert_stop_distance_m)
    assert inner.sum() < house.geo.goal_region(category).sum() and not (inner & ~house.geo.goal_region(category)).any()
    # stopped within 0.5 m of the goal's footprint, not on the 1.0 m region's edge
    assert house.geo.in_stop_region(category, NAV.expert_stop_distance_m, *stop_xy)


def test_stop_region_falls_back_to_the_goal_region_when_nothing_that_close_is_navigable():
    spec = corridor_spec(length=6.0, category="toilet")
    geo = GeodesicMap(build_occupancy(spec))
    within = NAV.robot_radius_m / 4  # closer to the footprint than the robot's body allows
    assert np.array_equal(geo.stop_region("toilet", within), geo.goal_region("toilet"))
    assert np.array_equal(geo.stop_distance_field("toilet", within), geo.distance_field("toilet"))
    assert np.array_equal(geo.stop_region("toilet", NAV.success_distance_m), geo.goal_region("toilet"))


def test_expert_reaches_the_goal_in_generated_houses(data_root):
    preset = get_preset("tiny")
    for stage in (1, 2, 3, 4):
        for e in get_episodes("hm3d", stage, "train", "tiny", library=LIB):
            house = load_house(e.house_seed, preset.house, LIB)
            assert run_expert(house, e.goal_category, (e.start_x, e.start_y, e.start_yaw))[0], e.episode_id


def test_search_expert_looks_around_and_goes_round_the_corner_before_it_sees_the_goal():
    spec = l_room_spec(category="plant")
    house = House(spec, GeodesicMap(build_occupancy(spec)))
    expert = SearchExpert(house, "plant")
    plant = spec.objects_of("plant")[0]
    assert not expert.sees_goal(0.5, 0.6, math.atan2(plant.y - 0.6, plant.x - 0.5))  # the inner wall is between
    assert expert.sees_goal(3.4, 2.0, math.pi / 2) and not expert.sees_goal(3.4, 2.0, -math.pi / 2)  # in / out of view
    assert not expert.sees_goal(3.4, plant.y - 4.5, math.pi / 2)  # in view but beyond see_range_m
    actions: list[int] = []
    success, steps, _ = run_expert(house, "plant", (0.5, 0.6, 0.0), kind="search", actions=actions)
    assert success
    assert actions[:11] == [TURN_LEFT] * 11  # looks around where it starts (330 deg), the goal out of sight
    shortest: list[int] = []
    assert run_expert(house, "plant", (0.5, 0.6, 0.0), actions=shortest)[0]
    assert shortest[0] == MOVE_FORWARD and steps > len(shortest) + 11


def test_search_expert_reaches_the_goal_in_generated_houses_and_asking_twice_changes_nothing(data_root):
    preset = get_preset("tiny")
    lengths = {"search": [], "shortest": []}
    for e in get_episodes("hm3d", 1, "train", "tiny", library=LIB):
        house = load_house(e.house_seed, preset.house, LIB)
        for kind in lengths:
            success, steps, _ = run_expert(house, e.goal_category, (e.start_x, e.start_y, e.start_yaw), kind=kind)
            assert success, (kind, e.episode_id)
            lengths[kind].append(steps)
    assert np.mean(lengths["search"]) > np.mean(lengths["shortest"])  # it searches rather than beelines
    e = get_episodes("hm3d", 1, "train", "tiny", library=LIB)[0]
    expert = SearchExpert(load_house(e.house_seed, preset.house, LIB), e.goal_category)
    pose = (e.start_x, e.start_y, e.start_yaw, 0.0)
    assert expert.optimal_action(pose) == expert.optimal_action(pose)


def test_search_expert_demonstrations_go_to_their_own_folder(reference, data_root):
    summary = collect_demos("hm3d", "tiny", (STAGES[0],), workers=1, expert="search", **FAST)
    assert summary["root"] == str(data_root / "demos_search") and summary["stages"][STAGES[0]]["failed"] == []
    searched = load_stage("hm3d", "tiny", STAGES[0], expert="search")
    shortest = reference[1][STAGES[0]]
    assert searched.num_trajectories() == shortest.num_trajectories()
    assert len(searched) > len(shortest)  # frames: searching takes longer than beelining
    with pytest.raises(DemoNotFoundError, match="no demos"):  # the default expert's folder is another one
        load_stage("hm3d", "tiny", STAGES[0])


def test_unknown_expert_is_one_line():
    with pytest.raises(ValueError, match="unknown expert 'oracle'"):
        make_expert("oracle", None, "bed")


def test_expert_policy_noise_is_keyed_by_episode_and_step():
    from tensordict import TensorDict

    def act(noise, keys, episode, steps, expert):
        td = TensorDict(expert_action=torch.tensor([[expert]] * len(steps)),
                        episode_index=torch.tensor([[episode]] * len(steps)), step=torch.tensor(steps)[:, None],
                        batch_size=[len(steps)])
        return ExpertPolicy(noise, seed=3, episode_keys=keys)(td)["action"].tolist()

    steps = list(range(200))
    assert act(0.0, None, 0, steps, MOVE_FORWARD) == [MOVE_FORWARD] * 200
    noisy = act(0.3, [5, 9], 1, steps, MOVE_FORWARD)
    assert noisy == act(0.3, [9], 0, steps, MOVE_FORWARD)  # same stable key 9, another file index
    assert noisy != act(0.3, [5, 9], 0, steps, MOVE_FORWARD)
    assert 20 < sum(a != MOVE_FORWARD for a in noisy) < 100 and set(noisy) <= {MOVE_FORWARD, TURN_LEFT, TURN_RIGHT}
    assert act(0.9, None, 0, steps, STOP) == [STOP] * 200


def test_partition_is_contiguous_and_balanced():
    assert partition([1.0] * 10, 1) == [0]
    assert partition([1.0] * 10, 2) == [0, 5]
    assert partition([9.0, 1, 1, 1, 1, 1, 1, 1, 1, 1], 2) == [0, 1]
    assert partition([1.0, 1.0], 2) == [0, 1]
    with pytest.raises(DemoError):
        partition([1.0], 2)


# ------------------------------------------------------------------ collection
def test_collected_trajectories_end_with_stop_and_success(reference):
    summary, stages = reference
    for stage, demos in stages.items():
        episodes = get_episodes("hm3d", stage, "train", "tiny", library=LIB)
        assert summary["stages"][stage]["status"] == "complete" and not summary["stages"][stage]["failed"]
        assert demos.num_trajectories() == len(episodes)
        seen = []
        for traj_id, traj in enumerate(demos.iter_trajectories()):
            n = traj.shape[0]
            assert set(ID_KEYS) <= set(traj.keys()) and {("next", k) for k in NEXT_KEYS} <= set(traj.keys(True))
            assert set(OBSERVATIONS) <= set(traj.keys())
            assert int(traj["action"][-1]) == STOP and traj["next", "success"][-1].item()
            assert traj["next", "done"][-1].item() and not traj["next", "done"][:-1].any()
            assert torch.equal(traj["t"], torch.arange(n)) and (traj["traj_id"] == traj_id).all()
            assert torch.equal(traj["action"], traj["expert_action"][:, 0])  # no noise
            e = episodes[int(traj["episode_index"][0])]
            assert (traj["scene_id"] == e.house_seed).all() and (traj["stage"] == stage).all()
            assert (traj["category"] == traj["objectgoal"][:, 0]).all()
            assert traj["rgb"].dtype == torch.uint8 and traj["rgb"].shape == (n, 128, 128, 3)
            seen.append(int(traj["episode_index"][0]))
        assert seen == list(range(len(episodes)))  # every episode once, sorted


def test_stats_and_histogram(reference, data_root):
    _, stages = reference
    stats = json.loads((data_root / "ref" / "hm3d" / "tiny" / "stats.json").read_text())
    for stage, demos in stages.items():
        s = stats["stages"][str(stage)]
        assert s["trajectories"] == demos.num_trajectories() and s["frames"] == len(demos)
        assert sum(s["action_histogram"].values()) == len(demos) and s["action_histogram"]["stop"] == s["trajectories"]
        assert s["expert_success"] == 1.0 and 0 < s["expert_spl"] <= 1 and s["median_length"] > 0
    assert set(stats["stages"]) == {str(s) for s in STAGES}
    assert (data_root / "ref" / "hm3d" / "tiny" / "trajectory_lengths.png").read_bytes()[:4] == b"\x89PNG"


def test_buffer_dumps_loads_round_trip_is_exact(reference, tmp_path):
    _, stages = reference
    demos = stages[STAGES[0]]
    demos.buffer.dumps(tmp_path / "copy")
    restored = TensorDictReplayBuffer(storage=LazyMemmapStorage(len(demos)))
    restored.loads(tmp_path / "copy")
    assert len(restored) == len(demos)
    assert_same(restored.storage[: len(demos)], demos.data)
    assert_same(load_stage("hm3d", "tiny", STAGES[0], demos.directory.parents[2]).data, demos.data)


def test_window_sampler_stays_inside_trajectories(reference):
    _, stages = reference
    sampler = stages[STAGES[0]].window_sampler(slice_len=8, batch_size=5, generator=torch.Generator().manual_seed(0))
    windows = sampler.sample()
    assert windows.shape == (5, 8)
    mask = windows["collector", "mask"]
    for row, valid in zip(windows, mask, strict=True):
        assert (row["traj_id"][valid] == row["traj_id"][0]).all()
        assert torch.equal(row["t"][valid], row["t"][0] + torch.arange(int(valid.sum())))


def test_two_workers_collect_the_same_trajectories(reference, data_root):
    _, stages = reference
    summary = collect_demos("hm3d", "tiny", STAGES, data_root / "two", workers=2, **FAST)
    assert summary["collection"]["workers"] == 2
    for stage in STAGES:
        assert_same(load_stage("hm3d", "tiny", stage, data_root / "two").data, stages[stage].data)


def test_resume_after_interruption_neither_duplicates_nor_drops(reference, data_root):
    _, stages = reference
    root = data_root / "resume"
    first = collect_demos("hm3d", "tiny", STAGES, root, workers=1, stop_after_chunks=1, **FAST)
    assert first["collection"]["interrupted"]
    partial = [s for s in STAGES if first["stages"][s]["status"] == "partial"]
    assert partial
    with pytest.raises(DemoNotFoundError, match="incomplete"):
        load_stage("hm3d", "tiny", partial[0], root)
    done_before = {s: first["stages"][s]["attempted"] for s in STAGES}
    second = collect_demos("hm3d", "tiny", STAGES, root, workers=1, **FAST)
    assert second["collection"]["trajectories"] == sum(stages[s].num_trajectories() - done_before[s] for s in STAGES)
    for stage in STAGES:
        assert_same(load_stage("hm3d", "tiny", stage, root).data, stages[stage].data)
    third = collect_demos("hm3d", "tiny", STAGES, root, workers=1, **FAST)
    assert "collection" not in third and all(third["stages"][s]["status"] == "skipped" for s in STAGES)


def test_a_second_collector_waits_for_the_first_then_skips_what_it_finished(reference, data_root, capsys):
    """Two runs collecting into one folder take turns (an flock on `<split>/<preset>/.lock`): the second says it
    waits, blocks while the first holds the folder, then finds the stages complete. (flock locks belong to an
    open file, so a lock held here blocks a thread of this process exactly as it blocks another process.)"""
    import threading

    from cnav_sapien.demos.store import preset_dir
    from cnav_sapien.fileio import directory_lock

    _, stages = reference
    folder = preset_dir("hm3d", "tiny", data_root / "ref")
    summaries = []
    second = threading.Thread(target=lambda: summaries.append(
        collect_demos("hm3d", "tiny", STAGES, data_root / "ref", workers=1, **FAST)))
    with directory_lock(folder):
        second.start()
        deadline = time.time() + 30
        while "waiting for another process" not in capsys.readouterr().err and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        assert second.is_alive() and not summaries  # blocked while the folder is held
    second.join(timeout=60)
    assert summaries and all(summaries[0]["stages"][s]["status"] == "skipped" for s in STAGES)
    for stage in STAGES:
        assert_same(load_stage("hm3d", "tiny", stage, data_root / "ref").data, stages[stage].data)


def test_kill_9_never_leaves_a_stage_that_loads_as_complete(reference, data_root):
    _, stages = reference
    root, stage = data_root / "killed", STAGES[0]
    code = (f"from cnav_sapien.demos import collect_demos; collect_demos('hm3d', 'tiny', ({stage},), {str(root)!r}, "
            f"library={LIB!r}, progress=False, chunk_frames=20)")
    (root / "tmp").mkdir(parents=True)  # the killed run's temporary episode file stays in the test's folder
    proc = subprocess.Popen([sys.executable, "-c", code], env=os.environ | {"TMPDIR": str(root / "tmp")},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifest = stage_dir("hm3d", "tiny", stage, root) / "manifest.json"
    deadline = time.time() + 90
    chunk_written = False
    while time.time() < deadline and proc.poll() is None:
        if manifest.exists() and json.loads(manifest.read_text())["chunks"]:
            chunk_written = True
            break
        time.sleep(0.02)
    exited_early = proc.poll() is not None
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # Say why the kill could not be tested instead of failing later on a missing manifest (a starved machine).
    assert chunk_written, (f"the collection {'exited' if exited_early else 'wrote no chunk within 90 s'} "
                           "before it could be killed mid-stage")
    state = json.loads(manifest.read_text())
    assert state["status"] == "partial" and 0 < len(state["results"]) < stages[stage].num_trajectories()
    with pytest.raises(DemoNotFoundError):
        load_stage("hm3d", "tiny", stage, root)
    collect_demos("hm3d", "tiny", (stage,), root, workers=1, **FAST)
    assert_same(load_stage("hm3d", "tiny", stage, root).data, stages[stage].data)
    assert not list(stage_dir("hm3d", "tiny", stage, root).rglob("*.tmp-*"))


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("kwargs, message", [
    (dict(split="hm4d"), "unknown split 'hm4d'"),
    (dict(preset="huge"), "unknown preset 'huge'"),
    (dict(stages=(5,)), "unknown stage 5"),
    (dict(workers=0), "workers must be an integer >= 1"),
    (dict(noise=1.5), "noise must be in"),
    (dict(expert="oracle"), "unknown expert 'oracle'"),
])
def test_bad_arguments_raise_one_line(kwargs, message, data_root):
    args = dict(split="hm3d", preset="tiny", stages=(1,), workers=1) | kwargs
    with pytest.raises(DemoError, match=message) as info:
        collect_demos(args.pop("split"), args.pop("preset"), args.pop("stages"), data_root / "bad", **args, **FAST)
    assert "\n" not in str(info.value)


def test_foreign_and_mismatched_directories_are_refused_and_kept(reference, data_root):
    foreign = stage_dir("hm3d", "tiny", STAGES[0], data_root / "foreign")
    foreign.mkdir(parents=True)
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(DemoError, match="holds something else"):
        collect_demos("hm3d", "tiny", STAGES, data_root / "foreign", **FAST)
    assert (foreign / "notes.txt").read_text() == "mine"
    (data_root / "other" / "hm3d" / "tiny").mkdir(parents=True)
    (data_root / "other" / "hm3d" / "tiny" / "results.csv").write_text("x")
    with pytest.raises(DemoError, match="holds something else"):
        collect_demos("hm3d", "tiny", STAGES, data_root / "other", **FAST)
    with pytest.raises(DemoError, match="collected with noise=0.0 .asked: noise=0.1"):
        collect_demos("hm3d", "tiny", STAGES, data_root / "ref", noise=0.1, **FAST)
    with pytest.raises(DemoError, match="collected with seed=0"):
        load_stage("hm3d", "tiny", STAGES[0], data_root / "ref", seed=1)
    with pytest.raises(DemoError, match="collected with expert='shortest' .asked: expert='search'"):
        collect_demos("hm3d", "tiny", STAGES, data_root / "ref", expert="search", **FAST)
    with pytest.raises(DemoError, match="collected with expert='shortest' .asked: expert='search'"):
        load_stage("hm3d", "tiny", STAGES[0], data_root / "ref", expert="search")
    stage = STAGES[0]
    assert load_stage("hm3d", "tiny", stage, data_root / "ref").num_trajectories() == \
        reference[1][stage].num_trajectories()
    with pytest.raises(DemoNotFoundError, match="no demos"):
        load_stage("hm3d", "tiny", 4, data_root / "ref")


@pytest.mark.parametrize("damage, message", [
    ("truncate", "truncated or corrupt"),
    ("flip", "corrupt"),
    ("manifest", "not valid JSON"),
])
def test_corrupt_or_truncated_stages_are_refused(reference, tmp_path, damage, message):
    _, stages = reference
    copy = stage_dir("hm3d", "tiny", STAGES[0], tmp_path)
    shutil.copytree(stages[STAGES[0]].directory, copy)
    storage = copy / "buffer" / "storage"
    if damage == "truncate":
        with open(storage / "rgb.memmap", "r+b") as f:
            f.truncate(1000)
    elif damage == "flip":
        data = bytearray((storage / "action.memmap").read_bytes())
        data[8] ^= 0x01
        (storage / "action.memmap").write_bytes(bytes(data))
    else:
        (copy / "manifest.json").write_text("{ not json")
    with pytest.raises(DemoError, match=message) as info:
        load_stage("hm3d", "tiny", STAGES[0], tmp_path)
    assert "\n" not in str(info.value)


def test_demos_of_another_house_generator_version_are_refused_and_kept(reference, tmp_path):
    """A stage recorded in houses an older generator built is refused from its manifest (never deleted)."""
    _, stages = reference
    copy = stage_dir("hm3d", "tiny", STAGES[0], tmp_path)
    shutil.copytree(stages[STAGES[0]].directory, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["arguments"]["content_version"]["generator"] -= 1
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DemoError, match="with house / episode / expert code versions .*remove that directory"):
        load_stage("hm3d", "tiny", STAGES[0], tmp_path)
    assert (copy / "buffer").is_dir()


def test_script_prints_one_error_line_and_exits_2(data_root, capsys):
    """The script's own parsing and error path, run in this process (a subprocess would add ~10 s of imports)."""
    spec = importlib.util.spec_from_file_location("collect_demos_script", REPO / "scripts" / "collect_demos.py")
    script = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = script  # dataclasses resolve annotations through it
    spec.loader.exec_module(script)
    for argv, expected in ((["--workers", "0"], "workers must be an integer >= 1"),
                           (["--split", "hm4d"], "unknown split 'hm4d'"), (["--stages", "7"], "unknown stage 7")):
        args = tyro.cli(script.Args, args=[*argv, "--out", str(data_root / "script"), "--no-progress"])
        assert script.main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and expected in err[0], err
    assert not (data_root / "script").exists()


def test_a_disk_without_room_for_the_merge_is_one_line_and_keeps_the_chunks(reference, data_root, monkeypatch):
    """Merging the chunks into buffer/ writes a second copy: with too little free space the stage is refused
    before the copy (no SIGBUS of a memory-mapped write), its chunks stay committed, and the next call (with
    room) merges them without collecting again."""
    from collections import namedtuple

    from cnav_sapien.demos import store

    _, stages = reference
    root, stage = data_root / "full_disk", STAGES[0]
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(store.shutil, "disk_usage", lambda path: usage(10**12, 10**12, 0))
    with pytest.raises(DemoError, match=r"needs .* GiB free on its disk, 0\.0 GiB are; .*chunks are kept"):
        collect_demos("hm3d", "tiny", (stage,), root, workers=1, **FAST)
    chunks = store.stage_dir("hm3d", "tiny", stage, root) / "chunks"
    assert store.chunks_bytes(chunks) > 0
    with pytest.raises(DemoNotFoundError):
        load_stage("hm3d", "tiny", stage, root)
    monkeypatch.undo()
    again = collect_demos("hm3d", "tiny", (stage,), root, workers=1, **FAST)
    assert again.get("collection", {}).get("trajectories", 0) == 0  # merged what was there, collected nothing
    assert_same(load_stage("hm3d", "tiny", stage, root).data, stages[stage].data)
    assert not chunks.exists()


def test_the_merge_streams_chunk_by_chunk_and_resumes_where_it_was_interrupted(reference, data_root, monkeypatch):
    """The merge holds one chunk's copy at most (a disk with room for the largest chunk but not for a second
    copy of them all merges), it resumes after an interruption in a chunk and after one between renaming the
    merged buffer and recording it, without collecting again, and
    its buffer is what the copy-everything merge made: trajectories sorted by episode, `traj_id` 0..N-1,
    without the chunks' `index`."""
    from collections import namedtuple

    from cnav_sapien.demos import store

    _, stages = reference
    root, stage = data_root / "streamed", STAGES[0]
    finalize = store.StageStore.finalize
    monkeypatch.setattr(store.StageStore, "finalize", lambda self: None)  # collect, keep the chunks
    collect_demos("hm3d", "tiny", (stage,), root, workers=1, **FAST)
    monkeypatch.setattr(store.StageStore, "finalize", finalize)
    directory = store.stage_dir("hm3d", "tiny", stage, root)
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["status"] == "partial" and len(manifest["chunks"]) >= 3
    # the buffer the copy-everything merge wrote: every chunk's trajectories sorted by episode
    pieces = []
    for chunk in manifest["chunks"]:
        data = store._open_buffer(directory / "chunks" / chunk["name"], chunk["frames"]).storage[:chunk["frames"]]
        pieces += [(int(data["episode_index"][a]), data[a:b].exclude("index").clone())
                   for a, b in store.trajectory_bounds(data["episode_index"])]
    pieces.sort(key=lambda p: p[0])
    expected = torch.cat([td.set("traj_id", torch.full((td.shape[0],), i)) for i, (_, td) in enumerate(pieces)])
    sizes = [store.chunks_bytes(directory / "chunks" / c["name"]) for c in manifest["chunks"]]
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(store.shutil, "disk_usage", lambda path: usage(10**12, 10**12, int(max(sizes) * 1.1)))
    assert max(sizes) * 1.1 < sum(sizes) * store.FREE_SPACE_MARGIN  # the old merge would have been refused

    calls = []
    merge_chunk = store.StageStore._merge_chunk

    def interrupted(buffer, path, chunk, chunk_pieces):
        calls.append(chunk["name"])
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed while merging the second chunk
        merge_chunk(buffer, path, chunk, chunk_pieces)

    monkeypatch.setattr(store.StageStore, "_merge_chunk", staticmethod(interrupted))
    with pytest.raises(KeyboardInterrupt):
        collect_demos("hm3d", "tiny", (stage,), root, workers=1, **FAST)
    half = json.loads((directory / "manifest.json").read_text())
    first = manifest["chunks"][0]["name"]
    assert half["status"] == "partial" and half["merge"]["merged"] == [first]
    assert not (directory / "chunks" / first).exists() and (directory / "chunks" / calls[1]).is_dir()
    assert (directory / store.MERGE_DIR).is_dir()
    monkeypatch.setattr(store.StageStore, "_merge_chunk", staticmethod(merge_chunk))
    write_manifest = store.StageStore._write_manifest

    def killed_before_complete(self, manifest):
        if manifest.get("status") == "complete":
            raise KeyboardInterrupt  # killed between renaming the merged buffer and saying so
        write_manifest(self, manifest)

    monkeypatch.setattr(store.StageStore, "_write_manifest", killed_before_complete)
    with pytest.raises(KeyboardInterrupt):
        collect_demos("hm3d", "tiny", (stage,), root, workers=1, **FAST)
    assert (directory / "buffer").is_dir() and not list((directory / "chunks").glob("chunk_*"))  # all merged
    assert json.loads((directory / "manifest.json").read_text())["status"] == "partial"
    monkeypatch.setattr(store.StageStore, "_write_manifest", write_manifest)
    again = collect_demos("hm3d", "tiny", (stage,), root, workers=1, **FAST)
    assert again.get("collection", {}).get("trajectories", 0) == 0  # merged what was there, collected nothing
    loaded = load_stage("hm3d", "tiny", stage, root)
    assert_same(loaded.data, expected)
    assert_same(loaded.data, stages[stage].data)  # and what one uninterrupted run collects and merges
    done = json.loads((directory / "manifest.json").read_text())
    assert "merge" not in done and done["buffer"]["trajectories"] == len(pieces)
    assert not (directory / "chunks").exists() and not (directory / store.MERGE_DIR).exists()


def test_bench_merge_reports_a_peak_of_the_chunks_plus_one(tmp_path, capsys):
    """`scripts/bench_merge.py` (small sizes): the merge's peak disk use stays within the chunks plus the largest
    chunk, far under the two copies a copy-then-delete merge holds, and its temporary folder is removed."""
    spec = importlib.util.spec_from_file_location("bench_merge_script",
                                                  Path(__file__).resolve().parent.parent / "scripts" / "bench_merge.py")
    script = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = script
    spec.loader.exec_module(script)
    script.main(script.Args(trajectories=40, length=25, chunk_frames=100, dir=tmp_path, json=True))
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 1000 and result["chunks"] >= 8 and result["within_target"]
    assert result["peak_gib"] < 1.5 * result["chunks_gib"] and result["merged_gib"] <= result["chunks_gib"] * 1.02
    assert list(tmp_path.iterdir()) == []
