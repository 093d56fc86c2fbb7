"""evaluation/column_selector.py — which PNN column acts, step by step, when a Memento-PNN agent plays a whole game.

Thesis Sec. 5.2: "a task discrimination method is needed in order to know, at what time / environment state which
column of the PNN model must be active"; Sec. 4.2.3 and App. D suggest that a linear learner could separate the
contexts. Besides the evaluator's default of one fixed column (`--policy column --column K`), two selectors, each
used per step by evaluate_memento_buffer.py (`--policy score|learned`):

- `ScoreSelector`: start with column 1; move to column k+1 once the game score reaches the boundary of context k,
  a quantile (`--switch-quantile`, default the median) of the game scores of buffer k's states, the states column
  k+1 was trained from; never switch back within a game.
- `LearnedSelector`: a linear probe on the columns' features (the input of every column's heads, concatenated;
  all columns are frozen at evaluation) that predicts the context; the acting column changes only after the probe
  has named the same other column for `--switch-patience` consecutive steps (hysteresis, so it does not flap).

The probe is trained by this file's own command, from observations of each column's own context: column 1 playing
from game starts, column k playing from states of buffer k-1 (the buffer it was trained on):

    python -m evaluation.column_selector --checkpoint runs/c3/best.pt --buffers runs/c1/buffer.npz runs/c2/buffer.npz \
        --output runs/c3/selector.pt

It writes the probe with its provenance (checkpoint and buffers by sha256) and prints its held-out accuracy (on
whole held-out episodes) beside a shuffled-label control trained the same way.
"""

from __future__ import annotations

import datetime
import os
import sys
from dataclasses import dataclass
from pathlib import Path

if not __package__:  # run by path (as pipeline.py's stage commands do): import the project from its root
    sys.path[0] = str(Path(__file__).resolve().parents[1])

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # waiting OpenMP threads sleep, not spin: shared cores (issue 40)

import numpy as np
import torch
import tyro

from cli.sections import check_numbers
from games.game_backends import env_info_for, make_vector_env
from memento_env import MementoBuffer, atomic_write, sha256_file
from pnn import PNN, load_checkpoint

SELECTOR_FORMAT = "memento-pnn column selector v1"


class SelectorError(ValueError):
    """A selector file or its inputs do not fit the checkpoint (one line naming the file)."""


# ----- the selectors: per env slot, which column acts -----------------------------------------------------------
class ScoreSelector:
    """Column k+1 once the game score reaches context k's boundary; never back within a game."""

    def __init__(self, boundaries: list[float], num_slots: int):
        self.boundaries = np.asarray(boundaries, np.float64)  # boundary of context k = entry k-1, increasing
        self.active = np.zeros(num_slots, np.int64)

    def begin(self, slots) -> None:
        self.active[slots] = 0  # every whole game starts in context 1

    def choose(self, features, game_scores: np.ndarray, active_slots: np.ndarray) -> np.ndarray:
        reached = (game_scores[:, None] >= self.boundaries[None, :]).sum(1)  # contexts whose boundary is passed
        self.active = np.where(active_slots, np.maximum(self.active, reached), self.active)  # never back
        return self.active


class LearnedSelector:
    """A linear probe on the concatenated features of all columns, with `patience` steps of hysteresis."""

    def __init__(self, probe: dict, patience: int, num_slots: int):
        self.weight, self.bias = probe["weight"].float(), probe["bias"].float()
        self.mean, self.std = probe["mean"].float(), probe["std"].float()
        self.patience = max(1, int(patience))
        self.active = np.zeros(num_slots, np.int64)
        self.candidate = np.zeros(num_slots, np.int64)
        self.count = np.zeros(num_slots, np.int64)

    def begin(self, slots) -> None:
        self.active[slots] = self.candidate[slots] = self.count[slots] = 0

    def predict(self, features: torch.Tensor) -> np.ndarray:
        x = (features.float().cpu() - self.mean) / self.std
        return (x @ self.weight.T + self.bias).argmax(1).numpy()

    def choose(self, features: torch.Tensor, game_scores, active_slots: np.ndarray) -> np.ndarray:
        predicted = self.predict(features)
        same = predicted == self.candidate
        self.count = np.where(same, self.count + 1, 1)
        self.candidate = predicted
        switch = active_slots & (self.candidate != self.active) & (self.count >= self.patience)
        self.active = np.where(switch, self.candidate, self.active)
        return self.active


# ----- boundaries and probe files -------------------------------------------------------------------------------
def lineage_buffers(ckpt: dict) -> list[dict]:
    """The buffers the columns 2..K of a checkpoint trained on, oldest first: [{"path", "sha256"}] from the
    memento_pnn stages of its lineage (newest stage = last column)."""
    stages, lineage = [], ckpt.get("lineage")
    while isinstance(lineage, dict):
        if lineage.get("mode") in ("memento_pnn", "random_column_pnn", "stacked"):  # stacked: pnn.stack_checkpoints
            stages.append({"path": lineage.get("memento_buffer"), "sha256": lineage.get("memento_buffer_sha256")})
        lineage = lineage.get("parent_lineage")
    return stages[::-1]


def resolve_context_buffers(ckpt_path: str | Path, ckpt: dict, given: list[str]) -> list[str]:
    """Buffers 1..K-1 for a K-column checkpoint: the given ones (checked against the lineage's sha256) or the
    lineage's own paths (relative paths tried against the working directory and the checkpoint's run folders)."""
    arch = ckpt["model"]["architecture"]
    # the acting columns: one that only feeds laterals (random_column_pnn's agent) has no context of its own
    num_columns = len(arch.get("acting_columns") or range(int(arch["num_columns"])))
    expected = lineage_buffers(ckpt)
    if len(expected) != num_columns - 1:
        raise SelectorError(f"{ckpt_path}: field 'lineage' names {len(expected)} Memento-PNN buffer(s), expected "
                            f"{num_columns - 1} (one per column after the first)")
    if given:
        if len(given) != num_columns - 1:
            raise SelectorError(f"--context-buffers: {len(given)} file(s), expected {num_columns - 1} (buffers 1.."
                                f"{num_columns - 1} of {ckpt_path})")
        for k, (path, want) in enumerate(zip(given, expected), start=1):
            if not Path(path).is_file():
                raise SelectorError(f"{path}: file not found (expected buffer {k} of {ckpt_path})")
            if want["sha256"] and sha256_file(path) != want["sha256"]:
                raise SelectorError(f"{path}: sha256 differs from buffer {k} in the lineage of {ckpt_path}")
        return list(given)
    found = []
    for k, want in enumerate(expected, start=1):
        candidates = [Path(want["path"] or "")]
        for parent in Path(ckpt_path).resolve().parents[:3]:  # a pipeline runs the trainer in its own folder
            candidates.append(parent / (want["path"] or ""))
        hit = next((c for c in candidates if want["path"] and c.is_file() and sha256_file(c) == want["sha256"]),
                   None)
        if hit is None:
            raise SelectorError(f"{ckpt_path}: buffer {k} of its lineage ({want['path']}) not found; pass the "
                                f"buffers as --context-buffers")
        found.append(str(hit))
    return found


def score_boundaries(buffers: list[str], quantile: float) -> list[float]:
    """Context k ends where the game score reaches the `quantile` of buffer k's states' game scores."""
    bounds = [float(np.quantile(MementoBuffer.load(b).game_scores, quantile)) for b in buffers]
    return list(np.maximum.accumulate(bounds)) if bounds else []


def collection_seed(seed: int, context: int) -> int:
    """The env seed of the games the probe collects context `context` (0-based) from."""
    return int(seed) + 1000 * int(context)


def collection_seeds(provenance: dict) -> set[int]:
    """Every seed a probe file's training games came from (files before this field: seed + 1000 k, k < K)."""
    if "collection_seeds" in provenance:
        return {int(s) for s in provenance["collection_seeds"]}
    return {collection_seed(provenance["seed"], k) for k in range(len(provenance.get("buffers", [])) + 1)}


def load_probe(path: str | Path, checkpoint_sha256: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise SelectorError(f"{path}: selector file not found (train one with python -m evaluation.column_selector)")
    try:
        probe = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for foreign files
        raise SelectorError(f"{path}: not a readable selector file ({type(e).__name__})") from None
    if not isinstance(probe, dict) or probe.get("format") != SELECTOR_FORMAT:
        raise SelectorError(f"{path}: field 'format' is {probe.get('format') if isinstance(probe, dict) else None!r}"
                            f", expected {SELECTOR_FORMAT!r}")
    if probe["provenance"]["checkpoint_sha256"] != checkpoint_sha256:
        raise SelectorError(f"{path}: field 'provenance.checkpoint_sha256' names another checkpoint "
                            f"({probe['provenance']['checkpoint']}), expected the evaluated one")
    return probe


# ----- training the probe ---------------------------------------------------------------------------------------
@dataclass
class Args:
    checkpoint: str
    """K-column checkpoint (.pt) whose contexts the probe separates"""
    output: str
    """where to write the selector (.pt)"""
    buffers: tuple[str, ...] = ()
    """buffers 1..K-1 (column k+1 plays from buffer k's states); default: the checkpoint's lineage"""
    episodes_per_context: int = 32
    """episodes played per context to collect observations"""
    max_steps_per_episode: int = 1000
    """agent steps kept per episode (a long game would otherwise dominate its context's samples)"""
    num_envs: int = 16
    """games played in parallel while collecting"""
    epsilon: float = 0.001
    """epsilon-greedy of the playing columns (as in stage 2)"""
    held_out_fraction: float = 0.25
    """share of each context's episodes held out to measure the accuracy"""
    max_episode_frames: int = 108_000
    """frame cap of the collecting episodes (counted from each start state)"""
    seed: int = 1
    """seed of the games, the exploration and the probe"""
    torch_threads: int = 1
    """torch intra-op threads (0: torch's default); 1 beside other stages on a small CPU"""
    epochs: int = 200
    """full-batch Adam epochs of the probe"""


def collect(model: PNN, env_id: str, env_kwargs: dict, column: int, buffer: str | None, args: Args,
            seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Features of all columns on observations of `column` (0-based) playing `args.episodes_per_context` episodes
    from game starts (buffer None) or from the buffer's states; returns (features, episode ids)."""
    envs = make_vector_env(env_id, args.num_envs, seed, memento_buffer=buffer, **env_kwargs)
    rng = np.random.default_rng(seed)
    feats, episode_ids = [], []
    slot_episode = np.arange(args.num_envs)
    steps = np.zeros(args.num_envs, np.int64)
    next_episode, done = args.num_envs, 0
    try:
        obs, _ = envs.reset(seed=seed)
        while done < args.episodes_per_context:
            with torch.inference_mode():
                logits, _, features = model.forward_all_columns(torch.from_numpy(obs))
            keep = (steps < args.max_steps_per_episode) & (slot_episode < args.episodes_per_context)
            feats.append(torch.cat(features, 1)[torch.from_numpy(keep)].numpy())
            episode_ids.append(slot_episode[keep])
            greedy = logits[column].argmax(1).numpy()
            explore = rng.random(args.num_envs) < args.epsilon
            actions = np.where(explore, rng.integers(envs.single_action_space.n, size=args.num_envs), greedy)
            obs, _, _, _, info = envs.step(actions)
            steps += 1
            for i in np.flatnonzero(info.get("_episode", np.zeros(args.num_envs, bool))):
                done += int(slot_episode[i] < args.episodes_per_context)
                slot_episode[i], steps[i] = next_episode, 0
                next_episode += 1
    finally:
        envs.close()
    return np.concatenate(feats), np.concatenate(episode_ids)


def fit_probe(x: np.ndarray, y: np.ndarray, num_classes: int, epochs: int, seed: int) -> dict:
    """Standardised inputs, one linear layer, class-balanced cross-entropy, full-batch Adam."""
    g = torch.Generator().manual_seed(seed)
    xt, yt = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(y, dtype=torch.long)
    mean, std = xt.mean(0), xt.std(0) + 1e-6
    layer = torch.nn.Linear(x.shape[1], num_classes)
    with torch.no_grad():
        layer.weight.normal_(0.0, 0.01, generator=g)
        layer.bias.zero_()
    counts = torch.bincount(yt, minlength=num_classes).float()
    weights = counts.sum() / (num_classes * counts.clamp(min=1))  # each context counts equally
    opt = torch.optim.Adam(layer.parameters(), lr=1e-2, weight_decay=1e-4)
    xs = (xt - mean) / std
    for _ in range(epochs):
        opt.zero_grad()
        torch.nn.functional.cross_entropy(layer(xs), yt, weight=weights).backward()
        opt.step()
    return {"weight": layer.weight.detach().clone(), "bias": layer.bias.detach().clone(), "mean": mean, "std": std}


def balanced_accuracy(probe: dict, x: np.ndarray, y: np.ndarray, num_classes: int) -> float:
    selector = LearnedSelector(probe, 1, 1)
    predicted = selector.predict(torch.as_tensor(x))
    return float(np.mean([np.mean(predicted[y == k] == k) for k in range(num_classes) if (y == k).any()]))


def train_selector(args: Args) -> dict:
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    ckpt = load_checkpoint(args.checkpoint)
    model = PNN.from_checkpoint(ckpt).eval()
    num_columns = model.num_columns
    if num_columns < 2:
        raise SelectorError(f"{args.checkpoint}: has 1 column, expected >= 2 (nothing to select)")
    buffers = resolve_context_buffers(args.checkpoint, ckpt, list(args.buffers))
    env_info = ckpt["env"]
    _, backend_kwargs = env_info_for(env_info["env_id"], env_info.get("preprocessing"))  # as the checkpoint trained
    env_kwargs = {"episodic_life": False, "clip_rewards": False, "max_episode_frames": args.max_episode_frames,
                  **backend_kwargs}
    xs, ys, held = [], [], []
    rng = np.random.default_rng(args.seed)
    for k in range(num_columns):  # context k+1: column k+1 from game starts (k = 0) or from buffer k's states
        x, episodes = collect(model, env_info["env_id"], env_kwargs, k, None if k == 0 else buffers[k - 1], args,
                              collection_seed(args.seed, k))
        held_out = rng.permutation(args.episodes_per_context)[:max(1, round(args.held_out_fraction *
                                                                              args.episodes_per_context))]
        xs.append(x), ys.append(np.full(len(x), k)), held.append(np.isin(episodes, held_out))
        print(f"context {k + 1}: {len(x):,} observations from {args.episodes_per_context} episodes of column {k + 1}"
              f" ({'game starts' if k == 0 else Path(buffers[k - 1]).name})", flush=True)
    x, y, test = np.concatenate(xs), np.concatenate(ys), np.concatenate(held)
    probe = fit_probe(x[~test], y[~test], num_columns, args.epochs, args.seed)
    accuracy = balanced_accuracy(probe, x[test], y[test], num_columns)
    shuffled = fit_probe(x[~test], rng.permutation(y[~test]), num_columns, args.epochs, args.seed)
    control = balanced_accuracy(shuffled, x[test], y[test], num_columns)
    provenance = {
        "checkpoint": str(Path(args.checkpoint).resolve()), "checkpoint_sha256": sha256_file(args.checkpoint),
        "buffers": [{"path": str(Path(b).resolve()), "sha256": sha256_file(b)} for b in buffers],
        "held_out_balanced_accuracy": accuracy, "shuffled_label_control_accuracy": control,
        "chance": 1.0 / num_columns, "samples_per_context": [int((y == k).sum()) for k in range(num_columns)],
        "episodes_per_context": args.episodes_per_context, "seed": args.seed,
        "collection_seeds": [collection_seed(args.seed, k) for k in range(num_columns)],
        "created_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    payload = {"format": SELECTOR_FORMAT, "num_columns": num_columns, "feature_dim": int(x.shape[1]), **probe,
               "provenance": provenance}
    atomic_write(args.output, lambda f: torch.save(payload, f))
    print(f"held-out balanced accuracy {accuracy:.3f} (shuffled-label control {control:.3f}, chance "
          f"{1 / num_columns:.3f}) -> {args.output}")
    return provenance


if __name__ == "__main__":
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    check_numbers(args, {"episodes_per_context": (1, None, True), "max_steps_per_episode": (1, None, True),
                         "num_envs": (1, None, True), "epsilon": (0, 1, True), "held_out_fraction": (0, 0.9, False),
                         "max_episode_frames": (1, None, True), "seed": (0, None, True),
                         "torch_threads": (0, None, True), "epochs": (1, None, True)})
    try:
        train_selector(args)
    except ValueError as e:
        raise SystemExit(f"error: {' '.join(str(e).split())}")
    sys.exit(0)

