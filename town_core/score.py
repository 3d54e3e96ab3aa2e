"""The frozen compatibility score (paper Eq. 5) and the reranked order (Eq. 6)."""

from __future__ import annotations

from dataclasses import dataclass

from schema.records import Coefficients, Signature
from town_core.parser import context_string
from town_core.text import jaccard


@dataclass(frozen=True)
class Components:
    """The inputs of s(h, x) for one candidate."""

    s_clip: float
    m_obj: float
    m_tgt: float
    m_ctx: float
    r_obj: int
    r_tgt: int
    clip_rank: int


def components(task: Signature, context: Signature, s_clip: float, clip_rank: int) -> Components:
    """Overlaps and mismatch indicators of a candidate context against the task parse."""
    m_obj = jaccard(task.obj, context.obj)
    m_tgt = jaccard(task.tgt, context.tgt)
    m_ctx = jaccard(context_string(task.obj, task.tgt), context_string(context.obj, context.tgt))
    return Components(
        s_clip=s_clip,
        m_obj=m_obj,
        m_tgt=m_tgt,
        m_ctx=m_ctx,
        r_obj=int(bool(context.obj) and m_obj == 0.0),
        r_tgt=int(bool(context.tgt) and m_tgt == 0.0),
        clip_rank=clip_rank,
    )


def score(c: Components, k: Coefficients) -> float:
    """s = a_clip s_clip + a_obj m_obj + a_tgt m_tgt + a_ctx m_ctx - l_obj r_obj - l_tgt r_tgt - eta rank.

    Evaluated left to right in this order, so that anyone recomputing it in IEEE doubles with the
    same order gets the same bits.
    """
    return (
        k.alpha_clip * c.s_clip
        + k.alpha_obj * c.m_obj
        + k.alpha_tgt * c.m_tgt
        + k.alpha_ctx * c.m_ctx
        - k.lambda_obj * c.r_obj
        - k.lambda_tgt * c.r_tgt
        - k.eta * c.clip_rank
    )


def rerank(scored: list[tuple[float, int]]) -> list[int]:
    """Positions sorted by descending score; ties go to the lower clip rank. Input: (score, clip_rank)."""
    return [i for i, _ in sorted(enumerate(scored), key=lambda item: (-item[1][0], item[1][1]))]
