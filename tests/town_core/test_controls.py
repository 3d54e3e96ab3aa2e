"""The prompt-form controls: wrong-field choice, the meaningless append, and their routes."""

from __future__ import annotations

from collections.abc import Callable

import pytest
from hypothesis import given
from hypothesis import strategies as st

from schema.records import Signature
from town_core.controls import NONCE_WORDS, control_fields, meaningless_text, wrong_field
from town_core.interface import TownInterface
from verifier import spec


def sig(obj: str, tgt: str, rel: str = "on") -> Signature:
    return Signature(obj=obj, rel=rel, tgt=tgt)


@pytest.mark.parametrize(
    ("method", "contexts", "expected"),
    [
        ("capsule_wrong_object", [sig("black bowl", "plate"), sig("white mug", "plate")], (2, "white mug")),
        # A location-clause variant names the same object.
        ("capsule_wrong_object", [sig("black bowl next to ramekin", "plate"), sig("ketchup", "basket")],
         (2, "ketchup")),
        ("capsule_wrong_target", [sig("black bowl", "plate"), sig("bowl", "stove")], (2, "stove")),
        # No candidate has another target: fall back to another candidate's object.
        ("capsule_wrong_target", [sig("black bowl", "plate"), sig("white mug", "plate")], (2, "white mug")),
        ("capsule_wrong_object", [sig("black bowl", "plate"), sig("", "")], None),
    ],
    ids=["object", "location-clause-is-same", "target", "target-fallback", "none"],
)
def test_wrong_field(method: str, contexts: list[Signature], expected: tuple[int, str] | None) -> None:
    task = sig("black bowl", "plate")
    assert wrong_field(task, contexts, method) == expected
    # The verifier's restatement agrees.
    assert spec.wrong_field(task.obj, task.tgt, [(c.obj, c.tgt) for c in contexts], method) == expected


def test_control_fields_replace_exactly_one_field() -> None:
    task = sig("black bowl", "plate")
    assert control_fields(task, "ketchup", "capsule_wrong_object") == sig("ketchup", "plate")
    assert control_fields(task, "stove", "capsule_wrong_target") == sig("black bowl", "stove")


@given(st.integers(min_value=1, max_value=600), st.text(max_size=30))
def test_meaningless_text_is_length_matched_nonce_words(length: int, key: str) -> None:
    text = meaningless_text(length, key)
    assert len(text) == length
    assert not text.startswith(" ") and not text.endswith(" ") and "  " not in text
    assert spec.is_meaningless(text)
    assert set(text.split()[:-1]) <= set(NONCE_WORDS)
    assert meaningless_text(length, key) == text


def test_meaningless_text_of_length_zero_is_empty() -> None:
    assert meaningless_text(0, "k") == ""


@pytest.mark.parametrize("method", ["capsule_wrong_object", "capsule_wrong_target", "append_meaningless"])
def test_control_routes(make_town: Callable[..., TownInterface], method: str) -> None:
    town = make_town(method=method, profile="paper")
    raw = make_town(method="raw_append", profile="paper")
    text = "put the bowl on the plate"
    r = town.resolve(text)
    assert r.state == "authorized" and r.route.budget.retrievals == 1 and not r.route.checks
    if method == "append_meaningless":
        appended = r.route.appended_text
        assert appended is not None and r.resolved_instruction == f"{text} {appended}"
        assert len(appended) == len(raw.resolve(text).route.appended_text or "")
    else:
        cap = r.route.capsule
        assert cap is not None and cap.fields_from == "control" and r.resolved_instruction == cap.text
        changed = cap.object if method == "capsule_wrong_object" else cap.target
        kept = cap.target if method == "capsule_wrong_object" else cap.object
        assert changed not in ("bowl", "plate") and kept in ("bowl", "plate")
        assert not r.route.signature_preserved


def test_controls_reject_an_unparseable_instruction(make_town: Callable[..., TownInterface]) -> None:
    town = make_town(method="capsule_wrong_object", profile="paper")
    r = town.resolve("")
    assert r.state == "rejected" and r.prompt == town.resolve("").route.base_prompt
