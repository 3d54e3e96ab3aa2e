"""The per-route checks, rewritten for speed, give exactly the findings they gave before.

`tests/verifier/reference` holds the checks as they were before the rewrite (issue 13, goal 2). Every
route these tests can make is checked both ways, as the msgspec Struct `verifier.fast_route` decodes
and as the pydantic model, and the findings must be equal: the same properties, the same reasons
word for word, in the same order, the same warning flags, and the same exception where the old code
raised one. Compared are `verifier.scan._route_findings` (what `check_file` reports) and each
catalogue entry's own check (what `town_fuzz` and the tests call).

The routes: every route of `traces/golden/*.mcap` and `tests/data/traces/*.mcap`; the session's
honest traces; routes of every method and both profiles from the real interface; the forgeries of
`tests/verifier/forge.py` (every forgery, every single-field edit); and random edits of real routes
and their run headers (hypothesis): leaves replaced, lists reordered, cut and repeated, subtrees
grafted from other routes, hashes recomputed or not.
"""

from __future__ import annotations

import contextlib
import copy
import glob
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from schema.constants import TOPIC_ROUTE, TOPIC_RUN
from schema.container import Container
from schema.records import CAPSULE_FORMS, METHODS, Route, RunHeader
from tests.verifier import forge
from tests.verifier.conftest import Traces, libero_instructions
from tests.verifier.reference import properties as reference
from tests.verifier.reference import route_ids as reference_ids
from town_core.interface import TownInterface
from verifier import fast_route, properties, route_ids, scan

Json = dict[str, Any]
Pair = tuple[Json, Json]  # (run header, route)
ROOT = Path(__file__).resolve().parents[2]
FILES = sorted(glob.glob(str(ROOT / "traces" / "golden" / "*.mcap")) + glob.glob(str(ROOT / "tests" / "data" /
                                                                                     "traces" / "*.mcap")))  # fmt: skip
REFERENCE_CHECKS = tuple((p.id, p.check) for p in reference.CATALOGUE if p.check is not None)
LIVE_CHECKS = {p.id: p.check for p in properties.CATALOGUE if p.check is not None}


# ---------------------------------------------------------------------------------------------
# Both ways, one route
# ---------------------------------------------------------------------------------------------


def reference_findings(route: Any, header: RunHeader) -> list[tuple[str, str, bool]]:
    """`verifier.scan._route_findings` as it was: every reference check in catalogue order."""
    findings = []
    for property_id, check in REFERENCE_CHECKS:
        warning = property_id == "W1" and not reference.w1_is_violation(header)
        findings += [(property_id, reason, warning) for reason in check(route, header)]
    return findings


def outcome(fn: Callable[..., Any], *args: Any) -> Any:
    """What `fn(*args)` returns (each item with its type) or the exception it raises."""
    try:
        value = fn(*args)
    except Exception as err:  # noqa: BLE001 (the old code's exceptions are part of its behaviour)
        return ("raised", type(err).__name__, str(err))
    return ("ok", [(item, type(item).__name__) for item in value])


def decoded(data: bytes) -> list[Any]:
    """The route in `data` as every reader the verifier has: the Struct, the strict model (those that accept it)."""
    forms: list[Any] = []
    struct = fast_route.decode_route(data)
    if struct is not None:
        forms.append(struct)
    with contextlib.suppress(ValidationError):
        forms.append(Route.model_validate_json(data, strict=True))
    return forms


def header_of(header: Json) -> RunHeader | None:
    try:
        return RunHeader.model_validate_json(forge.json_bytes(header), strict=True)
    except ValidationError:
        return None


def assert_same(header_json: Json, route_json: Json, where: str) -> int:
    """Old and new findings of one route, each way it decodes; how many comparisons were made."""
    header = header_of(header_json)
    if header is None:
        return 0
    made = 0
    for route in decoded(forge.json_bytes(route_json)):
        want = outcome(reference_findings, route, header)
        assert outcome(scan._route_findings, route, header) == want, f"{where}: {type(route).__name__}"
        for property_id, check in REFERENCE_CHECKS:
            live = LIVE_CHECKS[property_id]
            assert outcome(live, route, header) == outcome(check, route, header), f"{where}: {property_id}"
        made += 1
    return made


def file_pairs(path: str | Path) -> list[Pair]:
    """(run header, route) of every route of a trace file, as JSON."""
    header: Json | None = None
    pairs = []
    for message in Container(str(path)).messages():
        if message.topic == TOPIC_RUN:
            header = json.loads(message.data)
        elif message.topic == TOPIC_ROUTE and header is not None:
            pairs.append((header, json.loads(message.data)))
    return pairs


def trace_pairs(trace: forge.Trace) -> list[Pair]:
    """(run header, route) of every route of a forger's trace."""
    return [(trace.header, m.data) for m in trace.messages if m.topic == forge.ROUTE]


# ---------------------------------------------------------------------------------------------
# Sources of routes
# ---------------------------------------------------------------------------------------------

# Interfaces beyond the session traces: every method under both profiles, the capsule forms and renderers.
CONFIGS: tuple[dict[str, Any], ...] = (
    *({"method": m, "profile": p} for m in METHODS for p in ("strict", "paper")),
    {"capsule": "canonical"}, {"capsule": "qualified"}, {"renderer": "pi05"}, {"renderer": "identity"},
    {"method": "reranked", "max_checks": 1}, {"top_k": 3, "max_checks": 3},
    {"profile": "paper", "capsule": "qualified"},
)  # fmt: skip


@pytest.fixture(scope="module")
def method_pairs(town: Callable[..., TownInterface]) -> list[Pair]:
    """Routes of 16 LIBERO instructions under each configuration of `CONFIGS`, with their headers."""
    texts = libero_instructions()[::4][:16]
    pairs = []
    for k, config in enumerate(CONFIGS):
        interface = town(run_id=f"equivalence-{k}", **config)
        header = interface.header.model_dump(mode="json")
        pairs += [(header, interface.resolve(t, input_id=f"in-{i}").route.model_dump(mode="json"))
                  for i, t in enumerate(texts)]  # fmt: skip
    return pairs


@pytest.fixture(scope="module")
def pool(method_pairs: list[Pair], traces: Traces) -> list[Pair]:
    """Every real route the tests have, with its header."""
    found = [pair for path in FILES for pair in file_pairs(path)]
    for name in ("strict", "paper", "task_prior", "episode"):
        found += file_pairs(traces.by_name(name))
    return found + method_pairs


def test_every_real_route_gives_the_old_findings(pool: list[Pair]) -> None:
    made = sum(assert_same(h, r, f"route {r['route_id']}") for h, r in pool)
    methods = {r["method"] for _, r in pool}
    assert methods == set(METHODS) and {r["state"] for _, r in pool} == {"bypass", "rejected", "authorized"}
    assert made >= 2 * len(pool) - 2  # both readers accept (nearly) every honest route


def test_the_pool_has_findings_to_compare(pool: list[Pair]) -> None:
    """Honest routes find little: the edits below are what exercise the reasons (this counts the ones they reach)."""
    header, route = pool[0]
    broken = copy.deepcopy(route)
    broken["budget"]["scores"] += 1
    parsed = header_of(header)
    assert parsed is not None
    (struct, *_) = decoded(forge.json_bytes(broken))
    assert any(p == "I3" for p, _, _ in scan._route_findings(struct, parsed))


# ---------------------------------------------------------------------------------------------
# Forgeries
# ---------------------------------------------------------------------------------------------

FORGERIES: tuple[Callable[..., Any], ...] = (
    forge.candidate_off_context, forge.capsule_signature_is_task, forge.capsule_signature_off_fields,
    forge.relation_on_to_under, forge.instruction_rerendered,
    forge.entry_renamed_everywhere, forge.grounding_index_shifted, forge.grounding_dropped, forge.qualifier_added,
    forge.grounded_route_refused, forge.form_richer_than_the_run,
)  # fmt: skip


def forged_pairs(path: str | Path) -> Iterator[Pair]:
    """(run header, route) of every route a forgery of `forge` changed in the trace at `path` (several picks
    of each; every route when the forgery changed the header), and of every single-field edit of each route."""
    trace = forge.load(path)
    original = trace_pairs(trace)
    forged: list[forge.Trace] = []
    for forgery in FORGERIES:
        for pick in range(3):
            try:
                made = forgery(trace, pick=pick)
            except forge.NoTargetError:
                break
            forged.append(made[0] if isinstance(made, tuple) else made)
    forged += [forge.scaled_coefficients(trace, factor) for factor in (2.0, 0.5, 4.0)]  # powers of two: exact
    for name in ("top_k", "max_checks", "capsule_form", "memory", "encoder"):
        with contextlib.suppress(forge.NoTargetError, KeyError):
            forged.append(forge.header_without(trace, name))
    for made in forged:
        for pair, (header, route) in zip(trace_pairs(forge.seal(made)), original, strict=True):
            if pair != (header, {**route, "seq": pair[1]["seq"]}):
                yield pair
    for header, route in original:
        for name in forge.FIELDS:
            for pick in range(4) if forge.applies(route, name) else ():
                edited = copy.deepcopy(route)
                forge.edit_field(edited, name, pick)
                forge.rehash(edited)
                yield header, edited


def test_every_forgery_gives_the_old_findings(traces: Traces) -> None:
    sources = [*FILES, traces.strict, traces.paper, traces.task_prior]
    made = sum(assert_same(h, r, f"{Path(path).name}: {r['route_id']}") for path in sources
               for h, r in forged_pairs(path))  # fmt: skip
    assert made > 5_000


# ---------------------------------------------------------------------------------------------
# Random edits
# ---------------------------------------------------------------------------------------------

STRINGS = (
    "", " ", "on", "in", "under", "next to", "on top of", "into", "to the left of", "black bowl", "plate", "bowl",
    "put the", "the", "from", "to", "it", "Put The Black Bowl", "plate\n", "café", "blick dax wug", "blick da",
    "ungrounded", "empty_context", "object_conflict", "target_conflict", "signature_mismatch", "task_incomplete",
    "capsule_signature_mismatch", "task:object_clause", "task:multi_task", "grounded", "task", "context", "control",
    *CAPSULE_FORMS, "authorized", "rejected", "bypass", *METHODS, "rel:on", "REL:on", "black", "1.3", "1.4", "1.5",
    "strict", "paper", "openvla-oft", "pi05", "identity", "always_on", "task_prior", "1.²", "1.10", "2.0",
)  # fmt: skip
FLOATS = (0.0, -0.0, 1.0, -1.0, 0.5, 0.25, 1e-10, 3.0, 1e300)
INTS = (0, 1, 2, 3, 4, 5, 6, -1, 100)


def _nodes(value: Any, prefix: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """The path of every node under `value` (not `value` itself)."""
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in items:
        yield (*prefix, key)
        yield from _nodes(child, (*prefix, key))


def _get(value: Any, path: tuple[Any, ...]) -> Any:
    for key in path:
        value = value[key]
    return value


def _set(value: Any, path: tuple[Any, ...], new: Any) -> None:
    _get(value, path[:-1])[path[-1]] = new


def _graft(draw: st.DrawFn, pool: list[Pair], side: int, path: tuple[Any, ...]) -> Any:
    """The value at `path` in another route (or header) of the pool, when it has one."""
    other = pool[draw(st.integers(0, len(pool) - 1))][side]
    try:
        return copy.deepcopy(_get(other, path))
    except (KeyError, IndexError, TypeError):
        return None


def _leaf(draw: st.DrawFn, value: Any) -> Any:
    """Another value of the leaf's JSON type (or of another type, now and then: the readers refuse those)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, float):
        return draw(st.one_of(st.sampled_from(FLOATS), st.just(value * (1 + 2**-52)), st.just(value + 1e-9),
                              st.just(-value), st.floats(-4.0, 4.0, allow_nan=False)))  # fmt: skip
    if isinstance(value, int):
        return draw(st.one_of(st.sampled_from(INTS), st.just(value + 1), st.just(value - 1)))
    if isinstance(value, str):
        words = value.split(" ")
        at = draw(st.integers(0, max(0, len(words) - 1)))
        return draw(st.one_of(
            st.sampled_from(STRINGS), st.just(value.upper()), st.just(value + " please"), st.just(value[:-1]),
            st.just(" ".join(words[:at] + words[at + 1 :])), st.just(" ".join([*words[:at], draw(st.sampled_from(
                STRINGS)), *words[at:]])), st.just(value.replace(" ", "  ")),
        ))  # fmt: skip
    return draw(st.sampled_from([*STRINGS[:12], *FLOATS[:3], *INTS[:3], None, True]))


@st.composite
def edited(draw: st.DrawFn, pool: list[Pair]) -> Pair:
    """A pool route (and its header) with one to four random edits, hashes recomputed or not."""
    header, route = copy.deepcopy(pool[draw(st.integers(0, len(pool) - 1))])
    for _ in range(draw(st.integers(1, 4))):
        side = draw(st.sampled_from((1, 1, 1, 0)))
        target = (header, route)[side]
        nodes = list(_nodes(target))
        path = draw(st.sampled_from(nodes))
        value = _get(target, path)
        op = draw(st.sampled_from(("leaf", "leaf", "graft", "null", "list")))
        if op == "list" and isinstance(value, list):
            items, kind = list(value), draw(st.sampled_from(("drop", "repeat", "swap", "reverse", "clear")))
            i, j = draw(st.integers(0, max(0, len(items) - 1))), draw(st.integers(0, max(0, len(items) - 1)))
            if kind == "clear" or not items:
                items = []
            elif kind == "drop":
                del items[i]
            elif kind == "repeat":
                items.insert(j, copy.deepcopy(items[i]))
            elif kind == "swap":
                items[i], items[j] = items[j], items[i]
            else:
                items.reverse()
            _set(target, path, items)
        elif op == "graft":
            _set(target, path, _graft(draw, pool, side, path))
        elif op == "null":
            _set(target, path, None)
        elif not isinstance(value, dict | list):
            _set(target, path, _leaf(draw, value))
    if draw(st.booleans()):
        with contextlib.suppress(KeyError, TypeError, AttributeError, UnicodeEncodeError):
            forge.rehash(route)
    return header, route


def _random_edits(pool: list[Pair], examples: int) -> None:
    @settings(max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(data=st.data())
    def run(data: st.DataObject) -> None:
        header, route = data.draw(edited(pool))
        assert_same(header, route, "edited route")

    run()


def test_random_edits_give_the_old_findings(pool: list[Pair]) -> None:
    _random_edits(pool, 1_500)


@pytest.mark.slow
def test_many_random_edits_give_the_old_findings(pool: list[Pair]) -> None:
    _random_edits(pool, 20_000)


@pytest.mark.slow
def test_every_leaf_edited_gives_the_old_findings(pool: list[Pair]) -> None:
    """Each leaf of each route (one route per method and state) changed a few fixed ways."""
    chosen: dict[tuple[str, str, str], Pair] = {}
    for header, route in pool:
        chosen.setdefault((header["profile"], route["method"], route["state"]), (header, route))
    made = 0
    for header, route in chosen.values():
        for path in list(_nodes(route)):
            value = _get(route, path)
            if isinstance(value, bool):
                news: list[Any] = [not value]
            elif isinstance(value, float):
                news = [-0.0, 0.0, value + 1e-9, value * (1 + 2**-52)]
            elif isinstance(value, int):
                news = [value + 1, value - 1, 0]
            elif isinstance(value, str):
                news = ["", value + " x", value.upper(), "on"]
            elif isinstance(value, list):
                news = [value[1:], value[::-1], value + value[:1]]
            else:
                news = [None]
            for new in news:
                for rehash in (False, True):
                    changed = copy.deepcopy(route)
                    _set(changed, path, new)
                    if rehash:
                        forge.rehash(changed)
                    made += assert_same(header, changed, f"{route['route_id']} {path} = {new!r}")
    assert made > 5_000


# ---------------------------------------------------------------------------------------------
# Route ids
# ---------------------------------------------------------------------------------------------


ROUTE_IDS = st.one_of(
    st.integers(0, 12).map(lambda n: f"run-{n:06d}"), st.integers(0, 12).map(lambda n: f"run-{n}"),
    st.sampled_from(["run-x", "other-000003", "run", "run-a-000002", "run-0000001", "-000001", "run-\u0663"]),
)  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(ids=st.lists(ROUTE_IDS, max_size=30), prefix=st.sampled_from([None, "run", "run-a"]), first=st.integers(0, 3),
       copied=st.booleans())  # fmt: skip
def test_route_numbering_gives_the_old_problems(ids: list[str], prefix: str | None, first: int, copied: bool) -> None:
    live, old = route_ids.RouteNumbering("run", prefix, first, copied), reference_ids.RouteNumbering("run", prefix,
                                                                                                    first, copied)
    for route_id in ids:
        assert live.add(route_id) == old.add(route_id), route_id
        assert live.span() == old.span()
