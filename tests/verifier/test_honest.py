"""Honest traces verify clean: the fixtures, their rewrites, and traces of arbitrary inputs."""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from pathlib import Path

import jsonschema
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from schema.io import read_trace
from tests.strategies import (
    FIVE_SUITE_ALLOW,
    FIVE_SUITE_SKIP,
    instructions,
    memories_with_instructions,
    memory_from_rows,
)
from tests.verifier.conftest import Traces, route_into
from tests.verifier.tamper import rewrite
from town_core.interface import TownInterface
from town_core.memory import Memory
from verifier.properties import CATALOGUE
from verifier.results import FileReport
from verifier.scan import check_file

TRACE_NAMES = ("strict", "paper", "task_prior", "episode")
ROUTE_PROPERTIES = tuple(p.id for p in CATALOGUE if p.check is not None)
HONEST = settings(max_examples=30)
MakeTown = Callable[..., TownInterface]


def assert_clean(report: FileReport) -> None:
    """Exit 0, no error, not a single violation (warnings allowed)."""
    violated = {pid: [o.reason for o in t.offenders] for pid, t in report.tallies.items() if t.violations}
    assert report.error is None, report.error
    assert violated == {}
    assert report.exit_code == 0


@pytest.mark.parametrize("name", TRACE_NAMES)
def test_every_honest_trace_verifies_clean(traces: Traces, name: str) -> None:
    path = traces.by_name(name)
    report = check_file(path)
    assert_clean(report)
    contents = read_trace(path)
    assert (report.routes, report.steps, report.episodes) == (
        len(contents.routes), len(contents.steps), len(contents.episodes))  # fmt: skip
    for pid in ROUTE_PROPERTIES:
        assert report.tallies[pid].checked == len(contents.routes), pid
    if name == "episode":
        assert report.tallies["I2"].checked == len(contents.episodes) > 0


def test_the_libero_traces_mix_states(traces: Traces) -> None:
    for name, wanted in (("strict", {"authorized", "rejected"}), ("paper", {"authorized", "rejected"}),
                         ("task_prior", {"bypass", "rejected"}), ("episode", {"authorized", "rejected"})):  # fmt: skip
        states = {r.state for r in read_trace(traces.by_name(name)).routes}
        assert wanted <= states, name
    assert len(read_trace(traces.strict).routes) == 60


def test_paper_signature_changes_are_warnings_and_strict_has_none(traces: Traces) -> None:
    paper, strict = check_file(traces.paper), check_file(traces.strict)
    assert paper.tallies["W1"].warnings > 0 and paper.tallies["W1"].violations == 0
    assert all(o.warning for o in paper.tallies["W1"].offenders)
    assert strict.tallies["W1"].warnings == strict.tallies["W1"].violations == 0


@pytest.mark.parametrize("name", TRACE_NAMES)
def test_a_rewrite_without_mutation_verifies_clean(traces: Traces, name: str, tmp_path: Path) -> None:
    """The control for every mutation: the tamper helper's writer alone changes nothing the verifier sees."""
    original = check_file(traces.by_name(name))
    again = check_file(rewrite(traces.by_name(name), tmp_path / "rewritten.mcap"))
    assert_clean(again)
    assert (again.routes, again.steps, again.episodes) == (original.routes, original.steps, original.episodes)


@pytest.mark.parametrize("name", TRACE_NAMES)
def test_an_independent_reader_validates_every_message_against_its_embedded_schema(traces: Traces,
                                                                                   name: str) -> None:  # fmt: skip
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    with open(traces.by_name(name), "rb") as handle:
        reader = make_reader(handle)
        counted = 0
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
            if schema.id not in validators:
                embedded = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(embedded)
                validators[schema.id] = jsonschema.Draft202012Validator(embedded)
            record = json.loads(message.data)
            validators[schema.id].validate(record)
            assert record["seq"] == message.sequence == counted
            counted += 1
    contents = read_trace(traces.by_name(name))
    assert counted == 2 + len(contents.routes) + len(contents.steps) + len(contents.episodes)


CONFIGS = st.fixed_dictionaries({
    "profile": st.sampled_from(("strict", "paper")),
    "method": st.sampled_from(("town", "town", "town", "base", "raw_append", "capsule_top1", "reranked")),
    "renderer": st.sampled_from(("openvla-oft", "openvla-oft", "pi05", "identity")),
})  # fmt: skip
LABELS = st.sampled_from(FIVE_SUITE_ALLOW + FIVE_SUITE_SKIP)


def _verify_fresh_trace(interface: TownInterface, texts: list[str], labels: list[str | None] | None) -> FileReport:
    with tempfile.TemporaryDirectory() as folder:
        return check_file(route_into(interface, Path(folder) / "honest.mcap", texts, labels))


@pytest.mark.slow
@HONEST
@given(config=CONFIGS, texts=st.lists(instructions(), min_size=1, max_size=4), prior=st.booleans(), data=st.data())
def test_honest_traces_of_arbitrary_instructions_never_violate(town: MakeTown, config: dict[str, str],
                                                               texts: list[str], prior: bool,
                                                               data: st.DataObject) -> None:  # fmt: skip
    labels: list[str | None] | None = None
    if prior:
        config = {**config, "admission": "task_prior"}
        labels = [data.draw(LABELS) for _ in texts]
    assert_clean(_verify_fresh_trace(town(run_id="arbitrary", **config), texts, labels))


@pytest.mark.slow
@HONEST
@given(config=CONFIGS, case=memories_with_instructions())
def test_honest_traces_on_arbitrary_memories_never_violate(town: MakeTown, config: dict[str, str],
                                                           case: tuple[Memory, list[str]]) -> None:  # fmt: skip
    memory, texts = case
    # Known interface bug (test_raw_append_with_an_empty_plan_is_base_restored below): kept out of the
    # property so that it keeps searching for others.
    assume(not (config["method"] == "raw_append" and any(e.raw_plan == "" for e in memory.entries)))
    assert_clean(_verify_fresh_trace(town(memory=memory, run_id="memory", **config), texts, None))


EMPTY_PLAN = memory_from_rows([{"id": "bowl", "description": "put the black bowl on the plate", "hint": "",
                                "context": {"object": "black bowl", "relation": "on", "target": "plate"},
                                "raw_plan": ""}])  # fmt: skip


def test_raw_append_with_an_empty_plan_is_base_restored(town: MakeTown) -> None:
    interface = town(memory=EMPTY_PLAN, method="raw_append", run_id="empty-plan")
    assert_clean(_verify_fresh_trace(interface, ["put the black bowl on the plate"], None))


TOP_OF = memory_from_rows([{"id": "cabinet", "description": "put the black bowl on top of the cabinet", "hint": "",
                            "context": {"object": "black bowl", "relation": "on", "target": "top of the cabinet"},
                            "raw_plan": "open the drawer"}])  # fmt: skip


@pytest.mark.parametrize("profile", ["strict", "paper"])
def test_a_capsule_whose_relation_runs_into_its_target_is_honest(town: MakeTown, profile: str) -> None:
    # Found by the property above: "on" + "the top of cabinet" is read back as "on the top of" + "cabinet", so
    # the capsule's parsed signature differs from its fields although nothing was forged; C3 must not fire.
    interface = town(memory=TOP_OF, run_id="top-of", profile=profile)
    report = _verify_fresh_trace(interface, ["put the black bowl on top of the top of the cabinet"], None)
    assert_clean(report)
    assert report.tallies["C3"].checked == 1
