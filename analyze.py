"""analyze.py — can a new column's context be told from the observation, and does the new column use transfer?

Two analyses of a finished pipeline (thesis Sec. 4.2.3 and Sec. 5.2), written into <folder>/analysis/:

    python analyze.py runs/breakout_pipeline                       # a pipeline.py folder
    python analyze.py runs/c2_memento_pnn_s1 runs/c2_memento_pnn_s2 --out runs/analysis   # run folders

1. The observation space (Sec. 4.2.3, Fig. 4.5-4.6). Three classes of observations: the base agent's play (column
   1 from game starts), the Memento buffer's states, the Memento-PNN agent's play (column 2 from the buffer's
   states), each a random sample of --samples-per-class (450) from a pool of --pool-size (10,000) observations
   (the buffer's pool is its states). UMAP (500 epochs, 15 neighbours) and t-SNE (500 iterations, perplexity 40,
   learning rate 10) of the raw observations in the three pairings: embedding_umap.png, embedding_tsne.png;
   samples.png: sample observations from regions of the base-vs-Memento-PNN map (Fig. 4.6). The question the
   pictures ask, as numbers (observations.json): the held-out balanced accuracy of a linear classifier
   (logistic regression, folds of whole games) on the raw observations and on each column's features, beside a
   shuffled-label control; and, over whole games from the real start, how a probe trained on the base-vs-Memento-
   PNN sample (as column_selector.py trains the learned selector) labels the states on either side of the score
   boundary, and what the learned selector does when it acts.
2. Transfer (Sec. 5.2, Rusu et al. 2016 Sec. 3), for every K-column checkpoint (K >= 2) found: transfer.json,
   transfer.png. Per column k and hidden layer i, with the policy of the last column acting in its own context:
     AFS(i, k) = mean over features m of F(i,k,m) / sum_k' F(i,k',m), F(i,k,m) = E_s E_{a~pi} [sum over pixels
                 (d log pi(a|s) / d h_hat)^2], h_hat = the activation divided by its std over the states
                 (the normalised activation); features with no Fisher information in any column are left out;
     APS(i, k) = the drop of the mean game score when Gaussian noise of --aps-noise-std (1 and 3) times each
                 unit's std is added to layer i of column k, on the same games (same seeds and start states) as
                 the clean run.
   alphas.png: every adapter's alpha over training, from each run's metrics.jsonl.
3. analysis.md: the numbers above in tables, and a few sentences that read them.

Games are independent: game g plays in its own env seeded from np.random.SeedSequence([seed, g]) (never consecutive
games of one env, which replay shifted copies of one random stream in MinAtar), with its own exploration stream.
CIs are 95% percentile bootstraps over games (the independent unit). Needs scikit-learn and umap-learn
(requirements.txt); without umap-learn, --embeddings tsne still runs. Time on this project's 2-core machine, shared
with other jobs: 4-9 min for a 2-column MinAtar Breakout pipeline with the defaults (~50 s of it numba compiling
UMAP); on Atari the 84x84x4 frames and the Table 4.2 network make play ~10x and the maps ~3x slower (fewer
--transfer-games or one --aps-noise-std keep the transfer part short).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import shlex
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import torch
import tyro

import column_selector as cs
from memento_env import MementoBuffer, atomic_write, env_info_for, make_vector_env, sha256_file
from pnn import PNN, CheckpointError, load_checkpoint

ROOT = Path(__file__).resolve().parent
FORMAT = "memento-pnn analysis v1"
BLUE, RED = "#1f77b4", "#d62728"
METHOD_NAMES = {"umap": "UMAP", "tsne": "t-SNE"}  # Fig. 4.5: the first class of a pairing blue, the second red
NEW_COLUMN_MODES = ("memento_pnn", "pnn_normal")  # trainer modes whose checkpoint's last column reads earlier ones


class AnalysisError(ValueError):
    """Bad input to the analysis (one line naming the file or flag and what was expected)."""


@dataclass
class Args:
    paths: tyro.conf.Positional[tuple[str, ...]] = ()
    """a pipeline.py folder (with pipeline.json and runs/), or run folders of ppo_pnn_memento.py"""
    out: str | None = None
    """where to write (default: <pipeline folder>/analysis, or <the run folders' common parent>/analysis)"""
    checkpoint_file: Literal["latest.pt", "best.pt"] = "latest.pt"
    """which checkpoint of each run is analysed (latest.pt: the trained agent at the end of its run)"""
    embedding_run: str | None = None
    """the Memento-PNN run whose observations are embedded (default: the pipeline's chosen seed of the lowest
    context, else the first run found)"""
    parts: tuple[Literal["observations", "transfer"], ...] = ("observations", "transfer")
    """which analyses to run"""
    seed: int = 1
    """seed of the games, the samples, the embeddings, the classifier folds and the bootstraps"""
    epsilon: float = 0.001
    """epsilon-greedy of every playing column (as the evaluator's stage 2)"""
    max_episode_frames: int = 108_000
    """frame cap of every game, counted from its start state (as stage 2)"""
    num_envs: int = 16
    """games played at once (one env per game)"""
    threads: int = 1
    """threads of torch and of the BLAS / OpenMP pools of numpy, scikit-learn and t-SNE (0: the libraries'
    defaults); 1 is fastest on a small CPU shared with other jobs (idle threads spin)"""
    # ----- Sec. 4.2.3: the observation space
    pool_size: int = 10_000
    """observations of play per class from which the sample is drawn (Fig. 4.5: a pool of 10,000)"""
    samples_per_class: int = 450
    """observations drawn per class (Fig. 4.5: 450)"""
    max_steps_per_game: int = 1000
    """agent steps of one game kept in a pool (a long game would otherwise fill it alone)"""
    embeddings: tuple[Literal["umap", "tsne"], ...] = ("umap", "tsne")
    """which maps to draw"""
    umap_epochs: int = 500
    """UMAP n_epochs (Fig. 4.5: 500)"""
    umap_neighbors: int = 15
    """UMAP n_neighbors (Fig. 4.5: 15)"""
    tsne_iterations: int = 500
    """t-SNE iterations (Fig. 4.5: 500; scikit-learn needs >= 250)"""
    tsne_perplexity: float = 40.0
    """t-SNE perplexity (Fig. 4.5: 40)"""
    tsne_learning_rate: float = 10.0
    """t-SNE learning rate (Fig. 4.5: 10)"""
    classifier_folds: int = 5
    """folds of the held-out classifier accuracy; a game's (or buffer state's) observations stay in one fold"""
    regions: int = 4
    """regions of the base-vs-Memento-PNN map shown in samples.png (Fig. 4.6; k-means on the map)"""
    samples_per_region: int = 3
    """observations of each class shown per region"""
    whole_games: int = 50
    """whole games from the real start per selector (score, learned) for the selector comparison (K = 2 only)"""
    switch_quantile: float = 0.5
    """the score selector's boundary: this quantile of buffer 1's states' game scores (the evaluator's default)"""
    switch_patience: int = 10
    """the learned selector's hysteresis in agent steps (the evaluator's default)"""
    probe_epochs: int = 200
    """full-batch Adam epochs of the probe (column_selector.py's default)"""
    # ----- Sec. 5.2: transfer
    transfer_games: int = 50
    """games per APS condition (clean and each perturbed layer) from the last column's start states"""
    fisher_states: int = 5000
    """states of the clean games used for the AFS (a random subset when the games visit more)"""
    aps_noise_std: tuple[float, ...] = (1.0, 3.0)
    """stds of the APS noise, in units of each unit's std over the clean states, one set of perturbed games per
    value (0: no noise, APS = 0)"""
    prune_afs_below: float = 0.05
    """analysis.md names a (column, layer) with AFS below this and an APS CI that includes 0 as unused"""
    bootstrap_resamples: int = 2000
    """resamples of every 95% bootstrap CI"""
    note: str = ""
    """a paragraph put at the top of analysis.md (e.g. what the analysed pipeline is)"""


# ----- the optional packages -------------------------------------------------------------------------------------
def require(module: str, package: str, what: str):
    try:
        return __import__(module)
    except ImportError:
        raise AnalysisError(f"{package} is not installed (needed for {what}): .venv/bin/pip install -r "
                            f"requirements.txt") from None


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


def find_agents(args: Args) -> tuple[list[Agent], Path]:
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


# ----- Sec. 4.2.3: pools, samples, classifier, embeddings ----------------------------------------------------------
@dataclass
class Sample:
    name: str  # "base agent", "Memento buffer", "Memento-PNN agent"
    obs: np.ndarray  # uint8 (n, C, H, W)
    groups: np.ndarray  # int64 (n,): the game (or buffer state) each observation comes from
    scores: np.ndarray  # float (n,): the game score at the observation
    pool: int  # observations the sample was drawn from
    pool_games: int  # games (or buffer states) in the pool
    features: list[np.ndarray] = field(default_factory=list)  # per column: (n, F) head inputs of the K-col model


def play_sample(agent: Agent, column: int, start_buffer, name: str, args: Args, seed: int) -> Sample:
    """Draw samples_per_class observations, uniformly without replacement, from the first pool_size observations
    of `column` (0-based) playing games from game starts or from start_buffer's states."""
    rng = np.random.default_rng([seed, 7])
    take = np.sort(rng.choice(args.pool_size, size=min(args.samples_per_class, args.pool_size), replace=False))
    wanted = np.zeros(args.pool_size, bool)
    wanted[take] = True
    kept_obs, kept_games, kept_scores, seen, games = [], [], [], [0], set()

    def observe(game_ids, obs, features, acting, scores):
        for g, o, s in zip(game_ids, obs, scores):
            if seen[0] < args.pool_size:
                if wanted[seen[0]]:
                    kept_obs.append(o.copy()), kept_games.append(int(g)), kept_scores.append(float(s))
                games.add(int(g))
                seen[0] += 1

    play_games(agent.model, (agent.env_id, agent.env_kwargs), 10**9, seed, start_buffer,
               FixedColumn(column, args.num_envs), epsilon=args.epsilon, parallel=args.num_envs,
               max_steps=args.max_steps_per_game, observe=observe, stop=lambda: seen[0] >= args.pool_size)
    return Sample(name, np.stack(kept_obs), np.asarray(kept_games, np.int64), np.asarray(kept_scores),
                  seen[0], len(games))


def buffer_sample(path: Path, args: Args, seed: int) -> Sample:
    buf = MementoBuffer.load(path)
    rng = np.random.default_rng([seed, 8])
    take = np.sort(rng.choice(len(buf), size=min(args.samples_per_class, len(buf)), replace=False))
    return Sample("Memento buffer", np.asarray(buf.observations[take]), take.astype(np.int64),
                  np.asarray(buf.game_scores[take], float), len(buf), len(buf))


def column_features(model: PNN, obs: np.ndarray, batch: int = 256) -> list[np.ndarray]:
    """Every column's head input (its last hidden layer, flattened) on `obs`."""
    out = [[] for _ in range(model.num_columns)]
    with torch.inference_mode():
        for i in range(0, len(obs), batch):
            _, _, feats = model.forward_all_columns(torch.from_numpy(obs[i:i + batch]))
            for c, f in enumerate(feats):
                out[c].append(f.float().numpy())
    return [np.concatenate(f) for f in out]


def flat(obs: np.ndarray) -> np.ndarray:
    """Raw observations as vectors in [0, 1] (Atari frames / 255; MinAtar's 0/1 grid as it is)."""
    x = obs.reshape(len(obs), -1).astype(np.float32)
    return x / 255.0 if obs.max(initial=0) > 1 else x


def balanced_accuracy(y: np.ndarray, predicted: np.ndarray) -> float:
    return float(np.mean([np.mean(predicted[y == k] == k) for k in np.unique(y)]))


def held_out_accuracy(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int, seed: int, resamples: int,
                      shuffle_labels: bool = False) -> dict:
    """Balanced accuracy of a logistic regression on standardised x, predicted out of fold with folds of whole
    groups (games / buffer states), and its 95% bootstrap CI over groups; shuffle_labels: the same on randomly
    permuted labels (the control: what the classifier finds with no signal)."""
    require("sklearn", "scikit-learn", "the classifier")
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import StratifiedGroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    rng = np.random.default_rng([seed, 11])
    y = rng.permutation(y) if shuffle_labels else np.asarray(y)
    folds = min(folds, *(len(np.unique(groups[y == k])) for k in np.unique(y)))
    if folds < 2 or len(np.unique(y)) < 2:
        return {"balanced_accuracy": None, "ci": [None, None], "folds": folds}
    predicted = np.zeros_like(y)
    splitter = StratifiedGroupKFold(n_splits=folds, shuffle=True, random_state=seed)
    for train, test in splitter.split(x, y, groups):
        clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, class_weight="balanced"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # convergence warnings on separable data
            clf.fit(x[train], y[train])
        predicted[test] = clf.predict(x[test])
    rows = [np.flatnonzero(groups == g) for g in np.unique(groups)]

    def resampled(idx):  # the accuracy on a resample of whole groups
        r = np.concatenate([rows[j] for j in idx])
        return balanced_accuracy(y[r], predicted[r]) if len(np.unique(y[r])) > 1 else None

    lo, hi = bootstrap_ci(resampled, len(rows), resamples, seed)
    return {"balanced_accuracy": balanced_accuracy(y, predicted), "ci": [lo, hi], "folds": folds}


def embed(x: np.ndarray, method: str, args: Args) -> tuple[np.ndarray, dict]:
    n = len(x)
    if method == "umap":
        umap = require("umap", "umap-learn", "the UMAP maps (or pass --embeddings tsne)")
        settings = {"n_epochs": args.umap_epochs, "n_neighbors": min(args.umap_neighbors, n - 1)}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "n_jobs overridden by random_state" and numba notices
            y = umap.UMAP(n_components=2, random_state=args.seed, **settings).fit_transform(x)
        return np.asarray(y), settings
    require("sklearn", "scikit-learn", "the t-SNE maps")
    from sklearn.manifold import TSNE

    settings = {"max_iter": args.tsne_iterations, "perplexity": min(args.tsne_perplexity, (n - 1) / 3),
                "learning_rate": args.tsne_learning_rate, "init": "pca"}
    return TSNE(n_components=2, random_state=args.seed, **settings).fit_transform(x), settings


PAIRINGS = (("a", 0, 1), ("b", 0, 2), ("c", 2, 1))  # Fig. 4.5: (a) base vs buffer, (b) base vs PNN, (c) PNN vs buffer


def pairing_label(samples: list[Sample], first: int, second: int) -> str:
    return f"{samples[first].name} vs {samples[second].name}"


def game_name(env_id: str) -> str:
    if env_id.startswith("MinAtar/"):
        return env_id.split("/")[1].rsplit("-", 1)[0] + " (MinAtar)"
    return env_id.replace("NoFrameskip-v4", "")


def plot_embeddings(path: Path, method: str, maps: dict, samples: list[Sample], accuracy: dict, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 5.2))
    for ax, (key, first, second) in zip(axes, PAIRINGS):
        y = maps[key]
        n1 = len(samples[first].obs)
        ax.scatter(y[:n1, 0], y[:n1, 1], s=5, c=BLUE, alpha=0.6, label=f"{samples[first].name} (n={n1})")
        ax.scatter(y[n1:, 0], y[n1:, 1], s=5, c=RED, alpha=0.6,
                   label=f"{samples[second].name} (n={len(samples[second].obs)})")
        raw = accuracy[key]["raw"]
        ax.set_title(f"({key}) {pairing_label(samples, first, second)}\nlinear classifier, raw obs: "
                     f"{fmt_ci(raw['balanced_accuracy'], raw['ci'])}", fontsize=9)
        ax.legend(fontsize=8, loc="best", markerscale=2)
        ax.set_xticks([]), ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def save_figure(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


def render(obs: np.ndarray) -> np.ndarray:
    """MinAtar's channels as coloured cells, an Atari stack's newest frame as a grey image (videos.py)."""
    import videos

    return videos.render_observation(obs)


def plot_samples(path: Path, y: np.ndarray, samples: list[Sample], first: int, second: int, args: Args,
                 title: str) -> list[dict]:
    """Fig. 4.6: the base-vs-Memento-PNN map cut into --regions by k-means, and per region the observations of
    each class nearest to its centre."""
    require("sklearn", "scikit-learn", "the map's regions")
    from sklearn.cluster import KMeans
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n1 = len(samples[first].obs)
    cls = np.r_[np.zeros(n1, int), np.ones(len(y) - n1, int)]
    obs = np.concatenate([samples[first].obs, samples[second].obs])
    scores = np.concatenate([samples[first].scores, samples[second].scores])
    regions = min(args.regions, len(y))
    km = KMeans(n_clusters=regions, random_state=args.seed, n_init=10).fit(y)
    per = args.samples_per_region
    fig = plt.figure(figsize=(3.2 + 1.6 * 2 * per, max(3.2, 1.75 * regions)))
    grid = fig.add_gridspec(regions, 1 + 2 * per, width_ratios=[2.2] + [1] * (2 * per))
    ax = fig.add_subplot(grid[:, 0])
    ax.scatter(y[cls == 0, 0], y[cls == 0, 1], s=4, c=BLUE, alpha=0.5, label=samples[first].name)
    ax.scatter(y[cls == 1, 0], y[cls == 1, 1], s=4, c=RED, alpha=0.5, label=samples[second].name)
    for r, centre in enumerate(km.cluster_centers_):
        ax.text(centre[0], centre[1], str(r + 1), fontsize=14, weight="bold", ha="center", va="center")
    ax.set_xticks([]), ax.set_yticks([])
    ax.legend(fontsize=7, loc="best")
    table = []
    for r, centre in enumerate(km.cluster_centers_):
        members = km.labels_ == r
        table.append({"region": r + 1, samples[first].name: int((members & (cls == 0)).sum()),
                      samples[second].name: int((members & (cls == 1)).sum())})
        for k, colour in ((0, BLUE), (1, RED)):
            idx = np.flatnonzero(members & (cls == k))
            idx = idx[np.argsort(np.linalg.norm(y[idx] - centre, axis=1))][:per]
            for j in range(per):
                cell = fig.add_subplot(grid[r, 1 + k * per + j])
                cell.set_xticks([]), cell.set_yticks([])
                if j < len(idx):
                    cell.imshow(render(obs[idx[j]]), interpolation="nearest")
                    cell.set_title(f"region {r + 1}, score {scores[idx[j]]:g}", fontsize=7)
                for side in cell.spines.values():
                    side.set_edgecolor(colour), side.set_linewidth(3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)
    return table


def selector_study(agent: Agent, samples: list[Sample], args: Args) -> dict:
    """A probe trained on the base-vs-Memento-PNN sample's features (as column_selector.py trains the learned
    selector), read at every step of whole games from the real start, once with the score selector acting and
    once with the learned selector (the probe with hysteresis) acting: which column the probe names, before and
    after the score boundary, while column 1 or column 2 plays."""
    boundary = cs.score_boundaries([str(b) for b in agent.context_buffers], args.switch_quantile)
    x = np.concatenate([np.concatenate(samples[0].features, 1), np.concatenate(samples[2].features, 1)])
    y = np.r_[np.zeros(len(samples[0].obs), np.int64), np.ones(len(samples[2].obs), np.int64)]
    probe = cs.fit_probe(x, y, 2, args.probe_epochs, args.seed)
    reader = cs.LearnedSelector(probe, 1, 1)
    env = (agent.env_id, agent.env_kwargs)
    out = {"boundary_game_score": boundary[0], "switch_quantile": args.switch_quantile,
           "switch_patience": args.switch_patience, "games": args.whole_games,
           "probe_training_samples": [int((y == 0).sum()), int((y == 1).sum())]}
    for name, selector in (("score_selector", cs.ScoreSelector(boundary, args.num_envs)),
                           ("learned_selector", cs.LearnedSelector(probe, args.switch_patience, args.num_envs))):
        counts = np.zeros((args.whole_games, 2, 2, 2))  # game, after the boundary, acting column, probe says 2

        def observe(game_ids, obs, features, acting, scores, counts=counts):
            says2 = reader.predict(torch.cat([torch.as_tensor(f) for f in features], 1)) == 1
            np.add.at(counts, (game_ids, (scores >= boundary[0]).astype(int), np.minimum(acting, 1),
                               says2.astype(int)), 1)

        games = play_games(agent.model, env, args.whole_games, args.seed + 100, None, selector,
                           epsilon=args.epsilon, parallel=args.num_envs, observe=observe)
        r, seed = args.bootstrap_resamples, args.seed
        cells = {}
        for after, side in ((0, "before"), (1, "after")):
            for col in (0, 1):
                def share(idx, after=after, col=col):
                    c = counts[idx, after, col].sum(0)
                    return c[1] / c.sum() if c.sum() else None
                steps = int(counts[:, after, col].sum())
                value = share(np.arange(args.whole_games))
                cells[f"{side}_boundary_column{col + 1}_playing"] = {
                    "steps": steps, "probe_says_column2": value,
                    "ci": list(bootstrap_ci(share, args.whole_games, r, seed)) if value is not None else [None, None]}

        def agreement(idx):  # the probe against the score boundary, each side weighted equally
            c = counts[idx].sum((0, 2))  # (after, says2)
            if c[0].sum() == 0 or c[1].sum() == 0:
                return None
            return 0.5 * (c[0, 0] / c[0].sum() + c[1, 1] / c[1].sum())

        value = agreement(np.arange(args.whole_games))
        out[name] = {"score": estimate([g.score for g in games], r, seed),
                     "column2_share": estimate([g.column_steps[1] / max(g.steps, 1) for g in games], r, seed),
                     "steps_after_boundary_share": float(counts[:, 1].sum() / max(counts.sum(), 1)),
                     "probe_vs_boundary_balanced_accuracy": {
                         "value": value, "ci": list(bootstrap_ci(agreement, args.whole_games, r, seed))
                         if value is not None else [None, None]},
                     "probe": cells}
    return out


def observation_study(agent: Agent, args: Args, out: Path) -> dict:
    t0 = time.perf_counter()
    k = agent.num_columns  # pairings of context k: column k-1's play, buffer k-1, column k's play
    previous_start = agent.context_buffers[k - 3] if k > 2 else None
    first_name = "base agent" if k == 2 else f"column {k - 1} agent"
    samples = [play_sample(agent, k - 2, previous_start, first_name, args, args.seed),
               buffer_sample(agent.context_buffers[k - 2], args, args.seed),
               play_sample(agent, k - 1, agent.context_buffers[k - 2], "Memento-PNN agent", args, args.seed + 1)]
    for s in samples:
        s.features = column_features(agent.model, s.obs)
        if s.name != "Memento buffer":
            s.groups = s.groups + (0 if s is samples[0] else 10**7)  # games of the two plays are different groups
        else:
            s.groups = s.groups + 2 * 10**7
    t_play = time.perf_counter() - t0
    print(f"observations: {' | '.join(f'{s.name} {len(s.obs)} of {s.pool:,}' for s in samples)} "
          f"({t_play:.0f} s)", flush=True)
    accuracy = {}
    for key, first, second in PAIRINGS:
        a, b = samples[first], samples[second]
        y = np.r_[np.zeros(len(a.obs), np.int64), np.ones(len(b.obs), np.int64)]
        groups = np.r_[a.groups, b.groups]

        def clf(x, shuffle=False, y=y, groups=groups):
            return held_out_accuracy(x, y, groups, args.classifier_folds, args.seed, args.bootstrap_resamples, shuffle)
        raw = flat(np.concatenate([a.obs, b.obs]))
        accuracy[key] = {"pairing": pairing_label(samples, first, second), "n": [len(a.obs), len(b.obs)],
                         "groups": [len(np.unique(a.groups)), len(np.unique(b.groups))],
                         "raw": clf(raw), "raw_shuffled_control": clf(raw, True),
                         "columns": [clf(np.concatenate([a.features[c], b.features[c]]))
                                     for c in range(agent.num_columns)],
                         "columns_shuffled_control": [clf(np.concatenate([a.features[c], b.features[c]]), True)
                                                      for c in range(agent.num_columns)]}
    t_clf = time.perf_counter() - t0 - t_play
    raw_accuracies = " | ".join(f"({key}) raw {fmt_acc(v['raw'])}" for key, v in accuracy.items())
    print(f"classifier: {raw_accuracies} ({t_clf:.0f} s)", flush=True)
    title = (f"{game_name(agent.env_id)}: {{method}} of raw observations ({agent.run}/{agent.checkpoint.name}); "
             + ", ".join(f"{s.name} {len(s.obs)} of {s.pool:,}" for s in samples))
    maps, settings, timings = {}, {}, {}
    for method in args.embeddings:
        t1 = time.perf_counter()
        maps[method] = {}
        for key, first, second in PAIRINGS:
            maps[method][key], settings[method] = embed(flat(np.concatenate([samples[first].obs,
                                                                             samples[second].obs])), method, args)
        plot_embeddings(out / f"embedding_{method}.png", method, maps[method], samples, accuracy,
                        title.format(method=METHOD_NAMES[method]))
        timings[method] = time.perf_counter() - t1
        print(f"{method}: 3 maps ({timings[method]:.0f} s) -> {out / f'embedding_{method}.png'}", flush=True)
    regions = None
    if maps:
        method = "umap" if "umap" in maps else next(iter(maps))
        regions = plot_samples(out / "samples.png", maps[method]["b"], samples, 0, 2, args,
                               f"{game_name(agent.env_id)}: observations from regions of the "
                               f"{METHOD_NAMES[method]} map of "
                               f"(b) {pairing_label(samples, 0, 2)} (blue frames: {samples[0].name}, red: "
                               f"{samples[2].name})")
    selector = None
    if k == 2 and args.whole_games > 0:
        t1 = time.perf_counter()
        selector = selector_study(agent, samples, args)
        selector["wall_s"] = time.perf_counter() - t1
        print(f"selectors over {args.whole_games} whole games each ({selector['wall_s']:.0f} s)", flush=True)
    return {"run": agent.run, "checkpoint": str(agent.checkpoint), "checkpoint_sha256": agent.sha256,
            "env_id": agent.env_id, "classes": [{"name": s.name, "n": int(len(s.obs)), "pool": int(s.pool),
                                                 "pool_games": int(s.pool_games)} for s in samples],
            "buffer": str(agent.context_buffers[k - 2]), "pool_size": args.pool_size,
            "max_steps_per_game": args.max_steps_per_game, "epsilon": args.epsilon, "accuracy": accuracy,
            "embedding_settings": settings, "map_regions": regions, "selector": selector,
            "wall_s": {"play": t_play, "classifier": t_clf, **{f"embedding_{m}": t for m, t in timings.items()}}}


# ----- Sec. 5.2: Average Fisher Sensitivity and Average Perturbation Sensitivity -----------------------------------
def hidden_blocks(model: PNN) -> list[list]:
    """blocks[c][i]: layer i of column c (the hidden layers whose outputs the later layers and columns read)."""
    return [list(column.blocks) for column in model.columns]


def layer_names(model: PNN) -> list[str]:
    kind = "conv" if model.arch["kind"] == "conv" else "fc"
    return [f"{kind}{i + 1}" for i in range(len(model.columns[0].blocks))]


@contextlib.contextmanager
def captured_activations(model: PNN):
    """Forward hooks that keep every column's hidden-layer outputs, as tensors the policy's gradient reaches: a
    frozen first layer's output becomes a leaf that requires grad, later ones stay in the graph."""
    store: dict[tuple[int, int], torch.Tensor] = {}
    handles = []
    for c, blocks in enumerate(hidden_blocks(model)):
        for i, block in enumerate(blocks):
            def hook(module, inputs, output, key=(c, i)):
                if not output.requires_grad:
                    output = output.detach().requires_grad_(True)
                store[key] = output
                return output
            handles.append(block.register_forward_hook(hook))
    try:
        yield store
    finally:
        for h in handles:
            h.remove()


def fisher_terms(model: PNN, obs: np.ndarray) -> list[dict]:
    """Per layer i: g2 (C, B, M) = E_{a~pi}[sum over pixels (d log pi(a|s) / d h)^2] of the last column's policy
    (the raw activations; the std normalisation comes later), h (C, B, M) = sum over pixels of h, h2 of h^2,
    pixels = the layer's pixels per feature."""
    params = [p.requires_grad for p in model.parameters()]
    for p in model.parameters():
        p.requires_grad_(False)  # gradients of activations only
    try:
        with torch.enable_grad(), captured_activations(model) as store:
            logits, _, _ = model.forward_all_columns(torch.from_numpy(obs))
            log_pi = torch.log_softmax(logits[-1], 1)
            probs = log_pi.detach().exp()
            keys = sorted(store)
            tensors = [store[k] for k in keys]
            g2 = {k: torch.zeros(t.shape[:2], dtype=torch.float64) for k, t in zip(keys, tensors)}
            for a in range(log_pi.shape[1]):  # the expectation over a ~ pi(.|s), exactly
                grads = torch.autograd.grad(log_pi[:, a].sum(), tensors, retain_graph=True, allow_unused=True)
                for k, g in zip(keys, grads):
                    if g is not None:
                        sq = g.double().pow(2)
                        g2[k] += probs[:, a, None].double() * (sq.flatten(2).sum(2) if sq.dim() > 2 else sq)
    finally:
        for p, flag in zip(model.parameters(), params):
            p.requires_grad_(flag)
    layers = []
    num_columns, num_layers = model.num_columns, len(model.columns[0].blocks)
    for i in range(num_layers):
        hs = [store[(c, i)].detach().double() for c in range(num_columns)]
        per_pixel = [h.flatten(2) if h.dim() > 2 else h[:, :, None] for h in hs]
        layers.append({"g2": torch.stack([g2[(c, i)] for c in range(num_columns)]).numpy(),
                       "h": torch.stack([p.sum(2) for p in per_pixel]).numpy(),
                       "h2": torch.stack([p.pow(2).sum(2) for p in per_pixel]).numpy(),
                       "pixels": int(per_pixel[0].shape[2])})
    return layers


@dataclass
class FisherSums:
    """Per game sums over its states, per layer: g2, h, h2 of shape (G, C, M); states (G,)."""
    g2: list[np.ndarray]
    h: list[np.ndarray]
    h2: list[np.ndarray]
    pixels: list[int]
    states: np.ndarray


def fisher_sums(model: PNN, obs: np.ndarray, games: np.ndarray, num_games: int, batch: int = 128) -> FisherSums:
    sums = None
    for i in range(0, len(obs), batch):
        terms = fisher_terms(model, obs[i:i + batch])
        g = games[i:i + batch]
        if sums is None:
            sums = FisherSums(*[[np.zeros((num_games, *t["g2"].shape[::2])) for t in terms] for _ in range(3)],
                              [t["pixels"] for t in terms], np.zeros(num_games))
        for layer, t in enumerate(terms):
            for name in ("g2", "h", "h2"):
                np.add.at(getattr(sums, name)[layer], g, np.moveaxis(t[name], 1, 0))
        np.add.at(sums.states, g, 1)
    return sums


def unit_stds(sums: FisherSums, games: np.ndarray | None = None) -> list[np.ndarray]:
    """Per layer (C, M): each unit's std over the states (and pixels) of `games` (all by default)."""
    out = []
    for layer in range(len(sums.g2)):
        sel = slice(None) if games is None else games
        count = sums.states[sel].sum() * sums.pixels[layer]
        mean = sums.h[layer][sel].sum(0) / count
        var = np.maximum(sums.h2[layer][sel].sum(0) / count - mean ** 2, 0.0)
        out.append(np.sqrt(var))
    return out


def afs(sums: FisherSums, games: np.ndarray | None = None) -> list[dict]:
    """Rusu et al. (2016) Sec. 3: F(i,k,m) of the normalised activations h/std = std^2 E[(d log pi / d h)^2];
    AFS(i,k,m) = F(i,k,m) / sum_k F(i,k,m); per layer, the mean over the features with any Fisher information
    (so that it sums to 1 over the columns)."""
    sel = slice(None) if games is None else games
    stds = unit_stds(sums, games)
    out = []
    for layer in range(len(sums.g2)):
        fisher = sums.g2[layer][sel].sum(0) / max(sums.states[sel].sum(), 1) * stds[layer] ** 2  # (C, M)
        total = fisher.sum(0)
        used = total > 0
        share = fisher[:, used] / total[used] if used.any() else np.full((fisher.shape[0], 0), np.nan)
        out.append({"per_column": share.mean(1) if used.any() else np.full(fisher.shape[0], np.nan),
                    "per_feature": share, "features": int(fisher.shape[1]), "features_used": int(used.sum())})
    return out


@contextlib.contextmanager
def perturbed(model: PNN, column: int, layer: int, noise: torch.Tensor, generator: torch.Generator):
    """Gaussian noise with per-unit std `noise` (M,) added to the output of `layer` of `column` (APS)."""
    def hook(module, inputs, output):
        shape = (1, -1) + (1,) * (output.dim() - 2)
        return output + noise.view(shape).to(output.dtype) * torch.randn(output.shape, generator=generator,
                                                                       dtype=output.dtype)
    handle = model.columns[column].blocks[layer].register_forward_hook(hook)
    try:
        yield
    finally:
        handle.remove()


class Reservoir:
    """A uniform random sample of at most `size` of the observations seen (Algorithm R), with their games."""

    def __init__(self, size: int, seed: int):
        self.size, self.seen, self.rng = int(size), 0, np.random.default_rng([seed, 13])
        self.obs: list[np.ndarray] = []
        self.games: list[int] = []

    def __call__(self, game_ids, obs, features, acting, scores) -> None:
        for g, o in zip(game_ids, obs):
            if len(self.obs) < self.size:
                self.obs.append(o.copy()), self.games.append(int(g))
            else:
                j = int(self.rng.integers(self.seen + 1))
                if j < self.size:
                    self.obs[j], self.games[j] = o.copy(), int(g)
            self.seen += 1


def percentile_ci(values: np.ndarray) -> list:
    """95% percentile interval over the first axis of bootstrap values (NaN resamples left out)."""
    values = np.asarray(values, float)
    ok = values[np.isfinite(values)]
    return [float(np.percentile(ok, 2.5)), float(np.percentile(ok, 97.5))] if len(ok) > 1 else [None, None]


def transfer_study(agent: Agent, args: Args) -> dict:
    """AFS and APS of a K-column checkpoint's last column in its own context (its start buffer's states, or
    game starts): clean games (their states give the AFS), then the same games with noise in one layer of one
    column at a time."""
    t0 = time.perf_counter()
    model, last = agent.model, agent.num_columns - 1
    env = (agent.env_id, agent.env_kwargs)
    buffer = MementoBuffer.load(agent.start_buffer) if agent.start_buffer else None

    def play(observer=None):
        return play_games(model, env, args.transfer_games, args.seed + 200, buffer,
                          FixedColumn(last, args.num_envs), epsilon=args.epsilon, parallel=args.num_envs,
                          observe=observer)

    states = Reservoir(args.fisher_states, args.seed)
    clean = play(states)
    clean_scores = np.asarray([g.score for g in clean])
    order = np.argsort(states.games, kind="stable")  # by game: the AFS batches then hold few games each
    obs, games = np.stack(states.obs)[order], np.asarray(states.games)[order]
    sums = fisher_sums(model, obs, games, args.transfer_games)
    t_fisher = time.perf_counter() - t0
    stds = unit_stds(sums)
    names = layer_names(model)
    n, num_columns = args.transfer_games, agent.num_columns
    resamples = np.random.default_rng([args.seed, 17]).integers(n, size=(args.bootstrap_resamples, n))
    table = afs(sums)
    boot_afs = np.asarray([[t["per_column"] for t in afs(sums, idx)] for idx in resamples])  # (R, L, C)
    clean_return = float(np.mean([g.score - g.start_score for g in clean]))  # what the column adds
    rows = []
    for i, name in enumerate(names):
        for c in range(num_columns):
            value = table[i]["per_column"][c]
            row = {"layer": name, "column": c + 1, "afs": None if np.isnan(value) else float(value),
                   "afs_ci": percentile_ci(boot_afs[:, i, c]), "features": table[i]["features"],
                   "features_with_fisher": table[i]["features_used"], "aps": []}
            for sigma in args.aps_noise_std:
                noise = torch.as_tensor(sigma * stds[i][c], dtype=torch.float32)
                generator = torch.Generator().manual_seed(args.seed * 1000 + 10 * c + i)
                with perturbed(model, c, i, noise, generator):
                    noisy = np.asarray([g.score for g in play()])
                drop = clean_scores - noisy  # paired: the same games, seeds and start states
                row["aps"].append({"noise_std": sigma, "drop": float(drop.mean()),
                                   "ci": percentile_ci(drop[resamples].mean(1)),
                                   "relative_to_return": float(drop.mean() / clean_return) if clean_return else None,
                                   "perturbed_score": estimate(noisy, args.bootstrap_resamples, args.seed)})
            rows.append(row)
        shown = rows[-num_columns:]
        print(f"{agent.run}: {name} AFS " + " / ".join("—" if x["afs"] is None else f"{x['afs']:.2f}" for x in shown)
              + " | APS " + " / ".join(",".join(f"{a['drop']:+.2f}" for a in x["aps"]) for x in shown), flush=True)
    return {"run": agent.run, "mode": agent.mode, "checkpoint": str(agent.checkpoint),
            "checkpoint_sha256": agent.sha256, "num_columns": num_columns,
            "start_states": str(agent.start_buffer) if agent.start_buffer else "game starts", "games": n,
            "states": int(len(obs)), "states_visited": int(states.seen),
            "clean_score": estimate(clean_scores, args.bootstrap_resamples, args.seed),
            "clean_return": clean_return, "aps_noise_std": list(args.aps_noise_std), "layers": names, "rows": rows,
            "wall_s": {"clean_games_and_fisher": t_fisher, "total": time.perf_counter() - t0}}


def read_alphas(metrics: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every adapter's alpha over training: {metric name: (global_step, value)} from a run's metrics.jsonl."""
    series: dict[str, list] = {}
    if not metrics.is_file():
        return {}
    for line in metrics.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue  # a torn last line of a running trainer
        for key, value in record.items():
            if key.startswith("pnn/alpha/"):
                series.setdefault(key, []).append((record["global_step"], value))
    return {k: (np.asarray([s for s, _ in v]), np.asarray([a for _, a in v])) for k, v in series.items()}


def alpha_label(key: str, names: list[str]) -> str:
    """'pnn/alpha/blocks.1/from_column_1' -> 'conv2 <- column 1' (the adapter of layer 2 reading column 1)."""
    part, source = key[len("pnn/alpha/"):].rsplit("/", 1)
    layer = names[int(part.split(".")[1])] if part.startswith("blocks.") else part.replace("_", " ")
    return f"{layer} <- column {source.rsplit('_', 1)[1]}"


def plot_transfer(path: Path, results: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 2, figsize=(11, 3.4 * len(results)), squeeze=False)
    colours = plt.get_cmap("tab10")
    for row, res in zip(axes, results):
        names, k = res["layers"], res["num_columns"]
        x = np.arange(len(names))
        bottom = np.zeros(len(names))
        for c in range(k):
            vals = np.asarray([next(r["afs"] for r in res["rows"] if r["layer"] == n and r["column"] == c + 1) or 0.0
                               for n in names])
            row[0].bar(x, vals, 0.6, bottom=bottom, color=colours(c), label=f"column {c + 1}")
            bottom += vals
        row[0].set_xticks(x, names), row[0].set_ylim(0, 1), row[0].set_ylabel("AFS (share per layer)")
        row[0].set_title(f"{res['run']}: AFS, {res['states']:,} states of {res['games']} games", fontsize=9)
        row[0].legend(fontsize=7)
        sigmas = res["aps_noise_std"]
        width = 0.8 / (k * len(sigmas))
        for c in range(k):
            rs = [next(r for r in res["rows"] if r["layer"] == n and r["column"] == c + 1) for n in names]
            for j, sigma in enumerate(sigmas):
                aps = [r["aps"][j] for r in rs]
                vals = np.asarray([a["drop"] for a in aps])
                err = np.asarray([[v - (a["ci"][0] if a["ci"][0] is not None else v),
                                   (a["ci"][1] if a["ci"][1] is not None else v) - v] for v, a in zip(vals, aps)]).T
                slot = c * len(sigmas) + j
                row[1].bar(x + (slot - (k * len(sigmas) - 1) / 2) * width, vals, width, yerr=err, capsize=2,
                           color=colours(c), alpha=0.45 + 0.55 * (j + 1) / len(sigmas),
                           label=f"column {c + 1}, noise {sigma:g} std")
        row[1].axhline(0, color="k", lw=0.6)
        row[1].axhline(res["clean_return"], color="grey", lw=0.8, ls="--")
        row[1].set_xticks(x, names), row[1].set_ylabel("APS: drop of the game score")
        row[1].set_title(f"APS: {res['games']} games per bar; dashed: the clean return {res['clean_return']:.2f} "
                         f"(score {res['clean_score']['mean']:.2f})", fontsize=9)
        row[1].legend(fontsize=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def plot_alphas(path: Path, agents: list[Agent], title: str) -> list[dict]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = [(a, read_alphas(a.run_dir / "metrics.jsonl")) for a in agents]
    fig, axes = plt.subplots(1, len(series), figsize=(5.5 * len(series), 3.8), squeeze=False)
    summary = []
    for ax, (agent, alphas) in zip(axes[0], series):
        names = layer_names(agent.model)
        for key, (steps, values) in sorted(alphas.items()):
            ax.plot(steps, values, lw=1, label=alpha_label(key, names))
            summary.append({"run": agent.run, "adapter": alpha_label(key, names), "first": float(values[0]),
                            "last": float(values[-1]), "max_abs": float(np.abs(values).max()),
                            "updates": int(len(values))})
        ax.set_title(f"{agent.run}" + ("" if alphas else " (no alpha records in metrics.jsonl)"), fontsize=9)
        ax.set_xlabel("agent steps"), ax.set_ylabel("alpha")
        if alphas:
            ax.legend(fontsize=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    return summary


# ----- analysis.md ---------------------------------------------------------------------------------------------------
def git_head() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def pipeline_provenance(paths: tuple[str, ...]) -> list[str]:
    lines = []
    for p in map(Path, paths):
        record = p / "pipeline.json"
        if not record.is_file():
            continue
        data = json.loads(record.read_text())
        stages = data.get("stages", {})
        stage_s = sum(s.get("wall_s") or 0 for s in stages.values())
        lines.append(f"- pipeline `{p}`: {len(stages)} stages, {stage_s:.0f} s "
                     f"of stage time, created {data.get('created_at')}, last updated {data.get('updated_at')}")
        for name, s in stages.items():
            lines.append(f"  - `{name}` ({s.get('status')}, {s.get('wall_s') or 0:.0f} s): `{s.get('command')}`")
    return lines


def fmt_acc(entry: dict) -> str:
    return fmt_ci(entry.get("balanced_accuracy"), entry.get("ci"))


def observations_md(o: dict) -> list[str]:
    k = len(o["accuracy"]["a"]["columns"])
    lines = ["## Can the contexts be told apart from the observation? (Sec. 4.2.3, Fig. 4.5-4.6)", "",
             f"Run `{o['run']}` (`{Path(o['checkpoint']).name}`, sha256 {o['checkpoint_sha256'][:12]}). Classes: "
             + "; ".join(f"{c['name']}: {c['n']} observations drawn from {c['pool']:,} "
                         f"({c['pool_games']:,} {'states' if c['name'] == 'Memento buffer' else 'games'})"
                         for c in o["classes"])
             + f". Play is epsilon-greedy {o['epsilon']:g}, at most {o['max_steps_per_game']:,} steps of a game in "
               f"a pool.", ""]
    for method in o["embedding_settings"]:
        lines.append(f"![{method}](embedding_{method}.png)")
    if o["map_regions"] is not None:
        lines += ["", "![samples from regions of the map](samples.png)"]
    lines += ["", "Held-out balanced accuracy of a linear classifier (logistic regression on standardised inputs; "
                  "folds of whole games, a buffer state being its own game), 95% bootstrap CI over games; chance is "
                  "0.50:", "",
              "| pairing | n per class (games) | raw observations | shuffled-label control | "
              + " | ".join(f"column {c + 1} features" for c in range(k)) + " |",
              "|---|---|---|---|" + "---|" * k]
    for key, acc in o["accuracy"].items():
        lines.append(f"| ({key}) {acc['pairing']} | {acc['n'][0]} ({acc['groups'][0]}), {acc['n'][1]} "
                     f"({acc['groups'][1]}) | {fmt_acc(acc['raw'])} | {fmt_acc(acc['raw_shuffled_control'])} | "
                     + " | ".join(fmt_acc(c) for c in acc["columns"]) + " |")
    controls = [c["balanced_accuracy"] for acc in o["accuracy"].values()
                for c in [acc["raw_shuffled_control"], *acc["columns_shuffled_control"]]
                if c["balanced_accuracy"] is not None]
    if controls:
        lines += ["", f"The shuffled-label controls (raw and every column's features) lie between "
                      f"{min(controls):.2f} and {max(controls):.2f}."]
    sel = o.get("selector")
    if sel:
        lines += ["", "### The probe and the learned selector over whole games", "",
                  f"A probe trained on the sample of (b) (as column_selector.py trains the learned selector: one "
                  f"linear layer on all columns' features; {sel['probe_training_samples'][0]} + "
                  f"{sel['probe_training_samples'][1]} observations), read at every step of {sel['games']} whole "
                  f"games from the real start per selector (the same game seeds for both). Boundary: game score "
                  f"{sel['boundary_game_score']:g} (quantile {sel['switch_quantile']:g} of buffer 1's states); the "
                  f"learned selector acts after the probe names another column {sel['switch_patience']} steps in a "
                  f"row. 95% CIs over games.", "",
                  "| acting selector | mean game score | column 2's share of steps | steps past the boundary | "
                  "probe vs boundary (balanced accuracy) |", "|---|---|---|---|---|"]
        for name in ("score_selector", "learned_selector"):
            d = sel[name]
            probe = d["probe_vs_boundary_balanced_accuracy"]
            lines.append(f"| {name.replace('_', ' ')} | {fmt_ci(d['score']['mean'], d['score']['ci'])} (n="
                         f"{d['score']['n']}) | {fmt_ci(d['column2_share']['mean'], d['column2_share']['ci'])} | "
                         f"{d['steps_after_boundary_share']:.2f} | "
                         f"{fmt_ci(probe['value'], probe['ci'])} |")
        lines += ["", "How often the probe names column 2, by side of the boundary and playing column (steps):", "",
                  "| acting selector | before, column 1 plays | before, column 2 plays | after, column 1 plays | "
                  "after, column 2 plays |", "|---|---|---|---|---|"]
        for name in ("score_selector", "learned_selector"):
            cells = sel[name]["probe"]
            lines.append(f"| {name.replace('_', ' ')} | " + " | ".join(
                f"{fmt_ci(cells[k]['probe_says_column2'], cells[k]['ci'])} ({cells[k]['steps']:,})"
                for k in ("before_boundary_column1_playing", "before_boundary_column2_playing",
                          "after_boundary_column1_playing", "after_boundary_column2_playing")) + " |")
    return lines


def reading_observations(o: dict) -> list[str]:
    acc, out = o["accuracy"], []
    raw = {k: v["raw"]["balanced_accuracy"] for k, v in acc.items()}
    controls = [c["balanced_accuracy"] for v in acc.values() for c in [v["raw_shuffled_control"],
                                                                        *v["columns_shuffled_control"]]
                if c["balanced_accuracy"] is not None]
    if None not in raw.values():
        out.append(f"A linear classifier on the raw observations tells (a) {acc['a']['pairing']} apart with held-out "
                   f"balanced accuracy {raw['a']:.2f}, (b) {acc['b']['pairing']} {raw['b']:.2f} and (c) "
                   f"{acc['c']['pairing']} {raw['c']:.2f} (chance 0.50; the shuffled-label controls "
                   f"{min(controls):.2f}-{max(controls):.2f}), so the classes the maps colour are "
                   + ("linearly separable from the observation alone, as the thesis found for Asterix"
                      if min(raw.values()) >= 0.9 else "separable in part: the maps' overlap is real")
                   + ". On the columns' features: " + "; ".join(
                       f"({k}) " + ", ".join(f"column {c + 1} {x['balanced_accuracy']:.2f}"
                                             for c, x in enumerate(v["columns"]) if x["balanced_accuracy"] is not None)
                       for k, v in acc.items()) + ".")
    sel = o.get("selector")
    if sel:
        score, learned = sel["score_selector"], sel["learned_selector"]
        p_col2 = score["probe"]["after_boundary_column2_playing"]["probe_says_column2"]
        p_col1 = [d["probe"]["after_boundary_column1_playing"] for d in (learned, score)]
        p_col1 = max(p_col1, key=lambda c: c["steps"])  # the games where column 1 played past the boundary most
        before = score["probe"]["before_boundary_column1_playing"]["probe_says_column2"]
        if p_col2 is not None and p_col1["probe_says_column2"] is not None and before is not None:
            reads = ("its output follows which column is playing more than the side of the boundary"
                     if p_col2 - p_col1["probe_says_column2"] > 0.3 else
                     "it reads the side of the boundary whichever column plays")
            out.append(f"Over whole games from the real start, the probe trained on sample (b) names column 2 in "
                       f"{before:.0%} of the steps before the score boundary, and after it in {p_col2:.0%} of the "
                       f"steps while column 2 plays but {p_col1['probe_says_column2']:.0%} while column 1 plays "
                       f"({p_col1['steps']:,} steps): {reads}. The sample's two classes are each column's own play "
                       f"in its own context, so a held-out accuracy on them does not say how the probe labels the "
                       f"states of a whole game.")
        out.append(f"Acting, the learned selector gives column 2 {learned['column2_share']['mean']:.0%} of the steps "
                   f"(the score selector {score['column2_share']['mean']:.0%}) and scores "
                   f"{fmt_ci(learned['score']['mean'], learned['score']['ci'])} against "
                   f"{fmt_ci(score['score']['mean'], score['score']['ci'])} with the score selector "
                   f"({learned['score']['n']} games each).")
    return out


def transfer_md(t: dict, args: Args) -> list[str]:
    lines = ["## Does the new column use transfer? (Sec. 5.2; Rusu et al. 2016, Sec. 3)", "",
             "![AFS and APS](transfer.png)", "", "![alphas over training](alphas.png)", "",
             f"AFS: each column's share of the Fisher information of the last column's policy with respect to the "
             f"normalised activations of a layer (mean over the layer's features that have any; 1 = the policy "
             f"reads only this column there). APS: the drop of the mean game score when Gaussian noise of "
             f"{' or '.join(f'{x:g}' for x in t['aps_noise_std'])} times each unit's std is added to that layer of "
             f"that column, on the same games (same seeds and start states); relative to the clean games' mean return "
             f"(what the column adds to its start states). States and games: the last column's own start states, "
             f"epsilon {args.epsilon:g}; 95% bootstrap CIs over games."
             + (" MinAtar's conv2 is the fully connected layer (128 units, written as an 8x8 conv, pnn.py)."
                if t["env_id"].startswith("MinAtar/") else ""), ""]
    for res in t["checkpoints"]:
        sigmas = res["aps_noise_std"]
        lines += [f"**{res['run']}** ({res['mode']}, {res['num_columns']} columns, `{Path(res['checkpoint']).name}`,"
                  f" sha256 {res['checkpoint_sha256'][:12]}; start states: {res['start_states']}; {res['games']} "
                  f"games, {res['states']:,} states for the AFS; clean score "
                  f"{fmt_ci(res['clean_score']['mean'], res['clean_score']['ci'])}, clean return "
                  f"{res['clean_return']:.2f}):", "",
                  "| layer | column | AFS [95% CI] | features with Fisher info | "
                  + " | ".join(f"APS, noise {x:g} std: drop [95% CI] (of the return)" for x in sigmas) + " |",
                  "|---|---|---|---|" + "---|" * len(sigmas)]
        for r in res["rows"]:
            aps = [f"{fmt_ci(a['drop'], a['ci'])} "
                   f"({'—' if a['relative_to_return'] is None else format(a['relative_to_return'], '+.0%')})"
                   for a in r["aps"]]
            lines.append(f"| {r['layer']} | {r['column']} | {fmt_ci(r['afs'], r['afs_ci'], 3)} | "
                         f"{r['features_with_fisher']}/{r['features']} | " + " | ".join(aps) + " |")
        lines.append("")
    if t["alphas"]:
        lines += ["Adapters' alpha (first and last logged value, largest |alpha|):", "",
                  "| run | adapter | first | last | max abs |", "|---|---|---|---|---|"]
        lines += [f"| {a['run']} | {a['adapter']} | {a['first']:.4f} | {a['last']:.4f} | {a['max_abs']:.4f} |"
                  for a in t["alphas"]]
        lines.append("")
    return lines


def reading_transfer(t: dict, args: Args) -> list[str]:
    out = []
    for res in t["checkpoints"]:
        k = res["num_columns"]
        old = [r for r in res["rows"] if r["column"] < k and r["afs"] is not None]
        if old:
            shares = ", ".join(f"{r['layer']} {r['afs']:.2f}" for r in old)
            out.append(f"{res['run']}: the earlier column(s) hold this share of the policy's Fisher information per "
                       f"layer: {shares} (the rest is the new column's own).")
        sigma, j = max((x, j) for j, x in enumerate(res["aps_noise_std"]))
        hurt = [(r, r["aps"][j]) for r in res["rows"] if r["aps"][j]["ci"][0] is not None and r["aps"][j]["ci"][0] > 0]
        if hurt:
            out.append(f"Noise of {sigma:g} std costs a measurable part of the return ({res['clean_return']:.2f} over "
                       f"the start states) only in " + ", ".join(
                           f"column {r['column']} {r['layer']} ({a['drop']:.2f}"
                           + ("" if a["relative_to_return"] is None else f", {a['relative_to_return']:.0%}") + ")"
                           for r, a in hurt) + "; in every other (column, layer) its 95% CI includes no drop.")
        else:
            out.append(f"Noise of {sigma:g} std in any one (column, layer) costs no measurable part of the return "
                       f"({res['clean_return']:.2f}): every APS CI includes 0.")
        leaned_on = [r for r in res["rows"] if r["column"] < k and r["afs"] is not None and r["afs"] >= 0.2
                     and not (r["aps"][j]["ci"][0] is not None and r["aps"][j]["ci"][0] > 0)]
        if leaned_on:
            out.append("The two measures disagree for " + ", ".join(
                f"column {r['column']} {r['layer']} (AFS {r['afs']:.2f}, no measurable APS)" for r in leaned_on)
                + ": the policy's log-probabilities are locally sensitive to it, but noise there costs no "
                  "measurable score.")
        alphas = [a for a in t["alphas"] if a["run"] == res["run"]]
        if alphas:
            out.append(f"{res['run']}'s adapter alphas went from " + ", ".join(
                f"{a['first']:.3f} to {a['last']:.3f} ({a['adapter']})" for a in alphas)
                + f" over {alphas[0]['updates']} updates.")
        unused = [r for r in res["rows"] if r["afs"] is not None and r["afs"] < args.prune_afs_below
                  and all(a["ci"][0] is not None and a["ci"][0] <= 0 <= a["ci"][1] for a in r["aps"])]
        if unused:
            out.append("Unused by this measure (AFS below " f"{args.prune_afs_below:g} and every APS CI including 0), "
                       "so candidates for pruning: " + ", ".join(f"column {r['column']} {r['layer']}" for r in unused)
                       + ".")
        else:
            out.append(f"No (column, layer) of {res['run']} is unused by this measure (AFS below "
                       f"{args.prune_afs_below:g} with every APS CI including 0).")
    return out


def write_md(path: Path, args: Args, obs: dict | None, transfer: dict | None, wall_s: float, game: str,
             command: str) -> None:
    lines = [f"# Observation space and transfer: {game}", ""]
    if args.note:
        lines += [args.note, ""]
    lines += ["## Reading", ""]
    lines += [f"- {s}" for s in (reading_observations(obs) if obs else []) + (reading_transfer(transfer, args)
                                                                          if transfer else [])]
    lines += [""]
    if obs:
        lines += observations_md(obs) + [""]
    if transfer:
        lines += transfer_md(transfer, args)
    lines += ["## How this was made", "",
              f"- `{command}` at git HEAD {git_head()}, "
              f"{datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}"
              f", {wall_s:.0f} s wall time ({os.cpu_count()} CPUs, --threads {args.threads}).",
              *pipeline_provenance(args.paths), ""]
    atomic_write(path, lambda f: f.write("\n".join(lines).encode()))


def write_json(path: Path, data: dict) -> None:
    def default(x):
        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
        raise TypeError(type(x).__name__)
    atomic_write(path, lambda f: f.write((json.dumps(data, indent=1, default=default) + "\n").encode()))


# ----- the command ---------------------------------------------------------------------------------------------------
def check_args(args: Args) -> None:
    for flag, value, low in (("--pool-size", args.pool_size, 1), ("--samples-per-class", args.samples_per_class, 2),
                             ("--num-envs", args.num_envs, 1), ("--transfer-games", args.transfer_games, 2),
                             ("--classifier-folds", args.classifier_folds, 2), ("--regions", args.regions, 1),
                             ("--tsne-iterations", args.tsne_iterations, 250), ("--umap-epochs", args.umap_epochs, 1),
                             ("--fisher-states", args.fisher_states, 1), ("--bootstrap-resamples",
                                                                          args.bootstrap_resamples, 1)):
        if value < low:
            raise AnalysisError(f"{flag} {value}: expected >= {low}")
    if not args.aps_noise_std or min(args.aps_noise_std) < 0:
        raise AnalysisError(f"--aps-noise-std {' '.join(map(str, args.aps_noise_std))}: expected one or more "
                            f"values >= 0")
    if not 0 <= args.epsilon <= 1:
        raise AnalysisError(f"--epsilon {args.epsilon}: expected a probability in [0, 1]")


def run(args: Args, command: str | None = None) -> dict:
    """The whole analysis; `command` is the command line recorded in analysis.md."""
    t0 = time.perf_counter()
    check_args(args)
    if "observations" in args.parts:
        require("sklearn", "scikit-learn", "the classifier and t-SNE")
        if "umap" in args.embeddings:
            require("umap", "umap-learn", "the UMAP maps (or pass --embeddings tsne)")
        import sklearn.cluster, sklearn.linear_model, sklearn.manifold  # noqa: E401, F401  (their pools load now)
    torch_threads = torch.get_num_threads()
    with contextlib.ExitStack() as stack:
        if args.threads > 0:
            torch.set_num_threads(args.threads)
            stack.callback(torch.set_num_threads, torch_threads)
            with contextlib.suppress(ImportError):  # scikit-learn's dependency; without it no pool to limit
                from threadpoolctl import threadpool_limits

                # the pools loaded so far: numpy's, scipy's, scikit-learn's OpenMP; restored on the way out
                stack.enter_context(threadpool_limits(args.threads))
        return analyse(args, command, t0)


def analyse(args: Args, command: str | None, t0: float) -> dict:
    agents, out = find_agents(args)
    out.mkdir(parents=True, exist_ok=True)
    game = game_name(agents[0].env_id)
    print(f"analysing {len(agents)} checkpoint(s) of {game}: {', '.join(a.run for a in agents)} -> {out}", flush=True)
    written, obs, transfer = [], None, None
    if "observations" in args.parts:
        candidates = [a for a in agents if a.mode == "memento_pnn" and len(a.context_buffers) == a.num_columns - 1]
        if args.embedding_run is not None:
            candidates = [a for a in candidates if a.run == args.embedding_run]
            if not candidates:
                raise AnalysisError(f"--embedding-run {args.embedding_run}: no Memento-PNN run of that name with "
                                    f"its buffers found (runs: {', '.join(a.run for a in agents)})")
        if not candidates:
            raise AnalysisError("no Memento-PNN run whose lineage's buffers were found: the observation study needs "
                                "one (or pass --parts transfer)")
        chosen = min(candidates, key=lambda a: (a.num_columns, a.selection_rank, a.run))
        obs = observation_study(chosen, args, out)
        write_json(out / "observations.json", {"format": FORMAT, **obs})
        written += [f"embedding_{m}.png" for m in args.embeddings] + ["samples.png", "observations.json"]
    if "transfer" in args.parts:
        results = []
        for agent in agents:
            results.append(transfer_study(agent, args))
        alphas = plot_alphas(out / "alphas.png", agents, f"{game}: adapter alphas over training (metrics.jsonl)")
        transfer = {"format": FORMAT, "env_id": agents[0].env_id, "aps_noise_std": list(args.aps_noise_std),
                    "epsilon": args.epsilon, "bootstrap_resamples": args.bootstrap_resamples,
                    "checkpoints": results, "alphas": alphas}
        plot_transfer(out / "transfer.png", results, f"{game}: AFS and APS of the last column's policy "
                                                     f"(Rusu et al. 2016, Sec. 3)")
        write_json(out / "transfer.json", transfer)
        written += ["transfer.png", "alphas.png", "transfer.json"]
    wall = time.perf_counter() - t0
    write_md(out / "analysis.md", args, obs, transfer, wall, game, command or f"analyze.run({args})")
    written.append("analysis.md")
    print(f"done in {wall:.0f} s -> {out}: {', '.join(written)}", flush=True)
    return {"out": out, "written": written, "observations": obs, "transfer": transfer, "wall_s": wall}


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])
    try:
        given = list(sys.argv[1:] if argv is None else argv)
        for i, a in enumerate(given[:-1]):  # the note is printed above; the command line names it only
            if a == "--note":
                given[i + 1] = "<the note above>"
        run(args, "python analyze.py " + shlex.join(given))
    except (AnalysisError, CheckpointError, cs.SelectorError, ValueError, OSError) as e:
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
