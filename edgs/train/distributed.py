"""Data-parallel training across the processes that torchrun starts (torch.distributed: gloo on the CPU,
NCCL on CUDA).

Every rank holds the whole model and renders its share of each step's batch: the global batch
(--batch-size B) is world_size x per-rank views, all ranks draw the same epoch order and each takes its
consecutive slice. After the backward pass the gradients (N x 59 floats: means 3, quats 4, scales 3,
opacity 1, SH 3 + 45) are averaged over the ranks, so every rank's Adam takes the step that one process
rendering the whole batch would take. The 3DGS strategy's per-Gaussian statistics (screen-space gradient
norms, visibility counts, max radii) are summed / maxed over the ranks, and every random draw (view order,
random backgrounds, MCMC relocation and noise) comes from generators whose state rank 0 hands to the
others: the Gaussians stay identical on all ranks. `DataParallel.assert_identical` checks that (at every
checkpoint, at the end, and every EDGS_DDP_CHECK_EVERY steps when that variable is set).

Rank 0 initialises (or resumes), evaluates and writes every file; the other ranks receive its
configuration and state. In one process (no process group, or world size 1) every exchange is the
identity, so a run there is exactly the run it always was.
"""
from __future__ import annotations

import io
import os
import zlib
from contextlib import contextmanager
from datetime import timedelta

import torch

from edgs.errors import EdgsError

TORCHRUN_VARIABLES = ("RANK", "WORLD_SIZE", "LOCAL_RANK")  # set by torchrun for every process it starts
CHECK_EVERY_VARIABLE = "EDGS_DDP_CHECK_EVERY"  # also assert identical Gaussians every N steps (debugging)
TIMEOUT_VARIABLE = "EDGS_DDP_TIMEOUT_MINUTES"
# the other ranks wait while rank 0 initialises (EDGS matching) and evaluates: a generous collective timeout
DEFAULT_TIMEOUT_MINUTES = 120.0


def launched_by_torchrun(environ=None) -> bool:
    """True when this process was started by torchrun (RANK, WORLD_SIZE and LOCAL_RANK are set)."""
    environ = os.environ if environ is None else environ
    return all(name in environ for name in TORCHRUN_VARIABLES)


def backend_for(device: torch.device) -> str:
    """The torch.distributed backend of a run on `device`: NCCL for CUDA, gloo for the CPU."""
    return "nccl" if device.type == "cuda" else "gloo"


@contextmanager
def process_group(device: torch.device):
    """Join torchrun's process group (backend_for(device), env:// rendezvous) for the duration of a command.
    Outside torchrun, or when a group exists already, nothing happens. Under NCCL each rank takes the GPU
    of its LOCAL_RANK."""
    import torch.distributed as dist

    if not launched_by_torchrun() or not dist.is_available() or dist.is_initialized():
        yield
        return
    if device.type == "cuda":
        torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
    minutes = float(os.environ.get(TIMEOUT_VARIABLE, DEFAULT_TIMEOUT_MINUTES))
    dist.init_process_group(backend_for(device), timeout=timedelta(minutes=minutes))
    try:
        yield
    except BaseException:
        dist.destroy_process_group()  # no barrier: the other ranks may be inside a collective
        raise
    # every rank leaves its last collective before any tears down: a gloo rank whose peer destroyed the group
    # while it was still finishing one aborted ("terminate called without an active exception", seen once in CI)
    dist.barrier()
    dist.destroy_process_group()


class DataParallel:
    """This process's place among the ranks of a run, and everything the ranks exchange.

    rank, world_size: from the process group (0 and 1 without one); local_rank: the rank on this machine
    (its GPU under NCCL); check_every: steps between identity checks (0: checkpoints and the end only).
    """

    def __init__(self, rank: int = 0, world_size: int = 1, local_rank: int = 0, check_every: int = 0):
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.local_rank = int(local_rank)
        self.check_every = int(check_every)

    @classmethod
    def current(cls) -> "DataParallel":
        """The ranks of the process group this process joined (edgs.train.distributed.process_group), or
        the single process."""
        import torch.distributed as dist

        if not (dist.is_available() and dist.is_initialized()):
            return cls()
        return cls(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)),
                   int(os.environ.get(CHECK_EVERY_VARIABLE, 0) or 0))

    @property
    def active(self) -> bool:
        """True when there are other ranks to exchange with."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that initialises, evaluates and writes."""
        return self.rank == 0

    def device_for(self, device: torch.device) -> torch.device:
        """The device this rank trains on: under NCCL the GPU of its local rank, else `device`."""
        if self.active and device.type == "cuda":
            return torch.device("cuda", self.local_rank)
        return device

    # -- the batch ------------------------------------------------------------------------
    def views_per_rank(self, batch_size: int) -> int:
        """Views each rank renders per step of a global batch of `batch_size`; EdgsError when it does not
        split evenly."""
        if batch_size < 1:
            raise EdgsError(f"--batch-size must be at least 1, got {batch_size}")
        if batch_size % self.world_size:
            raise EdgsError(f"--batch-size {batch_size} does not split evenly between {self.world_size} processes "
                            f"(the global batch is shared out; use a multiple of {self.world_size})")
        return batch_size // self.world_size

    def local_share(self, batch):
        """This rank's consecutive slice of a global batch (a list or a tensor along dim 0; all of it in one
        process)."""
        share = len(batch) // self.world_size
        return batch[self.rank * share:(self.rank + 1) * share]

    # -- what the ranks exchange ------------------------------------------------------------
    def average_gradients(self, params, scalars: dict[str, float]) -> dict[str, float]:
        """Average every parameter's gradient over the ranks, in place, and `scalars` (the loss and its parts)
        alike: one all-reduce of N x 59 + len(scalars) floats. Parameters without a gradient are skipped
        (the same ones on every rank: all ranks build the same graph). Returns the averaged scalars."""
        if not self.active:
            return dict(scalars)
        import torch.distributed as dist

        grads = [p.grad for p in params.values() if p.grad is not None]
        values = torch.tensor(list(scalars.values()), dtype=torch.float32, device=params["means"].device)
        flat = torch.cat([g.reshape(-1) for g in grads] + [values])
        dist.all_reduce(flat)
        flat /= self.world_size
        _scatter_back(flat, grads)
        return dict(zip(scalars, flat[-len(values):].tolist())) if len(values) else {}

    def share_statistics(self, sums: list[torch.Tensor], maxima: list[torch.Tensor]) -> None:
        """All-reduce per-Gaussian statistics in place: the tensors of `sums` summed over the ranks, those of
        `maxima` maxed (one all-reduce per kind; each list's tensors share a dtype)."""
        if not self.active:
            return
        import torch.distributed as dist

        for tensors, op in ((sums, dist.ReduceOp.SUM), (maxima, dist.ReduceOp.MAX)):
            if tensors:
                flat = torch.cat([t.reshape(-1) for t in tensors])
                dist.all_reduce(flat, op=op)
                _scatter_back(flat, tensors)

    def broadcast(self, obj):
        """Rank 0's `obj` (picklable) on every rank; what the other ranks pass is ignored."""
        if not self.active:
            return obj
        import torch.distributed as dist

        box = [obj if self.is_main else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def any_of(self, *flags: bool) -> list[bool]:
        """Each flag, True on every rank when it is True on any rank (a stop all ranks must take together)."""
        if not self.active:
            return [bool(f) for f in flags]
        import torch.distributed as dist

        values = torch.tensor([int(bool(f)) for f in flags], dtype=torch.int32, device=self._wire_device())
        dist.all_reduce(values, op=dist.ReduceOp.MAX)
        return [bool(v) for v in values.tolist()]

    def share_state(self, state, device: torch.device, optim, extent: float):
        """Rank 0's TrainState on every rank: rank 0 keeps its own, the others rebuild it from its checkpoint
        payload on `device` (optimisers, strategy state and RNG states included: every later random draw then
        matches rank 0's). `state` is ignored on the other ranks."""
        if not self.active:
            return state
        from edgs.train.state import TrainState

        blob = self.broadcast(_payload_bytes(state) if self.is_main else None)
        if self.is_main:
            return state
        data = torch.load(io.BytesIO(blob), map_location=device, weights_only=False)
        restored = TrainState.from_payload(data, device, optim, extent)
        if data.get("device_rng") is not None and device.type == "cuda":
            torch.cuda.set_rng_state(data["device_rng"], device)
        return restored

    def assert_identical(self, params, step: int) -> None:
        """EdgsError on every rank when the Gaussians differ between ranks (CRC-32 of each parameter's bytes)."""
        if not self.active:
            return
        import torch.distributed as dist

        mine = [(name, tuple(p.shape), zlib.crc32(p.detach().cpu().numpy().tobytes())) for name, p in params.items()]
        everyone = [None] * self.world_size
        dist.all_gather_object(everyone, mine)
        differing = sorted({ours[0] for theirs in everyone for ours, other in zip(mine, theirs) if ours != other})
        if differing:
            raise EdgsError(f"data-parallel ranks diverged at step {step}: {', '.join(differing)} differ between ranks")

    def checks_at(self, step: int) -> bool:
        """True when the identity check of every `check_every` steps falls on `step`."""
        return self.active and self.check_every > 0 and step % self.check_every == 0

    def _wire_device(self) -> torch.device:
        """Where small collective tensors live: the current GPU under NCCL, else the CPU."""
        import torch.distributed as dist

        if dist.get_backend() == "nccl":
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("cpu")


def _scatter_back(flat: torch.Tensor, tensors: list[torch.Tensor]) -> None:
    """Copy consecutive pieces of the 1-D `flat` back into `tensors` (their shapes, in order)."""
    offset = 0
    for t in tensors:
        t.copy_(flat[offset:offset + t.numel()].view_as(t))
        offset += t.numel()


def _payload_bytes(state) -> bytes:
    """A TrainState's checkpoint payload as bytes (torch.save); the CUDA RNG is kept for the sender's own GPU
    only ("device_rng"), since the receivers' GPUs have other indices."""
    payload = state.payload({})
    payload["rng"].pop("cuda", None)
    device = state.params["means"].device
    payload["device_rng"] = torch.cuda.get_rng_state(device) if device.type == "cuda" else None
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()
