"""Does a Mantis checkpoint do what the instruction says? Counterfactual instructions on a multi-object recording.

    .venv/bin/python benchmarks/instruction_following.py --policy-path <ckpt>/pretrained_model --dataset-root <dataset>

For the first frame of each episode, the recorded instruction is re-worded once per block colour ("the red block" ->
"the blue block", ...) and the policy's first action chunk is predicted for each, with the same noise seed. The block
the chunk heads for is the one whose direction from the gripper best matches the chunk's summed xy motion. For the
zone task, the frame where the instructed block first rises 5 cm above its start is probed the same way with the
zone's side swapped ("left" <-> "right"): the chunk should head for the instructed zone, and for the other one when
the side is swapped. `block_follow_rate` / `zone_follow_rate` are the fractions of probes that head where the
wording says (chance: 1/3 and 1/2); the recorded expert chunks are scored alike as a check of the read-out.
"""

import json
import re
from pathlib import Path

import numpy as np
import torch
from conditioning import checkpoint_arguments, load_policy, stack_frames
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_mantis.envs.fetch_multi import block_positions, destination_positions
from lerobot_mantis.envs.instructions import OBJECT_COLOURS

LIFT = 0.05  # m above its start: the instructed block is carried
SIDES = {"left": "right", "right": "left"}


def heading(motion: np.ndarray, origin: np.ndarray, candidates: np.ndarray) -> int:
    """Index of the candidate (n, 3) whose xy direction from `origin` best matches the xy `motion`."""
    directions = candidates[:, :2] - origin[:2]
    cosine = (
        directions @ motion[:2] / (np.linalg.norm(directions, axis=1) * np.linalg.norm(motion[:2]) + 1e-9)
    )
    return int(np.argmax(cosine))


class ChunkPredictor:
    """A checkpoint's first predicted action chunk, unnormalised, for one dataset frame and a given wording."""

    def __init__(self, policy_path: Path, seed: int):
        self.policy, self.preprocessor, self.postprocessor = load_policy(policy_path)
        self.seed = seed

    @torch.no_grad()
    def __call__(self, frame: dict, task: str) -> np.ndarray:
        batch = self.preprocessor(stack_frames([{**frame, "task": task}]))
        batch = {k: v for k, v in batch.items() if not k.startswith(ACTION)}
        generator = torch.Generator().manual_seed(self.seed)
        chunk = self.postprocessor(self.policy.predict_action_chunk(batch, generator=generator))
        return chunk[0, :, :3].sum(0).numpy()


def probe_episode(dataset: LeRobotDataset, start: int, end: int, predict: ChunkPredictor, chunk: int) -> dict:
    """Block and zone probes of one episode (frames start..end-1): lists of (followed, expert_followed)."""
    states = np.stack([dataset[i][OBS_STATE].numpy() for i in range(start, end)])
    blocks = block_positions(states)
    instructed = int(np.argmax(np.abs(blocks - blocks[0]).max(axis=(0, 2))))
    first = dataset[start]
    task = first["task"]
    named = next(c for c in OBJECT_COLOURS if re.search(rf"\b{c}\b", task))

    def expert_motion(i: int) -> np.ndarray:
        return sum(dataset[j][ACTION].numpy()[:3] for j in range(i, min(i + chunk, end)))

    result = {"block": [], "zone": []}
    grip = states[0, :3]
    expert = heading(expert_motion(start), grip, blocks[0]) == instructed
    for index, colour in enumerate(OBJECT_COLOURS):
        wording = re.sub(rf"\b{named}\b", colour, task)
        result["block"].append((heading(predict(first, wording), grip, blocks[0]) == index, expert))

    side = next((s for s in SIDES if re.search(rf"\b{s}\b", task)), None)
    lifted = np.flatnonzero(blocks[:, instructed, 2] > blocks[0, instructed, 2] + LIFT)
    if side is None or not len(lifted):
        return result
    at = int(lifted[0])
    zones = destination_positions(states[at])
    zone = int(np.argmin(np.linalg.norm(zones[:, :2] - blocks[-1, instructed, :2], axis=1)))
    carried = blocks[at, instructed]
    frame = dataset[start + at]
    expert = heading(expert_motion(start + at), carried, zones) == zone
    for wording, target in ((task, zone), (re.sub(rf"\b{side}\b", SIDES[side], task), 1 - zone)):
        result["zone"].append((heading(predict(frame, wording), carried, zones) == target, expert))
    return result


def main(argv: list[str] | None = None) -> dict:
    parser = checkpoint_arguments(__doc__)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    predict = ChunkPredictor(args.policy_path, args.seed)
    dataset = LeRobotDataset(f"local/{args.dataset_root.name}", root=args.dataset_root)
    episodes = dataset.meta.episodes
    probes = {"block": [], "zone": []}
    for e in range(min(args.episodes, dataset.meta.total_episodes)):
        start, end = int(episodes["dataset_from_index"][e]), int(episodes["dataset_to_index"][e])
        for kind, outcomes in probe_episode(
            dataset, start, end, predict, predict.policy.config.chunk_size
        ).items():
            probes[kind] += outcomes
    report = {"policy_path": str(args.policy_path), "dataset_root": str(args.dataset_root)}
    for kind, outcomes in probes.items():
        if outcomes:
            followed, expert = np.array(outcomes, dtype=float).T
            report[f"{kind}_probes"] = len(outcomes)
            report[f"{kind}_follow_rate"] = float(followed.mean())
            report[f"{kind}_expert_follow_rate"] = float(expert.mean())
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
