"""Data-parallel GCSL: a group of learner processes over ``torch.distributed``, one per core or GPU.

``torchrun`` starts the group (``fewhug run --bus.learners K`` runs it for you on one machine;
``torchrun --nnodes N ...`` spans machines) and sets RANK / WORLD_SIZE / MASTER_ADDR in each
process. Every member takes in every trajectory from the bus and samples its own batches;
``DistributedDataParallel`` averages the gradients (gloo on CPU, NCCL on GPUs), so the members'
nets stay the same, step for step. Rank 0 alone evaluates, checkpoints and publishes: the group
is one policy version stream. Each loop turn the members agree on how many steps to take (the
fewest any of them has credit for) and on whether to stop (any of them asks), so the collective
calls always pair up; a member that dies breaks the group, and the supervisor restarts it whole
from rank 0's checkpoint.
"""

from __future__ import annotations

import datetime
import os

import torch
import torch.distributed as dist


class LearnerGroup:
    """This process's place in a data-parallel learner group (``None`` from ``join`` when it has none)."""

    def __init__(self, device: torch.device):
        self.device = device
        backend = "nccl" if device.type == "cuda" else "gloo"
        # an evaluation on rank 0 keeps the others waiting in ``agree``; minutes, never this long
        dist.init_process_group(backend, timeout=datetime.timedelta(minutes=30))
        self.rank, self.size = dist.get_rank(), dist.get_world_size()

    @staticmethod
    def join(device: torch.device) -> LearnerGroup | None:
        """The group torchrun started this process in, or None (a single learner)."""
        if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
            return None
        from fewhug.launcher import die_with_parent

        die_with_parent()  # a member does not outlive the torchrun that started it
        return LearnerGroup(device)

    @staticmethod
    def member_device(name: str, default: torch.device) -> torch.device:
        """A member's GPU is the one torchrun's LOCAL_RANK names."""
        if default.type == "cuda" and name in ("auto", "cuda") and "LOCAL_RANK" in os.environ:
            return torch.device(f"cuda:{int(os.environ['LOCAL_RANK'])}")
        return default

    @property
    def leads(self) -> bool:
        """Rank 0: the member that evaluates, checkpoints and publishes."""
        return self.rank == 0

    def agree(self, steps: int, stop: bool) -> tuple[int, bool]:
        """(the fewest steps any member can take, whether any member stops), the same in every member."""
        t = torch.tensor([-steps, int(stop)], dtype=torch.int64, device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return -int(t[0]), bool(t[1])

    def share_state(self, state: dict | None) -> dict:
        """Rank 0's ``state`` (the learner's state_dict), in every member."""
        box = [state if self.leads else None]
        dist.broadcast_object_list(box, src=0, device=self.device if self.device.type == "cuda" else None)
        return box[0]

    def close(self) -> None:
        if dist.is_initialized():
            dist.destroy_process_group()
