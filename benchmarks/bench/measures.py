"""What the harness measures besides lerobot-eval's success: the do-nothing floor, the held-out action error, the
speed probe, and a cell's result JSON."""

import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from .plan import Budget, Cell, train_args
from .store import Layout, machine_info, write_json
from .tasks import FETCH_CAMERA_SIZE


def cell_result(
    cell: Cell, budget: Budget, record: dict, train: dict, evaluations: list[dict], cell_s: float
) -> dict:
    """A cell's result JSON from its recording, training and evaluation summaries (the last evaluation is final)."""
    final = evaluations[-1]
    return {
        **cell.describe(),
        "id": cell.id,
        "budget": budget.name,
        "success": final["success"],
        "n_episodes": final["n_episodes"],
        "inferences_per_episode": final.get("inferences_per_episode"),
        "inferences_per_step": final.get("inferences_per_step"),
        "convergence": [
            {"step": e["step"], "success": e["success"], "success_last_step": e.get("success_last_step")}
            for e in evaluations
        ],
        "wrong_object": final.get("wrong_object"),
        "wrong_destination": final.get("wrong_destination"),
        "train": train,
        "expert_success_rate": record.get("expert_success_rate"),
        # The work this cell did itself: a training or evaluation shared with an earlier cell counts there.
        "wall_s": {
            "record": 0.0 if record.get("reused") else record["seconds"],
            "train": 0.0 if train.get("reused") else train["wall_s"],
            "eval": sum(e["wall_s"] for e in evaluations if not e.get("reused")),
            "cell": cell_s,
        },
        "cpu_s": {
            "train": 0.0 if train.get("reused") else train.get("cpu_s", 0.0),
            "eval": sum(e.get("cpu_s", 0.0) for e in evaluations if not e.get("reused")),
        },
        "machine": machine_info(),
    }


def do_nothing_success(task: str, seeds: range) -> dict:
    """Success of a policy that never moves (zero actions) on the Fetch scenes of `seeds`: the floor every learner
    gets for free, since some scenes start with the object already at its goal."""
    import numpy as np

    from lerobot_mantis.envs import FetchEnv, make_fetch_env

    env_cfg = FetchEnv(task=task, front_size=FETCH_CAMERA_SIZE, wrist_size=FETCH_CAMERA_SIZE)
    env = make_fetch_env(task, **env_cfg.gym_kwargs)
    solved = []
    try:
        for seed in seeds:
            env.reset(seed=seed)
            success = terminated = truncated = False
            while not (terminated or truncated):
                _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, np.float32))
                success |= bool(info["is_success"])  # lerobot-eval's criterion: success at any step
            solved.append(success)
    finally:
        env.close()
    return {"task": task, "seeds": list(seeds), "solved": solved, "success": 100.0 * statistics.mean(solved)}


def held_out_action_error(checkpoint: Path, dataset_root: Path) -> dict:
    """Mean squared error between a checkpoint's first predicted action, clipped to Fetch's action space [-1, 1] as
    the env executes it, and the expert's, over every frame of the held-out expert episodes at `dataset_root`: a
    learning signal comparable across policies (each un-normalises its own way) that still moves while success sits
    at the do-nothing floor. Each of those frames is a fresh model query, so the same pass times `select_action`
    (median ms), at the CLIs' torch threads (OMP_NUM_THREADS) and from a fixed noise seed, so that a diffusion
    head's error does not move between two passes over the same checkpoint."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.constants import ACTION

    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.device = "cpu"
    policy = get_policy_class(config.type).from_pretrained(checkpoint, config=config).eval()
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    dataset = LeRobotDataset(f"local/{dataset_root.name}", root=dataset_root)
    keys = [k for k in dataset.features if k.startswith("observation.")]
    errors, latencies = [], []
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", torch.get_num_threads())))
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(0)
        for index in tqdm(range(len(dataset)), desc="held-out frames", leave=False):
            frame = dataset[index]
            policy.reset()  # a fresh query: the first action of a new chunk
            batch = preprocessor({k: frame[k] for k in keys} | {"task": frame["task"]})
            start = time.perf_counter()
            predicted = policy.select_action(batch)
            latencies.append(time.perf_counter() - start)
            action = postprocessor(predicted).clamp(-1.0, 1.0)
            errors.append(torch.mean((action[0] - frame[ACTION]) ** 2).item())
    return {
        "action_mse": statistics.mean(errors),
        "frames": len(errors),
        "episodes": dataset.num_episodes,
        "select_action_ms": 1e3 * statistics.median(latencies),
        "torch_threads": torch.get_num_threads(),
        "load_average": os.getloadavg()[0],  # other work on the box slows the queries
    }


def constant_action_errors(dataset_root: Path, train_root: Path) -> dict:
    """The held-out action error of two constant predictors, the scale that makes a policy's error readable:
    always the zero action, and always the mean action of the training recording."""
    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.constants import ACTION

    def actions(root: Path) -> torch.Tensor:
        return torch.stack(
            list(LeRobotDataset(f"local/{root.name}", root=root).hf_dataset.with_format("torch")[ACTION])
        )

    held_out, train_mean = actions(dataset_root), actions(train_root).mean(dim=0)
    return {
        "zero_action_mse": torch.mean(held_out**2).item(),
        "training_mean_action_mse": torch.mean((held_out - train_mean) ** 2).item(),
    }


@dataclass
class ProbeSetup:
    """What lerobot-train builds for one policy: its config, dataset, policy, preprocessor and optimizer."""

    cfg: Any  # TrainPipelineConfig
    dataset: Any  # LeRobotDataset
    policy: Any  # PreTrainedPolicy
    preprocessor: Any
    optimizer: Any


def speed_probe(layout: Layout, policy: str, size: str, out: Path) -> None:
    """Time lerobot-train's step and one `select_action` query of one policy in this process; write `out`."""
    import resource

    import torch

    budget = layout.budget
    dataset_root = layout.dataset_root(budget.focus_task)
    setup = _probe_setup(policy, size, dataset_root, budget)
    step_times = _train_step_times(setup, budget.speed_steps, desc=f"{policy} train steps")
    latencies = _query_latencies(setup, dataset_root, budget.speed_repeats, desc=f"{policy} select_action")
    params = sum(p.numel() for p in setup.policy.parameters())
    trainable = sum(p.numel() for p in setup.policy.parameters() if p.requires_grad)
    write_json(
        out,
        {
            "policy": policy,
            "size": size,
            "params_m": params / 1e6,
            "trainable_params_m": trainable / 1e6,
            "batch_size": setup.cfg.batch_size,
            "train_step_s": statistics.median(step_times),
            "select_action_ms": 1e3 * statistics.median(latencies),
            "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,  # Linux: KiB
            "torch_threads": torch.get_num_threads(),
            "load_average_after": os.getloadavg(),  # other work on the machine inflates every time above
        },
    )


def _probe_setup(policy: str, size: str, dataset_root: Path, budget: Budget) -> ProbeSetup:
    """Build what lerobot-train builds from the run's arguments (policy `size`, seed 0), without training."""
    import tempfile

    import draccus
    import torch
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_dataset
    from lerobot.optim.factory import make_optimizer_and_scheduler
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    with tempfile.TemporaryDirectory() as tmp:
        args = train_args(policy, size, "vanilla", dataset_root, Path(tmp) / "train", budget, seed=0)
        cfg = draccus.parse(TrainPipelineConfig, args=args)
    cfg.validate()
    torch.manual_seed(0)
    dataset = make_dataset(cfg)
    policy_model = make_policy(cfg.policy, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(cfg.policy, dataset_stats=dataset.meta.stats)
    optimizer, _ = make_optimizer_and_scheduler(cfg, policy_model)
    return ProbeSetup(cfg, dataset, policy_model, preprocessor, optimizer)


def _train_step_times(setup: ProbeSetup, steps: int, desc: str) -> list[float]:
    """Seconds of each of `steps` training steps (update only, batches loaded before the clock starts), after one
    warm-up step."""
    import torch

    cfg, dataset, policy_model = setup.cfg, setup.dataset, setup.policy
    loader = iter(
        torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=True)
    )

    def train_step() -> float:
        batch = next(loader)
        start = time.perf_counter()
        for key in dataset.meta.camera_keys:
            batch[key] = batch[key].float() / 255.0
        loss, _ = policy_model.forward(setup.preprocessor(batch))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy_model.parameters(), cfg.optimizer.grad_clip_norm)
        setup.optimizer.step()
        setup.optimizer.zero_grad()
        return time.perf_counter() - start

    policy_model.train()
    train_step()  # warm-up
    return [train_step() for _ in tqdm(range(steps), desc=desc)]


def _query_latencies(setup: ProbeSetup, dataset_root: Path, repeats: int, desc: str) -> list[float]:
    """Seconds of each of `repeats` `select_action` queries on the dataset's first frame, after one warm-up query."""
    import torch
    from lerobot.datasets import LeRobotDataset

    frame = LeRobotDataset(setup.dataset.meta.repo_id, root=dataset_root)[0]
    observation = {
        key: value.unsqueeze(0) for key, value in frame.items() if key.startswith("observation.")
    } | {"task": [frame["task"]]}
    policy_model = setup.policy
    policy_model.eval()

    def query() -> float:
        policy_model.reset()  # empty the action queue, so that select_action runs the model
        batch = setup.preprocessor(dict(observation))
        start = time.perf_counter()
        with torch.no_grad():
            policy_model.select_action(batch)
        return time.perf_counter() - start

    query()
    return [query() for _ in tqdm(range(repeats), desc=desc)]
