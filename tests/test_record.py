"""`mantis-record` / `record_dataset`: the LeRobotDataset it writes, bad input and interrupt safety."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset

from lerobot_mantis.datagen.record import main, record_dataset
from lerobot_mantis.envs import INSTRUCTIONS, STATE_DIMS

TASK = "FetchPickAndPlace-v4"
FPS = 25
FRAME_OFFSETS = [0, 4, 8]
ACTION_HORIZON = 10
DELTA_TIMESTAMPS = {
    "observation.images.front": [offset / FPS for offset in FRAME_OFFSETS],
    "action": [step / FPS for step in range(ACTION_HORIZON)],
}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("record") / "pick_and_place"
    summary = record_dataset(TASK, episodes=3, root=root, seed=0, progress=False)
    return root, summary


def _episode_bounds(dataset: LeRobotDataset, episode: int) -> tuple[int, int]:
    row = dataset.meta.episodes[episode]
    return row["dataset_from_index"], row["dataset_to_index"]


@pytest.mark.slow
def test_summary_matches_what_was_written(recorded):
    root, summary = recorded
    dataset = LeRobotDataset(summary["repo_id"], root=root)
    assert summary["root"] == str(root)
    assert summary["episodes_run"] == 3
    assert summary["episodes_kept"] == dataset.num_episodes == round(3 * summary["expert_success_rate"]) > 0
    assert summary["frames"] == dataset.num_frames == 50 * dataset.num_episodes
    assert dataset.fps == FPS
    assert not any(path.name.endswith(".partial") for path in root.parent.iterdir())


@pytest.mark.slow
def test_dataset_features_and_frames(recorded):
    root, summary = recorded
    dataset = LeRobotDataset(summary["repo_id"], root=root)
    features = dataset.meta.features
    assert features["observation.images.front"]["dtype"] == "image"
    assert tuple(features["observation.images.front"]["shape"]) == (128, 128, 3)
    assert tuple(features["observation.images.wrist"]["shape"]) == (64, 64, 3)
    assert tuple(features["observation.state"]["shape"]) == (STATE_DIMS[TASK],)
    assert tuple(features["action"]["shape"]) == (4,)

    item = dataset[0]
    assert item["observation.images.front"].shape == (3, 128, 128)
    assert item["observation.images.wrist"].shape == (3, 64, 64)
    assert item["observation.state"].dtype == torch.float32
    assert item["action"].abs().max() <= 1.0
    assert item["task"] in INSTRUCTIONS[TASK]["id"]
    episode_tasks = {dataset[_episode_bounds(dataset, ep)[0]]["task"] for ep in range(dataset.num_episodes)}
    assert len(episode_tasks) == dataset.num_episodes  # consecutive seeds give different paraphrases


@pytest.mark.slow
def test_future_frames_and_padding_at_episode_end(recorded):
    root, summary = recorded
    plain = LeRobotDataset(summary["repo_id"], root=root)
    windowed = LeRobotDataset(summary["repo_id"], root=root, delta_timestamps=DELTA_TIMESTAMPS)
    start, end = _episode_bounds(windowed, 0)

    first = windowed[start]
    assert first["observation.images.front"].shape == (len(FRAME_OFFSETS), 3, 128, 128)
    assert not first["observation.images.front_is_pad"].any()
    for slot, offset in enumerate(FRAME_OFFSETS):
        torch.testing.assert_close(
            first["observation.images.front"][slot], plain[start + offset]["observation.images.front"]
        )
    assert first["action"].shape == (ACTION_HORIZON, 4)

    last = windowed[end - 1]
    assert last["observation.images.front_is_pad"].tolist() == [False, True, True]
    assert last["action_is_pad"].tolist() == [False] + [True] * (ACTION_HORIZON - 1)


def test_existing_root_is_refused_and_left_untouched(tmp_path, capsys):
    root = tmp_path / "dataset"
    root.mkdir()
    (root / "keep.txt").write_text("old data")
    with pytest.raises(FileExistsError, match="already exists"):
        record_dataset(TASK, episodes=1, root=root, progress=False)
    assert main(["--task", TASK, "--episodes", "1", "--root", str(root)]) != 0
    assert "already exists" in capsys.readouterr().err
    assert [path.name for path in root.iterdir()] == ["keep.txt"]
    assert [path.name for path in tmp_path.iterdir()] == ["dataset"]


@pytest.fixture
def read_only_folder(tmp_path):
    """A folder in which nothing can be created, not even by root (made immutable when the tests run as root)."""
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    as_root = os.geteuid() == 0
    if as_root and subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode != 0:
        pytest.skip("running as root and chattr +i is unavailable: no folder is read-only for this process")
    yield folder
    if as_root:
        subprocess.run(["chattr", "-i", str(folder)], check=True)
    folder.chmod(0o755)


def test_read_only_root_is_a_one_line_error(read_only_folder, capsys):
    root = read_only_folder / "dataset"
    assert main(["--task", TASK, "--episodes", "1", "--root", str(root)]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"mantis-record: error: Cannot write the dataset to {root} (")
    assert error.count("\n") == 1 and "pass a --root in a folder you can write to" in error
    assert not any(read_only_folder.iterdir())


@pytest.mark.parametrize(
    ("task", "episodes", "message"),
    [("FetchSlide-v4", 1, "Valid tasks: FetchReach-v4"), (TASK, 0, "episodes must be a positive")],
)
def test_bad_input_is_rejected_before_anything_is_written(tmp_path, capsys, task, episodes, message):
    root = tmp_path / "dataset"
    with pytest.raises(ValueError, match=message):
        record_dataset(task, episodes=episodes, root=root, progress=False)
    assert main(["--task", task, "--episodes", str(episodes), "--root", str(root)]) != 0
    assert re.search(message, capsys.readouterr().err)
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_failed_episodes_are_dropped_unless_kept(tmp_path):
    # Three steps are too few to pick and place, so every episode fails.
    with pytest.raises(RuntimeError, match="solved none"):
        record_dataset(TASK, episodes=2, root=tmp_path / "dropped", episode_length=3, progress=False)
    assert not any(tmp_path.iterdir())

    summary = record_dataset(
        TASK, episodes=2, root=tmp_path / "kept", episode_length=3, keep_failures=True, progress=False
    )
    assert summary["episodes_kept"] == 2 and summary["expert_success_rate"] == 0.0
    assert LeRobotDataset(summary["repo_id"], root=tmp_path / "kept").num_frames == 6


@pytest.mark.slow
def test_no_successful_episode_is_a_one_line_error(tmp_path, capsys):
    # Three steps are too few to pick and place.
    arguments = ["--task", TASK, "--episodes", "1", "--episode-length", "3"]
    assert main([*arguments, "--root", str(tmp_path / "dataset")]) == 2
    last_line = capsys.readouterr().err.splitlines()[-1]  # after the progress bar
    assert last_line.startswith(f"mantis-record: error: The {TASK} expert solved none of the 1 episodes")
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_error_mid_recording_leaves_nothing(tmp_path, monkeypatch):
    save_episode = LeRobotDataset.save_episode
    saved = []

    def disk_full_on_second_episode(self, *args, **kwargs):
        if saved:
            raise OSError("No space left on device")
        saved.append(True)
        return save_episode(self, *args, **kwargs)

    monkeypatch.setattr(LeRobotDataset, "save_episode", disk_full_on_second_episode)
    with pytest.raises(OSError, match="No space left"):
        record_dataset("FetchReach-v4", episodes=3, root=tmp_path / "dataset", progress=False)
    assert saved and not any(tmp_path.iterdir())


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_signal_the_process_ignores_does_not_stop_a_recording(tmp_path, monkeypatch, signum):
    """Started with SIGINT ignored (a script's `... &` job), the recorder ignores it inside `add_frame` too."""
    add_frame = LeRobotDataset.add_frame
    sent = []

    def signal_during_the_first_frame(self, frame):
        if not sent:
            sent.append(signum)
            os.kill(os.getpid(), signum)
        return add_frame(self, frame)

    monkeypatch.setattr(LeRobotDataset, "add_frame", signal_during_the_first_frame)
    previous = signal.signal(signum, signal.SIG_IGN)
    try:
        summary = record_dataset("FetchReach-v4", episodes=2, root=tmp_path / "dataset", progress=False)
    except KeyboardInterrupt:
        pytest.fail(f"{signal.Signals(signum).name}, ignored by the process, stopped the recording")
    finally:
        signal.signal(signum, previous)
    assert sent
    assert summary["episodes_run"] == 2 and summary["episodes_kept"] == 2


def _ctrl_c_as_in_a_terminal():
    """Give the recorder Ctrl-C's default disposition, as a terminal's foreground job has it.

    A script's background job (`make test &`) starts with SIGINT ignored; the recorder rightly keeps ignoring it,
    and the test would hang.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("signum", "return_code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["ctrl-c", "sigterm"]
)
def test_an_interrupt_keeps_the_finished_episodes(tmp_path, signum, return_code):
    """Ctrl-C, or SIGTERM as `timeout` and job schedulers send it, to a real recorder process."""
    root = tmp_path / "dataset"
    log_path = tmp_path / "stderr.txt"
    command = [str(Path(sys.executable).parent / "mantis-record"), "--task", "FetchReach-v4"]
    command += ["--episodes", "500", "--root", str(root)]
    with log_path.open("w") as log:
        process = subprocess.Popen(
            command, stdout=subprocess.DEVNULL, stderr=log, preexec_fn=_ctrl_c_as_in_a_terminal
        )
        try:
            deadline = time.monotonic() + 180
            while time.monotonic() < deadline and process.poll() is None:
                done = [int(n) for n in re.findall(r"\|\s*(\d+)/500", log_path.read_text())]
                if done and max(done) >= 2:
                    break
                time.sleep(0.2)
            process.send_signal(signum)
            assert process.wait(timeout=120) == return_code, log_path.read_text()[-2000:]
        finally:
            if process.poll() is None:  # a failed test leaves no recorder running on
                process.kill()
                process.wait()

    dataset = LeRobotDataset("local/dataset", root=root)
    assert 2 <= dataset.num_episodes < 500
    assert dataset.num_frames == 50 * dataset.num_episodes
    np.testing.assert_array_equal(dataset.meta.episodes["episode_index"], np.arange(dataset.num_episodes))
    assert sorted(path.name for path in tmp_path.iterdir()) == ["dataset", "stderr.txt"]
