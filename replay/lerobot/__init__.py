"""Importing logged LeRobot datasets (PiPER episodes recorded behind the TOWN gate) into town traces.

- `replay.lerobot.dataset`: `read_dataset` reads a v2.1 or v3.0 dataset from disk into `LoggedDataset`;
- `replay.lerobot.importer`: `import_lerobot` writes a dataset as a town trace (`town import lerobot`);
- `replay.lerobot.synthetic`: scripted PiPER motions for fixtures, tests and benchmarks (numpy only).

This package imports nothing at load time, so that `synthetic` also runs in a virtualenv without town's dependencies
(the v3.0 fixture is written from one).
"""
