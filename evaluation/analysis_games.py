"""evaluation/analysis_games.py — what analyze.py's two studies share: the agents they analyse (each K-column
checkpoint with the buffers its columns trained on, found from a pipeline or run folders), whole games played with
one env and its own random streams per game, the percentile bootstrap over games, and the figure writer. args:
analyze.py's Args.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from evaluation import column_selector as cs
from games.game_backends import env_info_for, make_vector_env
from memento_env import MementoBuffer, atomic_write, sha256_file
from pnn import PNN, load_checkpoint

NEW_COLUMN_MODES = ("memento_pnn", "pnn_normal", "random_column_pnn")  # a last column that reads earlier ones


class AnalysisError(ValueError):
    """Bad input to the analysis (one line naming the file or flag and what was expected)."""


# ----- inputs: the K-column checkpoints and what they were trained from --------------------------------------------
@dataclass
class Agent:
    run: str  # run folder name, e.g. c2_memento_pnn_s1
    run_dir: Path
    checkpoint: Path
    sha256: str
    mode: str
    model: PNN
    env_id: str
    env_kwargs: dict
    start_buffer: Path | None  # the states the last column was trained from (None: game starts)
    context_buffers: list[Path]  # buffers 1..K-1 (memento_pnn only; [] otherwise)
    selection_rank: int = 1  # 0: the pipeline's chosen seed of its context

    @property
    def num_columns(self) -> int:
        return self.model.num_columns


def resolve_lineage_path(ckpt_path: Path, path: str | None, want_sha256: str | None, what: str) -> Path:
    """A path of a checkpoint's lineage (relative to the trainer's cwd, i.e. the pipeline folder), checked by
    sha256: tried as given, then against the working directory and the checkpoint's parent folders."""
    if not path:
        raise AnalysisError(f"{ckpt_path}: field 'lineage' names no {what}")
    candidates = [Path(path)] + [parent / path for parent in ckpt_path.resolve().parents[:3]]
    for c in candidates:
        if c.is_file() and (not want_sha256 or sha256_file(c) == want_sha256):
            return c
    raise AnalysisError(f"{ckpt_path}: {what} {path} of its lineage not found (or its sha256 differs)")


def run_folders(paths: tuple[str, ...]) -> tuple[list[Path], dict, Path]:
    """The run folders to look at, the pipeline's selections (if a pipeline folder is given) and the default
    output folder."""
    if not paths:
        raise AnalysisError("no folder given: expected a pipeline.py folder or run folders (analyze.py FOLDER...)")
    folders, selections = [], {}
    for p in map(Path, paths):
        if not p.is_dir():
            raise AnalysisError(f"{p}: folder not found, expected a pipeline.py folder or a run folder")
        if (p / "pipeline.json").is_file():
            try:
                selections.update(json.loads((p / "pipeline.json").read_text()).get("selections") or {})
            except json.JSONDecodeError as e:
                raise AnalysisError(f"{p / 'pipeline.json'}: not JSON ({e.msg})") from None
            folders += sorted(d for d in (p / "runs").glob("*") if d.is_dir())
        else:
            folders.append(p)
    if len(paths) == 1 and (Path(paths[0]) / "pipeline.json").is_file():
        default_out = Path(paths[0]) / "analysis"
    else:
        default_out = Path(os.path.commonpath([str(f.resolve()) for f in folders])) / "analysis"
        if len(folders) == 1:
            default_out = folders[0].resolve().parent / "analysis"
    return folders, selections, default_out


def find_agents(args) -> tuple[list[Agent], Path]:
    folders, selections, default_out = run_folders(args.paths)
    chosen = {sel.get("chosen") for sel in selections.values() if isinstance(sel, dict)}
    agents = []
    for folder in folders:
        path = folder / args.checkpoint_file
        if not path.is_file():
            continue
        ckpt = load_checkpoint(path)
        mode = ckpt.get("mode") or (ckpt.get("lineage") or {}).get("mode")
        if mode not in NEW_COLUMN_MODES or int(ckpt["model"]["architecture"]["num_columns"]) < 2:
            continue
        env = ckpt.get("env") or {}
        if "env_id" not in env:
            raise AnalysisError(f"{path}: field 'env.env_id' missing, expected a checkpoint of ppo_pnn_memento.py")
        _, backend = env_info_for(env["env_id"], env.get("preprocessing"))  # the game as the checkpoint trained
        lineage = ckpt.get("lineage") or {}
        start = (resolve_lineage_path(path, lineage.get("memento_buffer"), lineage.get("memento_buffer_sha256"),
                                      "memento buffer") if lineage.get("memento_buffer") else None)
        context = []
        if mode == "memento_pnn":
            try:
                context = [Path(b) for b in cs.resolve_context_buffers(path, ckpt, [])]
            except cs.SelectorError:
                context = []  # a lineage without every buffer: transfer only
        agents.append(Agent(run=folder.name, run_dir=folder, checkpoint=path, sha256=sha256_file(path), mode=mode,
                            model=PNN.from_checkpoint(ckpt).eval(), env_id=env["env_id"],
                            env_kwargs={"episodic_life": False, "clip_rewards": False,
                                        "max_episode_frames": args.max_episode_frames, **backend},
                            start_buffer=start, context_buffers=context,
                            selection_rank=0 if folder.name in chosen else 1))
    if not agents:
        raise AnalysisError(f"{', '.join(args.paths)}: no run with a {args.checkpoint_file} of >= 2 columns "
                            f"(modes {', '.join(NEW_COLUMN_MODES)}) found")
    games = {a.env_id for a in agents}
    if len(games) > 1:
        raise AnalysisError(f"the runs are of {len(games)} games ({', '.join(sorted(games))}), expected one")
    agents.sort(key=lambda a: (a.num_columns, a.mode != "memento_pnn", a.run))
    return agents, Path(args.out) if args.out else default_out


# ----- playing games: one env per game, its own random streams --------------------------------------------------
@dataclass
class GameResult:
    game: int
    score: float  # game score at the end: the start state's score + the return
    start_score: float  # game score of the start state (0 from a game start)
    steps: int
    column_steps: list[int]
    capped: bool = False  # stopped by max_steps (not a whole game)


class FixedColumn:
    """The selector interface (column_selector.py) for one column acting throughout."""

    def __init__(self, column: int, num_slots: int):
        self.active = np.full(num_slots, int(column), np.int64)

    def begin(self, slots) -> None:
        pass

    def choose(self, features, game_scores, active_slots) -> np.ndarray:
        return self.active


def game_streams(seed: int, game: int) -> tuple[int, np.random.Generator]:
    """Game g's env seed and exploration generator: independent of every other game and of its env slot."""
    env_ss, explore_ss = np.random.SeedSequence([int(seed), int(game)]).spawn(2)
    return int(env_ss.generate_state(1)[0]), np.random.default_rng(explore_ss)


def play_games(model: PNN, agent_env: tuple[str, dict], num_games: int, seed: int, start_buffer, selector, *,
               epsilon: float, parallel: int, max_steps: int | None = None, observe: Callable | None = None,
               stop: Callable[[], bool] | None = None) -> list[GameResult]:
    """Play games 0..num_games-1 (or until stop()), `parallel` at a time, each in its own one-game env: from a
    fresh game, or from a uniformly sampled state of `start_buffer` (the env's own Memento reset, seeded per
    game). Every step: all columns' forward pass, selector.choose() picks the acting column per slot,
    epsilon-greedy on its logits, observe(games, obs, features, acting, scores) sees the active slots."""
    env_id, env_kwargs = agent_env
    buffer = MementoBuffer.load(start_buffer) if isinstance(start_buffer, (str, Path)) else start_buffer
    envs: list = [None] * parallel
    game_of = np.full(parallel, -1, np.int64)
    scores, starts, steps = np.zeros(parallel), np.zeros(parallel), np.zeros(parallel, np.int64)
    column_steps = np.zeros((parallel, model.num_columns), np.int64)
    rngs: list[np.random.Generator | None] = [None] * parallel
    obs = np.zeros((parallel, *model.obs_shape), np.uint8)
    next_game, results = 0, []

    def start(slot: int) -> None:
        nonlocal next_game
        if next_game >= num_games:
            game_of[slot] = -1
            return
        env_seed, rngs[slot] = game_streams(seed, next_game)
        envs[slot] = make_vector_env(env_id, 1, env_seed, memento_buffer=buffer, num_workers=0, **env_kwargs)
        o, _ = envs[slot].reset()
        obs[slot] = o[0]
        scores[slot] = starts[slot] = envs[slot].clone_states([0])[0]["game_score"] if buffer is not None else 0.0
        game_of[slot], steps[slot], column_steps[slot] = next_game, 0, 0
        selector.begin([slot])
        next_game += 1

    def finish(slot: int, capped: bool) -> None:
        results.append(GameResult(int(game_of[slot]), float(scores[slot]), float(starts[slot]), int(steps[slot]),
                                  column_steps[slot].tolist(), capped))
        envs[slot].close()
        envs[slot] = None

    try:
        for slot in range(parallel):
            start(slot)
        while (game_of >= 0).any():
            active = game_of >= 0
            with torch.inference_mode():
                logits, _, features = model.forward_all_columns(torch.from_numpy(obs))
            acting = np.asarray(selector.choose(torch.cat(features, 1), scores.copy(), active), np.int64).copy()
            if observe is not None:
                idx = np.flatnonzero(active)
                observe(game_of[idx], obs[idx], [f.numpy()[idx] for f in features], acting[idx], scores[idx])
            greedy = logits[torch.from_numpy(acting), torch.arange(parallel)].argmax(1).numpy()
            for slot in np.flatnonzero(active):
                rng = rngs[slot]
                explore = rng.random() < epsilon
                action = int(rng.integers(model.num_actions)) if explore else int(greedy[slot])
                o, reward, _, _, info = envs[slot].step(np.array([action]))
                scores[slot] += float(reward[0])
                steps[slot] += 1
                column_steps[slot, acting[slot]] += 1
                obs[slot] = o[0]
                ended = "_episode" in info and bool(info["_episode"][0])
                if ended or (max_steps is not None and steps[slot] >= max_steps):
                    finish(slot, not ended)
                    start(slot)
            if stop is not None and stop():
                break
    finally:
        for env in envs:
            if env is not None:
                env.close()
    return sorted(results, key=lambda r: r.game)


# ----- statistics --------------------------------------------------------------------------------------------------
def bootstrap_ci(statistic: Callable[[np.ndarray], float], num_units: int, resamples: int, seed: int
                 ) -> tuple[float | None, float | None]:
    """95% percentile bootstrap CI of statistic(units) over resamples of the independent units (games)."""
    if num_units < 2:
        return None, None
    rng = np.random.default_rng(seed)
    values = [statistic(rng.integers(num_units, size=num_units)) for _ in range(resamples)]
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if not len(values):
        return None, None
    return float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5))


def estimate(values: np.ndarray, resamples: int, seed: int) -> dict:
    """Mean of independent per-game values with its n and 95% bootstrap CI."""
    values = np.asarray(values, float)
    lo, hi = bootstrap_ci(lambda i: values[i].mean(), len(values), resamples, seed)
    return {"mean": float(values.mean()) if len(values) else None, "ci": [lo, hi], "n": int(len(values))}


def fmt_ci(x: float | None, ci, digits: int = 2) -> str:
    if x is None:
        return "—"
    if ci is None or ci[0] is None:
        return f"{x:.{digits}f} (CI —)"
    return f"{x:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def save_figure(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
