"""Expert demonstrations: collection with torchrl collectors, the on-disk store, loading, statistics.

- `collect_demos` / `collect_stage` (`collect.py`): per-stage expert trajectories in train houses.
- `load_stage` (`store.py`): a collected stage as a `TensorDictReplayBuffer` with trajectory iteration
  and a fixed-length window sampler.
- `write_stats` (`stats.py`): `stats.json` and the trajectory-length histogram.
- `bench_collect` (`bench.py`): collection rate with 1 and 2 workers vs the raw render rate.

Key schema, layout on disk and resume semantics: README.md (Expert demonstrations).
"""

from __future__ import annotations

from pathlib import Path

from .collect import DEMO_SEED, ExpertPolicy, collect_demos, collect_stage
from .stats import write_stats
from .store import ID_KEYS, NEXT_KEYS, DemoError, DemoNotFoundError, DemoStage, demos_root, open_stage, stage_dir


def load_stage(split: str, preset: str, stage: int, root: str | Path | None = None, *, seed: int | None = None,
               noise: float | None = None, library: str | None = None, expert: str = "shortest") -> DemoStage:
    """The complete stage under `<root>/<split>/<preset>/stage_<stage>` (`root` defaults to data/demos, or
    data/demos_<expert> for another `expert` than the shortest-path one); `seed` / `noise` / `library`, when
    given, and `expert` must match the collection's. Demonstrations recorded in houses of
    another generator / geodesic / episode / expert code version are refused (the houses they show no longer
    exist, or the expert acts differently), checked from the manifest alone: recomputing the episodes' digest
    would cost minutes."""
    from .collect import demo_content_version

    directory = stage_dir(split, preset, stage, demos_root(root, expert))
    demos = open_stage(directory, dict(seed=seed, noise=noise, library=library))
    recorded_expert = demos.manifest["arguments"].get("expert", "shortest")
    if recorded_expert != expert:
        raise DemoError(f"{directory} was collected with expert={recorded_expert!r} (asked: expert={expert!r})")
    recorded, current = demos.manifest["arguments"].get("content_version"), demo_content_version()
    if recorded != current:
        raise DemoError(f"{directory} was collected with house / episode / expert code versions {recorded}, not "
                        f"the current {current}; remove that directory to recollect it")
    return demos


__all__ = ["DEMO_SEED", "ID_KEYS", "NEXT_KEYS", "DemoError", "DemoNotFoundError", "DemoStage", "ExpertPolicy",
           "collect_demos", "collect_stage", "load_stage", "stage_dir", "write_stats"]
