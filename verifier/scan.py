"""Checking one trace file in one streaming pass.

The scanner reads raw messages (`schema.io.iter_trace(validate=False)`), validates each against
its record model itself (so that one bad message is an S1 finding, not the end of the file),
tracks `seq` to notice removed, duplicated and reordered records (messages on the optional
Foxglove channels are checked for S1 only and take no part in `seq`), runs the route properties of
`verifier.properties`, and follows episodes for I2. Its memory is flat in the number of routes:
the only per-route state, the prompt hash each step must match, is kept only for files whose
MCAP summary says they hold steps or episodes (or that have no summary to ask).

Route messages, the bulk of a trace, are decoded once by `verifier.fast_route` (strict msgspec
Structs generated from the models; pydantic reads whatever they refuse, and names the problem), and
a route's findings are memoised by the bytes its checks read (`fast_route.split`): a later route
with the same bytes but its own head (`seq`, ids, timings) has only that head validated and its ids
checked, and reports the same findings under its own id. A file whose routes keep missing a full memo
(`MEMO_GIVE_UP` in a row: every route distinct) is read on without it.
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

from pydantic import ValidationError

from schema.constants import (
    FOXGLOVE_SCHEMAS,
    KIND_BY_TOPIC,
    SCHEMA_MAJOR,
    TOPIC_EPISODE,
    TOPIC_FOXGLOVE_ROUTE_LOG,
    TOPIC_ROUTE,
    TOPIC_RUN,
    TOPIC_STEP,
)
from schema.container import DEFAULT_LIMITS, Container, ContainerMessage, Limits, summary_topic_counts
from schema.embedded import embedded_schema_problem
from schema.errors import TraceError
from schema.foxglove import foxglove_message_problem, foxglove_schema_problem, route_log
from schema.records import MODEL_BY_KIND, Episode, Route, RunHeader, Step, TraceEnd
from schema.structure import message_problems
from verifier import fast_route
from verifier.channels import channel_problems
from verifier.grounded import grounded_strict
from verifier.imported_checks import ImportedRoutes
from verifier.properties import CATALOGUE, route_findings
from verifier.results import FileReport
from verifier.route_ids import RouteNumbering
from verifier.serve_checks import UpstreamIdentity

# The catalogue's per-route properties, in catalogue order.
ROUTE_CHECKS = tuple((p.id, p.check) for p in CATALOGUE if p.check is not None)
# A route-level recomputation (R1): reasons a route does not reproduce; a reason with `warning = True` is a warning.
Recompute = Callable[[Route, RunHeader], list[str]]
# A route's findings from the per-route properties: (property id, reason, warning).
Finding = tuple[str, str, bool]
# What `check_file` hands each message to (with the route's `fast_route.split`, if the fast path cut it).
Sink = Callable[[ContainerMessage, fast_route.Split | None], object]
# Distinct routes whose findings one file's scan remembers (each key is about one message: ~4 KiB).
MEMO_ROUTES = 1024
# Routes in a row that miss a full memo, after which the scan stops cutting routes for it (a file of distinct
# routes: the cut and the lookup cost ~3 us a route for nothing). The findings are the same either way.
MEMO_GIVE_UP = 4 * MEMO_ROUTES


class _Memo(NamedTuple):
    prompt_sha256: str
    findings: tuple[Finding, ...]


@dataclass
class _Episode:
    route_id: str
    steps: int = 0


@dataclass
class _State:
    report: FileReport
    keep_routes: bool
    header: RunHeader | None = None
    expected_seq: int = 0
    ended: bool = False
    # Closed by its writer (a trace_end that is no `town trace recover` rewrite): I2's routes without an episode.
    sealed: bool = False
    routes: int = 0
    steps: int = 0
    episodes: int = 0
    route_prompts: dict[str, str] = field(default_factory=dict)
    # Route ids: consecutive per the header's numbering, and unique, in (usually) constant memory.
    numbering: RouteNumbering | None = None
    open_episodes: dict[str, _Episode] = field(default_factory=dict)
    closed_episodes: set[str] = field(default_factory=set)
    routes_in_episodes: set[str] = field(default_factory=set)
    last_route_id: str | None = None
    headless: bool = False
    # Routes counted but not checked (no usable run header before them).
    headless_routes: int = 0
    # (topic, schema name, schema bytes) already compared with the shipped schemas.
    schemas_checked: set[tuple[str, str, bytes]] = field(default_factory=set)
    # `fast_route.split` key -> the findings of a route with exactly those checked bytes (this file's header).
    memo: dict[bytes, _Memo] = field(default_factory=dict)
    # Routes in a row that missed the memo while it was full (a hit starts the count again).
    memo_misses: int = 0
    # Files with a /foxglove/route_log channel: route id -> (level, message) of the log line its route makes.
    route_logs: dict[str, tuple[int, str]] | None = None
    # An episode whose route was copied from the deployed gate's trace (`routes_copied` means only that).
    imported_episode: bool = False
    # Policy files: how many steps were read before each route; the routes of imported (LeRobot) episodes.
    steps_at_route: dict[str, int] = field(default_factory=dict)
    imported_routes: set[str] = field(default_factory=set)
    # `town serve` episodes: the one upstream policy (metadata hash) behind all of them (I2).
    upstream: UpstreamIdentity = field(default_factory=UpstreamIdentity)
    # Imported episodes: the input id and instruction of every route, to check each episode's against (I2).
    imported: ImportedRoutes = field(default_factory=ImportedRoutes)
    # `fast_route.split` of the route message just read, when the fast path cut it (for the sink).
    split: fast_route.Split | None = None

    def s1(self, record_id: str | None, reason: str, malformed: bool = False) -> None:
        self.report.add("S1", record_id, reason, malformed=malformed)


def _has_episode_records(path: str) -> bool:
    """Whether the file may hold steps or episodes (True when its summary cannot tell)."""
    counts = summary_topic_counts(path)
    return counts is None or bool(counts.get(TOPIC_STEP, 0) or counts.get(TOPIC_EPISODE, 0))


def check_file(path: str | os.PathLike[str], recompute: Recompute | None = None,
               limits: Limits = DEFAULT_LIMITS, sink: Sink | None = None) -> FileReport:  # fmt: skip
    """Check every property on one trace file; never raises for bad data (it is in the report).

    `sink`, if given, is handed every message read, after it is checked, with the route message's
    `fast_route.split` when the fast path cut it (else None): `verifier.db_load` loads a file in the
    same pass, and discards the load unless the report passes it. It must not raise `TraceError`,
    which would read as damage to the file; anything else it raises ends the scan.
    """
    name = os.fspath(path)
    report = FileReport(path=name)
    if _not_regular(name):  # a FIFO or a device: opening it could block for ever
        report.fail(f"{name}: not a regular file (a FIFO, socket or device); a trace is a file")
        return report
    state = _State(report=report, keep_routes=_has_episode_records(name))
    if _has_route_log(name):
        state.route_logs = {}
    container = Container(name, limits)
    # Every message is checked for S1: counted once here (the tally first, as before), not per message.
    s1 = report.tally("S1")
    try:
        for message in container.messages():
            s1.checked += 1
            state.split = None
            _message(state, message, recompute)
            if sink is not None:
                sink(message, state.split)
    except TraceError as err:
        report.fail(str(err))
        report.add("S1", state.last_route_id, f"trace unreadable after {state.routes} routes: {err.problem}",
                   malformed=True)  # fmt: skip
    else:
        if not state.ended:
            state.s1(None, "no trace_end record: the file was truncated or its writer never closed it", True)
        if state.header is not None and state.header.routes_copied and not state.imported_episode:
            state.s1(None, "routes_copied is set, but no episode ran under a copied route (route_origin 'recorded'): "
                     "only `town import lerobot --routes` copies routes")  # fmt: skip
    _channels(state, container)
    if state.numbering is not None and state.header is not None and not state.header.routes_copied:
        report.route_span = state.numbering.span()
    # Every route is checked for every per-route property: counted once here, not per route.
    for property_id, _ in ROUTE_CHECKS:
        report.tally(property_id).checked += state.routes - state.headless_routes
    report.checked("S2")
    for finding in container.findings:
        report.add("S2", None, finding)
    for episode_id, episode in state.open_episodes.items():
        report.add("I2", episode.route_id, f"episode {episode_id} has {episode.steps} steps but no episode record")
    _routes_without_episode(state)
    report.routes, report.steps, report.episodes = state.routes, state.steps, state.episodes
    return report


def _not_regular(path: str) -> bool:
    """Whether `path` exists and is not a regular file (a missing file is the container's to report)."""
    try:
        return not stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return False


def _has_route_log(path: str) -> bool:
    """Whether the file may hold route log lines (True when its summary cannot tell)."""
    counts = summary_topic_counts(path)
    return counts is None or bool(counts.get(TOPIC_FOXGLOVE_ROUTE_LOG, 0))


def _channels(state: _State, container: Container) -> None:
    """S1 on every declared channel, used or not (`verifier.channels`)."""
    version = state.header.schema_version if state.header is not None else None
    for problem in channel_problems(container, state.schemas_checked, version):
        state.s1(None, problem)


def _record_id(message: ContainerMessage) -> str | None:
    """The route id a bad message names, read only when it is needed (a finding to attribute)."""
    try:
        value = json.loads(message.data)
    except (ValueError, RecursionError):
        return None
    found = value.get("route_id") if isinstance(value, dict) else None
    return found if isinstance(found, str) else None


def _message(state: _State, message: ContainerMessage, recompute: Recompute | None) -> None:
    position, topic, seq = message.position, message.topic, message.sequence
    problems = message_problems(message, ended=state.ended)
    for problem in problems:
        state.s1(_record_id(message), f"record {position} ({topic}): {problem.text}", malformed=problem.unreadable)
    if problems and any(problem.unreadable for problem in problems):
        return
    if topic in FOXGLOVE_SCHEMAS:
        _foxglove(state, message)
        return
    kind = KIND_BY_TOPIC[topic]
    embedded = (topic, message.schema_name, message.schema_data)
    if embedded not in state.schemas_checked:
        state.schemas_checked.add(embedded)
        version = state.header.schema_version if state.header is not None else _raw_version(message)
        schema_problem = embedded_schema_problem(kind, message.schema_name, message.schema_data, version)
        if schema_problem is not None:
            state.s1(_record_id(message), f"record {position} ({topic}): {schema_problem}")
    # A file with route log lines reads its routes whole (`_route` keeps the line each one makes).
    fast = recompute is None and state.header is not None and state.route_logs is None
    if topic == TOPIC_ROUTE and state.keep_routes:  # I2 of imported episodes (`verifier.imported_checks`)
        state.imported.route_message(message.data)
    if topic == TOPIC_ROUTE and fast and _fast_route(state, message):
        return
    try:
        # strict, as the embedded JSON Schema: "true" is not a bool, "1" not an int, NaN not a number.
        record = MODEL_BY_KIND[kind].model_validate_json(message.data, strict=True)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "<record>"
        state.s1(_record_id(message), f"record {position} ({topic}): field '{where}': {first['msg']}", malformed=True)
        state.expected_seq = seq + 1
        return
    record_id = getattr(record, "route_id", None)
    _sequence(state, position, record.seq, seq, record_id)
    if isinstance(record, RunHeader):
        _header(state, position, record)
    elif isinstance(record, TraceEnd):
        _end(state, record)
    elif state.header is None:
        if not state.headless:  # one finding, not one per record of the file
            state.s1(record_id, f"record {position}: no usable run header before the first {kind} record", True)
        state.headless = True
        # Unchecked without a header, but counted, so that the trace_end comparison stays meaningful.
        state.routes += isinstance(record, Route)
        state.headless_routes += isinstance(record, Route)
        state.steps += isinstance(record, Step)
        state.episodes += isinstance(record, Episode)
    elif isinstance(record, Route):
        _route(state, record, recompute)
    elif isinstance(record, Step):
        _step(state, record)
    elif isinstance(record, Episode):
        _episode(state, record)


def _foxglove(state: _State, message: ContainerMessage) -> None:
    """S1 on an optional Foxglove message: its channel's schema and its content; it is no town record,
    so it takes no part in `seq`, the counts or any other property."""
    where = f"record {message.position} ({message.topic})"
    embedded = (message.topic, message.schema_name, message.schema_data)
    if embedded not in state.schemas_checked:
        state.schemas_checked.add(embedded)
        schema_problem = foxglove_schema_problem(message.topic, message.schema_name, message.schema_data)
        if schema_problem is not None:
            state.s1(None, f"{where}: {schema_problem}")
    problem = foxglove_message_problem(message.topic, message.data)
    if problem is not None:
        state.s1(None, f"{where}: {problem}")
    elif message.topic == TOPIC_FOXGLOVE_ROUTE_LOG and state.route_logs is not None:
        _route_log_line(state, where, json.loads(message.data))


def _route_log_line(state: _State, where: str, log: dict[str, object]) -> None:
    """A log line that names its route (`route <id>: ...`, `schema.foxglove.route_log`) says what that route did."""
    assert state.route_logs is not None
    text = log["message"]
    if not isinstance(text, str) or not text.startswith("route ") or ": " not in text:
        return  # a line of another form names no route: nothing to compare
    route_id = text[len("route ") : text.index(": ")]
    expected = state.route_logs.get(route_id)
    if expected is None:
        state.s1(route_id, f"{where}: a route log line names route {route_id}, which was not logged before it")
    elif (log["level"], text) != expected:
        state.s1(route_id, f"{where}: the route log line is not what route {route_id} logged (its state, capsule, "
                 "u* or checks differ)")  # fmt: skip


def _raw_version(message: ContainerMessage) -> str | None:
    if message.topic != TOPIC_RUN:
        return None
    try:
        value = json.loads(message.data)
    except (ValueError, RecursionError):
        return None
    version = value.get("schema_version") if isinstance(value, dict) else None
    return version if isinstance(version, str) else None


def _sequence(state: _State, position: int, seq: int, mcap_seq: int, record_id: str | None) -> None:
    if seq != mcap_seq:
        state.s1(record_id, f"record {position}: seq {seq} differs from its MCAP message sequence {mcap_seq}")
    if seq > state.expected_seq:
        missing = seq - state.expected_seq
        state.s1(record_id, f"seq jumps from {state.expected_seq - 1} to {seq}: {missing} record(s) removed before it")
    elif seq < state.expected_seq:
        state.s1(record_id, f"seq {seq} repeats or goes back (expected {state.expected_seq}): duplicated or moved")
    state.expected_seq = max(state.expected_seq, seq + 1)


def _header(state: _State, position: int, header: RunHeader) -> None:
    if state.header is not None or position != 0:
        state.report.fail(f"record {position}: a second run header (a trace has exactly one, first)")
        return
    major = header.schema_version.split(".")[0]
    if major != str(SCHEMA_MAJOR):
        state.s1(None, f"schema_version {header.schema_version} is not readable (major {SCHEMA_MAJOR})", True)
        return
    state.header = header
    state.report.profile, state.report.method = header.profile, header.method
    if header.profile == "strict" and header.method == "town" and not grounded_strict(header):
        # Before 1.4 no grounding certificate binds a strict capsule to the instruction: only the logged task
        # signature does, and the verifier has no parser of its own to check that signature against the text.
        state.report.add("W1", None, f"schema {header.schema_version}: strict routes carry no grounding "
                         "certificate, so a capsule is bound to its instruction only by the logged task "
                         "signature, which this verifier cannot derive from the text (schema 1.4 added the "
                         "certificate)", warning=True)  # fmt: skip


def _fast_route(state: _State, message: ContainerMessage) -> bool:
    """A route read by `verifier.fast_route` (its findings memoised by the bytes they read): False when
    the fast decoder refuses the message, which then goes to pydantic as every other record does."""
    assert state.header is not None
    cut = state.split = fast_route.split(message.data) if state.memo_misses < MEMO_GIVE_UP else None
    memo = state.memo.get(cut.key) if cut is not None else None
    state.memo_misses = 0 if memo is not None else state.memo_misses + (len(state.memo) >= MEMO_ROUTES)
    if cut is not None and memo is not None:
        # The rest of the message is byte for byte a route the decoder accepted: validate what differs.
        head = fast_route.head_valid(cut.head)
        if head is not None:
            seq, route_id = head
            _sequence(state, message.position, seq, message.sequence, route_id)
            _route_done(state, route_id, memo.prompt_sha256, memo.findings)
            return True
    route = fast_route.decode_route(message.data)
    if route is None:
        return False
    _sequence(state, message.position, route.seq, message.sequence, route.route_id)
    findings = tuple(_route_findings(route, state.header))
    if cut is not None and len(state.memo) < MEMO_ROUTES and fast_route.memoisable(cut.key):
        state.memo[cut.key] = _Memo(route.resolved_prompt_sha256, findings)
    _route_done(state, route.route_id, route.resolved_prompt_sha256, findings)
    return True


def _route_findings(route: Route, header: RunHeader) -> list[Finding]:
    """The per-route properties' findings on one route: a function of the route's checked fields and the header
    (each of ROUTE_CHECKS in turn, W1's a warning unless `w1_is_violation`: `properties.route_findings`)."""
    return route_findings(route, header)


def _route(state: _State, route: Route, recompute: Recompute | None) -> None:
    assert state.header is not None
    findings = _route_findings(route, state.header)
    if recompute is not None:
        state.report.checked("R1")
        for reason in recompute(route, state.header):
            # verifier.recompute.R1Warning: a margin inside the float tolerance.
            findings.append(("R1", reason, getattr(reason, "warning", False)))
    if state.route_logs is not None:
        log = route_log(route, 0)
        state.route_logs[route.route_id] = (log.level, log.message)
    _route_done(state, route.route_id, route.resolved_prompt_sha256, findings)


def _route_done(state: _State, route_id: str, prompt_sha256: str, findings: Sequence[Finding]) -> None:
    """Count a checked route, report its findings, and check its id against the file's numbering."""
    header, report = state.header, state.report
    assert header is not None
    state.routes += 1
    state.last_route_id = route_id
    for property_id, reason, warning in findings:
        report.add(property_id, route_id, reason, warning=warning)
    if state.numbering is None:
        state.numbering = RouteNumbering(header.run_id, header.route_prefix, header.first_route, header.routes_copied)
    problem = state.numbering.add(route_id)
    if problem is not None:
        state.s1(route_id, problem)
    if state.keep_routes or header.policy is not None:
        state.route_prompts[route_id] = prompt_sha256
        state.steps_at_route[route_id] = state.steps


def _step(state: _State, step: Step) -> None:
    assert state.header is not None
    state.steps += 1
    add = state.report.add
    if step.episode_id in state.closed_episodes:
        add("I2", step.route_id, f"episode {step.episode_id}: step t={step.t} after its episode record")
        return
    episode = state.open_episodes.setdefault(step.episode_id, _Episode(step.route_id))
    prompt = state.route_prompts.get(step.route_id)
    if prompt is None:
        add("I2", step.route_id, f"episode {step.episode_id}: step t={step.t} before its route was logged")
    elif step.prompt_sha256 != prompt:
        add("I2", step.route_id, f"episode {step.episode_id}: step t={step.t} prompt hash differs from the route's p*")
    if step.route_id != episode.route_id:
        add("I2", step.route_id, f"episode {step.episode_id}: steps name two routes "
            f"({episode.route_id}, {step.route_id})")  # fmt: skip
    if step.t != episode.steps:
        add("I2", step.route_id, f"episode {step.episode_id}: step t={step.t}, expected t={episode.steps}")
    policy = state.header.policy
    if policy is None:
        add("I2", step.route_id, f"episode {step.episode_id}: steps recorded but the run header names no policy")
    elif (step.generator, step.generator_sha256) != (policy.policy_id, policy.parameter_sha256):
        add("I2", step.route_id, f"episode {step.episode_id}: step t={step.t} generated by {step.generator}, "
            f"not the frozen policy {policy.policy_id}")  # fmt: skip
    episode.steps += 1


def _episode(state: _State, episode: Episode) -> None:
    state.episodes += 1
    state.report.checked("I2")
    add = state.report.add
    seen = state.open_episodes.pop(episode.episode_id, _Episode(episode.route_id))
    if episode.episode_id in state.closed_episodes:
        add("I2", episode.route_id, f"episode {episode.episode_id} recorded twice")
    state.closed_episodes.add(episode.episode_id)
    if episode.route_id not in state.route_prompts:
        add("I2", episode.route_id, f"episode {episode.episode_id}: its route was not logged before it")
    if episode.route_id in state.routes_in_episodes:
        add("I2", episode.route_id, f"episode {episode.episode_id}: route already used by another episode")
    state.routes_in_episodes.add(episode.route_id)
    if seen.route_id != episode.route_id:
        add("I2", episode.route_id, f"episode {episode.episode_id}: its steps ran under route {seen.route_id}")
    if seen.steps != episode.steps:
        add("I2", episode.route_id, f"episode {episode.episode_id}: says {episode.steps} steps, {seen.steps} logged")
    if episode.steps == 0 and episode.success is not None:
        add("I2", episode.route_id, f"episode {episode.episode_id}: no step ran, yet its outcome is judged "
            f"(success {str(episode.success).lower()})")  # fmt: skip
    state.imported_episode |= episode.route_origin == "recorded"
    if episode.route_origin is not None and episode.backend.split(":")[0] == "lerobot":
        state.imported_routes.add(episode.route_id)
    for reason in state.upstream.findings(episode, state.header):
        add("I2", episode.route_id, reason)
    for reason in state.imported.findings(episode):
        add("I2", episode.route_id, reason)


def _routes_without_episode(state: _State) -> None:
    """I2 on a sealed trace whose header names a policy: every route belongs to an episode record (a route no
    episode names decided a prompt for an episode the file no longer holds). A recovered or unsealed file may
    end with routes in flight. An imported LeRobot episode's route may be followed, before any step, by the
    routes of its language annotations (`replay.lerobot.importer`), which no episode names."""
    if not state.sealed or state.header is None or state.header.policy is None:
        return
    # A route named by steps without an episode record is reported as that episode already.
    named = state.routes_in_episodes | {e.route_id for e in state.open_episodes.values()}
    carrier = None  # an imported episode's route, while its language annotations' routes may follow it
    for route_id in state.route_prompts:  # in the file's order
        if route_id in named:
            carrier = route_id if route_id in state.imported_routes else None
        elif carrier is None or state.steps_at_route[route_id] != state.steps_at_route[carrier]:
            state.report.add("I2", route_id, f"route {route_id} belongs to no episode record, in a trace closed by "
                             "its writer (every route of a policy's run is one episode's)")  # fmt: skip


def _end(state: _State, end: TraceEnd) -> None:
    state.ended = True
    state.sealed = end.recovery is None
    if end.recovery is not None:
        # Not its writer's close: `town trace recover` rewrote what survived of a damaged file.
        source = f" from a file with SHA-256 {end.recovered_from_sha256[:12]}..." if end.recovered_from_sha256 else ""
        what = "cut at its end" if end.recovery == "recovered" else "damaged inside; records after the damage lost"
        state.report.add("S1", None, f"trace {end.recovery} by town trace recover{source} ({what}): the writer never "
                         "closed it", warning=True)  # fmt: skip
    for kind, logged, counted in (("routes", end.routes, state.routes), ("steps", end.steps, state.steps),
                                  ("episodes", end.episodes, state.episodes)):  # fmt: skip
        if logged != counted:
            state.s1(state.last_route_id, f"trace_end counts {logged} {kind}, the file holds {counted}")
