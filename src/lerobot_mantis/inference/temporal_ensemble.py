"""Executing action chunks: temporal ensembling (ACT's rule) and Mantis's adaptive temporal ensemble (ATE).

`lerobot-eval` steps B envs through one policy and calls `reset()` once per batched rollout, so every piece of
state here is kept per env (the official code runs one env). Both pieces follow the official evaluation loop
(experiments/libero/run_libero_eval.py):

* `TemporalEnsembler`: every executed action is the weighted mean of all predictions made for that step,
  w_i = exp(-m * i) with i = 0 the oldest (LeRobot's ACT rule; m = 0.01).
* `AdaptiveSchedule`: an env queries the model at step t when t (counted from `reset()`) is on the absolute grid
  t % n_action_steps == 0 (the official `(t - 10) % query_frequency`, after its 10 settling steps), or when the
  patches that moved between the previous and the current primary frame ("dynamic") overlap the patches the
  instruction attends to ("targets", from the env's latest query).
  Since every query covers chunk_size >= n_action_steps steps, the grid alone guarantees that each step has a
  prediction; `TemporalEnsembler.pop` checks it.

Two deliberate differences from the official loop:
* The official loop decides at step t whether to query at t + 1, from the motion into frame t. Here step t decides
  for itself from the same motion, one step sooner.
* A patch whose pixels did not change at all is never dynamic. The official top-k ranks every patch, so a static
  scene still yields k "dynamic" patches picked by float noise, and a patch that stays black (cosine 0) is always
  "dynamic".
"""

import torch
from torch import Tensor


class TemporalEnsembler:
    """Per-env online weighted average of every chunk prediction that covers each upcoming step.

    LeRobot's `ACTTemporalEnsembler` keeps one count per future step shared by the whole batch and adds a chunk on
    every pop, so it needs every env to query every step. Here counts are per env, `add` takes a chunk for any
    subset of envs, and `pop` advances all envs by one step whether or not they queried (ATE). With a query for
    every env at every step it gives the same actions as ACT's.
    """

    def __init__(self, coeff: float, chunk_size: int):
        self.weights = torch.exp(-coeff * torch.arange(chunk_size, dtype=torch.float64))
        # Sum of the weights of the first c predictions, for c = 0..chunk_size.
        self.weight_sums = torch.cat([torch.zeros(1, dtype=torch.float64), self.weights.cumsum(0)])
        self.reset()

    def reset(self) -> None:
        """Forget all predictions."""
        self.mean: Tensor | None = None  # (B, chunk_size, A) running weighted mean per env and upcoming step
        self.count: Tensor | None = None  # (B, chunk_size) predictions averaged into each entry

    def add(self, chunks: Tensor, envs: Tensor) -> None:
        """Fold in chunks predicted now: `chunks` (n, chunk_size, A) for the n envs where `envs` (B,) is True."""
        if self.mean is None:
            self.mean = chunks.new_zeros((envs.shape[0], *chunks.shape[1:]))
            self.count = torch.zeros(self.mean.shape[:2], dtype=torch.long, device=chunks.device)
        count = self.count[envs]
        before = self.weight_sums.to(chunks.device)[count].to(chunks.dtype)[..., None]
        weight = self.weights.to(chunks.device)[count].to(chunks.dtype)[..., None]
        mean = (self.mean[envs] * before + chunks * weight) / (before + weight)
        # Out-of-place updates: lerobot-eval creates this state under torch.inference_mode().
        self.mean = self.mean.index_put((envs,), mean)
        self.count = self.count.index_put((envs,), count + 1)

    def pop(self) -> Tensor:
        """(B, A) ensembled actions of the current step; every env moves on to the next step."""
        if self.mean is None or not bool((self.count[:, 0] > 0).all()):
            missing = [] if self.mean is None else (self.count[:, 0] == 0).nonzero().flatten().tolist()
            raise RuntimeError(
                f"No prediction covers the current step (envs {missing or 'all'}): query first."
            )
        action = self.mean[:, 0]
        self.mean = torch.cat([self.mean[:, 1:], torch.zeros_like(self.mean[:, :1])], dim=1)
        self.count = torch.cat([self.count[:, 1:], torch.zeros_like(self.count[:, :1])], dim=1)
        return action
