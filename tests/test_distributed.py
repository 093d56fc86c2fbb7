"""ppo_pnn_memento.py under torchrun, 2 processes on CPU (gloo), on a real ROM: the split gradient is the whole
batch's, the ranks stay bitwise equal after every SGD step, one run folder holds every rank's games, and an
interrupted 2-rank run resumes to exactly the uninterrupted one."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from pnn import PNN, load_checkpoint
from ppo_pnn_memento import Args, RolloutBatch, ppo_loss, train

ROOT = Path(__file__).resolve().parents[1]
TORCHRUN = Path(sys.executable).with_name("torchrun")
GAME = "BreakoutNoFrameskip-v4"
# 4 envs (2 per rank) x 32 steps, 2 minibatches of 64 (32 rows per rank), 2 epochs, 5 updates; games capped at
# 200 frames (50 agent steps), so that every env ends games and the resumed updates hold resets
FLAGS = ["--env-id", GAME, "--num-envs", "4", "--num-steps", "32", "--num-minibatches", "2", "--update-epochs", "2",
         "--total-timesteps", "640", "--max-episode-frames", "200", "--wandb-mode", "disabled",
         "--save-every-updates", "1", "--torch-threads", "1"]
UPDATES = 5
ROWS = 16  # the fixed batch of the gradient test: 8 rows per rank


def torchrun(script: Path, *flags) -> list[str]:
    return [str(TORCHRUN), "--standalone", "--nproc-per-node", "2", str(script), *flags]


def torchrun_env(folder: Path) -> dict:
    # torchrun's /tmp/torchelastic_* folders go to the test's own folder (pytest removes it), not to /tmp
    tmp = Path(folder) / "tmp"
    tmp.mkdir(exist_ok=True)
    return {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp)}


def run_torchrun(script, *flags, cwd, timeout=240):
    result = subprocess.run(torchrun(script, *flags), cwd=cwd, capture_output=True, text=True,
                            timeout=timeout, env=torchrun_env(cwd))
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def read_records(run_dir) -> list[dict]:
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def without_timing(records):
    return [{k: v for k, v in r.items() if k != "charts/SPS" and not k.startswith("perf/")} for r in records]


# ----- the gradient of a batch split over two ranks --------------------------------------------------------------
def fixed_batch() -> tuple[PNN, RolloutBatch]:
    """A 2-column PNN (column 2 trained, reading column 1 through its adapters) and a random batch, the same in
    every process."""
    model = PNN((4, 84, 84), 4, num_columns=2, seed=0)
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (ROWS, 4, 84, 84), dtype=torch.uint8, generator=g
                        ).contiguous(memory_format=torch.channels_last)
    old_logits = torch.randn(ROWS, 4, generator=g)
    actions = torch.randint(0, 4, (ROWS,), generator=g)
    with torch.no_grad():
        laterals = model.lateral_inputs(obs)
        # the policy moved since the rollout: the ratio and the KL are not trivially 1 and 0
        for p in model.trainable_parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=g))
    return model, RolloutBatch(obs=obs, laterals=laterals, actions=actions,
                               logprobs=torch.log_softmax(old_logits, -1).gather(1, actions[:, None]).squeeze(1),
                               old_logits=old_logits, advantages=torch.randn(ROWS, generator=g),
                               returns=torch.randn(ROWS, generator=g), values=torch.randn(ROWS, generator=g))


SPLIT_GRADIENT = """
import os, sys, torch
sys.path.insert(0, os.environ["TESTS_DIR"])
import ppo_pnn_memento as trainer
from test_distributed import ROWS, fixed_batch
ranks = trainer.start_ranks(trainer.ranks_from_env(), cuda=False)
model, batch = fixed_batch()
rows = torch.arange(ranks.rank * ROWS // 2, (ranks.rank + 1) * ROWS // 2)  # this rank's half of the batch
mean, std = trainer.global_mean_std(batch.advantages[rows], ranks)
loss, _ = trainer.ppo_loss(model, batch, rows, 0.5, trainer.Args())
loss.backward()
params = list(model.trainable_parameters())
trainer.average_gradients(params, ranks)
torch.save({"grads": [p.grad for p in params], "mean": mean, "std": std}, f"rank{ranks.rank}.pt")
"""


def test_split_gradient_averaged_over_two_ranks_is_the_whole_batch_gradient(tmp_path):
    script = tmp_path / "split_gradient.py"
    script.write_text(SPLIT_GRADIENT)
    subprocess.run(torchrun(script), cwd=tmp_path, check=True, capture_output=True, timeout=180,
                   env={**torchrun_env(tmp_path), "TESTS_DIR": str(ROOT / "tests")})
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    model, batch = fixed_batch()
    loss, _ = ppo_loss(model, batch, torch.arange(ROWS), 0.5, Args())
    loss.backward()
    whole = [p.grad for p in model.trainable_parameters()]
    assert len(ranks[0]["grads"]) == len(whole) > 10
    for g0, g1, g in zip(ranks[0]["grads"], ranks[1]["grads"], whole):
        assert torch.equal(g0, g1)  # both ranks step Adam with the same gradient
        torch.testing.assert_close(g0, g, rtol=1e-4, atol=1e-6)
    assert any(g.abs().max() > 1e-3 for g in whole)  # not a vacuous comparison of zeros
    # advantage standardisation: the mean and std over both ranks' rows are the whole batch's
    for r in ranks:
        torch.testing.assert_close(r["mean"], batch.advantages.mean())
        torch.testing.assert_close(r["std"], batch.advantages.std())


# ----- a 2-rank run -----------------------------------------------------------------------------------------------
# the trainer under torchrun, writing the sha256 of the trainable parameters after every Adam step of this rank
RECORD_STEPS = """
import hashlib, json, os, sys, torch, tyro
from pathlib import Path
import ppo_pnn_memento as trainer
digests = []
class Adam(torch.optim.Adam):
    def step(self, *args, **kwargs):
        result = super().step(*args, **kwargs)
        d = hashlib.sha256()
        for group in self.param_groups:
            for p in group["params"]:
                d.update(p.detach().numpy().tobytes())
        digests.append(d.hexdigest())
        return result
torch.optim.Adam = Adam
try:
    trainer.train(tyro.cli(trainer.Args, args=sys.argv[1:]))
finally:
    Path(f"digests_rank{os.environ['RANK']}.json").write_text(json.dumps(digests))
"""


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """5 updates of a 2-rank run in one go, with every rank's parameter digests after each SGD step."""
    tmp = tmp_path_factory.mktemp("two_ranks")
    script = tmp / "record_steps.py"
    script.write_text(RECORD_STEPS)
    result = run_torchrun(script, *FLAGS, "--run-name", "uninterrupted", cwd=tmp)
    return {"dir": tmp, "run_dir": tmp / "runs" / "uninterrupted", "stdout": result.stdout,
            "digests": [json.loads((tmp / f"digests_rank{r}.json").read_text()) for r in (0, 1)]}


def test_two_ranks_hold_bitwise_equal_parameters_after_every_step(uninterrupted):
    rank0, rank1 = uninterrupted["digests"]
    assert len(rank0) == len(rank1) == UPDATES * 2 * 2  # updates x epochs x minibatches
    assert rank0 == rank1
    assert len(set(rank0)) == len(rank0)  # every step changed the parameters
    ckpt = load_checkpoint(uninterrupted["run_dir"] / "latest.pt")
    digest = hashlib.sha256()
    for p in PNN.from_checkpoint(ckpt).trainable_parameters():
        digest.update(p.detach().numpy().tobytes())
    assert digest.hexdigest() == rank0[-1]  # latest.pt holds what every rank holds


def test_two_rank_run_writes_one_folder_with_every_ranks_games(uninterrupted):
    assert [p.name for p in (uninterrupted["dir"] / "runs").iterdir()] == ["uninterrupted"]
    records = read_records(uninterrupted["run_dir"])
    updates = [r["global_step"] for r in records if "losses/loss" in r]
    assert updates == [128 * u for u in range(1, UPDATES + 1)]  # global steps, each update logged once
    games = [r for r in records if "charts/game_score" in r]
    assert {r["rank"] for r in games} == {0, 1}
    ckpt = load_checkpoint(uninterrupted["run_dir"] / "latest.pt")
    assert ckpt["world_size"] == 2 and len(ckpt["env_states"]) == 4 and ckpt["global_step"] == 640
    assert len(ckpt["rng"]["torch_per_rank"]) == 2
    assert ckpt["train_state"]["episodes"] == len(games)  # the smoothed score saw both ranks' games
    assert uninterrupted["stdout"].count("update 1/5 ") == 1  # progress lines from rank 0 only


def test_interrupted_two_rank_run_resumes_to_the_uninterrupted_one(uninterrupted, tmp_path):
    run = subprocess.Popen(torchrun(ROOT / "ppo_pnn_memento.py", *FLAGS, "--run-name", "interrupted"), cwd=tmp_path,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           env=torchrun_env(tmp_path))
    latest = tmp_path / "runs" / "interrupted" / "latest.pt"
    try:
        deadline = time.time() + 180
        while not latest.exists():  # update 1 done
            assert run.poll() is None and time.time() < deadline, run.stdout.read() if run.poll() else "timeout"
            time.sleep(0.05)
        run.send_signal(signal.SIGINT)  # Ctrl-C to torchrun: it forwards SIGINT to both ranks
        output = run.communicate(timeout=120)[0]
    finally:
        if run.poll() is None:
            run.kill()
    assert "interrupted: base" in output, output[-3000:]
    stopped_at = load_checkpoint(latest)["update"]
    assert 1 <= stopped_at < UPDATES  # both ranks stopped at the same update boundary and wrote latest.pt
    run_torchrun(ROOT / "ppo_pnn_memento.py", "--resume", str(latest), cwd=tmp_path)
    # the resumed run continues exactly: every record (games of both ranks, losses) as in the uninterrupted run
    assert without_timing(read_records(latest.parent)) == without_timing(read_records(uninterrupted["run_dir"]))


def test_a_stop_requested_while_the_ranks_agree_is_kept_for_the_next_agreement(monkeypatch):
    # the signal handler runs when the all-reduce returns: its request came after this rank's flag was sent
    from training import run_bookkeeping
    from training.ranks import Ranks

    stop = run_bookkeeping.StopFlag()
    try:
        def signal_during_all_reduce(ranks, flag):
            stop.requested = True  # what the handler does, after `flag` (False) went to the other ranks
            return flag

        monkeypatch.setattr(run_bookkeeping, "any_rank", signal_during_all_reduce)
        assert run_bookkeeping.stop_agreed(stop, Ranks()) is False  # every rank did this update's check on False
        monkeypatch.undo()
        assert run_bookkeeping.stop_agreed(stop, Ranks()) is True  # and stops at the next update boundary
    finally:
        stop.restore()


def test_world_size_and_env_split_are_checked(uninterrupted, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match=r"^error: --resume .*latest.pt: field 'world_size' is 2, this run has 1 "):
        train(Args(resume=str(uninterrupted["run_dir"] / "latest.pt")))
    for name, value in (("WORLD_SIZE", "2"), ("RANK", "0"), ("LOCAL_RANK", "0"), ("LOCAL_WORLD_SIZE", "2")):
        monkeypatch.setenv(name, value)
    tiny = dict(env_id=GAME, num_steps=32, wandb_mode="disabled")
    with pytest.raises(SystemExit, match=r"^error: --num-envs 3 is the number of envs over all 2 torchrun processes"):
        train(Args(**tiny, num_envs=3))
    with pytest.raises(SystemExit, match=r"^error: --num-minibatches 3 must divide each torchrun process's batch "
                                         r"of 2 envs x 32 steps = 64"):
        train(Args(**tiny, num_envs=4, num_minibatches=3))
    assert not Path("runs").exists()  # refused before any run folder or process group
