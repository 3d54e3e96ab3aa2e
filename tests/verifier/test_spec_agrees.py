"""The verifier's independent restatement of the contract (verifier.spec) agrees with town_core's code."""

from __future__ import annotations

from collections.abc import Callable

from hypothesis import given, settings
from hypothesis import strategies as st

from schema.records import Candidate, Coefficients, ContextFields
from tests.strategies import OBJECTS, RELATIONS, TARGETS, contexts, instructions
from tests.verifier.conftest import libero_instructions
from town_core.interface import TownInterface
from town_core.parser import parse_context, parse_task, task_signature
from town_core.render import RENDERERS, prompt_renderer, render_capsule
from town_core.score import Components, components
from town_core.score import score as core_score
from town_core.text import CANONICAL_RELATIONS, jaccard, tokens
from verifier import spec
from verifier.properties import BY_ID, _components_recompute

MANY = settings(max_examples=300)
FEW = settings(max_examples=30)
TEXTS = st.one_of(instructions(), st.text(), st.text(alphabet=st.characters(codec="utf-8")))
PHRASES = st.one_of(st.sampled_from(OBJECTS + TARGETS + RELATIONS), st.text(max_size=30),
                    st.lists(st.sampled_from(("bowl", "the", "plate", "->", "", " ", "black")), max_size=6)
                    .map(" ".join))  # fmt: skip
UNIT = st.floats(0.0, 1.0, allow_nan=False)
COEFFICIENTS = st.builds(
    Coefficients, **{name: st.floats(-10.0, 10.0, allow_nan=False) for name in Coefficients.model_fields}
)
COMPONENTS = st.builds(Components, s_clip=st.floats(-1.0, 1.0, allow_nan=False), m_obj=UNIT, m_tgt=UNIT, m_ctx=UNIT,
                       r_obj=st.sampled_from((0, 1)), r_tgt=st.sampled_from((0, 1)),
                       clip_rank=st.integers(1, 1000))  # fmt: skip


def test_the_verifier_knows_every_renderer() -> None:
    assert set(spec.RENDERER_NAMES) == set(RENDERERS)


@MANY
@given(name=st.sampled_from(sorted(RENDERERS)), u=TEXTS)
def test_render_prompt_agrees(name: str, u: str) -> None:
    assert spec.render_prompt(name, u) == prompt_renderer(name)(u)


@MANY
@given(obj=PHRASES, rel=PHRASES, tgt=PHRASES)
def test_capsule_text_agrees_wherever_a_capsule_renders(obj: str, rel: str, tgt: str) -> None:
    rendered = render_capsule(obj, rel, tgt)
    assert (rendered is None) == (not (obj and rel and tgt))
    if rendered is not None:
        assert spec.capsule_text(obj, rel, tgt) == rendered


@MANY
@given(a=PHRASES, b=PHRASES)
def test_jaccard_agrees_exactly(a: str, b: str) -> None:
    assert spec.jaccard(a, b) == jaccard(a, b)
    assert spec.jaccard(a, b) == spec.jaccard(b, a)


@MANY
@given(k=COEFFICIENTS, c=COMPONENTS)
def test_score_agrees_within_tolerance(k: Coefficients, c: Components) -> None:
    verifier_score = spec.score(k, c.s_clip, c.m_obj, c.m_tgt, c.m_ctx, c.r_obj, c.r_tgt, c.clip_rank)
    assert abs(verifier_score - core_score(c, k)) <= 1e-9


@MANY
@given(c=COMPONENTS)
def test_score_with_the_frozen_coefficients_agrees(c: Components) -> None:
    k = Coefficients()
    assert abs(spec.score(k, c.s_clip, c.m_obj, c.m_tgt, c.m_ctx, c.r_obj, c.r_tgt, c.clip_rank) - core_score(c, k)) \
        <= 1e-9  # fmt: skip


@MANY
@given(text=TEXTS, context=contexts(), s_clip=st.floats(-1.0, 1.0, allow_nan=False), rank=st.integers(1, 5))
def test_components_recompute_from_the_logged_parses(text: str, context: dict[str, str], s_clip: float,
                                                     rank: int) -> None:  # fmt: skip
    """The verifier's C2 restatement of m_obj, m_tgt, m_ctx, r_obj, r_tgt against town_core.score.components."""
    task = task_signature(parse_task(text))
    fields = ContextFields(**context)
    parsed = parse_context(fields)
    comps = components(task, parsed, s_clip, rank)
    candidate = Candidate(entry_id="e", clip_rank=rank, similarity=s_clip, context=fields, y_obj=parsed.obj,
                          y_tgt=parsed.tgt, m_obj=comps.m_obj, m_tgt=comps.m_tgt, m_ctx=comps.m_ctx,
                          r_obj=comps.r_obj, r_tgt=comps.r_tgt, score=None)  # fmt: skip
    assert _components_recompute(candidate, rank - 1, task.obj, task.tgt) == []


@MANY
@given(text=TEXTS)
def test_word_set_agrees_with_the_normalised_tokens(text: str) -> None:
    """W1's no-leak check tokenises as the parser normalises."""
    assert spec.word_set(text) == set(tokens(text))


def test_capsule_words_cover_the_template_and_every_canonical_relation() -> None:
    words = {w for relation in CANONICAL_RELATIONS for w in relation.split()} | {"put", "the"}
    assert words <= spec.CAPSULE_WORDS


@FEW
# Coefficients vary, instructions repeat: LIBERO's own, encoded once for the whole session.
@given(k=COEFFICIENTS, texts=st.lists(st.sampled_from(libero_instructions()), min_size=1, max_size=3))
def test_honest_scores_under_any_coefficients_pass_c2(town: Callable[..., TownInterface], k: Coefficients,
                                                      texts: list[str]) -> None:  # fmt: skip
    interface = town(coefficients=k, run_id="coefficients")
    for text in texts:
        route = interface.resolve(text).route
        assert BY_ID["C2"].check is not None
        assert BY_ID["C2"].check(route, interface.header) == []


def test_the_relation_alias_map_is_restated_exactly() -> None:
    from town_core.text import RELATION_ALIASES

    assert spec.RELATION_ALIASES == RELATION_ALIASES


@MANY
@given(obj=PHRASES, rel=st.one_of(st.sampled_from(RELATIONS), PHRASES), tgt=PHRASES)
def test_context_signature_agrees_with_parse_context(obj: str, rel: str, tgt: str) -> None:
    parsed = parse_context(ContextFields(object=obj, relation=rel, target=tgt))
    assert spec.context_signature(obj, rel, tgt) == (parsed.obj, parsed.rel, parsed.tgt)
