"""Closed-loop evaluation of a navigation policy in unseen (eval-range) houses.

Why closed loop: behaviour cloning is trained on expert prefixes, but success depends on where the
policy's *own* actions take it; only rolling it out in the simulator measures SR / SPL (paper Sec. 5).

Per step, for every running episode: the frozen backbones encode the RGB-D frame (`encode_frames`),
a `BevMapper` accumulates the egocentric map (bev arch), the step observations go into one TensorDict,
`policy.act` returns logits and the action is their argmax (`decoding="greedy"`, the default, as the paper
evaluates) or, with `decoding="sample"` (the fields of `agents.config.DecodingOptions`, passed as one
`decoding_options`), a draw from softmax(logits / temperature) by a generator seeded with
the episode's seed (so sampled episodes are reproducible too, whatever the grouping or number of workers;
imitation-learned ObjectNav agents are often rolled out this way, e.g. Habitat-Web, because sampling breaks
the loops and premature stops a greedy policy repeats). An episode ends when the policy
calls `stop` or after `max_steps` actions. Episodes come from `get_episodes(split, stage, "eval", preset)`
of the stages holding the requested categories, in file order (grouped by house).

Batching: `batch_envs` episodes run in lockstep in one process (one env each, one batched `act` and one
batched `encode_frames` per step; the policy's rollout contract needs episodes that start together);
finished slots stop stepping their env and their actions are ignored. Episodes are cut into consecutive
groups of `batch_envs`; with `workers > 1` whole groups are dealt to spawned worker processes in contiguous
blocks (one torch thread each), so every episode is computed in the same group with the same kernels
whatever the number of workers and the results equal those of `workers=1`.

Metrics (percent): SR = 100 * mean success, SPL = 100 * mean SPL, SoftSPL likewise, first over the episodes
of a category, then over categories (the paper's per-category averaging; every category weighs the same).

Examples:
    >>> from agents.baselines import RandomPolicy
    >>> from agents.evaluation import evaluate_policy
    >>> result = evaluate_policy(RandomPolicy(seed=0), None, split="hm3d", preset="tiny",
    ...                          categories=["bed"], max_steps=20, episodes_limit=1, image_size=32,
    ...                          progress=False)  # doctest: +SKIP
    >>> sorted(result.per_category)  # doctest: +SKIP
    ['bed']

Modules, one job each: `records` (episode records, results, aggregation, tables), `episodes` (which episodes),
`pictures` (videos, top-down maps), `rollout` (the batched rollout engine and the checks before it), `workers`
(the process pool) and `api` (the entry points re-exported here).
"""

from .api import evaluate_policy, rollout_episodes, run_evaluation
from .records import EpisodeRecord, EvalResult, EvaluationError, format_table, save_result

__all__ = ["EpisodeRecord", "EvalResult", "EvaluationError", "evaluate_policy", "format_table", "rollout_episodes",
           "run_evaluation", "save_result"]
