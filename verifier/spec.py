"""The contract's formulas, restated for the verifier from DESIGN.md, independently of `town_core`.

The verifier must not trust the code that wrote a trace, so it does not import it: the prompt
renderers, the capsule template, token-set Jaccard and the score are written again here from the
specification. A test compares both implementations on many inputs; if they ever disagree, one of
them is wrong, and the verifier is what says so.
"""

from __future__ import annotations

import math
import re

from schema.records import Coefficients

# Prompt renderers P, by the name the run header records.
RENDERER_NAMES = ("openvla-oft", "pi05", "identity")
# Absolute tolerance when recomputing a logged score from its logged components (IEEE doubles,
# same operation order: equal in practice; the tolerance admits a recomputation in another order).
SCORE_TOLERANCE = 1e-9
# Words a capsule may add to an instruction: the template's own and the canonical relations'.
CAPSULE_WORDS = frozenset({"put", "the", "on", "in", "under", "next", "to", "front", "of", "behind", "left", "right"})

_WORD = re.compile(r"[^\W_]+")
_APOSTROPHE = re.compile(r"['\u2019\u2018`]")


def render_prompt(renderer: str, u: str) -> str:
    """P(u) for a named renderer (KeyError for a name the verifier does not know)."""
    if renderer == "openvla-oft":
        return "In: What action should the robot take to " + u.lower() + "?\nOut:"
    if renderer in ("pi05", "identity"):
        return u
    raise KeyError(renderer)


def capsule_text(obj: str, rel: str, tgt: str) -> str:
    """The capsule template `put the <object> <relation> the <target>`."""
    return "put the " + obj + " " + rel + " the " + tgt


def word_set(text: str) -> set[str]:
    """Lower-cased word tokens (apostrophes dropped), for the no-leak check."""
    return set(_WORD.findall(_APOSTROPHE.sub("", text.lower())))


def jaccard(a: str, b: str) -> float:
    """Token-set Jaccard of whitespace tokens; 0 when both are empty."""
    left, right = set(a.split()), set(b.split())
    union = left | right
    return len(left & right) / len(union) if union else 0.0


def score(k: Coefficients, s_clip: float, m_obj: float, m_tgt: float, m_ctx: float, r_obj: int, r_tgt: int,
          clip_rank: int) -> float:  # fmt: skip
    """s = a_clip s_clip + a_obj m_obj + a_tgt m_tgt + a_ctx m_ctx - l_obj r_obj - l_tgt r_tgt - eta rank."""
    terms = (
        k.alpha_clip * s_clip, k.alpha_obj * m_obj, k.alpha_tgt * m_tgt, k.alpha_ctx * m_ctx,
        -k.lambda_obj * r_obj, -k.lambda_tgt * r_tgt, -k.eta * clip_rank,
    )  # fmt: skip
    return math.fsum(terms)


# The prompt-form controls: the nonce vocabulary of the meaningless append.
NONCE_WORDS = frozenset({"blick", "dax", "wug", "fep", "toma", "zorp", "kiv", "lun", "mip", "gazzer", "tupa", "rif"})


def wrong_field(task_obj: str, task_tgt: str, contexts: list[tuple[str, str]], method: str) -> tuple[int, str] | None:
    """A control's wrong field: the first context (in clip-rank order) whose same field is non-empty
    and names another object than the task's; failing that, the first whose other field names
    neither task field. A field "names the same object" when equal or when one extends the other by
    whole words ("black bowl" and "black bowl next to ramekin")."""

    def same(a: str, b: str) -> bool:
        return a == b or a.startswith(b + " ") or b.startswith(a + " ")

    own, other = (0, 1) if method == "capsule_wrong_object" else (1, 0)
    task = (task_obj, task_tgt)
    for field, excluded in ((own, (task[own],)), (other, task)):
        for rank, context in enumerate(contexts, start=1):
            value = context[field]
            if value and not any(same(value, e) for e in excluded):
                return rank, value
    return None


def is_meaningless(text: str) -> bool:
    """Nonce words separated by single spaces, the last possibly cut short (a length-matched append)."""
    words = text.split(" ")
    if not text or any(not w for w in words):
        return False
    return all(w in NONCE_WORDS for w in words[:-1]) and any(n.startswith(words[-1]) for n in NONCE_WORDS)
