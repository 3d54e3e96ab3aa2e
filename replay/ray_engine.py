"""`town eval --engine ray`: the same static plan as `--jobs N`, one Ray task per shard.

The plan does not change: item k goes to shard k mod N, so the traces depend on the seed and the
number of shards, never on scheduling or on which machine ran a shard. Each Ray task runs
`replay.evaluate.run_shard` into a folder of its own (on its own machine), and returns its
traces' bytes with the episode outcomes; the driver writes each trace into `--out` atomically. A
task whose worker dies is retried by Ray (`max_retries`), from scratch: its traces are written by
the driver only once the task has returned, so a lost worker loses nothing and duplicates nothing.

Resume: the run id is a function of the configuration, so a rerun of the same command recognises
the shards a lost driver finished. A shard counts as finished only when each of its traces reads
completely (`schema.reader.read_trace`: every CRC, trace_end present), carries this run's arm run
id and shard number, and holds exactly the shard's planned episodes in order; its outcomes are then
read back from the traces, and only the other shards run. `town eval` verifies every trace after
the run, as it does for a local one.

Ray is an optional extra (`pip install -e '.[ray]'`); `--address auto` joins a running cluster
(`ray start --head` on one machine, `ray start --address HEAD:6379` on the others).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from schema.errors import DataError, UsageError

# `replay.evaluate` calls this module and hands it what it needs (`run_shard`, `arm_trace_path`), so
# the two do not import each other. Its EvalConfig and WorkItem are typed Any here for the same reason.
EvalConfig = Any
WorkItem = Any
Outcome = tuple[str, str, str, bool, str]
# A task is retried this often when its worker process dies (Ray's system-failure retries).
MAX_RETRIES = 3
# How long `--address HOST:PORT` may take to accept a connection before the run is refused.
PROBE_SECONDS = 5.0


def probe_address(address: str) -> None:
    """`UsageError` unless something accepts a TCP connection at a HOST:PORT (or ray://HOST:PORT) address within
    `PROBE_SECONDS`: `ray.init` retries an address nothing answers at without end. "auto" is Ray's to resolve."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return  # "auto" (and anything else Ray resolves itself)
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=PROBE_SECONDS):
            pass
    except OSError as err:
        raise UsageError(f"--address {address}: nothing answers there ({type(err).__name__}: {err}); start the "
                         f"head with `ray start --head` or pass --address auto") from None


def require_ray() -> Any:
    """The `ray` module, or a UsageError saying how to install the extra."""
    try:
        import ray
    except ImportError:
        raise UsageError("--engine ray needs Ray: pip install -e '.[ray]'") from None
    return ray


def _run_shard_task(run_shard: Callable[..., None], config: EvalConfig, shard: int,
                    items: list[WorkItem]) -> tuple[int, dict[str, bytes], list[Outcome]]:  # fmt: skip
    """Body of one Ray task: run the shard into a private folder, return its traces' bytes and outcomes."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    outcomes: list[Outcome] = []
    with tempfile.TemporaryDirectory(prefix="town-ray-shard-") as folder:
        run_shard(config, Path(folder), shard, items, lambda *outcome: outcomes.append(outcome))
        files = {p.name: p.read_bytes() for p in sorted(Path(folder).glob("*.mcap"))}
    return shard, files, outcomes


def finished_outcomes(config: EvalConfig, out: Path, shard: int, items: list[WorkItem],
                      arm_trace_path: Callable[..., Path]) -> list[Outcome] | None:  # fmt: skip
    """The outcomes of shard `shard` read back from its traces in `out` (named by `arm_trace_path(config, out,
    policy, method, shard)`), if it finished; None otherwise."""
    from schema.errors import TownError
    from schema.reader import read_trace

    outcomes: list[Outcome] = []
    wanted = [item.episode_id for item in items]
    for policy in config.panel:
        for method in config.methods:
            path = arm_trace_path(config, out, policy, method, shard)
            if not path.is_file():
                return None
            try:
                trace = read_trace(path)
            except TownError:
                return None  # cut or damaged: the shard runs again and its traces are replaced
            header = trace.header
            if header.run_id != config.arm_run_id(policy, method) or header.shard != shard:
                return None
            if [e.episode_id for e in trace.episodes] != wanted:
                return None
            outcomes += [(method, e.suite or "", e.axis or "", bool(e.success), policy) for e in trace.episodes]
    return outcomes


def run_shards(config: EvalConfig, out: Path, shards: list[list[WorkItem]], done: Callable[..., None], *,
               run_shard: Callable[..., None], arm_trace_path: Callable[..., Path], address: str | None = None,
               workers: int | None = None) -> list[int]:  # fmt: skip
    """Run the shards not yet finished in `out` as Ray tasks (`run_shard` each); returns the shards that ran
    (the rest were resumed from their traces)."""
    ray = require_ray()
    ran: list[int] = []
    pending: list[int] = []
    for k, items in enumerate(shards):
        resumed = finished_outcomes(config, out, k, items, arm_trace_path)
        if resumed is None:
            pending.append(k)
        else:
            for outcome in resumed:
                done(*outcome)
    if not pending:
        return ran
    started = not ray.is_initialized()
    if started:
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                   "runtime_env": {"env_vars": worker_environment()}}  # fmt: skip
        if address:
            probe_address(address)  # `town eval` probes before its plan line; a library caller gets it here
            options["address"] = address
        else:
            options["num_cpus"] = workers or os.cpu_count() or 1
        ray.init(**options)
    try:
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_run_shard_task)
        refs = {task.remote(run_shard, config, k, shards[k]): k for k in pending}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            k = refs.pop(ready[0])
            try:
                shard, files, outcomes = ray.get(ready[0])
            except ray.exceptions.RayError as err:
                cause = getattr(err, "cause", None)
                if isinstance(cause, BaseException) and not isinstance(cause, ray.exceptions.RayError):
                    raise cause from None  # the shard's own error (a TownError pickles with its class)
                raise DataError(f"eval shard {k} failed on Ray: {str(err).splitlines()[0]}") from None
            for name, data in files.items():
                _write_atomically(out / name, data)
            for outcome in outcomes:
                done(*outcome)
            ran.append(shard)
    finally:
        if started:
            ray.shutdown()
    return sorted(ran)


def worker_environment() -> dict[str, str]:
    """What a Ray worker inherits from the driver: offline model loading, headless rendering, the
    driver's PYTHONPATH (a user's policy module) and every TOWN_* variable."""
    env = {"HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    env.update({k: v for k, v in os.environ.items() if k.startswith("TOWN_") or k == "PYTHONPATH"})
    return env


def _write_atomically(path: Path, data: bytes) -> None:
    """`data` as `path`, complete or not at all (a temporary file beside it, then a rename)."""
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial")
    try:
        with os.fdopen(handle, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
