"""Traces an earlier schema version wrote stay readable and verify under the rules of their version.

`tests/data/traces/*-schema-1.3.mcap` are the golden traces of schema 1.3 as committed before the
strict grounding rule (schema 1.4): strict then rendered the capsule from the task's own parse.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from schema.reader import read_trace
from verifier.grounded import grounded_strict
from verifier.scan import check_file

OLD = Path(__file__).resolve().parent.parent / "data" / "traces"


@pytest.mark.parametrize("name", ["strict-schema-1.3.mcap", "paper-schema-1.3.mcap"])
def test_a_schema_1_3_trace_reads_and_verifies(name: str) -> None:
    trace = read_trace(OLD / name)
    assert trace.header.schema_version == "1.3"
    assert trace.header.capsule_form == "canonical"  # the default a 1.3 header reads with
    assert all(r.grounding is None for r in trace.routes)
    assert not grounded_strict(trace.header)  # its strict routes keep the task-parse rule
    report = check_file(OLD / name)
    assert report.error is None and report.exit_code == 0
    assert report.tallies["C3"].checked == len(trace.routes) > 0


def test_the_old_strict_rule_still_catches_a_capsule_off_the_task(tmp_path: Path) -> None:
    from tests.verifier import forge

    trace = forge.load(OLD / "strict-schema-1.3.mcap")
    forged, route_id = forge.capsule_signature_off_fields(trace)
    report = check_file(forge.write(forged, tmp_path / "forged.mcap"))
    assert report.exit_code == 1
    assert any(o.route_id == route_id for o in report.tallies["C3"].offenders)


# `strict-rules-schema-1.4.mcap`: `town route --profile strict` of the schema 1.4 release (commit a7282d0) over
# three instructions. The first two were rejected as ungrounded: "For todays task pick up the ketchup and place it
# in the basket" (a preamble could not end at a verb before schema 1.5) and "move the black bowl to the plate" (a
# placing "to" did not ground "on").
RULES_14 = OLD / "strict-rules-schema-1.4.mcap"


def test_a_schema_1_4_trace_keeps_its_ungrounded_rejections() -> None:
    trace = read_trace(RULES_14)
    assert trace.header.schema_version == "1.4" and grounded_strict(trace.header)
    assert [r.state for r in trace.routes] == ["rejected", "rejected", "authorized"]
    assert trace.routes[0].checks[0].reasons == ("ungrounded",)
    report = check_file(RULES_14)
    assert report.error is None and report.exit_code == 0, report.tallies["C1"].offenders


def test_the_same_rejection_under_schema_1_5_rules_is_refuted(tmp_path: Path) -> None:
    """Relabelled 1.5, each route's own instruction grounds its rejected candidates' plain capsule: C1 refutes them."""
    from tests.verifier import forge

    trace = forge.load(RULES_14)
    trace.header["schema_version"] = "1.5"
    report = check_file(forge.write(trace, tmp_path / "relabelled.mcap"))
    assert report.exit_code == 1
    refuted = report.tallies["C1"].offenders
    first, second, _ = (r.route_id for r in read_trace(RULES_14).routes)
    assert [o.route_id for o in refuted] == [first, second, second]  # the bowl route checked two candidates
    assert all("grounds the plain capsule" in o.reason for o in refuted)


@pytest.mark.parametrize("name", ["strict-schema-1.4.mcap", "paper-schema-1.4.mcap"])
def test_the_schema_1_4_golden_traces_read_and_verify(name: str) -> None:
    """The golden traces as schema 1.4 wrote them (copied before the 1.5 bump) verify under their own rules."""
    trace = read_trace(OLD / name)
    assert trace.header.schema_version == "1.4"
    report = check_file(OLD / name)
    assert report.error is None and report.exit_code == 0
    assert report.tallies["C3"].checked == len(trace.routes) > 0


@pytest.mark.parametrize(("name", "warned"), [("strict-schema-1.3.mcap", True), ("paper-schema-1.3.mcap", False),
                                              ("strict-schema-1.4.mcap", False)])  # fmt: skip
def test_a_strict_trace_before_1_4_is_warned_that_no_certificate_binds_its_capsules(name: str, warned: bool) -> None:
    # A red team edited a real 1.3 strict route's instruction to a negation of its capsule, every hash
    # recomputed: 1.3's rules cannot see it (no certificate), so the file says what it does not prove.
    report = check_file(OLD / name)
    notes = [o.reason for o in report.tallies["W1"].offenders if o.warning and o.route_id is None]
    assert report.exit_code == 0
    assert any("no grounding certificate" in n for n in notes) is warned
