"""evaluation/transfer_analysis.py — analyze.py's second study (Sec. 5.2, Rusu et al. 2016 Sec. 3): does the newest
column use what the older ones learned? Per column and hidden layer the Average Fisher Sensitivity (AFS) and the
Average Perturbation Sensitivity (APS) with the last column's policy acting in its own context, the adapters' alphas
over training, and their tables (transfer.json, transfer.png, alphas.png, analysis.md's transfer part). args:
analyze.py's Args.
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from evaluation.analysis_games import Agent, FixedColumn, estimate, fmt_ci, play_games, save_figure
from memento_env import MementoBuffer
from pnn import MINATAR_CONV_LAYERS, PNN


# ----- Sec. 5.2: Average Fisher Sensitivity and Average Perturbation Sensitivity -----------------------------------
def hidden_blocks(model: PNN) -> list[list]:
    """blocks[c][i]: layer i of column c (the hidden layers whose outputs the later layers and columns read)."""
    return [list(column.blocks) for column in model.columns]


def layer_names(model: PNN) -> list[str]:
    """The hidden layers as the README and the thesis name them: conv1-conv3 (Table 4.2); MinAtar's conv1 and its
    fully connected layer fc (written as an 8x8 conv over the 8x8 map, pnn.MINATAR_CONV_LAYERS)."""
    n = len(model.columns[0].blocks)
    if model.arch["kind"] != "conv":
        return [f"fc{i + 1}" for i in range(n)]
    minatar = [list(x[:3]) for x in model.arch["conv_layers"]] == [list(x[:3]) for x in MINATAR_CONV_LAYERS]
    return ["fc" if minatar and i == n - 1 else f"conv{i + 1}" for i in range(n)]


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


def transfer_study(agent: Agent, args) -> dict:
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
        noise = ", ".join(f"{sd:g}" for sd in args.aps_noise_std)
        print(f"{agent.run}, layer {name}: AFS " + ", ".join(
            f"column {x['column']} " + ("—" if x["afs"] is None else f"{x['afs']:.2f}") for x in shown)
              + f" | APS (score drop, noise {noise} sd) " + "; ".join(
            f"column {x['column']} " + ", ".join(f"{a['drop']:+.2f}" for a in x["aps"]) for x in shown), flush=True)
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


def transfer_md(t: dict, args) -> list[str]:
    lines = ["## Does the new column use transfer? (Sec. 5.2; Rusu et al. 2016, Sec. 3)", "",
             "![AFS and APS](transfer.png)", "", "![alphas over training](alphas.png)", "",
             f"AFS: each column's share of the Fisher information of the last column's policy with respect to the "
             f"normalised activations of a layer (mean over the layer's features that have any; 1 = the policy "
             f"reads only this column there). APS: the drop of the mean game score when Gaussian noise of "
             f"{' or '.join(f'{x:g}' for x in t['aps_noise_std'])} times each unit's std is added to that layer of "
             f"that column, on the same games (same seeds and start states); relative to the clean games' mean return "
             f"(what the column adds to its start states). States and games: the last column's own start states, "
             f"epsilon {args.epsilon:g}; 95% bootstrap CIs over games."
             + (" MinAtar's fc is its fully connected layer (128 units, written as an 8x8 conv, pnn.py)."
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


def column_1_share(res: dict, layer: str) -> str:
    """Column 1's AFS share in one layer of a transfer result, with its CI."""
    row = next(x for x in res["rows"] if x["layer"] == layer and x["column"] == 1)
    return fmt_ci(row["afs"], row["afs_ci"], 2)


def trained_vs_untrained(t: dict) -> list[str]:
    """Per random_column_pnn checkpoint with its Memento-PNN twin (the same run name but the mode): the earlier column's
    AFS per layer in both. The twins differ only in whether the frozen column learned (issue 39), so a larger share
    in Memento-PNN's is what the laterals reading the base's knowledge would look like."""
    by_run = {res["run"]: res for res in t["checkpoints"]}
    out = []
    for res in t["checkpoints"]:
        twin = by_run.get(res["run"].replace("random_column_pnn", "memento_pnn"))
        if res["mode"] != "random_column_pnn" or twin is None or twin["num_columns"] != res["num_columns"]:
            continue
        layers = [name for name in res["layers"] if name in twin["layers"]]
        out.append(f"Column 1's AFS share, trained base column ({twin['run']}) against the same column untrained "
                   f"({res['run']}): " + "; ".join(f"{name} {column_1_share(twin, name)} vs {column_1_share(res, name)}"
                                                   for name in layers) + ".")
    return out


def reading_transfer(t: dict, args) -> list[str]:
    out = trained_vs_untrained(t)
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
