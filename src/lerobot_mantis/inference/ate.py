"""Mantis's adaptive temporal ensemble (ATE): when an env queries the model again before its chunk is spent.

An env queries at step t when t is on the grid t % n_action_steps == 0, or when the patches that moved between the
previous and the current primary frame ("dynamic") overlap the patches the instruction attends to ("targets", from
the env's latest query). See temporal_ensemble.py for how the predictions are then averaged and for the two
deliberate differences from the official loop.
"""

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

COSINE_EPS = 1e-8  # as the official code


def _top_mask(scores: Tensor, k: int) -> Tensor:
    """(B, N) bool mask of the k highest scores per row."""
    mask = torch.zeros_like(scores, dtype=torch.bool)
    return mask.scatter(1, scores.topk(k, dim=1).indices, True)


def target_patches(attention: Tensor, fraction: float) -> Tensor:
    """(B, N) mask of the top int(fraction * N) patches (at least one) by instruction -> image attention."""
    return _top_mask(attention, max(1, int(attention.shape[1] * fraction)))


def patch_blocks(frames: Tensor, grid: tuple[int, int]) -> Tensor:
    """(B, C, H, W) frames -> (B, rows * cols, C * H/rows * W/cols) pixel blocks in row-major token order."""
    batch, channels, height, width = frames.shape
    rows, cols = grid
    if height % rows or width % cols:
        raise ValueError(f"A {height}x{width} frame does not split into a {rows}x{cols} patch grid.")
    blocks = frames.reshape(batch, channels, rows, height // rows, cols, width // cols)
    return blocks.permute(0, 2, 4, 1, 3, 5).reshape(batch, rows * cols, -1)


def patch_similarity(previous: Tensor, current: Tensor, grid: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """(B, N) cosine similarity of the raw pixels of each patch between two frames, and whether it changed."""
    before, after = patch_blocks(previous, grid).float(), patch_blocks(current, grid).float()
    return F.cosine_similarity(before, after, dim=-1, eps=COSINE_EPS), (before != after).any(-1)


def dynamic_patches(previous: Tensor, current: Tensor, grid: tuple[int, int], fraction: float) -> Tensor:
    """(B, N) mask of the int(fraction * N) patches least similar between two frames, leaving out patches whose
    pixels did not change."""
    similarity, changed = patch_similarity(previous, current, grid)
    return _top_mask(-similarity, int(similarity.shape[1] * fraction)) & changed


class AdaptiveSchedule:
    """Decides, per env and step, whether ATE queries the model (see the module docstring)."""

    def __init__(self, n_action_steps: int, target_fraction: float, dynamic_fraction: float):
        self.n_action_steps = n_action_steps
        self.target_fraction = target_fraction
        self.dynamic_fraction = dynamic_fraction
        self.reset()

    def reset(self) -> None:
        """Back to step 0 with no frame and no targets."""
        self.step = 0
        self.previous: Tensor | None = None  # (B, C, H, W) primary frame of the previous step
        self.targets: Tensor | None = None  # (B, N) target patches of each env's latest query
        self.dynamic: Tensor | None = None  # (B, N) dynamic patches of the current step

    def due(self, frames: Tensor, grid: tuple[int, int]) -> Tensor:
        """(B,) bool: which envs query now. `frames` are the primary images as the backbone sees them, split
        into the (rows, cols) token grid; call once per step."""
        due = torch.full((frames.shape[0],), self.step % self.n_action_steps == 0, device=frames.device)
        if self.previous is not None:
            self.dynamic = dynamic_patches(self.previous, frames, grid, self.dynamic_fraction)
            due = due | (self.dynamic & self.targets).any(1)
        self.previous = frames
        self.step += 1
        return due

    def record(self, envs: Tensor, attention: Tensor) -> None:
        """Store the target patches of the envs that just queried: `attention` (n, N) for the True `envs`."""
        if self.targets is None:
            self.targets = torch.zeros(
                (envs.shape[0], attention.shape[1]), dtype=torch.bool, device=attention.device
            )
        self.targets = self.targets.index_put((envs,), target_patches(attention, self.target_fraction))
