"""Verifier holes a red-team pass found, each closed: a violating trace fails with the property id, the honest passes.

Every violating trace starts from a real trace (the fixtures of `conftest.py`: the real interface and
`TraceWriter`) and is forged with `forge.py` (everything a forger can recompute, recomputed), or, for the
optional Foxglove channels (which take no `seq`, so the forger's sealing does not apply), rewritten message
by message with the real `mcap` writer. The holes, numbered as in the red-team report:

4. `routes_copied` on a `town route` trace turned off the route-id order check;
5. leading routes removed with `first_route` moved: several files of one run must tile;
6. `signature_preserved` and the logged signatures disagreeing (every profile);
7. booleans accepted for integer fields;
8. unused channels and channel metadata;
9. camera frames that are not images, route log lines that lie about their route;
10. `action_shape` dimensions of 0, an episode without steps that has an outcome;
11. integers past the audit database's column types;
12. a FIFO where a signature file (or the trace) should be.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from mcap.records import Channel, Schema

from schema.constants import TOPIC_FOXGLOVE_CAMERA, TOPIC_FOXGLOVE_ROUTE_LOG
from schema.foxglove import CompressedImage, foxglove_json_schema, route_log, time_of_ns
from schema.hashing import sha256_text
from schema.io import RawMessage, TraceWriter
from schema.records import Episode, Step
from tests.verifier import forge
from tests.verifier.conftest import POLICY
from tests.verifier.forge import EPISODE, ROUTE, STEP, Trace
from tests.verifier.test_forgeries import Verdict, town, verify
from tests.verifier.test_foxglove_channels import _rewrite as rewrite_messages
from town_core.interface import TownInterface

Json = dict[str, Any]
# A 1x1 PNG: real bytes for the camera channel.
PNG = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg=="
)


@pytest.fixture(scope="module")
def strict(strict_trace: Path) -> Trace:
    """The strict trace of 60 LIBERO routes, loaded by the forger."""
    return forge.load(strict_trace)


@pytest.fixture(scope="module")
def episodes(episode_trace: Path) -> Trace:
    """The trace of four executed episodes, loaded by the forger."""
    return forge.load(episode_trace)


def _written(trace: Trace, path: Path, *, sealed: bool = True) -> Path:
    return forge.write(trace, path, sealed=sealed)


def _refused(verdict: Verdict, exit_code: int, property_id: str, words: str) -> None:
    """`town verify` exited `exit_code` with a `property_id` violation whose reason mentions `words`."""
    reasons = [o["reason"] for o in verdict.offenders(property_id)]
    assert verdict.exit_code == exit_code and any(words in r for r in reasons), (verdict.summary(), reasons)


def verify_many(paths: list[Path]) -> tuple[int, Json]:
    """`town verify P1 P2 ... --json OUT`, in process: the exit code and the report."""
    out = paths[0].with_name("many.report.json")
    out.unlink(missing_ok=True)
    code = town("verify", *map(str, paths), "--json", str(out))
    return code, json.loads(out.read_text(encoding="utf-8"))


def test_the_honest_traces_pass(strict_trace: Path, paper_trace: Path, episode_trace: Path) -> None:
    for path in (strict_trace, paper_trace, episode_trace):
        verdict = verify(path)
        assert verdict.exit_code == 0, verdict.summary()


# ---------------------------------------------------------------------------------------------
# Hole 4: routes_copied
# ---------------------------------------------------------------------------------------------


def test_routes_copied_on_a_route_trace_is_refused(strict: Trace, tmp_path: Path) -> None:
    trace = strict.clone()
    trace.header["routes_copied"] = True
    _refused(verify(_written(trace, tmp_path / "flag.mcap")), 1, "S1", "routes_copied is set")
    # The red team's case: the flag set to hide a middle route removed.
    gap = forge.delete_route(trace, pick=20)
    _refused(verify(_written(gap, tmp_path / "gap.mcap")), 1, "S1", "routes_copied is set")


def _imported(episodes: Trace) -> Trace:
    """The episode trace as `town import lerobot --routes` writes one: copied routes, recorded episodes."""
    trace = episodes.clone()
    trace.header["routes_copied"] = True
    for k, i in enumerate(trace.indexes(EPISODE)):
        record = trace.messages[i].data
        record["route_origin"] = "recorded"
        # What the importer writes of dataset episode k (I2, verifier/imported_checks.py): its index, the id it
        # makes of it, and the input id of its route.
        record["backend_config"]["episode_index"] = k
        old, record["episode_id"] = record["episode_id"], f"episode_{k:06d}"
        for m in trace.messages:
            if m.topic == STEP and m.data["episode_id"] == old:
                m.data["episode_id"] = record["episode_id"]
            elif m.topic == ROUTE and m.data["route_id"] == record["route_id"]:
                m.data["input_id"] = str(k)
    return trace


def test_copied_routes_may_skip_ids_but_count_up(episodes: Trace, tmp_path: Path) -> None:
    imported = _imported(episodes)
    assert verify(_written(imported.clone(), tmp_path / "imported.mcap")).exit_code == 0
    # A subset of the deployed gate's routes: a gap is what copying looks like.
    assert verify(_written(forge.delete_route(imported, pick=0), tmp_path / "subset.mcap")).exit_code == 0
    swapped = forge.swap_routes(imported, pick=1)
    _refused(verify(_written(swapped, tmp_path / "swapped.mcap")), 1, "S1", "copied routes keep their order")


# ---------------------------------------------------------------------------------------------
# Hole 5: the files of one run tile
# ---------------------------------------------------------------------------------------------


def _split(trace: Trace, at: int) -> tuple[Trace, Trace]:
    """The run's routes as two files of one interface: routes [0, at) and [at, end), the second's first_route moved."""
    routes = trace.routes()
    first, second = trace.clone(), trace.clone()
    first.messages = [m for i, m in enumerate(first.messages) if i not in routes[at:]]
    second.messages = [m for i, m in enumerate(second.messages) if i not in routes[:at]]
    second.header["first_route"] = at + 1
    return first, second


def test_the_files_of_one_run_tile(strict: Trace, tmp_path: Path) -> None:
    first, second = _split(strict, 30)
    a, b = _written(first, tmp_path / "a.mcap"), _written(second, tmp_path / "b.mcap")
    assert verify_many([a, b])[0] == 0
    # Leading routes of the second file removed and its first_route moved past them: alone it passes (the
    # documented single-file limit), beside the file before it the gap is an S1 violation.
    cut = second.clone()
    cut.messages = [m for i, m in enumerate(cut.messages) if i not in cut.routes()[:2]]
    cut.header["first_route"] = 33
    c = _written(cut, tmp_path / "c.mcap")
    assert verify(c).exit_code == 0
    code, report = verify_many([a, c])
    s1 = report["files"][1]["properties"]["S1"]
    assert code == 1 and any("routes removed between the files" in o["reason"] for o in s1["offenders"]), s1
    # Overlapping files: the second starts inside the first.
    overlap = second.clone()
    overlap.header["first_route"] = 30
    for n, i in enumerate(overlap.routes()):
        overlap.messages[i].data["route_id"] = f"strict-{30 + n:06d}"
    code, report = verify_many([a, _written(overlap, tmp_path / "d.mcap")])
    assert code == 1 and any("the files overlap" in o["reason"] for o in report["files"][1]["properties"]["S1"]
                             ["offenders"]), report["files"][1]  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Hole 6: signature fields
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("source", ["strict", "paper"])
def test_signature_preserved_must_say_what_the_signatures_say(strict_trace: Path, paper_trace: Path, tmp_path: Path,
                                                              source: str) -> None:  # fmt: skip
    trace = forge.load(strict_trace if source == "strict" else paper_trace)
    i = trace.routes(lambda d: d["state"] == "authorized")[0]
    route = trace.messages[i].data
    route["signature_preserved"] = not route["signature_preserved"]
    _refused(verify(_written(trace, tmp_path / "flag.mcap")), 1, "C3", "signature_preserved is")


def test_a_rejected_route_keeps_the_task_signature(strict: Trace, tmp_path: Path) -> None:
    trace = strict.clone()
    i = trace.routes(lambda d: d["state"] == "rejected")[0]
    trace.messages[i].data["resolved_signature"] = {"obj": "alphabet soup", "rel": "in", "tgt": "basket"}
    _refused(verify(_written(trace, tmp_path / "sig.mcap")), 1, "I1", "resolved signature")


# ---------------------------------------------------------------------------------------------
# Holes 7, 10, 11: integer fields (booleans, ranges), action shapes, episodes without steps
# ---------------------------------------------------------------------------------------------


def _candidate(trace: Trace) -> Json:
    i = trace.routes(lambda d: bool(d["candidates"]))[0]
    candidate: Json = trace.messages[i].data["candidates"][0]
    return candidate


def _edit_candidate(name: str, value: Any) -> Callable[[Trace], Trace]:
    def edit(trace: Trace) -> Trace:
        trace = trace.clone()
        _candidate(trace)[name] = value
        return trace

    return edit


def _edit_header(name: str, value: Any) -> Callable[[Trace], Trace]:
    def edit(trace: Trace) -> Trace:
        trace = trace.clone()
        trace.header[name] = value
        return trace

    return edit


def _edit_budget(trace: Trace) -> Trace:
    trace = trace.clone()
    trace.messages[trace.routes()[0]].data["budget"]["resolutions"] = 2**40
    return trace


INTEGER_FORGERIES = [
    ("r_obj-true", _edit_candidate("r_obj", True), "r_obj"),
    ("r_tgt-false", _edit_candidate("r_tgt", False), "r_tgt"),
    ("clip_rank-true", _edit_candidate("clip_rank", True), "clip_rank"),
    ("clip_rank-past-int32", _edit_candidate("clip_rank", 2**31), "clip_rank"),
    ("top_k-past-int32", _edit_header("top_k", 2**31), "top_k"),
    ("created-past-int64", _edit_header("created_unix_ns", 2**63), "created_unix_ns"),
    ("budget-past-int32", _edit_budget, "budget.resolutions"),
]


@pytest.mark.parametrize("build,field", [(b, f) for _, b, f in INTEGER_FORGERIES],
                         ids=[n for n, _, _ in INTEGER_FORGERIES])  # fmt: skip
def test_integer_fields_refuse_booleans_and_values_past_their_column(strict: Trace, tmp_path: Path,
                                                                    build: Callable[[Trace], Trace],
                                                                    field: str) -> None:  # fmt: skip
    verdict = verify(_written(build(strict), tmp_path / "int.mcap"))
    _refused(verdict, 2, "S1", f"{field}'")


def test_the_header_seq_refuses_false(strict: Trace, tmp_path: Path) -> None:
    trace = strict.clone()
    path = _written(trace, tmp_path / "seq.mcap")
    trace.header["seq"] = False  # after sealing: the header's seq is what changes
    _written(trace, path.with_name("seq-false.mcap"), sealed=False)
    _refused(verify(path.with_name("seq-false.mcap")), 2, "S1", "field 'seq'")


def _steps_of(trace: Trace, episode_id: str) -> list[int]:
    return trace.indexes(STEP, lambda d: d["episode_id"] == episode_id)


def test_action_shape_dimensions_are_at_least_one_and_fit_the_column(episodes: Trace, tmp_path: Path) -> None:
    for shape, action in (([0], []), ([2**64, 0], []), ([2**31, 1], [0.0])):
        trace = episodes.clone()
        step = trace.messages[trace.indexes(STEP)[0]].data
        step["action_shape"], step["action"] = shape, action
        _refused(verify(_written(trace, tmp_path / "shape.mcap")), 2, "S1", "field 'action_shape")


def test_an_episode_without_steps_has_no_outcome(episodes: Trace, tmp_path: Path) -> None:
    trace = episodes.clone()
    episode = trace.messages[trace.indexes(EPISODE)[0]].data
    trace.messages = [m for i, m in enumerate(trace.messages) if i not in _steps_of(trace, episode["episode_id"])]
    episode["steps"] = 0
    assert verify(_written(trace.clone(), tmp_path / "unjudged.mcap")).exit_code == 0  # not judged: fine
    episode["success"] = True
    _refused(verify(_written(trace, tmp_path / "judged.mcap")), 1, "I2", "no step ran, yet its outcome is judged")


def test_a_file_that_verifies_loads_in_the_database(episodes: Trace, tmp_path: Path) -> None:
    trace = episodes.clone()
    trace.messages[trace.indexes(EPISODE)[0]].data["seed"] = 2**63 - 1
    step = trace.messages[trace.indexes(STEP)[0]].data
    step["action_shape"] = [1, len(step["action"])]
    path = _written(trace, tmp_path / "edges.mcap")
    assert verify(path).exit_code == 0
    assert town("sql", str(path), "SELECT max(seed) FROM episodes") == 0
    trace.messages[trace.indexes(EPISODE)[0]].data["seed"] = 2**63
    _refused(verify(_written(trace, tmp_path / "past.mcap")), 2, "S1", "field 'seed'")


# ---------------------------------------------------------------------------------------------
# Hole 8: every declared channel is checked, with or without messages; no channel metadata
# ---------------------------------------------------------------------------------------------


def _extra_channel(trace: Trace, topic: str, name: str, data: bytes) -> Trace:
    trace = trace.clone()
    schema_id = max(s.id for s in trace.schemas) + 1
    trace.schemas.append(Schema(id=schema_id, name=name, encoding="jsonschema", data=data))
    trace.channels.append(Channel(id=max(c.id for c in trace.channels) + 1, schema_id=schema_id, topic=topic,
                                  message_encoding="json", metadata={}))  # fmt: skip
    return trace


def test_an_unused_channel_is_checked(strict: Trace, tmp_path: Path) -> None:
    log_schema = json.dumps(foxglove_json_schema(TOPIC_FOXGLOVE_ROUTE_LOG)).encode()
    step = _extra_channel(strict, "/town/step", "foxglove.Log", log_schema)
    _refused(verify(_written(step, tmp_path / "step.mcap")), 1, "S1", "channel schema is named 'foxglove.Log'")
    routes = json.dumps([m.data for m in strict.messages if m.topic == ROUTE][:10]).encode()
    shadow = _extra_channel(strict, "/town/route_shadow", "town.route", routes)
    _refused(verify(_written(shadow, tmp_path / "shadow.mcap")), 1, "S1", "unknown topic")


def test_channel_metadata_is_refused(strict: Trace, tmp_path: Path) -> None:
    trace = strict.clone()
    at = next(k for k, c in enumerate(trace.channels) if c.topic == ROUTE)
    trace.channels[at] = dataclasses.replace(trace.channels[at], metadata={"note": "routes of another run"})
    _refused(verify(_written(trace, tmp_path / "meta.mcap")), 1, "S1", "carries metadata")


# ---------------------------------------------------------------------------------------------
# Hole 9: camera frames are images; a route log line says what its route did
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def foxglove_trace(town: Callable[..., TownInterface], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two routes (one authorized, one rejected), each with its route log line, a step with a camera frame and
    its episode: what `town import lerobot --foxglove` and the recorder write."""
    path = tmp_path_factory.mktemp("redteam-foxglove") / "fox.mcap"
    interface = town(profile="strict", run_id="fox")
    header = interface.header.model_copy(update={"policy": POLICY})
    with TraceWriter(path, header) as writer:
        for e, text in enumerate(("put the black bowl on the plate", "open the top drawer of the cabinet")):
            route = writer.write(interface.resolve(text, input_id=f"fox-{e}").route)
            writer.write_foxglove(TOPIC_FOXGLOVE_ROUTE_LOG, route_log(route, 1000 + e), 1000 + e)
            writer.write(Step(episode_id=f"ep-{e}", route_id=route.route_id, t=0,
                              prompt_sha256=route.resolved_prompt_sha256, action=(0.1, -0.5, 1.0),
                              state_sha256=sha256_text(f"state {e}"), generator=POLICY.policy_id,
                              generator_sha256=POLICY.parameter_sha256))  # fmt: skip
            frame = CompressedImage(timestamp=time_of_ns(2000 + e), frame_id="camera",
                                    data=base64.b64encode(PNG).decode(), format="png")  # fmt: skip
            writer.write_foxglove(TOPIC_FOXGLOVE_CAMERA, frame, 2000 + e)
            writer.write(Episode(episode_id=f"ep-{e}", route_id=route.route_id, backend="test", steps=1))
    return path


def _rewrite(src: Path, dst: Path, topic: str, change: Callable[[Json], Json]) -> Path:
    """`src` written again with the real `mcap` writer, the first message of `topic` changed."""

    def edit(messages: list[RawMessage]) -> list[RawMessage]:
        at = next(i for i, m in enumerate(messages) if m.topic == topic)
        data = change(json.loads(messages[at].payload))
        messages[at] = messages[at]._replace(payload=json.dumps(data, separators=(",", ":")).encode())
        return messages

    return rewrite_messages(src, dst, edit)


def test_the_honest_foxglove_trace_passes_and_its_rewrite_too(foxglove_trace: Path, tmp_path: Path) -> None:
    assert verify(foxglove_trace).exit_code == 0
    assert verify(_rewrite(foxglove_trace, tmp_path / "same.mcap", TOPIC_FOXGLOVE_CAMERA, lambda d: d)).exit_code == 0


CAMERA_FORGERIES = [
    ("not-an-image", lambda d: {**d, "data": base64.b64encode(b"x" * 4096).decode()}, "png signature"),
    ("a-route-as-a-frame", lambda d: {**d, "format": "town/route",
                                      "data": base64.b64encode(b'{"kind":"route"}').decode()}, "not an image format"),
    ("png-called-jpeg", lambda d: {**d, "format": "jpeg"}, "jpeg signature"),
]  # fmt: skip


@pytest.mark.parametrize("change,words", [(c, w) for _, c, w in CAMERA_FORGERIES],
                         ids=[n for n, _, _ in CAMERA_FORGERIES])  # fmt: skip
def test_a_camera_frame_is_an_image_of_its_format(foxglove_trace: Path, tmp_path: Path,
                                                  change: Callable[[Json], Json], words: str) -> None:  # fmt: skip
    verdict = verify(_rewrite(foxglove_trace, tmp_path / "camera.mcap", TOPIC_FOXGLOVE_CAMERA, change))
    _refused(verdict, 1, "S1", words)


def test_a_route_log_line_says_what_its_route_did(foxglove_trace: Path, tmp_path: Path) -> None:
    def lie(log: Json) -> Json:
        route_id, _, _ = log["message"].partition(": ")
        return {**log, "message": f"{route_id}: rejected; u* 'put the black bowl on the plate'", "level": 3}

    verdict = verify(_rewrite(foxglove_trace, tmp_path / "log.mcap", TOPIC_FOXGLOVE_ROUTE_LOG, lie))
    _refused(verdict, 1, "S1", "the route log line is not what route")


# ---------------------------------------------------------------------------------------------
# Hole 12: a FIFO is refused, never waited on
# ---------------------------------------------------------------------------------------------


def _town_subprocess(*argv: str) -> subprocess.CompletedProcess[str]:
    """`town ARGV...` in a child process with a deadline: a blocked open fails the test instead of hanging it."""
    code = "import sys; from town_cli.main import main; sys.exit(main(sys.argv[1:]))"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120, env=env,
                          cwd=Path(__file__).resolve().parents[2])  # fmt: skip


def test_a_fifo_signature_file_or_trace_is_refused(strict_trace: Path, tmp_path: Path) -> None:
    key = tmp_path / "key.pem"
    assert town("keygen", "--out", str(key)) == 0
    trace = tmp_path / "r.mcap"
    trace.write_bytes(strict_trace.read_bytes())
    os.mkfifo(tmp_path / "r.mcap.sig.json")
    out = tmp_path / "r.json"
    done = _town_subprocess("verify", str(trace), "--trusted-key", f"{key}.pub", "--json", str(out))
    report = json.loads(out.read_text(encoding="utf-8"))["files"][0]["properties"]["A1"]
    assert done.returncode == 1 and "not a regular file" in report["offenders"][0]["reason"], (done.stderr, report)
    os.mkfifo(tmp_path / "fifo.mcap")
    done = _town_subprocess("verify", str(tmp_path / "fifo.mcap"))
    assert done.returncode == 3 and "not a regular file" in done.stderr and len(done.stderr.splitlines()) == 1, done
    os.mkfifo(tmp_path / "key.fifo")
    done = _town_subprocess("verify", str(strict_trace), "--trusted-key", str(tmp_path / "key.fifo"))
    assert done.returncode == 2 and "not a regular file" in done.stderr and len(done.stderr.splitlines()) == 1, done


# ---------------------------------------------------------------------------------------------
# R1: the header's memory and encoder describe the ones rebuilt from its hashes
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_r1_compares_the_headers_memory_and_encoder_with_the_rebuilt_ones(strict: Trace, tmp_path: Path) -> None:
    assert verify(_written(strict.clone(), tmp_path / "honest.mcap"), "--recompute").exit_code == 0
    for name, change in (("memory.entries", lambda h: h["memory"].update(entries=1000)),
                         ("encoder.dim", lambda h: h["encoder"].update(dim=768))):  # fmt: skip
        trace = strict.clone()
        change(trace.header)
        verdict = verify(_written(trace, tmp_path / f"{name}.mcap"), "--recompute")
        _refused(verdict, 1, "R1", f"run header {name} is")


# ---------------------------------------------------------------------------------------------
# 2. a head key spelled with an escape ("r\u006fute_id") on a memoised route
# ---------------------------------------------------------------------------------------------


def test_an_escaped_route_id_key_never_rides_the_memo(strict: Trace, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """Route B, a copy of route A with the next id, both ending in an escaped "route_id": A's id. Every JSON
    reader takes the last copy, so A's id is logged twice (S1); a memo keyed on B's bytes after its prefix would
    have taken B's id from the prefix instead and passed it."""
    trace = strict.clone()
    a_at = trace.routes()[0]
    a = trace.messages[a_at]
    trace.messages.insert(a_at + 1, forge.Msg(a.topic, json.loads(json.dumps(a.data)), a.log_time, a.publish_time))
    prefix = a.data["route_id"].rsplit("-", 1)[0]
    for n, i in enumerate(trace.routes(), start=1):
        trace.messages[i].data["route_id"] = f"{prefix}-{n:06d}"
    forge.seal(trace)
    a_id = a.data["route_id"]
    raw: dict[int, bytes] = {}
    for m in (trace.messages[a_at], trace.messages[a_at + 1]):
        body = forge.json_bytes(m.data)
        m.data["__raw__"] = len(raw)
        raw[len(raw)] = body[:-1] + b',"r\\u006fute_id":' + json.dumps(a_id).encode() + b"}"
    plain = forge.json_bytes
    monkeypatch.setattr(forge, "json_bytes", lambda v: raw[v["__raw__"]] if isinstance(v, dict) and "__raw__" in v
                        else plain(v))  # fmt: skip
    _refused(verify(_written(trace, tmp_path / "escaped.mcap", sealed=False)), 1, "S1", "route_id logged twice")


def test_check_file_on_a_fifo_returns_without_opening_it(tmp_path: Path) -> None:
    """The library entry point too (not only the CLI's path check): a FIFO is refused, never opened."""
    os.mkfifo(tmp_path / "fifo.mcap")
    code = ("import sys; from verifier.scan import check_file; r = check_file(sys.argv[1]); "
            "print(r.exit_code, r.error)")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "fifo.mcap")], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).resolve().parents[2])  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("2 ") and "not a regular file" in done.stdout, done.stdout
