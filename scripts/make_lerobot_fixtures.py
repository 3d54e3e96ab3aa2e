"""Write the committed LeRobot v3.0 fixture `tests/data/lerobot/v3_piper/` with a real v3.0 writer.

The v3.0 writer, `lerobot-dataset==0.4.4` (import name `ledataset`), cannot be installed next to `lerobot==0.3.2`
(their `datasets` pins conflict), so it lives in a virtualenv of its own, which also gets what `replay.piper` needs
to simulate the states (mujoco, piper-control, and town's `schema` dependencies):

    python3.11 -m venv /tmp/v3venv
    /tmp/v3venv/bin/pip install "torch==2.14.1" "torchvision==0.29.1" lerobot-dataset==0.4.4 numpy \
        "mujoco==4.0.1" "piper-control==1.5.0" "pydantic>=2.7,<3" "mcap>=1.2,<2" "zstandard>=0.22"
    HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 /tmp/v3venv/bin/python scripts/make_lerobot_fixtures.py

The episodes are `replay.lerobot.synthetic.episodes(4, (60, 54, 66, 48), seed=3)`: scripted minimum-jerk PiPER
motions over the four `synthetic.TASKS`, in scenes "kitchen"/"desk", methods "town"/"base", episode 2 failed. Their
`observation.state` comes from `--states`: `simulate` is `replay.piper.simulate` on the default PiPER model (each
command held for one frame on the position servos), `tracker` the perfect tracker (frame t's state is frame t-1's
command), and `auto` (the default) is `simulate` when `replay.piper` imports and `tracker` otherwise. The script
prints which it used. The committed fixture was written with states from `simulate` (`FIXTURE_STATES`), as
tests/data/lerobot/README.md records.

The writer has no hook for per-episode extras, so `success`, `scene` and `method` are added as columns of
`meta/episodes/chunk-000/file-000.parquet` after `finalize()`. Running the script again gives the same frames (the
parquet bytes may differ by writer metadata).

The v2.1 datasets of the tests are written at test time by lerobot 0.3.2 itself (`synthetic.write_v21`).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
# scripts/ is not a package and this runs in a virtualenv where town is not installed: import from the work tree.
sys.path.insert(0, str(REPO))

from replay.lerobot import synthetic  # noqa: E402

OUT = REPO / "tests" / "data" / "lerobot" / "v3_piper"
REPO_ID = "town/piper_v3_fixture"
FIXTURE_LENGTHS = (60, 54, 66, 48)
FIXTURE_SEED = 3
# Where the committed fixture's states came from (see the module docstring).
FIXTURE_STATES = "simulate"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"


def fixture_episodes(states: synthetic.StateSource = "auto") -> list[synthetic.SyntheticEpisode]:
    """The fixture's episodes (the tests rebuild them to compare with what the readers return)."""
    return synthetic.episodes(len(FIXTURE_LENGTHS), FIXTURE_LENGTHS, seed=FIXTURE_SEED, states=states)


def write_v3(root: Path, episodes: list[synthetic.SyntheticEpisode]) -> None:
    """Write `episodes` as a v3.0 dataset at `root` (which must not exist) with ledataset, extras included."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from ledataset.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset.create(
        REPO_ID, fps=synthetic.FPS, features=synthetic.features(), root=root, robot_type=synthetic.ROBOT_TYPE,
        use_videos=False,
    )  # fmt: skip
    for episode in episodes:
        for state, action in zip(episode.states, episode.actions, strict=True):
            dataset.add_frame({synthetic.STATE_FEATURE: state, synthetic.ACTION_FEATURE: action, "task": episode.task})
        dataset.save_episode()
    dataset.finalize()
    path = root / EPISODES_FILE
    table = pq.read_table(path)
    order = table.column("episode_index").to_pylist()
    by_index = {e.index: e for e in episodes}
    for name, values in (
        ("success", [by_index[i].success for i in order]),
        ("scene", [by_index[i].scene for i in order]),
        ("method", [by_index[i].method for i in order]),
    ):
        table = table.append_column(name, pa.array(values))
    pq.write_table(table, path)


def main(argv: list[str] | None = None) -> int:
    """Write the fixture to `--out` (default tests/data/lerobot/v3_piper), replacing what is there."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--states", choices=("tracker", "simulate", "auto"), default="auto")
    args = parser.parse_args(argv)
    source = synthetic.state_source(args.states)
    episodes = fixture_episodes(source)
    # Written beside, then swapped in: a failed run leaves the committed fixture as it was.
    with tempfile.TemporaryDirectory(dir=args.out.parent) as scratch:
        staged = Path(scratch) / "dataset"
        write_v3(staged, episodes)
        if args.out.exists():
            shutil.rmtree(args.out)
        shutil.move(str(staged), str(args.out))
    frames = sum(len(e.actions) for e in episodes)
    origin = "replay.piper.simulate" if source == "simulate" else "the perfect tracker"
    print(f"wrote {args.out}: {len(episodes)} episodes, {frames} frames, states from {origin}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
