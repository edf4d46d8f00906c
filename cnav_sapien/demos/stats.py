"""Statistics of collected demonstrations: `stats.json` and the trajectory-length histogram per stage.

The figure mirrors the paper's appendix plot of demonstration lengths: one panel per stage (4 panels).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from ..constants import CATEGORIES
from ..fileio import atomic_write_bytes
from ..splits import NUM_STAGES, stage_categories
from .store import DemoStage, _write_json, open_stage, preset_dir, read_manifest, stage_dir


def stage_stats(stage: DemoStage) -> dict:
    """Counts, lengths, expert success / SPL over all attempted episodes, and the action histogram."""
    lengths = np.array([stop - start for start, stop in stage.trajectory_bounds()])
    results = list(stage.manifest["results"].values())
    arguments = stage.manifest["arguments"]
    data = stage.data
    per_category = torch.bincount(data["category"][np.cumsum(lengths) - 1]).tolist()
    return dict(
        categories=list(stage_categories(arguments["split"], arguments["stage"])),
        trajectories=int(len(lengths)), frames=int(lengths.sum()), attempted=len(results),
        mean_length=round(float(lengths.mean()), 2), median_length=float(np.median(lengths)),
        min_length=int(lengths.min()), max_length=int(lengths.max()),
        expert_success=round(float(np.mean([r["success"] for r in results])), 4),
        expert_spl=round(float(np.mean([r["spl"] for r in results])), 4),
        failed=sorted(r["episode_id"] for r in results if not r["success"]),
        trajectories_per_category={CATEGORIES[c]: n for c, n in enumerate(per_category) if n},
        action_histogram=stage.action_histogram(),
        length_histogram=dict(zip(("counts", "bin_edges"), (a.tolist() for a in np.histogram(lengths, bins=20)),
                                  strict=True)),
        seed=arguments["seed"], noise=arguments["noise"], library=arguments["library"],
    )


def plot_lengths(lengths: dict[int, np.ndarray], split: str, preset: str) -> bytes:
    """PNG of the trajectory-length histogram of each stage (one panel per stage, empty when not collected)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, NUM_STAGES, figsize=(4 * NUM_STAGES, 3.2), sharey=False)
    for stage, ax in zip(range(1, NUM_STAGES + 1), axes, strict=True):
        ax.set_title(f"stage {stage}: {', '.join(stage_categories(split, stage))}"[:48], fontsize=9)
        ax.set_xlabel("trajectory length (steps)")
        values = lengths.get(stage)
        if values is None:
            ax.text(0.5, 0.5, "not collected", ha="center", va="center", transform=ax.transAxes)
            continue
        ax.hist(values, bins=min(30, max(5, len(values) // 2)), color="tab:blue", alpha=0.8)
        ax.axvline(values.mean(), color="tab:red", lw=1, label=f"mean {values.mean():.1f}")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("trajectories")
    fig.suptitle(f"expert demonstrations: {split} / {preset}", fontsize=10)
    fig.tight_layout()
    out = io.BytesIO()
    fig.savefig(out, format="png", dpi=100)
    plt.close(fig)
    return out.getvalue()


def write_stats(split: str, preset: str, root: str | Path | None = None) -> Path:
    """Write `stats.json` and `trajectory_lengths.png` for every complete stage of `<root>/<split>/<preset>`."""
    stats: dict[int, dict] = {}
    lengths: dict[int, np.ndarray] = {}
    for stage in range(1, NUM_STAGES + 1):
        directory = stage_dir(split, preset, stage, root)
        manifest = read_manifest(directory) if directory.exists() else None
        if manifest is not None and manifest["status"] == "complete":
            demos = open_stage(directory)
            stats[stage] = stage_stats(demos)
            lengths[stage] = np.array([stop - start for start, stop in demos.trajectory_bounds()])
    out = preset_dir(split, preset, root)
    _write_json(out / "stats.json", {"split": split, "preset": preset,
                                     "stages": {str(k): v for k, v in stats.items()}})
    atomic_write_bytes(out / "trajectory_lengths.png", plot_lengths(lengths, split, preset))
    return out / "stats.json"
