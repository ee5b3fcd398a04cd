"""The training loop the identity and expression stages share.

Auto-decoder training: a network plus a table of latent codes (one per subject or scan),
optimised jointly with AdamW (weights) and SparseAdam (codes, only the rows a step used).

- Data parallel over ``torchrun`` processes: every process draws the same global batch
  from ``(seed, step)`` and takes its share; gradients of the weights and of the used
  code rows are averaged over processes with one all-reduce each (gloo on CPU, NCCL on
  CUDA). ``DistributedDataParallel`` is not used because its reducer does not support
  ``torch.autograd.grad`` inside the forward pass, which the eikonal term needs; the
  averaging here is what its reducer would do. With the same global batch, one process
  and several give the same loss curve.
- Checkpoints (network, codes, optimisers, schedulers, step, logged history) are written
  atomically every ``checkpoint_every`` steps; a killed run resumes from the last one
  and, because every random draw is a function of ``(seed, step)``, ends with the same
  result as an uninterrupted run.
- A loss term that is not finite stops the run with the step and the term's name; the
  last good checkpoint stays as it was.
- Loss values are logged with DVCLive on rank 0 (flushed at each checkpoint, so the log
  always matches the checkpoint a resumed run starts from).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from nphm_core.models.config import OptimiserParams
from nphm_core.pipeline.atomic import write_torch
from nphm_core.pipeline.errors import ParamsError, one_line

logger = logging.getLogger(__name__)


class TrainingError(Exception):
    """Training cannot go on (bad data, a loss that is not finite); the message is one line."""


@dataclasses.dataclass(frozen=True)
class Distributed:
    """This process's place in a ``torchrun`` job (rank 0 of 1 when run directly)."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def share(self, items: np.ndarray) -> np.ndarray:
        """This rank's contiguous share of a global batch (its length divisible by world_size)."""
        if len(items) % self.world_size:
            raise TrainingError(f"global batch of {len(items)} does not split over {self.world_size} processes")
        per_rank = len(items) // self.world_size
        return items[self.rank * per_rank : (self.rank + 1) * per_rank]

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """Mean of a tensor over all processes (in place, returned for chaining)."""
        if self.world_size > 1:
            dist.all_reduce(values)
            values /= self.world_size
        return values

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` is CUDA (one device per local rank) when present, else the CPU."""
    if name == "cuda" and not torch.cuda.is_available():
        raise ParamsError("params: base.device: cuda, but no CUDA device is available (use auto or cpu)")
    if name in ("auto", "cuda") and torch.cuda.is_available():
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def init_distributed(device_name: str) -> Distributed:
    """Join the ``torchrun`` process group when launched by it (WORLD_SIZE > 1)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = resolve_device(device_name, int(os.environ.get("LOCAL_RANK", "0")))
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        if device.type == "cuda":
            torch.cuda.set_device(device)
    return Distributed(rank, world_size, device)


def close_distributed() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


class CodeTable(torch.nn.Module):
    """Latent codes of the training items, (items, dim), looked up with sparse gradients."""

    def __init__(self, items: int, dim: int, init_std: float, generator: torch.Generator) -> None:
        super().__init__()
        self.embedding = torch.nn.Embedding(items, dim, sparse=True)
        with torch.no_grad():
            self.embedding.weight.normal_(0.0, init_std / math.sqrt(dim), generator=generator)

    def forward(self, indices: torch.Tensor) -> torch.Tensor:
        return self.embedding(indices)

    @property
    def weight(self) -> torch.Tensor:
        return self.embedding.weight

    def project(self, max_norm: float) -> None:
        """Scale every code longer than ``max_norm`` back onto that norm (same on every rank)."""
        with torch.no_grad():
            norms = self.embedding.weight.norm(dim=1, keepdim=True)
            self.embedding.weight.mul_(torch.clamp(max_norm / norms.clamp_min(1e-12), max=1.0))


def _average_gradients(parameters: list[torch.nn.Parameter], codes: CodeTable, context: Distributed) -> None:
    """Average weight gradients (one flat all-reduce) and used code-row gradients over ranks."""
    if context.world_size == 1:
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in parameters]
    flat = torch.cat([g.reshape(-1) for g in grads])
    context.mean(flat)
    offset = 0
    for parameter, grad in zip(parameters, grads):
        parameter.grad = flat[offset : offset + grad.numel()].view_as(grad).clone()
        offset += grad.numel()
    weight = codes.weight
    dense = weight.grad.to_dense() if weight.grad is not None else torch.zeros_like(weight)
    context.mean(dense)
    rows = torch.nonzero(dense.abs().sum(dim=1) > 0).squeeze(1)
    weight.grad = torch.sparse_coo_tensor(rows.unsqueeze(0), dense[rows], weight.shape)


LossFunction = Callable[[int], dict[str, torch.Tensor]]
"""Loss terms of one step: ``step -> {term: scalar tensor}`` (unweighted), this rank's share."""


@dataclasses.dataclass
class TrainingResult:
    steps: int
    resumed_from: int
    final_terms: dict[str, float]
    history: list[dict[str, float]]
    seconds: float


class Trainer:
    """Optimises ``network`` and ``codes`` on a loss function; see the module docstring.

    Args:
        network: the weights (any module; its parameters that require grad are trained).
        codes: the latent code table.
        weights: loss weight of each term the loss function returns.
        params: schedule, optimisers, checkpoint and logging cadence.
        checkpoint: checkpoint file.
        log_dir: DVCLive folder.
        run_fingerprint: identifies data + params; a checkpoint of another run is ignored.
        context: this process's place in the job.
    """

    def __init__(
        self,
        network: torch.nn.Module,
        codes: CodeTable,
        weights: dict[str, float],
        params: OptimiserParams,
        checkpoint: Path,
        log_dir: Path,
        run_fingerprint: str,
        context: Distributed,
    ) -> None:
        self.network, self.codes, self.weights, self.params = network, codes, weights, params
        self.checkpoint, self.log_dir, self.run_fingerprint, self.context = (
            checkpoint,
            log_dir,
            run_fingerprint,
            context,
        )
        self.parameters = [p for p in network.parameters() if p.requires_grad]
        self.optimiser = torch.optim.AdamW(self.parameters, lr=params.learning_rate, weight_decay=params.weight_decay)
        self.code_optimiser = torch.optim.SparseAdam(list(codes.parameters()), lr=params.code_learning_rate)
        self.schedulers = [
            torch.optim.lr_scheduler.StepLR(o, params.halve_every, gamma=0.5)
            for o in (self.optimiser, self.code_optimiser)
        ]
        self.history: list[dict[str, float]] = []
        self.last_checkpoint_step = 0

    # checkpoints ---------------------------------------------------------------------------
    def _state(self, step: int) -> dict:
        return {
            "fingerprint": self.run_fingerprint,
            "step": step,
            "network": self.network.state_dict(),
            "codes": self.codes.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "code_optimiser": self.code_optimiser.state_dict(),
            "schedulers": [s.state_dict() for s in self.schedulers],
            "history": self.history,
        }

    def _save(self, step: int) -> None:
        if self.context.is_main:
            write_torch(self.checkpoint, self._state(step))
        self.last_checkpoint_step = step
        self.context.barrier()

    def _resume(self) -> int:
        """Load a checkpoint of this run; returns the step to continue from (0: fresh).

        The run's identity leaves out the number of steps, so a checkpoint of a shorter
        schedule is continued: the learning rates halve at fixed steps and every step draws
        its batch from its own seed, so the result equals an uninterrupted run of the
        longer schedule."""
        if not self.checkpoint.exists():
            return 0
        try:
            state = torch.load(self.checkpoint, map_location=self.context.device, weights_only=True)
        except Exception as error:  # noqa: BLE001 - torch raises many types for a damaged file
            raise TrainingError(
                f"{self.checkpoint}: unreadable checkpoint ({one_line(error, 200)}); delete it to start over"
            ) from None
        if state.get("fingerprint") != self.run_fingerprint:
            logger.info("%s belongs to other params or data; starting over", self.checkpoint)
            return 0
        if int(state["step"]) > self.params.steps:
            # The schedule was shortened: a state past its end cannot be wound back.
            logger.info("%s is at step %d, past the %d steps asked for; starting over", self.checkpoint, state["step"], self.params.steps)
            return 0
        self.network.load_state_dict(state["network"])
        self.codes.load_state_dict(state["codes"])
        self.optimiser.load_state_dict(state["optimiser"])
        self.code_optimiser.load_state_dict(state["code_optimiser"])
        for scheduler, saved in zip(self.schedulers, state["schedulers"]):
            scheduler.load_state_dict(saved)
        self.history = list(state["history"])
        self.last_checkpoint_step = int(state["step"])
        logger.info("resuming from %s at step %d", self.checkpoint, state["step"])
        return int(state["step"])

    # logging -------------------------------------------------------------------------------
    def _open_log(self, resumed: bool):
        if not self.context.is_main:
            return None
        from dvclive import Live  # imported here: slow import, rank 0 only

        return Live(dir=str(self.log_dir), resume=resumed, save_dvc_exp=False, dvcyaml=None, report=None)

    def _flush_log(self, live, flushed: int) -> int:
        if live is None:
            return len(self.history)
        for entry in self.history[flushed:]:
            live.step = int(entry["step"])
            for name, value in entry.items():
                if name != "step":
                    live.log_metric(f"loss/{name}", value)
            live.next_step()
        return len(self.history)

    # the loop ------------------------------------------------------------------------------
    def run(self, loss_terms: LossFunction, on_step: Callable[[int], None] | None = None) -> TrainingResult:
        """Train from the last checkpoint (or step 0) to ``params.steps``.

        ``on_step(step)`` runs after every finished step (1-based), after any checkpoint.

        Raises:
            TrainingError: a loss term is not finite (the checkpoint on disk is kept).
        """
        start = self._resume()
        live = self._open_log(resumed=start > 0)
        flushed = len(self.history)
        names = list(self.weights)
        began = time.perf_counter()
        progress_every = max(1, self.params.steps // 20)
        for step in range(start, self.params.steps):
            terms = loss_terms(step)
            total = sum(self.weights[name] * terms[name] for name in names)
            self.optimiser.zero_grad(set_to_none=True)
            self.code_optimiser.zero_grad(set_to_none=True)
            total.backward()
            values = self.context.mean(
                torch.stack([terms[name].detach() for name in names] + [total.detach()]).double().cpu()
            )
            bad = [name for name, value in zip(names + ["total"], values.tolist()) if not math.isfinite(value)]
            if bad:
                kept = (
                    f"last good checkpoint {self.checkpoint} (step {self.last_checkpoint_step})"
                    if self.checkpoint.exists()
                    else "no checkpoint written yet"
                )
                raise TrainingError(
                    f"step {step + 1}: loss term '{bad[0]}' is {values[names.index(bad[0]) if bad[0] in names else -1].item()}; stopped, {kept}"
                )
            _average_gradients(self.parameters, self.codes, self.context)
            torch.nn.utils.clip_grad_norm_(self.parameters, self.params.grad_clip)
            self.optimiser.step()
            self.code_optimiser.step()
            for scheduler in self.schedulers:
                scheduler.step()
            self.codes.project(self.params.code_max_norm)
            done = step + 1
            if done % self.params.log_every == 0 or done == self.params.steps:
                self.history.append({"step": done, **dict(zip(names + ["total"], values.tolist()))})
            if done % self.params.checkpoint_every == 0 or done == self.params.steps:
                self._save(done)
                flushed = self._flush_log(live, flushed)
            if self.context.is_main and (done % progress_every == 0 or done == self.params.steps):
                _log_progress(done, start, self.params.steps, float(values[-1]), time.perf_counter() - began)
            if on_step is not None:
                on_step(done)
        if live is not None:
            live.end()
        final = {key: value for key, value in self.history[-1].items() if key != "step"} if self.history else {}
        return TrainingResult(self.params.steps, start, final, self.history, time.perf_counter() - began)


def _log_progress(done: int, start: int, steps: int, loss: float, seconds: float) -> None:
    """One console line: step, total loss, speed and the time left at that speed."""
    rate = (done - start) / seconds if seconds > 0 else 0.0
    left = (steps - done) / rate if rate > 0 else 0.0
    logger.info(
        "step %d/%d (%d%%): loss %.5g, %.2f steps/s, ETA %dm%02ds",
        done, steps, 100 * done // steps, loss, rate, int(left) // 60, int(left) % 60,
    )  # fmt: skip


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict:
    """A finished checkpoint's state (network, codes, step), for the stages downstream.

    Raises:
        TrainingError: missing or unreadable file, named in the message.
    """
    if not Path(path).exists():
        raise TrainingError(f"{path}: checkpoint missing (run the training stage first)")
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception as error:  # noqa: BLE001 - torch raises many types for a damaged file
        raise TrainingError(f"{path}: unreadable checkpoint ({one_line(error, 200)})") from None
