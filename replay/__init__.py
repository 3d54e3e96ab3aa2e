"""Deterministic execution: the embedded MuJoCo tabletop, the reference policy, evaluation and replay.

- `replay.sim`: the tabletop (objects, scenes, tasks, axes, `TabletopEnv`, perception, scripted control);
- `replay.policy`: the reference policy's grammar and `ReferencePolicy`;
- `replay.evaluate`: `EvalConfig`, `plan`, `run_eval` (`town eval`);
- `replay.replayer`: `replay_file` (`town replay`);
"""
