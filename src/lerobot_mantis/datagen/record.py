"""Record scripted-expert Fetch demonstrations as a LeRobotDataset (v3, PNG image storage).

``mantis-record --task FetchPush-v4 --episodes 100 --root data/fetch_push`` runs the expert on seeds
``seed .. seed+episodes-1`` and keeps the successful episodes (all of them with ``--keep-failures``). The
dataset uses the keys the ``fetch`` env gives a policy at evaluation time: ``observation.images.front``,
``observation.images.wrist``, ``observation.state`` and ``action``, at 25 fps, with the episode's
instruction as the per-frame ``task``. The multi-object tasks record their ``id`` instructions only: their
``paraphrase`` and ``reasoning`` sets are out-of-distribution evaluation sets and are refused.

Interrupt safety: the dataset is written into a hidden staging folder next to ``root`` and renamed to
``root`` only once finalized, so ``root`` never holds a half-written dataset. On Ctrl-C (KeyboardInterrupt) or
SIGTERM (`Terminated`, what ``timeout`` and job schedulers send) the unfinished episode is dropped, the finished
ones are finalized and moved to ``root`` (nothing is left if none had finished), and the interrupt is re-raised
(exit code 130, or 143 for SIGTERM). Either signal during ``add_frame``, ``save_episode`` or the final clean-up is
held until that is done. A signal the process was started with ignored (SIGINT in a script's ``... &`` job)
stays ignored throughout. Any other exception discards the staging folder and leaves nothing.
"""

import argparse
import contextlib
import fcntl
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import datasets
from lerobot.configs import FeatureType
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE
from tqdm import tqdm

from lerobot_mantis.envs.experts import make_expert
from lerobot_mantis.envs.fetch import (
    MULTI_OBJECT_TASKS,
    FetchEnv,
    FetchPixelObservation,
    check_task,
    make_fetch_env,
)
from lerobot_mantis.envs.instructions import ALL_INSTRUCTION_SETS, check_instruction_set

IMAGE_WRITER_THREADS = 2  # PNG encoding off the simulation thread


class Terminated(KeyboardInterrupt):
    """SIGTERM during a recording: it stops the recording the way Ctrl-C does."""


class RecordingError(RuntimeError):
    """A recording that cannot be written or kept no episode; the CLIs report it in one line with exit code 2."""


def dataset_features(env_cfg: FetchEnv) -> dict:
    """LeRobotDataset features matching what `env_cfg` feeds a policy (same keys, HWC images, float32)."""
    features = {}
    for key, feature in env_cfg.features.items():
        if feature.type is FeatureType.VISUAL:
            spec = {"dtype": "image", "shape": feature.shape, "names": ["height", "width", "channels"]}
        else:
            spec = {"dtype": "float32", "shape": feature.shape, "names": None}
        features[env_cfg.features_map[key]] = spec
    return features


def _in_main_thread() -> bool:
    """Whether signal handlers can be installed here (only the main thread can)."""
    return threading.current_thread() is threading.main_thread()


def _raise_terminated(signum, frame):
    raise Terminated


@contextlib.contextmanager
def _sigterm_interrupts():
    """Turn SIGTERM inside the block into `Terminated`, so that it stops a recording as Ctrl-C does."""
    if not _in_main_thread() or signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _interrupts_deferred():
    """Hold a Ctrl-C or SIGTERM that arrives inside the block and raise it when the block is done."""
    if not _in_main_thread():
        yield
        return
    received = []
    previous = {
        signum: signal.signal(signum, lambda signum, _: received.append(signum))
        for signum in (signal.SIGINT, signal.SIGTERM)
        if signal.getsignal(signum) is not signal.SIG_IGN
    }
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if signal.SIGTERM in received:
        raise Terminated
    if received:
        raise KeyboardInterrupt


def add_frame(dataset: LeRobotDataset, frame: dict) -> None:
    """`dataset.add_frame`, holding Ctrl-C and SIGTERM until it returns: an interrupt inside its image queue's `put`
    can swallow a later wakeup of the image-writer threads, and finalizing would then wait for them forever."""
    with _interrupts_deferred():
        dataset.add_frame(frame)


@contextlib.contextmanager
def _datasets_progress_bars_disabled():
    """Silence the `datasets` "Map" bars printed by every save_episode, which garble the episode bar."""
    was_enabled = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if was_enabled:
            datasets.enable_progress_bars()


@contextlib.contextmanager
def staged_dataset(root: Path, repo_id: str, fps: int, features: dict):
    """Yield a new LeRobotDataset that is written next to `root` and moved there once finalized.

    `root` receives the dataset only when the block ends normally with at least one saved episode; an
    exception in the block leaves nothing. SIGTERM raises `Terminated` in the block. Finalizing (which also stops the
    image-writer threads), the move to `root` and removing the staging folder hold Ctrl-C and SIGTERM.
    """
    _check_new_root(root)
    with _sigterm_interrupts(), _root_lock(root):
        _check_new_root(root)  # again, now that no other recorder can be writing it
        try:
            staging = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".partial", dir=root.parent))
        except OSError as error:
            raise _unwritable(root, error) from error
        kept = False
        try:
            dataset = LeRobotDataset.create(
                repo_id,
                fps=fps,
                features=features,
                root=staging / "dataset",
                use_videos=False,
                image_writer_threads=IMAGE_WRITER_THREADS,
            )
            completed = False
            try:
                with _datasets_progress_bars_disabled():
                    yield dataset
                completed = True
            finally:
                with _interrupts_deferred():
                    dataset.finalize()
                    if completed and dataset.num_episodes > 0:
                        try:
                            (staging / "dataset").rename(root)
                        except OSError as error:
                            kept = True
                            raise RecordingError(
                                f"Could not move the recorded dataset to {root} ({error.strerror or error}); its "
                                f"{dataset.num_episodes} episodes are kept in {staging / 'dataset'}: move that "
                                "folder to a new --root."
                            ) from error
        finally:
            if not kept:
                with _interrupts_deferred():
                    shutil.rmtree(staging, ignore_errors=True)


def _check_new_root(root: Path) -> None:
    if root.exists():
        raise FileExistsError(
            f"{root} already exists. LeRobotDataset.create needs a new folder: pass another --root, "
            "or delete the old dataset first."
        )


def _unwritable(root: Path, error: OSError) -> RecordingError:
    return RecordingError(
        f"Cannot write the dataset to {root} ({error.strerror or error}): pass a --root in a folder you can write to."
    )


@contextlib.contextmanager
def _root_lock(root: Path):
    """Hold an exclusive lock on recording into `root` (a lock file next to it), or refuse if another recorder
    holds it. The lock goes with the process, so a killed recorder leaves none behind; the file is removed after
    the dataset is in place, and a recorder that opened it before then finds `root` already there."""
    lock_path = root.parent / f".{root.name}.lock"
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        lock = lock_path.open("a")
    except OSError as error:
        raise _unwritable(root, error) from error
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RecordingError(
                f"Another recorder is writing {root} right now: wait for it to finish, or pass another --root."
            ) from None
        try:
            yield
        finally:
            lock_path.unlink(missing_ok=True)


def _record_episode(env: FetchPixelObservation, expert, dataset: LeRobotDataset, seed: int) -> bool:
    """Run the expert for one episode, adding every (observation, action) frame; return its success."""
    observation, _ = env.reset(seed=seed)
    expert.reset()
    terminated = truncated = False
    while not (terminated or truncated):
        action = expert(env.last_raw_observation)
        frame = {f"{OBS_IMAGES}.{camera}": image for camera, image in observation["pixels"].items()}
        frame.update({OBS_STATE: observation["agent_pos"], ACTION: action, "task": env.task_description})
        add_frame(dataset, frame)
        observation, _, terminated, truncated, info = env.step(action)
    return bool(info["is_success"])


def _record_episodes(
    dataset: LeRobotDataset, env_cfg: FetchEnv, seeds: range, keep_failures: bool, progress: bool
) -> tuple[int, int, KeyboardInterrupt | None]:
    """Record one expert episode per seed into `dataset`; return (episodes run, successes, the interrupt if any)."""
    env = make_fetch_env(env_cfg.task, **env_cfg.gym_kwargs)
    expert = make_expert(env_cfg.task)
    episodes_run = successes = 0
    try:
        for seed in tqdm(seeds, desc=f"recording {env_cfg.task}", disable=not progress):
            success = _record_episode(env, expert, dataset, seed)
            with _interrupts_deferred():
                if success or keep_failures:
                    dataset.save_episode()
                else:
                    dataset.clear_episode_buffer()
                episodes_run += 1
                successes += success
    except KeyboardInterrupt as interrupt:
        dataset.clear_episode_buffer()
        return episodes_run, successes, interrupt
    finally:
        env.close()
    return episodes_run, successes, None


def _check_request(task: str, instruction_set: str, episodes: int, seed: int) -> None:
    """A known task, an instruction set it records, a positive episode count and a seed gymnasium accepts."""
    check_task(task)
    check_instruction_set(instruction_set, task)
    if task in MULTI_OBJECT_TASKS and instruction_set != "id":
        raise ValueError(
            f"{task} records its 'id' instructions only: {instruction_set!r} is an out-of-distribution "
            "evaluation set (use it with lerobot-eval --env.instruction_set)."
        )
    if episodes <= 0:
        raise ValueError(f"episodes must be a positive number of episodes to run, got {episodes}.")
    if seed < 0:
        raise ValueError(f"seed must be >= 0 (gymnasium seeds are non-negative), got {seed}.")


def record_dataset(
    task: str,
    episodes: int,
    root: str | Path,
    seed: int = 0,
    front_size: int = 128,
    wrist_size: int = 64,
    episode_length: int = 50,
    instruction_set: str = "id",
    keep_failures: bool = False,
    repo_id: str | None = None,
    progress: bool = True,
) -> dict:
    """Record `episodes` expert episodes of `task` into a new LeRobotDataset at `root`; return a summary.

    The summary holds `root`, `repo_id`, `task`, `episodes_run`, `episodes_kept`, `frames`,
    `expert_success_rate` and `seconds`. See the module docstring for what an interrupt leaves behind.
    """
    root = Path(root)
    _check_request(task, instruction_set, episodes, seed)
    repo_id = repo_id or f"local/{root.name}"
    env_cfg = FetchEnv(
        task=task,
        front_size=front_size,
        wrist_size=wrist_size,
        episode_length=episode_length,
        instruction_set=instruction_set,
    )
    start = time.perf_counter()
    with staged_dataset(root, repo_id, env_cfg.fps, dataset_features(env_cfg)) as dataset:
        episodes_run, successes, interrupted = _record_episodes(
            dataset, env_cfg, range(seed, seed + episodes), keep_failures, progress
        )

    if interrupted is not None:
        kept = (
            f"kept its {dataset.num_episodes} finished episodes in {root}"
            if root.exists()
            else "kept nothing"
        )
        print(f"Recording interrupted after {episodes_run} episodes: {kept}.", file=sys.stderr)
        raise interrupted
    if dataset.num_episodes == 0:
        raise RecordingError(
            f"The {task} expert solved none of the {episodes} episodes, so nothing was written. "
            "Pass --keep-failures to record them anyway."
        )
    return {
        "root": str(root),
        "repo_id": repo_id,
        "task": task,
        "episodes_run": episodes_run,
        "episodes_kept": dataset.num_episodes,
        "frames": dataset.num_frames,
        "expert_success_rate": successes / episodes_run,
        "seconds": time.perf_counter() - start,
    }


def report_recording(program: str, record) -> int:
    """Run `record()` for a CLI: print its summary, or a clear error; return the process exit code."""
    try:
        summary = record()
    except Terminated:
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileExistsError, RecordingError) as error:
        print(f"{program}: error: {error}", file=sys.stderr)
        return 2
    print(
        f"Kept {summary['episodes_kept']}/{summary['episodes_run']} episodes "
        f"({summary['frames']} frames, expert success {summary['expert_success_rate']:.0%}) "
        f"in {summary['seconds']:.0f} s -> {summary['root']} (repo_id {summary['repo_id']})"
    )
    return 0


def _seed(text: str) -> int:
    """An episode seed from the command line: gymnasium takes non-negative integers only."""
    if not text.isdigit():
        raise argparse.ArgumentTypeError(
            f"must be an integer >= 0 (gymnasium seeds are non-negative), got {text}"
        )
    return int(text)


def recording_parser(
    program: str, description: str, default_task: str, task_help: str
) -> argparse.ArgumentParser:
    """The options every recorder CLI shares (task, episodes, root, seed, repo id, failures kept)."""
    parser = argparse.ArgumentParser(prog=program, description=description)
    parser.add_argument("--task", default=default_task, help=f"{task_help} (default: %(default)s)")
    parser.add_argument("--episodes", type=int, required=True, help="scripted expert episodes to run")
    parser.add_argument("--root", type=Path, required=True, help="new folder for the dataset")
    parser.add_argument(
        "--seed", type=_seed, default=0, help="seed of the first episode, >= 0 (default: %(default)s)"
    )
    parser.add_argument("--repo-id", default=None, help="dataset repo id (default: local/<root name>)")
    parser.add_argument("--keep-failures", action="store_true", help="also keep unsuccessful episodes")
    return parser


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = recording_parser("mantis-record", __doc__.split("\n\n")[0], "FetchPush-v4", "Fetch task id")
    parser.add_argument("--front-size", type=int, default=128, help="front camera side in px")
    parser.add_argument("--wrist-size", type=int, default=64, help="wrist camera side in px")
    parser.add_argument("--episode-length", type=int, default=50, help="steps per episode")
    parser.add_argument(
        "--instruction-set",
        default="id",
        choices=ALL_INSTRUCTION_SETS,
        help="paraphrase set (multi-object tasks: id only)",
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Console entry point of `mantis-record`."""
    args = _parse_args(argv)
    return report_recording(
        "mantis-record",
        lambda: record_dataset(
            task=args.task,
            episodes=args.episodes,
            root=args.root,
            seed=args.seed,
            front_size=args.front_size,
            wrist_size=args.wrist_size,
            episode_length=args.episode_length,
            instruction_set=args.instruction_set,
            keep_failures=args.keep_failures,
            repo_id=args.repo_id,
        ),
    )


if __name__ == "__main__":
    sys.exit(main())
