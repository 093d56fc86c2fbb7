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
from typing import Literal

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # waiting OpenMP threads sleep, not spin: shared cores (issue 40)

import numpy as np
import torch
import tyro

from cli.sections import flatten, sectioned
from evaluation import column_selector as cs
from evaluation.analysis_games import (Agent, AnalysisError, FixedColumn, bootstrap_ci, estimate, find_agents, fmt_ci,
                                       play_games, save_figure)
from evaluation.transfer_analysis import plot_alphas, plot_transfer, reading_transfer, transfer_md, transfer_study
from memento_env import MementoBuffer, atomic_write
from pnn import PNN, CheckpointError

ROOT = Path(__file__).resolve().parent
FORMAT = "memento-pnn analysis v1"
BLUE, RED = "#1f77b4", "#d62728"
METHOD_NAMES = {"umap": "UMAP", "tsne": "t-SNE"}  # Fig. 4.5: the first class of a pairing blue, the second red


@dataclass
class Args:
    paths: tyro.conf.Positional[tuple[str, ...]] = ()
    """a pipeline.py folder (with pipeline.json and runs/), or run folders of ppo_pnn_memento.py"""
    out: str | None = None
    """where to write"""
    checkpoint_file: Literal["latest.pt", "best.pt"] = "latest.pt"
    """which checkpoint of each run is analysed (latest.pt: the trained agent at the end of its run)"""
    embedding_run: str | None = None
    """the Memento-PNN run whose observations are embedded"""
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


def render(obs: np.ndarray) -> np.ndarray:
    """MinAtar's channels as coloured cells, an Atari stack's newest frame as a grey image (videos.py)."""
    from evaluation import videos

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


# --help in groups (cli/sections.py): the first field of each -> (group, title); what an unset flag does; metavars
HELP_SECTIONS = {"paths": ("inputs", "What to analyse and where to write"),
                 "seed": ("games", "The games both studies play"),
                 "pool_size": ("observations", "Sec. 4.2.3: the observation space (Fig. 4.5-4.6, classifier, "
                                               "selectors)"),
                 "transfer_games": ("transfer", "Sec. 5.2: transfer (AFS, APS, the alphas)"),
                 "bootstrap_resamples": ("report", "Statistics and analysis.md")}
HELP_UNSET = {"out": "<pipeline folder>/analysis, or <the run folders' common parent>/analysis",
              "embedding_run": "the pipeline's chosen seed of the lowest context, else the first run found",
              "paths": "none: name at least one folder"}
METAVARS = {"paths": "FOLDER [FOLDER ...]", "out": "PATH", "embedding_run": "RUN"}


def main(argv: list[str] | None = None) -> int:
    parsed = tyro.cli(sectioned(Args, HELP_SECTIONS, HELP_UNSET, METAVARS), args=argv,
                      description=__doc__.split("\n\n")[0])
    args = Args(**flatten(parsed))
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
