"""Importing logged LeRobot datasets (PiPER episodes recorded behind the TOWN gate) into town traces.

- `replay.lerobot.dataset`: `read_dataset` reads a v2.1 or v3.0 dataset from disk into `LoggedDataset`, through the
  format readers `replay.lerobot.v21` and `replay.lerobot.v30` (which share `replay.lerobot.tables`);
- `replay.lerobot.format`: the on-disk layouts as named constants (`INFO_PATH`, `SUPPORTED_VERSIONS`, ...);
- `replay.lerobot.episodes`: `LoggedDataset`, `LoggedEpisode`, `LoggedFrame` and `DatasetError`;
- `replay.lerobot.importer`: `import_lerobot` writes a dataset as a town trace (`town import lerobot`);
- `replay.lerobot.synthetic`: scripted PiPER motions for fixtures, tests and benchmarks (numpy only).

This package imports nothing at load time, so that `synthetic` also runs in a virtualenv without town's dependencies
(the v3.0 fixture is written from one).
"""
