"""evaluation/buffer_summary.py — the <stem>.summary.json beside every buffer evaluate_memento_buffer.py writes: its
keys, how they follow from the buffer provenance's per-episode table (so a merge of shards rebuilds them), and the
lines the evaluator prints from them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _stats(values) -> dict:
    v = np.asarray(values, np.float64)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
            "std": float(v.std())}


SUMMARY_KEYS = {  # every key of <stem>.summary.json (README "The evaluator" lists the same)
    "buffer": "absolute path of the buffer this summary belongs to",
    "checkpoint": "absolute path of the evaluated checkpoint",
    "env_id, column, policy, epsilon, seed, partial, num_shards, shard_index": "the run's settings",
    "episodes": "episodes played = states in the buffer",
    "score": "game score at the episode's end = start state's score + return (mean/median/min/max/std)",
    "return": "raw return since the episode's start state (equals score for episodes from game starts)",
    "max_return": "R_max of eq. 3.2 (max over the states the game can continue from), with percentiles",
    "start_game_score": "game score of the episodes' start states (0 from game starts)",
    "agent_steps": "agent steps per episode, and their total",
    "episodes_truncated": "episodes ended by the frame cap (counted from their start state), not by game over",
    "truncated_idle_agent_steps": "of those, agent steps since their last nonzero reward (an agent idling to the cap)",
    "max_frames": "the frame cap per episode",
    "episodes_max_at_step_0": "episodes that never rose above their start (their start state is kept)",
    "distinct_games": "episodes that differ in (score, agent steps, frames): copies of one game count once (Atari v4 "
    "games from the real start differ only by their 1-30 no-ops, unless --repeat-action-probability), and so do "
    "different games that end alike (a lower bound)",
    "column_policy, column_share, episodes_reaching_column, per_episode": "--policy score|learned only: which "
    "selector, each column's share of the steps, games in which each column acted, per-episode score/switches",
}


def make_summary(provenance: dict, buffer_path: str | Path) -> dict:
    table = provenance["episodes"]
    max_returns = np.asarray(table["max_return"], np.float64)
    percentiles = (0, 5, 25, 50, 75, 95, 100)
    truncated = np.asarray(table["truncated"], bool)
    idle = np.asarray(table.get("idle_agent_steps", [0] * len(truncated)), np.float64)[truncated]
    return {
        "buffer": str(Path(buffer_path).resolve()), "env_id": provenance["env_id"], "checkpoint": provenance["checkpoint"],
        "column": provenance["column"], "policy": provenance["policy"], "epsilon": provenance["epsilon"],
        "seed": provenance["seed"], "partial": provenance["partial"], "num_shards": provenance["num_shards"],
        "shard_index": provenance["shard_index"], "episodes": len(table["index"]),
        "score": _stats(table["score"]), "return": _stats(table["return"]),
        "max_return": {**_stats(max_returns),
                       **{f"p{p}": float(np.percentile(max_returns, p)) for p in percentiles}},
        "start_game_score": _stats(table["start_game_score"]),
        "agent_steps": {**_stats(table["agent_steps"]), "total": int(np.sum(table["agent_steps"]))},
        "episodes_truncated": int(np.sum(truncated)),
        "truncated_idle_agent_steps": _stats(idle) if len(idle) else None,
        "max_frames": provenance["max_episode_frames"],
        "episodes_max_at_step_0": int(np.sum(np.asarray(table["max_agent_step"]) == 0)),
        "distinct_games": len(set(zip(table["score"], table["agent_steps"], table["frames"]))),
        **whole_game_summary(provenance, table),
    }


def whole_game_summary(provenance: dict, table: dict) -> dict:
    """--policy score / learned: per episode the score, the switches and each column's share of the steps."""
    if "column_steps" not in table:
        return {}
    steps = np.asarray(table["column_steps"], np.float64)
    shares = steps / np.maximum(steps.sum(1, keepdims=True), 1)
    reached = [int(np.sum(steps[:, k] > 0)) for k in range(steps.shape[1])]
    return {
        "column_policy": provenance.get("column_policy"),
        "column_share": {"mean": shares.mean(0).tolist(), "of_all_steps": (steps.sum(0) / steps.sum()).tolist()},
        "episodes_reaching_column": reached,
        "per_episode": [{"episode": e, "score": sc, "column_share": sh.tolist(), "switches": sw}
                        for e, sc, sh, sw in zip(table["index"], table["score"], shares, table["switches"])],
    }


def format_summary(summary: dict) -> str:
    s, m = summary["score"], summary["max_return"]
    whole_game = ""
    if "column_share" in summary:
        whole_game = (f" with the {summary['column_policy']} selector; column shares "
                      + "/".join(f"{x:.2f}" for x in summary["column_share"]["of_all_steps"])
                      + f", games reaching each column {summary['episodes_reaching_column']}")
    return "\n".join([
        f"{summary['env_id']} {'columns 1-' if whole_game else 'column '}{summary['column']}{whole_game} ({summary['policy']}"
        f"{'' if summary['policy'] == 'sample' else ' ' + str(summary['epsilon'])}), "
        f"{summary['episodes']} episodes{' (PARTIAL)' if summary['partial'] else ''}",
        f"  game score: mean {s['mean']:.1f}  median {s['median']:.1f}  min {s['min']:.1f}  max {s['max']:.1f}  "
        f"std {s['std']:.1f}",
        f"  R_max: p5 {m['p5']:.1f}  p25 {m['p25']:.1f}  p50 {m['p50']:.1f}  p75 {m['p75']:.1f}  p95 {m['p95']:.1f}",
        f"  truncated at {summary['max_frames']:,} frames: {summary['episodes_truncated']}"
        + (f" (idle for a median {summary['truncated_idle_agent_steps']['median']:,.0f} agent steps since their last "
           f"reward{'; --fire-after-life-loss saves that compute' if summary['episodes_truncated'] else ''})"
           if summary.get("truncated_idle_agent_steps") else "") + "   "
        f"max at step 0 (start state kept): {summary['episodes_max_at_step_0']}   "
        f"distinct games: {summary['distinct_games']}",
    ])
