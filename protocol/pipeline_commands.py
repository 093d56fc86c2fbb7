"""protocol/pipeline_commands.py — what each stage of a pipeline runs: the checkpoints chosen from earlier results
(the best base by its selection games, the chain's Memento-PNN seed), the budget of a context, every stage's command
line, and the files it reads and writes (their sha256 go into pipeline.json). p: the pipeline (pipeline.Pipeline):
its args, folder and record.
"""

from __future__ import annotations

import json
import shlex

from protocol.pipeline_plan import (EVALUATOR, FRESH_AGENTS, PNN_TOOL, PROBE, SELECTOR, STACKED_AGENTS, TRAIN_OUTPUTS,
                                    TRAINER, NoPlateauError, PipelineError, Stage, buffer_path, chain_stages,
                                    given_flags, read_train_state, select_name, selection_path, sha256,
                                    stacked_checkpoint, train_name, whole_game_output)


class StageCommands:
    def __init__(self, p):
        self.p = p


    # ---- stage inputs chosen from earlier results
    def best_of(self, context: int) -> str:
        """Context 1: the base seed whose selected checkpoint has the highest mean over the independent selection
        games; k >= 2: the Memento-PNN seed whose best.pt has the best smoothed score (ties: the earlier seed)."""
        names = chain_stages(self.p.args, context)
        gate = [select_name(s) for s in self.p.args.base_seeds] if context == 1 else names
        if not all(self.p.rec(n)["status"] == "done" for n in gate):
            if not self.p.dry_run:
                raise PipelineError(f"best seed of context {context} asked before its runs finished")
            self.p.assumed[f"c{context}"] = names[0]
            return names[0]  # dry run: the first seed stands in (documented in --help and the output)
        if context == 1:
            chosen = {n: json.loads((self.p.out / selection_path(s)).read_text())
                      for n, s in zip(names, self.p.args.base_seeds)}
            plateaus = {n: read_train_state(self.p.out / "runs" / n / "latest.pt")["train_state"].get("plateau_step")
                        for n in names}
            left_out = [n for n in names if self.p.args.require_plateau and plateaus[n] is None]
            if len(left_out) == len(names):
                self.p.record["selections"]["c1"] = {"rule": "no base seed plateaued (--require-plateau)",
                                                   "plateau_steps": plateaus, "left_out": left_out}
                raise NoPlateauError(f"no base seed plateaued within --base-timesteps {self.p.args.base_timesteps:,} "
                                     f"({', '.join(left_out)}): left out (--require-plateau; the rule checks every "
                                     f"--plateau-window-steps of --train-args)")
            names = tuple(n for n in names if n not in left_out)
            best = max(names, key=lambda n: (chosen[n]["chosen_mean"], -names.index(n)))
            self.p.record["selections"]["c1"] = {
                "rule": f"highest mean over {self.p.args.select_episodes} independent epsilon-greedy games (seed "
                        f"{self.p.args.select_seed}) of each seed's candidate checkpoints; ties to the earlier seed",
                "selected": {n: {"checkpoint": c["chosen"], "mean": c["chosen_mean"], "ci95": c["chosen_ci95"],
                                 "n_games": self.p.args.select_episodes} for n, c in chosen.items()},
                "plateau_steps": plateaus, "left_out": left_out,
                "chosen": best, "checkpoint": chosen[best]["chosen"],
                "checkpoint_agent_steps": read_train_state(self.p.out / chosen[best]["chosen"])["global_step"]}
            return best
        scores = {n: read_train_state(self.p.out / "runs" / n / "best.pt")["train_state"]["best_score"] for n in names}
        best = max(names, key=lambda n: (scores[n], -names.index(n)))
        self.p.record["selections"][f"c{context}"] = {"rule": "highest train_state.best_score of best.pt, ties to "
                                                            "the earlier seed", "best_scores": scores, "chosen": best,
                                                    "checkpoint": f"runs/{best}/latest.pt"}
        return best

    def checkpoint_of(self, context: int) -> str:
        """The checkpoint context+1 starts from: context 1's selected candidate; from context 2 on, the last
        checkpoint of the chosen Memento-PNN seed (Sec. 4.2.2: "continuing from the last checkpoint of the previous
        one"), the one its whole games and its buffer come from."""
        best = self.best_of(context)
        if context == 1 and (not self.p.dry_run or "checkpoint" in self.p.record["selections"].get("c1", {})):
            return self.p.record["selections"]["c1"]["checkpoint"]  # a dry run of a continued pipeline: the real one
        return f"runs/{best}/best.pt" if context == 1 else f"runs/{best}/latest.pt"

    def context_budget(self) -> str:
        """--total-timesteps of every run of context k >= 2: --context-timesteps, or --context-budget-multiple x the
        base checkpoint's agent steps (all compared agents of a context get the same budget)."""
        if self.p.args.context_budget_multiple <= 0:
            return str(self.p.args.context_timesteps)
        checkpoint = self.p.out / self.checkpoint_of(1)
        if self.p.dry_run and not checkpoint.is_file():
            return f"<{self.p.args.context_budget_multiple:g} x the agent steps of {self.checkpoint_of(1)}>"
        return str(int(round(self.p.args.context_budget_multiple * read_train_state(checkpoint)["global_step"])))

    def with_threads(self, cmd: list[str], extra: str) -> list[str]:
        # several stages at once share the cores: each gets its share of torch threads unless the user set them
        if self.p.threads is not None and "--torch-threads" not in given_flags(extra):
            cmd = cmd + ["--torch-threads", str(self.p.threads)]
        return cmd + shlex.split(extra)

    def fresh_command(self, stage: Stage) -> list[str]:
        a = self.p.args
        if stage.kind == "eval":
            cmd = [self.p.python, str(EVALUATOR), "--checkpoint", self.checkpoint_of(stage.context),
                   "--num-episodes", str(a.eval_episodes), "--seed", str(a.buffer_seed),
                   "--output", buffer_path(stage.context)]
            if stage.context >= 2:  # Sec. 4.2.2: column k is evaluated from the states where column k-1 stopped
                cmd += ["--memento-buffer", buffer_path(stage.context - 1)]
            return self.with_threads(cmd, a.eval_args)
        if stage.kind == "select":
            cmd = [self.p.python, str(SELECTOR), "--run", f"runs/{train_name(1, 'base', stage.seed)}",
                   "--episodes", str(a.select_episodes), "--seed", str(a.select_seed),
                   "--output", selection_path(stage.seed)]
            given = given_flags(a.eval_args)  # of the evaluator's flags, the selection takes these two
            picked = [x for i, f in enumerate(given[:-1]) if f in ("--num-envs", "--torch-threads")
                      for x in (f, given[i + 1])]
            return self.with_threads(cmd, shlex.join(picked))
        if stage.kind == "stack":  # C's column, then the control's final column of each context 2..k
            tops = [f"runs/{train_name(j, STACKED_AGENTS[stage.agent], stage.seed)}/latest.pt"
                    for j in range(2, stage.context + 1)]
            return [self.p.python, str(PNN_TOOL), "--stack", self.checkpoint_of(1), *tops,
                    "--output", stacked_checkpoint(stage.agent, stage.seed, stage.context)]
        if stage.kind == "probe":
            return self.with_threads([self.p.python, str(PROBE), "--checkpoint",
                                      f"runs/{train_name(2, 'memento_pnn', stage.seed)}/latest.pt",
                                      "--output", f"whole_games/probe_s{stage.seed}.pt", "--seed", str(a.probe_seed)],
                                     a.probe_args)
        if stage.kind == "whole_game":
            return self.with_threads([self.p.python, str(EVALUATOR), *self.whole_game_flags(stage),
                                      "--num-episodes", str(a.whole_games), "--seed", str(a.whole_game_seed),
                                      "--output", whole_game_output(stage.agent, stage.seed, stage.context)],
                                     f"{a.eval_args} {a.whole_game_args}".strip())
        cmd = [self.p.python, str(TRAINER), "--env-id", a.env_id, "--seed", str(stage.seed), "--run-name", stage.name]
        if stage.agent == "base":
            cmd += ["--total-timesteps", str(a.base_timesteps), "--stop-on-plateau"]
        elif stage.agent in FRESH_AGENTS:  # a fresh network on the same Memento env: no checkpoint, no laterals
            cmd += ["--memento-buffer", buffer_path(stage.context - 1), "--total-timesteps", self.context_budget()]
            if stage.agent == "fresh_memento_wide":  # as many trainable weights as Memento-PNN's column k
                cmd += ["--capacity-of-column", str(stage.context)]
        else:
            # context 2: every agent starts from C; later, Memento-PNN from its chain, each control from its own run
            start = (self.checkpoint_of(stage.context - 1) if stage.context == 2 or stage.agent == "memento_pnn"
                     else f"runs/{train_name(stage.context - 1, stage.agent, stage.seed)}/latest.pt")
            cmd += ["--init-checkpoint", start, "--total-timesteps", self.context_budget()]
            if stage.agent in ("memento_pnn", "memento", "random_column_pnn"):
                cmd += ["--memento-buffer", buffer_path(stage.context - 1)]
            if stage.agent == "random_column_pnn":  # Memento-PNN exactly, over the base column at its initialisation
                cmd += ["--untrained-earlier-columns"]
            if stage.agent == "memento" and stage.context >= 3:  # Memento-PNN's states, not its own plateaus
                cmd += ["--allow-foreign-buffer"]
            if stage.agent == "memento":
                cmd += ["--no-add-column"]
            if stage.agent == "pnn_normal":
                cmd += ["--add-column"]
        if self.p.wandb_flags:
            cmd += ["--wandb-group", self.p.record["wandb_group"] or self.p.out.name,
                    "--wandb-job-type", f"c{stage.context}_{stage.agent}"]
        extra = a.train_args if stage.agent == "base" else f"{a.train_args} {a.context_train_args}".strip()
        return self.with_threads(cmd, extra)

    def whole_game_flags(self, stage: Stage) -> list[str]:
        """The checkpoint and column policy of one whole-game agent (final checkpoints: latest.pt)."""
        agent, s, k = stage.agent, stage.seed, stage.context
        if agent == "base_checkpoint":
            return ["--checkpoint", self.checkpoint_of(1)]
        if agent in ("base_final", "memento"):
            return ["--checkpoint", f"runs/{train_name(k, agent, s)}/latest.pt"]
        if agent == "pnn_normal":  # its newest column, trained on the normal game
            return ["--checkpoint", f"runs/{train_name(k, agent, s)}/latest.pt", "--column", str(k)]
        if agent in STACKED_AGENTS:
            return ["--checkpoint", stacked_checkpoint(agent, s, k), "--policy", "score"]
        checkpoint = ["--checkpoint", f"runs/{train_name(k, 'memento_pnn', s)}/latest.pt"]
        if agent == "memento_pnn_score":
            return [*checkpoint, "--policy", "score"]
        return [*checkpoint, "--policy", "learned", "--selector", f"whole_games/probe_s{s}.pt"]

    def inputs_of(self, cmd: list[str]) -> dict[str, str]:
        paths = [cmd[i + 1] for i, f in enumerate(cmd[:-1]) if f in ("--init-checkpoint", "--memento-buffer",
                                                                      "--checkpoint", "--selector")]
        if "--stack" in cmd:
            paths += cmd[cmd.index("--stack") + 1:cmd.index("--output")]
        if "--run" in cmd:  # a selection reads every checkpoint of the run
            run = self.p.out / cmd[cmd.index("--run") + 1]
            paths += [str(f.relative_to(self.p.out)) for f in [run / "best.pt", run / "latest.pt",
                                                              *sorted((run / "candidates").glob("*.pt"))]
                      if f.is_file()]
        return {p: sha256(self.p.out / p) for p in paths}

    def outputs_of(self, stage: Stage) -> list[str]:
        if stage.kind == "eval":
            return [buffer_path(stage.context), buffer_path(stage.context).replace(".npz", ".summary.json")]
        if stage.kind == "select":
            return [selection_path(stage.seed)]
        if stage.kind == "stack":
            return [stacked_checkpoint(stage.agent, stage.seed, stage.context)]
        if stage.kind == "probe":
            return [f"whole_games/probe_s{stage.seed}.pt"]
        if stage.kind == "whole_game":
            out = whole_game_output(stage.agent, stage.seed, stage.context)
            return [out, out.replace(".npz", ".summary.json")]
        return [f"runs/{stage.name}/{f}" for f in TRAIN_OUTPUTS]
