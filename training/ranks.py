"""training/ranks.py — the trainer's torchrun seam: this process's place among the ranks, and the collectives it joins.

Under torchrun (torchrun --nproc-per-node G ppo_pnn_memento.py ...) each of the G processes steps num_envs / G of
the envs, and these functions keep the ranks in step: the same minibatch gradient, the same advantage statistics,
the same stop decision. Without torchrun `ranks_from_env()` is one process of rank 0 and every function here is the
identity or does nothing (no process group, no torch.distributed import), so the single-process trainer reads as
if they were not there.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Ranks:
    """This process's place among torchrun's processes; without torchrun one process of rank 0 (nothing changes)."""
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    device: torch.device = torch.device("cpu")  # where the collectives' tensors live (NCCL needs the GPU)

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:  # rank 0 alone writes wandb, metrics.jsonl, checkpoints and progress lines
        return self.rank == 0


def ranks_from_env() -> Ranks:
    """The ranks torchrun describes in WORLD_SIZE, RANK, LOCAL_RANK, LOCAL_WORLD_SIZE (absent: one process)."""
    names = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "LOCAL_WORLD_SIZE")
    try:
        world_size, rank, local_rank, local_world_size = (int(os.environ.get(n, default))
                                                          for n, default in zip(names, (1, 0, 0, 1)))
    except ValueError:
        raise SystemExit(f"error: environment {', '.join(f'{n}={os.environ.get(n)!r}' for n in names)}: expected "
                         f"integers (as torchrun sets them)")
    if not (world_size >= 1 and 0 <= rank < world_size and 0 <= local_rank < local_world_size <= world_size):
        raise SystemExit(f"error: environment WORLD_SIZE={world_size} RANK={rank} LOCAL_RANK={local_rank} "
                         f"LOCAL_WORLD_SIZE={local_world_size}: expected 0 <= RANK < WORLD_SIZE and "
                         f"0 <= LOCAL_RANK < LOCAL_WORLD_SIZE <= WORLD_SIZE (as torchrun sets them)")
    return Ranks(rank, world_size, local_rank, local_world_size)


def start_ranks(ranks: Ranks, cuda: bool) -> Ranks:
    """Join torchrun's process group: NCCL with one GPU per local rank, gloo on CPU."""
    import torch.distributed as dist

    if cuda:
        if torch.cuda.device_count() < ranks.local_world_size:
            raise SystemExit(f"error: torchrun started {ranks.local_world_size} processes on this node but it has "
                             f"{torch.cuda.device_count()} GPUs (one per process; --no-cuda trains on CPU with gloo)")
        torch.cuda.set_device(ranks.local_rank)
    dist.init_process_group(backend="nccl" if cuda else "gloo")
    device = torch.device("cuda", ranks.local_rank) if cuda else torch.device("cpu")
    return Ranks(ranks.rank, ranks.world_size, ranks.local_rank, ranks.local_world_size, device)


def all_gather(ranks: Ranks, value) -> list:
    """Every rank's `value` (any picklable object), in rank order, on every rank."""
    if not ranks.distributed:
        return [value]
    import torch.distributed as dist

    values = [None] * ranks.world_size
    dist.all_gather_object(values, value)
    return values


def all_mean(ranks: Ranks, values: list[float]) -> list[float]:
    """The mean over ranks of each value (one all-reduce, float64)."""
    if not ranks.distributed:
        return values
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64, device=ranks.device)
    dist.all_reduce(t)
    return (t / ranks.world_size).tolist()


def any_rank(ranks: Ranks, flag: bool) -> bool:
    """True on every rank when it is True on any: stop decisions must be the same everywhere, or the ranks that go
    on wait for the others in the next all-reduce for ever."""
    return flag if not ranks.distributed else max(all_mean(ranks, [float(flag)])) > 0


def average_gradients(parameters: list[torch.Tensor], ranks: Ranks) -> None:
    """Replace each gradient by its mean over ranks (one all-reduce of all of them): with equal shares of the
    minibatch per rank this is the gradient of the whole minibatch's mean loss."""
    if not ranks.distributed:
        return
    import torch.distributed as dist

    grads = [p.grad for p in parameters if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= ranks.world_size
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()


def parameters_sha256(parameters: list[torch.Tensor]) -> str:
    """sha256 of the parameters' bytes: equal on all ranks after every step, checked at every checkpoint."""
    digest = hashlib.sha256()
    for p in parameters:
        digest.update(p.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def global_mean_std(x: torch.Tensor, ranks: Ranks) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and (unbiased) std of `x` over all ranks' rows, two passes in float64 (x.mean(), x.std() in one process)."""
    if not ranks.distributed:
        return x.mean(), x.std()
    import torch.distributed as dist

    total = torch.tensor([x.double().sum().item(), x.numel()], dtype=torch.float64, device=ranks.device)
    dist.all_reduce(total)
    mean = total[0] / total[1]
    squares = ((x.double() - mean) ** 2).sum().reshape(1).to(ranks.device)
    dist.all_reduce(squares)
    return mean.to(x.dtype), (squares[0] / (total[1] - 1)).sqrt().to(x.dtype)


def global_explained_variance(values: torch.Tensor, returns: torch.Tensor, ranks: Ranks) -> float:
    """1 - Var(returns - values) / Var(returns) over all ranks' rows (nan when the returns do not vary)."""
    if not ranks.distributed:
        y_pred, y_true = values.cpu().numpy(), returns.cpu().numpy()
        var_y = np.var(y_true)
        return float("nan") if var_y == 0 else float(1 - np.var(y_true - y_pred) / var_y)
    y, d = returns.double(), (returns - values).double()
    n, sy, syy, sd, sdd = all_mean(ranks, [y.numel(), y.sum().item(), (y * y).sum().item(), d.sum().item(),
                                           (d * d).sum().item()])
    var_y, var_d = syy / n - (sy / n) ** 2, sdd / n - (sd / n) ** 2
    return float("nan") if var_y <= 0 else float(1 - var_d / var_y)



def rank_seeds(seed: int, rank: int, distributed: bool) -> tuple[int, int, int]:
    """Seeds of python's random, numpy and torch: --seed in one process; under torchrun independent streams from
    SeedSequence([seed, rank]) (seed + rank would give seed 1's rank 1 the stream of seed 2's rank 0)."""
    if not distributed:
        return seed, seed, seed
    python_seed, numpy_seed, torch_seed = (int(x) for x in np.random.SeedSequence([seed, rank]).generate_state(3))
    return python_seed, numpy_seed, torch_seed



def leave_ranks(ranks: Ranks) -> None:
    """Leave torchrun's process group (one process: there is none)."""
    if ranks.distributed:
        import torch.distributed as dist

        dist.destroy_process_group()


# ----- the trainer's device and its torchrun split (args: the trainer's Args) -----------------------------------------
def training_device(args, ranks: Ranks) -> torch.device:
    """--device with CleanRL's --cuda: auto is cuda when there is a GPU and --cuda, else cpu."""
    if args.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    try:
        device = torch.device(args.device)
    except RuntimeError:
        raise SystemExit(f"error: --device {args.device!r}: expected auto, cpu, cuda or cuda:N") from None
    if device.type not in ("cpu", "cuda"):
        raise SystemExit(f"error: --device {args.device!r}: expected auto, cpu, cuda or cuda:N")
    if device.type == "cuda" and not args.cuda:
        raise SystemExit(f"error: --device {args.device} contradicts --no-cuda (which is --device cpu)")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"error: --device {args.device}: CUDA is not available on this machine")
    if device.index is not None and ranks.distributed:
        raise SystemExit(f"error: --device {args.device} under torchrun: each process takes the GPU of its "
                         f"LOCAL_RANK, expected --device cuda (or auto)")
    return device


def check_split(args, ranks: Ranks) -> None:
    """--num-envs is the global count: each rank steps num_envs / world_size of them, and each rank's share of
    a minibatch is minibatch_size / world_size rows, so the batch and minibatch mean what they mean in one process."""
    if args.num_envs % ranks.world_size:
        raise SystemExit(f"error: --num-envs {args.num_envs} is the number of envs over all {ranks.world_size} "
                         f"torchrun processes and must divide by {ranks.world_size} (WORLD_SIZE)")
    local_batch = args.num_envs // ranks.world_size * args.num_steps
    if local_batch % args.num_minibatches:
        raise SystemExit(f"error: --num-minibatches {args.num_minibatches} must divide each torchrun process's batch "
                         f"of {args.num_envs // ranks.world_size} envs x {args.num_steps} steps = {local_batch} "
                         f"(--num-envs {args.num_envs} over WORLD_SIZE {ranks.world_size})")
