"""DD-PPO's plumbing over ``torch.distributed`` (Wijmans et al. 2020): one learner per worker,
gradients all-reduced by DDP, stragglers preempted through the rendezvous store.

Started by ``torchrun`` (``torchrun --nproc_per_node=N .venv/bin/tsgm-finetune ...``), which
sets ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` / ``MASTER_ADDR`` / ``MASTER_PORT``: gloo on the
CPU, nccl on GPUs. Without those variables (or with ``WORLD_SIZE=1``) :func:`init` gives the
one-process :class:`Workers`, whose collectives are the identity, so the loop has one code path.
No process is started here: torchrun owns them, and restarts them after a kill.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist

__all__ = ["Workers", "init", "shutdown"]


@dataclass
class Workers:
    """This process's place among the DD-PPO workers, and the collectives the loop uses."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    store: Any = field(default=None, repr=False)  # the rendezvous store (preemption counts)

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def sum(self, value: float) -> float:
        """``value`` summed over the workers (a float64 all-reduce)."""
        if not self.distributed:
            return float(value)
        t = torch.tensor([float(value)], dtype=torch.float64, device=self._device())
        dist.all_reduce(t)
        return float(t.item())

    def mean(self, value: float) -> float:
        return self.sum(value) / self.world_size

    def mean_and_std(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and (sample) std of ``x`` pooled over every worker's elements, as one process
        holding all of them would compute (habitat's ``distributed_var_mean``); one process:
        ``x.mean()``, ``x.std()``."""
        if not self.distributed:
            return x.mean(), x.std()
        stats = torch.stack([torch.tensor(float(x.numel()), dtype=torch.float64,
                                          device=x.device), x.double().sum()])
        dist.all_reduce(stats)
        n, mean = stats[0], stats[1] / stats[0]
        sq = ((x.double() - mean) ** 2).sum()
        dist.all_reduce(sq)
        std = (sq / (n - 1).clamp(min=1)).sqrt()
        return mean.to(x.dtype), std.to(x.dtype)

    def gather(self, obj: Any) -> list[Any]:
        """Every worker's ``obj``, in rank order (pickled; small things: episode records,
        RNG states)."""
        if not self.distributed:
            return [obj]
        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def gather_to_main(self, obj: Any) -> list[Any] | None:
        """Every worker's ``obj`` on rank zero, in rank order (None elsewhere): for things
        only rank zero writes, too big to send to every worker (the envs' resume state)."""
        if not self.distributed:
            return [obj]
        out: list[Any] | None = [None] * self.world_size if self.is_main else None
        dist.gather_object(obj, out, dst=0)
        return out

    def broadcast_module(self, module: torch.nn.Module) -> None:
        """Rank zero's parameters and buffers into every worker's ``module`` (in place)."""
        if self.distributed:
            for t in module.state_dict().values():
                if isinstance(t, torch.Tensor):
                    dist.broadcast(t, 0)

    def weight_spread(self, params: list[torch.Tensor]) -> float:
        """The largest difference, over workers, of any parameter tensor's sum and sum of
        squares from rank zero's: 0.0 when the workers hold the same weights (DDP keeps them
        bitwise equal)."""
        if not self.distributed:
            return 0.0
        sums = torch.stack([q.detach().double().sum() for q in params]
                           + [q.detach().double().square().sum() for q in params])
        gathered = [torch.empty_like(sums) for _ in range(self.world_size)]
        dist.all_gather(gathered, sums)
        return float(max((g - gathered[0]).abs().max() for g in gathered))

    # --- straggler preemption (DD-PPO section 3.2) -----------------------------------------

    def finished_rollout(self, update: int) -> None:
        """Count this worker as done with update ``update``'s rollout."""
        if self.distributed:
            self.store.add(f"ddppo/done/{update}", 1)

    def preempted(self, update: int, step: int, num_steps: int, fraction: float,
                  min_steps: float) -> bool:
        """Whether this worker should end update ``update``'s rollout after ``step + 1`` of
        ``num_steps`` steps: once ``fraction`` of the workers finished theirs, and it has done
        at least ``min_steps`` of ``num_steps``. ``fraction >= 1`` never preempts."""
        if not self.distributed or fraction >= 1.0 or step + 1 >= num_steps:
            return False
        if step + 1 < math.ceil(min_steps * num_steps):
            return False
        done = int(self.store.add(f"ddppo/done/{update}", 0))
        return done >= math.ceil(fraction * self.world_size)

    def _device(self) -> torch.device:
        backend = dist.get_backend()
        return torch.device("cuda", self.local_rank) if backend == "nccl" else torch.device("cpu")


def init(device: torch.device) -> Workers:
    """Join the workers torchrun started (gloo on the CPU, nccl on CUDA: the learner's
    ``device``, whose index becomes ``LOCAL_RANK``), or the one-process :class:`Workers`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Workers()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(local)
        dist.init_process_group(backend)
    # a client of torchrun's rendezvous store: a counter every worker can read without a
    # collective, so a worker learns that the others finished while it is still stepping
    store = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]),
                          is_master=False, timeout=dist.default_pg_timeout)
    # keys of this attempt only: torchrun's store outlives a restart after a kill
    attempt = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")
    return Workers(rank, world, local, dist.PrefixStore(f"tsgm/attempt{attempt}", store))


def shutdown(workers: Workers) -> None:
    if workers.distributed and dist.is_initialized():
        dist.destroy_process_group()

