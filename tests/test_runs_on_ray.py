"""run_benchmark on Ray: a 2-run grid (two seeds) on `tiny` on a local 2-CPU Ray, finished runs skipped, failed
runs reported while the others go on, and a one-line error without the extra.

Named to run after tests/test_runner.py: the session's tiny demonstrations and features are then already there
(the grid's runs load them through the same locks), which keeps this file to about a minute in the suite."""

from __future__ import annotations

import sys
import time

import pytest

from continual.benchmark import GridError, GridFailures, gather, run_benchmark, run_finished
from continual.results import load_results
from continual.runner import RunConfig, prepare_run_dir, validate

BASE = dict(max_train_steps=1, eval_episodes_per_category=1, eval_max_steps=10)


def test_without_ray_installed_the_grid_refuses_in_one_line(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(GridError, match=r"^--ray needs the optional dependency ray: pip install 'cnav-sapien\[ray\]'$"):
        run_benchmark(["rnn"], ["finetune"], preset="tiny", out=str(tmp_path), ray=True)
    with pytest.raises(GridError, match="give --workers or --ray, not both"):
        run_benchmark(["rnn"], ["finetune"], preset="tiny", out=str(tmp_path), ray=True, workers=2)
    assert not any(tmp_path.iterdir())  # nothing was started


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """rnn finetune, seeds 0 and 1, as two Ray tasks on a local Ray of 2 CPUs that run_benchmark starts (and
    stops); the runs share the demonstrations and features through their folder locks."""
    pytest.importorskip("ray")
    out = tmp_path_factory.mktemp("grid")
    start = time.perf_counter()
    out_dir = run_benchmark(["rnn"], ["finetune"], preset="tiny", seeds=[0, 1], out=str(out),
                            base=RunConfig(**BASE), ray=True, ray_cpus=2)
    return out, out_dir, time.perf_counter() - start


def test_a_two_run_grid_on_a_local_ray(grid):
    out, out_dir, seconds = grid
    print(f"2-run tiny grid on a local 2-CPU Ray: {seconds:.1f} s")
    runs = [load_results(out / f"rnn__finetune__hm3d__tiny__{seed}") for seed in (0, 1)]
    assert [r.seed for r in runs] == [0, 1] and all(len(r.stages) == 4 for r in runs)
    # the evaluation episodes are the same for every seed: the intervals pair them episode by episode
    last = [r.stages[-1].per_category for r in runs]
    assert all(last[0][c].per_episode.episode_id == last[1][c].per_episode.episode_id for c in last[0])
    table = (out_dir / "benchmark.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| Finetuning |"))
    assert row.count(" ± ") == 4 and "Seeds per cell: 2 (averaged)" in table
    comparison = (out_dir / "comparison.md").read_text()
    assert "### Per seed" in comparison and "| Finetuning | 0 |" in comparison and "| Finetuning | 1 |" in comparison


def test_finished_runs_are_skipped_and_a_failed_run_is_reported(grid, capsys):
    """Re-running the grid submits no task for finished runs; a run failing in its task is reported with its
    error (GridFailures) after the table of the finished runs is written."""
    ray = pytest.importorskip("ray")
    out, _, _ = grid
    ray.init(num_cpus=2, include_dashboard=False)  # already running: the grid uses it and leaves it running
    try:
        broken = validate(RunConfig(**BASE, arch="rnn", method="finetune", preset="tiny", seed=2, out=str(out)))
        prepare_run_dir(broken)  # a folder whose config lacks the backbone id: the run refuses it in its task
        with pytest.raises(GridFailures) as info:
            run_benchmark(["rnn"], ["finetune"], preset="tiny", seeds=[0, 1, 2], out=str(out),
                          base=RunConfig(**BASE), ray=True)
        printed = capsys.readouterr().out
        assert "skip rnn__finetune__hm3d__tiny__0: finished" in printed and "__1: finished" in printed
        failures = info.value.failures
        assert list(failures) == ["rnn__finetune__hm3d__tiny__2"]
        assert failures["rnn__finetune__hm3d__tiny__2"].startswith("RunError: run folder ")
        assert "was trained with backbones" in failures["rnn__finetune__hm3d__tiny__2"] and not run_finished(broken)
        assert "Seeds per cell: 2" in (info.value.out_dir / "benchmark.md").read_text()  # the finished ones

        @ray.remote(max_retries=0)
        def fails():
            raise ValueError("bad value 7")

        @ray.remote
        def works(*_):
            return "fine"

        first = fails.remote()
        done, failed = gather(ray, {first: "a", works.remote(): "b", works.remote(first): "c"}, after={"c": "a"})
        assert done == ["b"] and failed == {"a": "ValueError: bad value 7", "c": "its stage-1 source a failed"}
    finally:
        ray.shutdown()
