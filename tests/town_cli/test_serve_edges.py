"""`town serve` at its edges (red team, round 2): episodes in which no step ran, upstream replies that are not
actions, episode ids and prompts beyond their bounds, an upstream that swaps its policy, and observation keys
that differ only in their type."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from schema.io import read_trace
from schema.records import PolicyInfo
from tests.town_cli.openpi_fakes import FakePolicyServer, OpenpiClient, observation, packb
from tests.town_cli.serve_harness import serving
from town_cli.openpi_wire import MapFrame
from town_cli.openpi_wire import packb as wire_packb
from town_cli.serve import BACKEND
from town_cli.serve_proxy import MAX_EPISODE_ID_CHARS
from town_cli.serve_trace import ServeEpisode, ServeRecorder
from town_core.inputs import MAX_INSTRUCTION_CHARS
from town_core.interface import TownInterface
from town_core.wrap import observation_sha256
from verifier.scan import check_file

AUTHORIZED = "Place the black bowl on the plate."
POLICY = PolicyInfo(policy_id="pi05-libero", parameter_sha256="ab" * 32)


@pytest.fixture(scope="module")
def town(make_town: Callable[..., TownInterface]) -> TownInterface:
    return make_town(renderer="pi05", run_id="serve-edges")


def _verified(trace: Path) -> None:
    report = check_file(trace)
    assert report.error is None and report.exit_code == 0, [(p, t.offenders) for p, t in report.tallies.items()
                                                            if t.offenders]  # fmt: skip


def _i2(trace: Path) -> list[str]:
    return [o.reason for o in check_file(trace).tallies["I2"].offenders]


# -- 1. an episode in which no step ran is not judged ------------------------------------------------------------


def test_an_episode_without_steps_is_recorded_unjudged(town: TownInterface, tmp_path: Path) -> None:
    with FakePolicyServer() as upstream, serving(town, upstream, tmp_path) as proxy:
        with OpenpiClient(proxy.url) as client:  # an operator aborts (and judges) before the first request
            client.infer({"__town__": "episode_start", "episode_id": "judged", "prompt": AUTHORIZED})
            ended = client.infer({"__town__": "episode_end", "success": True})
            assert ended == {"__town__": "episode_end", "episode_id": "judged", "steps": 0, "success": None}
        # The first request meets an upstream error.
        with OpenpiClient(proxy.url) as client, pytest.raises(RuntimeError, match="policy failure requested"):
            client.infer({**observation(AUTHORIZED), "raise": "boom"})
    episodes = {e.episode_id: e for e in read_trace(proxy.trace).episodes}
    judged, failed = episodes["judged"], episodes["c0002-e0001"]
    assert (judged.steps, judged.success, judged.backend_config["closed_by"]) == (0, None, "episode_end")
    assert judged.backend_config["unjudged"] == "no step ran; episode_end said success true"
    assert (failed.steps, failed.success, failed.backend_config["closed_by"]) == (0, None, "upstream_error")
    assert failed.backend_config["unjudged"] == "no step ran; upstream_error said success false"
    _verified(proxy.trace)


# -- 2. only a real numeric array is relayed as an action --------------------------------------------------------


def _nd(array: np.ndarray) -> dict[bytes, Any]:
    """An array as openpi's wire packs it, for dtypes openpi's own packer refuses (complex) too."""
    return {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": array.dtype.str, b"shape": list(array.shape)}


ODD_REPLIES: dict[str, tuple[Any, str]] = {
    "zero-dim": (_nd(np.ones((10, 0), np.float32)), "has shape [10, 0]"),
    "empty-list": ([], "has shape [0]"),
    "complex": (_nd((np.ones((2, 7)) * (1 + 5j)).astype(np.complex64)), "has dtype complex64"),
    "0-d": (_nd(np.array(0.5, np.float32)), "has shape []"),
    "string": ("1.5", "is a str, not an array of numbers"),
    "bool": (True, "is a bool, not an array of numbers"),
    "bool-array": (_nd(np.ones((2, 7), np.bool_)), "has dtype bool"),
    "bools-in-a-list": ([1.0, True], "holds a bool"),
    "ragged": ([[1.0, 2.0], [3.0]], "not a rectangular array"),
    "float128": (_nd(np.ones(3, np.longdouble)), "has dtype float128"),
    "huge-int": (_nd(np.array([2**60], np.int64)), "integers beyond 2**53"),
}


class OddUpstream(FakePolicyServer):
    """The fake policy server, replying `{"actions": ODD_REPLIES[obs["odd"]]}` when asked."""

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        if "odd" in obs:
            return {"actions": ODD_REPLIES[obs["odd"]][0]}
        if "list" in obs:
            return {"actions": [[0.5, -1], [2, 0.25]]}
        return super().infer(obs)


@pytest.mark.parametrize("odd", list(ODD_REPLIES))
def test_a_reply_that_is_not_a_real_array_is_not_relayed(town: TownInterface, tmp_path: Path, odd: str,
                                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    with OddUpstream() as upstream, serving(town, upstream, tmp_path) as proxy, OpenpiClient(proxy.url) as client:
        client.infer(observation(AUTHORIZED))
        with pytest.raises(RuntimeError, match="town serve: upstream reply not relayed: 'actions' ") as raised:
            client.infer({**observation(AUTHORIZED, 1), "odd": odd})
        assert ODD_REPLIES[odd][1] in str(raised.value) and client.close_code == 1011
    err = capsys.readouterr().err
    logged = [line for line in err.splitlines() if "upstream reply not relayed" in line]
    assert len(logged) == 1 and logged[0].startswith("town serve: episode c0001-e0001: upstream reply not relayed")
    assert "Traceback" not in err and "Warning" not in err
    contents = read_trace(proxy.trace)
    assert len(contents.steps) == 1  # the refused reply is no step
    assert (contents.episodes[0].steps, contents.episodes[0].success) == (1, False)
    assert contents.episodes[0].backend_config["closed_by"] == "upstream_error"
    _verified(proxy.trace)


def test_a_list_of_numbers_is_an_action_chunk(town: TownInterface, tmp_path: Path) -> None:
    with OddUpstream() as upstream, serving(town, upstream, tmp_path) as proxy, OpenpiClient(proxy.url) as client:
        assert client.infer({**observation(AUTHORIZED), "list": True})["actions"] == [[0.5, -1], [2, 0.25]]
    (step,) = read_trace(proxy.trace).steps
    assert (step.action, step.action_shape) == ((0.5, -1.0, 2.0, 0.25), (2, 2))
    _verified(proxy.trace)


# -- 3. an episode id and a prompt are bounded -------------------------------------------------------------------


def _refused(url: str, frame: dict[str, Any]) -> tuple[str, int | None, str | None]:
    """(the text frame, close code, close reason) the proxy answers `frame` with."""
    with connect(url, compression=None, max_size=None, proxy=None) as ws:
        ws.recv()  # metadata
        ws.send(packb(frame))
        text = ws.recv()
        assert isinstance(text, str)
        with pytest.raises(ConnectionClosed):
            ws.recv()
        return text, ws.close_code, ws.close_reason


@pytest.mark.parametrize(("frame", "problem"), [
    ({"__town__": "episode_start", "episode_id": "E" * (17 * 1024 * 1024)},
     "episode_start's 'episode_id' is 17825792 characters long; the limit is 256"),
    ({"__town__": "episode_start", "episode_id": "E" * (MAX_EPISODE_ID_CHARS + 1)},
     "episode_start's 'episode_id' is 257 characters long; the limit is 256"),
    ({"__town__": "episode_start", "episode_id": "e", "prompt": "x" * (MAX_INSTRUCTION_CHARS + 1)},
     "episode_start's 'prompt' is 4097 characters long; the limit is 4096"),
    (observation("put the bowl " * 1000), "'prompt' is 13000 characters long; the limit is 4096"),
], ids=["17-MiB-id", "257-char-id", "long-start-prompt", "long-observation-prompt"])  # fmt: skip
def test_an_episode_id_or_prompt_beyond_its_bound_is_refused(town: TownInterface, tmp_path: Path,
                                                             frame: dict[str, Any], problem: str) -> None:  # fmt: skip
    with FakePolicyServer() as upstream, serving(town, upstream, tmp_path) as proxy:
        text, code, reason = _refused(proxy.url, frame)
        assert text == f"town serve: bad frame: {problem}" and code == 1008
        assert reason is not None and reason.startswith("town serve: bad frame: ")
        # The longest allowed id and prompt are served.
        with OpenpiClient(proxy.url) as client:
            longest = "i" * MAX_EPISODE_ID_CHARS
            client.infer({"__town__": "episode_start", "episode_id": longest, "prompt": AUTHORIZED})
            client.infer(observation(AUTHORIZED))
    assert len(upstream.frames) == 1  # the refused frame never went upstream
    contents = read_trace(proxy.trace)
    assert [e.episode_id for e in contents.episodes] == [longest]
    _verified(proxy.trace)


# -- 4. the upstream's metadata is pinned, and the verifier checks one upstream per run ---------------------------


def test_with_a_named_policy_the_first_connection_pins_the_metadata(town: TownInterface, tmp_path: Path) -> None:
    with FakePolicyServer() as upstream, serving(town, upstream, tmp_path, policy=POLICY) as proxy:
        with OpenpiClient(proxy.url) as client:
            client.infer(observation(AUTHORIZED))
        upstream.metadata["policy"] = "some-other-policy"  # the upstream swaps its policy mid-run
        text, code, _ = _refused_at_metadata(proxy.url)
        assert "the upstream's metadata changed since the proxy started" in text and code == 1011
    assert len(upstream.frames) == 1 and len(read_trace(proxy.trace).episodes) == 1
    _verified(proxy.trace)


def _refused_at_metadata(url: str) -> tuple[str, int | None, str | None]:
    with connect(url, compression=None, max_size=None, proxy=None) as ws:
        text = ws.recv()
        assert isinstance(text, str)
        with pytest.raises(ConnectionClosed):
            ws.recv()
        return text, ws.close_code, ws.close_reason


def _env() -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


@pytest.mark.slow
def test_town_serve_with_policy_sha256_pins_the_metadata_at_start(tmp_path: Path) -> None:
    with FakePolicyServer() as upstream:
        process = subprocess.Popen(
            [sys.executable, "-m", "town_cli.main", "serve", "--upstream", upstream.url, "--port", "0", "--out",
             str(tmp_path), "--policy-id", POLICY.policy_id, "--policy-sha256", POLICY.parameter_sha256],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
        )  # fmt: skip
        try:
            assert process.stdout is not None
            deadline = time.monotonic() + 120
            line = process.stdout.readline()
            while "listening on" not in line:
                assert line and time.monotonic() < deadline, process.stderr.read() if process.stderr else ""
                line = process.stdout.readline()
            port = int(line.split("ws://127.0.0.1:")[1].split(",")[0])
            upstream.metadata["policy"] = "some-other-policy"  # swapped after the proxy's start
            text, code, _ = _refused_at_metadata(f"ws://127.0.0.1:{port}")
            assert "the upstream's metadata changed since the proxy started" in text and code == 1011
        finally:
            process.send_signal(signal.SIGTERM)
            _, err = process.communicate(timeout=120)
    assert process.returncode == 0, err
    assert "town serve: connection 1: the upstream's metadata changed" in err and upstream.frames == []


def _served(town: TownInterface, path: Path, policy: PolicyInfo, metadata: list[str], upstream: str) -> Path:
    """A serve trace written by `ServeRecorder` itself: one 1-step episode per metadata hash."""
    recorder = ServeRecorder(town, path, policy, backend=BACKEND, upstream=upstream)
    for number, digest in enumerate(metadata, 1):
        episode = ServeEpisode(f"e{number}", number, "prompt_change", metadata_sha256=digest)
        recorder.reserve(episode.episode_id)
        recorder.route(episode, town.resolve(AUTHORIZED, input_id=episode.episode_id))
        recorder.step(episode, (0.0,) * 7, None, state_sha256="0" * 64, proprio=())
        recorder.finish(episode, closed_by="disconnect", success=None)
    recorder.close()
    return path


def test_the_verifier_refuses_two_upstream_identities_in_one_run(town: TownInterface, tmp_path: Path) -> None:
    url = "ws://gpu-box:8000"
    one, other = "1" * 64, "2" * 64
    _verified(_served(town, tmp_path / "honest.mcap", POLICY, [one, one], url))
    assert _i2(_served(town, tmp_path / "swapped.mcap", POLICY, [one, other, one], url)) == [
        "episode e2: upstream metadata SHA-256 222222222222... differs from episode e1's 111111111111...: "
        "another policy served it"
    ]
    # Named by the upstream itself (no --policy-id): the metadata hash is the header's parameter hash.
    by_upstream = PolicyInfo(policy_id=f"openpi:{url}", parameter_sha256=one)
    _verified(_served(town, tmp_path / "named.mcap", by_upstream, [one], url))
    assert _i2(_served(town, tmp_path / "renamed.mcap", by_upstream, [other], url)) == [
        f"episode e1: upstream metadata SHA-256 222222222222... is not the header's policy openpi:{url} "
        "(111111111111...)"
    ]


# -- 5. observation keys are hashed with their type --------------------------------------------------------------


def test_observation_keys_are_hashed_with_their_type() -> None:
    state = np.zeros(8, np.float32)

    def parsed(obs: dict[Any, Any]) -> dict[Any, Any]:  # through the proxy's own parsing path
        return MapFrame.parse(wire_packb(obs)).decoded()

    digests = {observation_sha256(parsed({"observation/state": state, key: 1.0, "prompt": "x"}))
               for key in (b"gripper", "b'gripper'", "gripper", 1, "1")}  # fmt: skip
    assert len(digests) == 5
    nested = {observation_sha256(parsed({"o": {key: 1}})) for key in (b"k", "b'k'")}
    assert len(nested) == 2
    # Text keys hash as they always have: traces written before keys were typed keep their state_sha256.
    obs = {"observation/state": np.arange(8, dtype=np.float32), "observation/image": np.zeros((4, 4, 3), np.uint8),
           "prompt": "x", "meta": {"b": [1, 2.5, None, True], "a": "text"}, "Zed": b"raw"}  # fmt: skip
    assert observation_sha256(obs) == "e453a4e91e8282208af5f0289ca61792253c006e70ad3d16e2c2cc278460ef80"
    assert observation_sha256(parsed(obs)) == observation_sha256(obs)
