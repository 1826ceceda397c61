"""The base preset at its real widths and image sizes, on random weights: lerobot-train steps and select_action.

    .venv/bin/python benchmarks/base_preset_real_width.py [--dtype float32] [--batch-size 1] [--depth reduced]
        [--vae-blocks 2,2,2,3,3,3] [--device cpu] [--steps 1] [--estimate-batch 8]

`configs/policy/mantis_base.json` is built from the public configs of its parts (`paper_parts`, what a saved
checkpoint records), with the offline tokenizer at Qwen2.5-VL's vocabulary size and special-token ids, LIBERO's two
cameras (512 and 256 px) and a 7-D action. Every part has its real width. `--depth reduced` (the test's) keeps two
ViT blocks (a windowed and a full-attention one), one LLM layer and one connector, Sana and action-head block;
`--depth full` is the paper's model. `--vae-blocks` sets the blocks of the DC-AE's six stages (the real ones by
default; same widths and 32x compression with fewer). The steps go through lerobot-train's own `update_policy`, with
the preset's AdamW and scheduler and an Accelerator set up as lerobot-train sets it (mixed precision from the
policy's dtype; gradient checkpointing on, as in the preset); then `select_action` runs in each inference mode on one
observation. It prints each part's parameters, forward time, peak memory and the memory it keeps for backward, the
step's time and peak, select_action's latency, and the estimated training memory of the full-depth model on one GPU
in bf16 at `--estimate-batch` (8, the paper's per-GPU batch): weights, gradients and AdamW states of what the
finetune stage trains, exact from the full-depth build on the meta device, plus activations scaled from this run.
`scripts/gpu_check.sh` runs it at full depth on CUDA, where the step's peak is measured rather than estimated.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import threading
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import psutil
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim.factory import make_optimizer_and_scheduler
from lerobot.scripts.lerobot_train import update_policy
from lerobot.utils.constants import ACTION
from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

from lerobot_mantis.configuration_mantis import INFERENCE_MODES, MantisConfig
from lerobot_mantis.model.paper_parts import paper_part_configs
from lerobot_mantis.modeling_mantis import MantisPolicy
from lerobot_mantis.tools.meta_policy import meta_policy

PRESET = Path(__file__).resolve().parents[1] / "configs" / "policy" / "mantis_base.json"
PRIMARY, WRIST = "observation.images.image", "observation.images.image2"
PRIMARY_SIZE, WRIST_SIZE, ACTION_DIM = 512, 256, 7
GB = 1024**3
# Repeated blocks of each part at the reduced depth.
REDUCED = {"ViT + merger": 2, "LLM": 1, "connector": 1, "Sana": 1, "action head": 1}
# Parameters the finetune stage trains in the base preset: all but the ViT (with its merger) and the DC-AE.
FINETUNE_PREFIXES = (
    "backbone.vlm.model.language_model.",
    "dvf_head.connector.",
    "dvf_head.transformer.",
    "action_head.",
)


def base_config(
    dtype: str = "bfloat16", depth: str = "reduced", vae_blocks: list[int] | None = None, device: str = "cpu"
) -> MantisConfig:
    """The base preset with its parts built from configs at their real widths; `depth` "reduced" or "full";
    `vae_blocks` the blocks of each of the DC-AE's six stages, encoder and decoder (None: the real ones)."""
    parts = paper_part_configs(MantisConfig.from_preset(PRESET, device=device))
    depths = {}
    if depth == "reduced":
        vision = parts["vlm_config"]["vision_config"]
        # Block 0 attends within 112 px windows, block 1 over the whole image, as blocks 0 and 7 of the 32 do.
        parts["vlm_config"]["vision_config"] = {
            **vision,
            "depth": REDUCED["ViT + merger"],
            "fullatt_block_indexes": [1],
        }
        parts["vlm_config"]["num_hidden_layers"] = REDUCED["LLM"]
        parts["sana_config"]["num_layers"] = REDUCED["Sana"]
        depths = {
            "connector_num_layers": REDUCED["connector"],
            "action_head_num_layers": REDUCED["action head"],
        }
    elif depth != "full":
        raise ValueError(f"depth must be 'reduced' or 'full', got {depth!r}")
    if vae_blocks is not None:
        parts["vae_config"]["encoder_layers_per_block"] = list(vae_blocks)
        parts["vae_config"]["decoder_layers_per_block"] = list(vae_blocks)
    # processor_name None: the offline tokenizer, which takes Qwen's special-token ids from this VLM config.
    config = MantisConfig.from_preset(
        PRESET, **parts, **depths, dtype=dtype, device=device, processor_name=None
    )
    config.input_features = {
        PRIMARY: PolicyFeature(FeatureType.VISUAL, (3, PRIMARY_SIZE, PRIMARY_SIZE)),
        WRIST: PolicyFeature(FeatureType.VISUAL, (3, WRIST_SIZE, WRIST_SIZE)),
    }
    config.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return config


def train_batch(config: MantisConfig, batch_size: int, device: str = "cpu", seed: int = 0) -> dict:
    """A normalised LIBERO-shaped training batch as lerobot-train hands it to the policy (current + future frame)."""
    g = torch.Generator().manual_seed(seed)
    frames = len(config.observation_delta_indices)
    batch = {
        PRIMARY: torch.rand(batch_size, frames, 3, PRIMARY_SIZE, PRIMARY_SIZE, generator=g),
        WRIST: torch.rand(batch_size, frames, 3, WRIST_SIZE, WRIST_SIZE, generator=g),
        f"{PRIMARY}_is_pad": torch.zeros(batch_size, frames, dtype=torch.bool),
        f"{WRIST}_is_pad": torch.zeros(batch_size, frames, dtype=torch.bool),
        ACTION: torch.rand(batch_size, config.chunk_size, ACTION_DIM, generator=g) * 2 - 1,
        f"{ACTION}_is_pad": torch.zeros(batch_size, config.chunk_size, dtype=torch.bool),
    }
    batch = {key: value.to(device) for key, value in batch.items()}
    tasks = ["put the black bowl on the plate", "open the top drawer of the cabinet and put the bowl inside"]
    return {**batch, "task": [tasks[i % 2] for i in range(batch_size)]}


def observation(batch: dict) -> dict:
    """The first sample's current frames and instruction, as lerobot-eval hands one env's to select_action."""
    return {PRIMARY: batch[PRIMARY][:1, 0], WRIST: batch[WRIST][:1, 0], "task": batch["task"][:1]}


def make_accelerator(config: MantisConfig):
    """The Accelerator lerobot-train builds for this policy config (mixed precision from its dtype)."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    return Accelerator(
        step_scheduler_with_optimizer=False,
        mixed_precision={"bfloat16": "bf16", "float32": "no"}[config.dtype],
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        cpu=config.device == "cpu",
    )


@dataclass
class StepResult:
    """What the lerobot-train steps gave; the gradients are those of the first step."""

    loss: float
    outputs: dict
    seconds: list[float]
    gpu_mem_gb: float | None  # lerobot-train's own peak figure of the last step (CUDA only)
    with_grad: set[str]  # parameters holding a gradient when the optimizer was called
    finite_grads: bool
    frozen_rows_zero: bool  # the embedding's frozen (text) rows got a zero gradient
    moved_rows: int  # embedding rows with a nonzero gradient


def train_steps(policy: MantisPolicy, batch: dict, steps: int = 1, update: bool = True) -> StepResult:
    """`steps` steps of lerobot-train on `batch`: its Accelerator, optimizer and scheduler presets,
    `accelerator.prepare` and its own `update_policy`. A step pre-hook of the optimizer reads the gradients as AdamW
    gets them; with `update=False` it then releases them, so that AdamW moves nothing and allocates no state."""
    config = policy.config
    accelerator = make_accelerator(config)
    setup = SimpleNamespace(
        use_policy_training_preset=True,
        optimizer=config.get_optimizer_preset(),
        scheduler=config.get_scheduler_preset(),
        steps=1000,
    )
    optimizer, scheduler = make_optimizer_and_scheduler(setup, policy)
    embedding = policy.backbone.vlm.get_input_embeddings().weight
    trainable_rows = policy._row_freeze.trainable_rows.to(embedding.device)
    seen = {}

    def read_grads(*_):
        if not seen:
            grads = {name: p.grad for name, p in policy.named_parameters() if p.grad is not None}
            moved = embedding.grad.abs().amax(1) > 0
            seen.update(
                with_grad=set(grads),
                finite=all(bool(torch.isfinite(g).all()) for g in grads.values()),
                frozen_rows_zero=not bool(moved[~trainable_rows].any()),
                moved_rows=int(moved.sum()),
            )
        if not update:
            policy.zero_grad(set_to_none=True)

    optimizer.register_step_pre_hook(read_grads)
    policy, optimizer, scheduler = accelerator.prepare(policy, optimizer, scheduler)
    meters = {
        name: AverageMeter(name, ":.3f") for name in ("loss", "grad_norm", "lr", "update_s", "gpu_mem_gb")
    }
    metrics = MetricsTracker(batch[ACTION].shape[0], 1000, 10, meters)
    seconds = []
    for _ in range(steps):
        metrics, outputs = update_policy(
            metrics, policy, batch, optimizer, config.optimizer_grad_clip_norm, accelerator, scheduler
        )
        seconds.append(metrics.update_s.val)
    return StepResult(
        loss=metrics.loss.val,
        outputs=outputs,
        seconds=seconds,
        gpu_mem_gb=metrics.gpu_mem_gb.val if metrics.gpu_mem_gb.count else None,
        with_grad=seen["with_grad"],
        finite_grads=seen["finite"],
        frozen_rows_zero=seen["frozen_rows_zero"],
        moved_rows=seen["moved_rows"],
    )


def select_actions(policy: MantisPolicy, obs: dict, rounds: int = 1) -> dict[str, tuple[torch.Tensor, float]]:
    """The first action of each inference mode after a reset (a querying step) and its median latency in seconds
    over `rounds` resets."""
    actions = {}
    for mode in INFERENCE_MODES:
        policy.config.inference_mode = mode
        times = []
        for _ in range(rounds):
            policy.reset()
            start = time.perf_counter()
            action = policy.select_action(obs)
            _sync(action.device)
            times.append(time.perf_counter() - start)
        actions[mode] = (action, statistics.median(times))
    return actions


# ----------------------------------------------------------------------------------------------- measurement


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Memory:
    """Memory in use and its peak since `reset`: CUDA's allocator statistics, or on CPU the process's resident
    memory, sampled every 2 ms (it also counts memory the allocator has freed but not returned)."""

    def __init__(self, device: torch.device):
        self.device = device
        self._process = psutil.Process()
        self._peak = 0
        self._stop = threading.Event()
        if device.type != "cuda":
            threading.Thread(target=self._sample, daemon=True).start()

    def _sample(self) -> None:
        while not self._stop.wait(0.002):
            self._peak = max(self._peak, self._process.memory_info().rss)

    def now(self) -> int:
        if self.device.type == "cuda":
            return torch.cuda.memory_allocated(self.device)
        return self._process.memory_info().rss

    def reset(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
        self._peak = self.now()

    def peak(self) -> int:
        if self.device.type == "cuda":
            return torch.cuda.max_memory_allocated(self.device)
        return max(self._peak, self.now())

    def close(self) -> None:
        self._stop.set()


@dataclass
class PartRecord:
    seconds: list[float] = field(default_factory=list)
    peak: int = 0  # the largest memory in use during the part's forward, over the memory at its start
    kept: int = 0  # bytes the part keeps for backward: saved tensors outside checkpoints, checkpointed inputs
    per_block: int = (
        0  # of which one repeated block keeps (its input, plus what it saves when not checkpointed)
    )


class PartMeter:
    """Forward time, peak memory and memory kept for backward of the policy's parts, from module hooks and a
    saved-tensors hook (`with meter:` around the steps). A saved tensor counts once per storage, parameters
    excluded, while autograd still holds it (a weak reference tells): inside a checkpointed block only its inputs
    are saved this way (the checkpoint's own hooks take the rest), and a frozen block's checkpoint is freed at once.
    Kept memory is read after each part's forward, so the last reading of a step is its whole forward."""

    def __init__(self, policy: MantisPolicy, memory: Memory):
        vlm = policy.backbone.vlm.model
        self.parts = {
            "ViT + merger": vlm.visual,
            "LLM": vlm.language_model,
            "DC-AE encoder": policy.dvf_head.vae.encoder,
            "connector": policy.dvf_head.connector,
            "Sana": policy.dvf_head.transformer,
            "action head": policy.action_head,
        }
        self.memory = memory
        self.records = {name: PartRecord() for name in [*self.parts, "rest of the policy"]}
        self.overall_peak = 0
        self._active: list[tuple[str, float, int]] = []
        self._block: list[int] | None = None  # [input bytes, bytes first saved inside] of the running block
        self._saved: dict[int, tuple[str, int, list[weakref.ref]]] = {}  # storage -> part, bytes, its tensors
        self._parameters = {p.untyped_storage().data_ptr() for p in policy.parameters()}
        self._handles = []
        for name, module in self.parts.items():
            self._handles.append(module.register_forward_pre_hook(self._enter(name)))
            self._handles.append(module.register_forward_hook(self._leave))
        blocks = set(MantisPolicy._fsdp_wrap_modules)
        for module in policy.modules():
            if type(module).__name__ in blocks and any(p.requires_grad for p in module.parameters()):
                self._handles.append(module.register_forward_pre_hook(self._enter_block))
                self._handles.append(module.register_forward_hook(self._leave_block))
        self._hooks = torch.autograd.graph.saved_tensors_hooks(self._pack, lambda tensor: tensor)

    def __enter__(self) -> PartMeter:
        self._hooks.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._hooks.__exit__(*exc)
        _sync(self.memory.device)
        self.overall_peak = max(self.overall_peak, self.memory.peak())
        for handle in self._handles:
            handle.remove()

    @staticmethod
    def _alive(refs: list[weakref.ref]) -> bool:
        return any(ref() is not None for ref in refs)

    def _pack(self, tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        key = storage.data_ptr()
        if key not in self._parameters:
            entry = self._saved.get(key)
            if entry is None or not self._alive(entry[2]):  # new, or a freed storage's address reused
                name = self._active[-1][0] if self._active else "rest of the policy"
                entry = self._saved[key] = (name, storage.nbytes(), [])
                if self._block is not None:
                    self._block[1] += storage.nbytes()
            entry[2].append(weakref.ref(tensor))
        return tensor

    def _read_kept(self) -> None:
        kept = dict.fromkeys(self.records, 0)
        for name, size, refs in self._saved.values():
            if self._alive(refs):
                kept[name] += size
        for name, size in kept.items():
            self.records[name].kept = size

    def _enter_block(self, module, args) -> None:
        if torch.is_grad_enabled() and module.training:
            self._block = [args[0].untyped_storage().nbytes() if args else 0, 0]

    def _leave_block(self, module, args, output) -> None:
        # A checkpointed block's input was saved before the block ran; an unchecked one saves it inside.
        if self._block is not None and self._active:
            record = self.records[self._active[-1][0]]
            record.per_block = max(record.per_block, self._block[1] or self._block[0])
        self._block = None

    def _enter(self, name):
        def hook(module, args):
            _sync(self.memory.device)
            self.overall_peak = max(self.overall_peak, self.memory.peak())
            self.memory.reset()
            self._active.append((name, time.perf_counter(), self.memory.now()))

        return hook

    def _leave(self, module, args, output) -> None:
        _sync(self.memory.device)
        name, start, used = self._active.pop()
        record = self.records[name]
        record.seconds.append(time.perf_counter() - start)
        peak = self.memory.peak()
        self.overall_peak = max(self.overall_peak, peak)
        record.peak = max(record.peak, peak - used)
        if torch.is_grad_enabled():
            self._read_kept()


def static_bytes(policy: MantisPolicy) -> dict[str, int]:
    """Weights (and buffers), gradients and AdamW states (two per trainable parameter, in its dtype)."""
    weights = sum(t.numel() * t.element_size() for t in [*policy.parameters(), *policy.buffers()])
    trainable = sum(p.numel() * p.element_size() for p in policy.parameters() if p.requires_grad)
    return {"weights": weights, "gradients": trainable, "AdamW states": 2 * trainable}


def block_counts(config: MantisConfig) -> dict[str, int]:
    """Repeated blocks of each part, whose kept activations grow with depth."""
    vlm = config.vlm_config
    return {
        "ViT + merger": vlm["vision_config"]["depth"],
        "LLM": vlm.get("text_config", vlm)["num_hidden_layers"],
        "connector": config.connector_num_layers,
        "Sana": config.sana_config["num_layers"],
        "action head": config.action_head_num_layers,
    }


def activation_estimate(
    records: dict[str, PartRecord], measured: MantisConfig, target: MantisConfig, batch_ratio: float
) -> int:
    """Activations of a step of `target`: what each part keeps for backward, with one block's share more per
    block that `target` has beyond the measured ones, plus the largest working set of one part's forward (a block,
    the DC-AE encode); all scaled by the batch."""
    have, want = block_counts(measured), block_counts(target)
    kept = sum(r.kept + r.per_block * (want.get(n, 0) - have.get(n, 0)) for n, r in records.items())
    working = max(max(record.peak - record.kept, 0) for record in records.values())
    return int(batch_ratio * (kept + working))


def optimizer_temporaries(policy: MantisPolicy, foreach: bool) -> int:
    """Bytes of the temporaries of an AdamW step: with `foreach` (CUDA's default) one per parameter of the largest
    dtype bucket of a param group (`get_optim_params`: matrices, vectors, the row-masked embedding); without (CPU)
    two of the largest parameter."""
    trainable = [p for p in policy.parameters() if p.requires_grad]
    if not foreach:
        return 2 * max(p.numel() * p.element_size() for p in trainable)
    masked = {id(weight) for weight in policy._row_freeze.weights}
    buckets = {}
    for p in trainable:
        key = ("embedding" if id(p) in masked else p.ndim >= 2, p.dtype)
        buckets[key] = buckets.get(key, 0) + p.numel() * p.element_size()
    return max(buckets.values())


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def run(args: argparse.Namespace) -> None:
    """Build, train, select actions and print the figures."""
    torch.manual_seed(0)
    device = torch.device(args.device)
    memory = Memory(device)
    start = time.perf_counter()
    config = base_config(args.dtype, args.depth, args.vae_blocks, args.device)
    policy = MantisPolicy(config).to(device)
    _sync(device)
    build_s = time.perf_counter() - start
    static = static_bytes(policy)
    built = memory.now()
    print(
        f"base preset, depth {args.depth}, DC-AE blocks per stage {args.vae_blocks or 'real'}, {args.dtype} on "
        f"{torch.cuda.get_device_name(device) if device.type == 'cuda' else 'CPU'}, batch {args.batch_size}, "
        f"torch threads {torch.get_num_threads()}; built in {build_s:.1f} s"
    )
    print(
        f"memory after build {memory.now() / GB:.2f} GB (parameters and buffers {static['weights'] / GB:.2f} GB)"
    )

    batch = train_batch(policy.config, args.batch_size, args.device)
    memory.reset()
    with PartMeter(policy, memory) as meter:
        result = train_steps(policy, batch, steps=args.steps)
    step_peak = max(meter.overall_peak, int((result.gpu_mem_gb or 0) * GB))
    steps = ", ".join(f"{s:.2f}" for s in result.seconds)
    print(f"\ntraining steps (update_policy): {steps} s; peak memory {step_peak / GB:.2f} GB")
    print(f"  loss {result.loss:.4f}; " + ", ".join(f"{k} {v:.4f}" for k, v in result.outputs.items()))
    print(
        f"  gradients on {len(result.with_grad)} tensors, all finite: {result.finite_grads}; embedding rows "
        f"with a gradient {result.moved_rows}, frozen rows untouched: {result.frozen_rows_zero}"
    )
    counts = {name: sum(p.numel() for p in module.parameters()) for name, module in meter.parts.items()}
    print(
        f"\n{'part (forward, 1st step)':<22} {'params':>9} {'time':>9} {'peak':>9} {'kept for backward':>18} "
        f"{'per block':>10}"
    )
    for name, record in meter.records.items():
        params = f"{counts[name] / 1e6:8.1f}M" if name in counts else f"{'':9}"
        seconds = f"{record.seconds[0]:8.2f}s" if record.seconds else f"{'':9}"
        print(
            f"{name:<22} {params} {seconds} {record.peak / GB:7.2f}GB {record.kept / GB:16.3f}GB "
            f"{record.per_block / GB:8.3f}GB"
        )

    obs = observation(batch)
    policy.eval()
    gc.collect()  # the optimizer and its states, with the Accelerator that held them
    memory.reset()
    before = memory.now()
    actions = select_actions(policy, obs, rounds=args.rounds)
    print(
        f"\nselect_action, one observation, a querying step (median of {args.rounds}); memory {before / GB:.2f} GB "
        f"before, peak {memory.peak() / GB:.2f} GB"
    )
    for mode, (action, seconds) in actions.items():
        print(f"  {mode:<18} {seconds * 1000:9.0f} ms  action {tuple(action.shape)} {action.dtype}")
    memory.close()

    # The peak of a step: weights, gradients and AdamW states, plus the larger of the activations (forward and
    # backward) and the optimizer step's temporaries (after backward has freed the activations).
    foreach = device.type == "cuda"
    here = activation_estimate(meter.records, policy.config, policy.config, 1.0)
    predicted = built + static["gradients"] + static["AdamW states"]
    predicted += max(here, optimizer_temporaries(policy, foreach))
    print(
        f"\nthe estimate's formula on this run: {predicted / GB:.2f} GB (memory after build, gradients, AdamW states, "
        f"the larger of activations {here / GB:.2f} GB and the optimizer's temporaries); measured peak "
        f"{step_peak / GB:.2f} GB"
    )
    full = meta_policy(base_config("bfloat16", "full"))
    fixed = static_bytes(full)
    activations = activation_estimate(
        meter.records, policy.config, full.config, args.estimate_batch / args.batch_size
    )
    temporaries = optimizer_temporaries(full, foreach=True)
    print(
        f"estimate: full-depth base preset, bf16, batch {args.estimate_batch}, one GPU, gradient checkpointing, "
        f"activations scaled from this {args.dtype} run"
    )
    for name, value in {**fixed, "activations": activations, "AdamW step temporaries": temporaries}.items():
        print(f"  {name:<24} {value / GB:6.1f} GB")
    print(f"  {'peak':<24} {(sum(fixed.values()) + max(activations, temporaries)) / GB:6.1f} GB")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dtype", choices=("bfloat16", "float32"), default="float32")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--depth", choices=("reduced", "full"), default="reduced")
    parser.add_argument(
        "--vae-blocks",
        type=lambda text: [int(n) for n in text.split(",")],
        default=None,
        help="blocks of the DC-AE's six stages, e.g. 0,1,1,1,1,1 (default: the real 2,2,2,3,3,3 / 3,3,3,3,3,3)",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--steps", type=int, default=1, help="training steps (the first one includes warm-up)"
    )
    parser.add_argument("--rounds", type=int, default=1, help="select_action queries per mode (median)")
    parser.add_argument("--estimate-batch", type=int, default=8)
    run(parser.parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
