"""The contract's formulas, restated for the verifier from DESIGN.md, independently of `town_core`.

The text functions are pure and memoised (a trace repeats the same memory contexts and task
phrases on route after route).

The verifier must not trust the code that wrote a trace, so it does not import it: the prompt
renderers, the capsule template, token-set Jaccard and the score are written again here from the
specification. A test compares both implementations on many inputs; if they ever disagree, one of
them is wrong, and the verifier is what says so.
"""

from __future__ import annotations

import functools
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


# The relation-alias map (DESIGN.md: "on/onto/on top of -> on; in/into/inside -> in, ..."), restated.
RELATION_ALIASES: dict[str, tuple[str, ...]] = {
    "on": ("on", "onto", "on to", "on top of", "on the top of", "atop", "upon", "on top"),
    "in": ("in", "into", "in to", "inside", "inside of", "within"),
    "under": ("under", "underneath", "beneath", "below"),
    "next to": ("next to", "beside", "adjacent to", "alongside"),
    "in front of": ("in front of", "to the front of", "at the front of"),
    "behind": ("behind", "to the back of", "at the back of"),
    "to the left of": ("to the left of", "left of", "on the left of", "at the left of"),
    "to the right of": ("to the right of", "right of", "on the right of", "at the right of"),
}
_RELATION_OF = {phrase: canonical for canonical, phrases in RELATION_ALIASES.items() for phrase in phrases}
_ARTICLES = frozenset({"a", "an", "the"})
_NON_WORD = re.compile(r"[^\w]|_")


def normalized_words(text: str) -> list[str]:
    """Lower case, apostrophes dropped, punctuation and underscores to spaces, split on whitespace."""
    return _NON_WORD.sub(" ", _APOSTROPHE.sub("", text.lower())).split()


@functools.lru_cache(maxsize=1 << 16)
def phrase(text: str) -> str:
    """A normalised phrase: `normalized_words` without articles, joined by single spaces."""
    return " ".join(w for w in normalized_words(text) if w not in _ARTICLES)


@functools.lru_cache(maxsize=1 << 16)
def canonical_relation(text: str) -> str:
    """The canonical relation a whole phrase means, or "" when the alias map does not know it."""
    return _RELATION_OF.get(" ".join(normalized_words(text)), "")


@functools.lru_cache(maxsize=1 << 16)
def context_signature(obj: str, rel: str, tgt: str) -> tuple[str, str, str]:
    """ParseContext(h) of a stored context: its object and target phrases and canonical relation."""
    return phrase(obj), canonical_relation(rel), phrase(tgt)


@functools.lru_cache(maxsize=1 << 16)
def mentions_relation(text: str) -> bool:
    """Whether a relation phrase occurs in `text` (a capsule field that would parse ambiguously)."""
    words = normalized_words(text)
    return any(" ".join(words[i:j]) in _RELATION_OF for i in range(len(words)) for j in range(i + 1, len(words) + 1))


def relation_crosses(obj: str, rel: str, tgt: str) -> bool:
    """Whether, in a capsule's `<obj> <rel> the <tgt>`, a relation phrase other than `rel` itself overlaps `rel`
    (`on` + `the top of cabinet` reads as `on the top of` + `cabinet`): its text may parse to other fields."""
    left, middle = normalized_words(obj), normalized_words(rel)
    words = [*left, *middle, "the", *normalized_words(tgt)]
    a, b = len(left), len(left) + len(middle)
    return any((i < a or j > b) and " ".join(words[i:j]) in _RELATION_OF  # reaching out of `rel`'s own words
               for i in range(b) for j in range(max(i, a) + 1, len(words) + 1))  # fmt: skip


def word_set(text: str) -> set[str]:
    """Lower-cased word tokens (apostrophes dropped), for the no-leak check."""
    return set(_WORD.findall(_APOSTROPHE.sub("", text.lower())))


@functools.lru_cache(maxsize=1 << 16)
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


def check_reasons(task: tuple[str, str, str], issues: tuple[str, ...], context: tuple[str, str, str], r_obj: int,
                  r_tgt: int, strict: bool) -> tuple[list[str], str | None]:  # fmt: skip
    """R(h, l) restated: the checker's reasons, in its order, and the one reason that needs the parser.

    The second value is "capsule_signature_mismatch" when the strict checker may or may not add
    it (a field holding a relation phrase makes sig(capsule) something only the parser knows), or
    None when it is determined (and then included in the list, or not, as the contract says).
    """
    reasons = []
    if not all(context):
        reasons.append("empty_context")
    if r_obj:
        reasons.append("object_conflict")
    if r_tgt:
        reasons.append("target_conflict")
    if not strict:
        return reasons, None
    reasons += ["task:" + issue for issue in issues]
    complete = all(task)
    if not complete:
        reasons.append("task_incomplete")
    elif context != task:
        reasons.append("signature_mismatch")
    if complete and (mentions_relation(task[0]) or mentions_relation(task[2])):
        return reasons, "capsule_signature_mismatch"
    return reasons, None
