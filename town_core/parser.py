"""The frozen text parser: ParseTask, ParseContext and sig (paper Sec. 3.2).

Two fixed pick/place templates, a deterministic fallback, and a list of named *issues*: the
things the capsule template `put <object> <relation> <target>` cannot represent faithfully
(two tasks in one instruction, drawers and appliances, a location clause the capsule would drop,
chatter after the target, negation). The `paper` profile ignores issues, as the paper does;
`strict` fails closed on any of them. The parser reads text only.
"""

from __future__ import annotations

from schema.records import ContextFields, Signature, TaskParse
from town_core.text import ARTICLES, canonical_relation, match_relation, phrase, relation_spans, tokens

PICK_VERBS = frozenset({"pick", "grab", "grasp", "lift", "take", "retrieve", "collect", "gather", "get", "fetch"})
PLACE_VERBS = frozenset(
    {
        "put", "place", "set", "position", "move", "relocate", "deposit", "insert", "drop", "lay",
        "transfer", "stack", "bring", "carry", "rest", "store", "leave",
    }
)  # fmt: skip
# Verbs of tasks the capsule cannot express (articulation, pushing, switching).
OTHER_ACTION_VERBS = frozenset(
    {"open", "close", "shut", "turn", "switch", "push", "pull", "press", "rotate", "twist", "slide", "flip", "wipe"}
)
ACTION_VERBS = PICK_VERBS | PLACE_VERBS | OTHER_ACTION_VERBS
ARTICULATED = frozenset(
    {"drawer", "drawers", "door", "doors", "microwave", "oven", "fridge", "refrigerator", "dishwasher", "faucet"}
)
NEGATIONS = frozenset(
    {"not", "dont", "never", "no", "avoid", "without", "except", "instead", "nor", "cannot", "cant", "wont",
     "shouldnt", "stop", "neither", "isnt", "arent", "doesnt"}
)  # fmt: skip
MULTI_OBJECT = frozenset({"both", "all", "each", "every", "two", "three", "pair", "them", "they", "these", "those"})
PRONOUNS = frozenset(
    {"it", "its", "them", "they", "we", "you", "i", "im", "me", "us", "our", "your", "my", "their", "this", "that",
     "these", "those", "there", "here", "itself", "one"}
)  # fmt: skip
# Words that open a post-nominal clause: whatever follows them qualifies the noun.
CLAUSE_WORDS = frozenset(
    {"from", "between", "near", "at", "located", "sitting", "resting", "positioned", "lying", "placed", "found",
     "that", "thats", "which", "who", "whose", "where", "with", "containing", "holding", "of", "by", "and", "then",
     "for", "to", "so", "when", "while", "because", "if", "or", "but", "as", "labeled", "labelled", "used"}
)  # fmt: skip
# Sequencing and manner words that, after a target, change or extend the task ("... basket first").
SEQUENCING = frozenset(
    {
        "first",
        "next",
        "later",
        "then",
        "afterwards",
        "after",
        "before",
        "also",
        "too",
        "again",
        "instead",
        "finally",
        "last",
        "until",
        "unless",
    }
)
# Tokens allowed between the place verb's pronoun and the relation ("set it down on ...").
PARTICLES = frozenset({"down", "back", "carefully", "gently"})
TRAILING_POLITENESS = (("thank", "you"), ("for", "me"), ("please",), ("thanks",), ("now",))


def _strip_trailing_politeness(words: list[str]) -> list[str]:
    changed = True
    while changed and words:
        changed = False
        for tail in TRAILING_POLITENESS:
            if len(words) > len(tail) and tuple(words[-len(tail) :]) == tail:
                words = words[: -len(tail)]
                changed = True
    return words


def _object_issues(words: list[str]) -> list[str]:
    content = [w for w in words if w not in ARTICLES]
    if not content:
        return ["no_object"]
    issues = []
    if all(w in PRONOUNS for w in content):
        issues.append("pronoun_object")
    if relation_spans(words) or any(w in CLAUSE_WORDS for w in content[1:]):
        issues.append("object_clause")
    if any(w in MULTI_OBJECT for w in content):
        issues.append("multi_object")
    return issues


def _target_issues(words: list[str]) -> list[str]:
    content = [w for w in words if w not in ARTICLES]
    if not content:
        return ["no_target"]
    if relation_spans(words) or any(
        w in PRONOUNS or w in SEQUENCING or (w in CLAUSE_WORDS and w != "of") for w in content
    ):
        return ["target_clause"]
    return []


def _find_verb(words: list[str], verbs: frozenset[str], start: int = 0) -> int | None:
    return next((i for i in range(start, len(words)) if words[i] in verbs), None)


def _pick_place(words: list[str], v: int) -> tuple[list[str], str, list[str], int, list[str]] | None:
    """`<pick> X and [then] <place> [it] [down] REL Y` -> (X, rel, Y, verbs used, issues)."""
    x_start = v + 2 if words[v] == "pick" and v + 1 < len(words) and words[v + 1] == "up" else v + 1
    for a in range(x_start, len(words) - 1):
        if words[a] != "and":
            continue
        p = a + 2 if words[a + 1] == "then" else a + 1
        if p >= len(words) or words[p] not in PLACE_VERBS:
            continue
        x = words[x_start:a]
        if words[v] == "pick" and x and x[-1] == "up":
            x = x[:-1]
        issues: list[str] = []
        i = p + 1
        if i < len(words) and words[i] in {"it", "them"}:
            if words[i] == "them":
                issues.append("multi_object")
            i += 1
        j = i
        while j < len(words) and match_relation(words, j) is None:
            j += 1
        if j >= len(words):
            return None
        if any(w not in PARTICLES for w in words[i:j]):
            issues.append("extra_words")
        rel, length = match_relation(words, j) or ("", 0)
        return x, rel, words[j + length :], 2, issues
    return None


def _place(words: list[str], v: int) -> tuple[list[str], str, list[str], int, list[str]] | None:
    """`<place> X REL Y`, split at the last relation phrase; more than one is ambiguous."""
    rest = words[v + 1 :]
    spans = relation_spans(rest)
    if not spans:
        return None
    start, end, rel = spans[-1]
    issues = ["ambiguous_relation"] if len(spans) > 1 else []
    return rest[:start], rel, rest[end:], 1, issues


def parse_task(text: str) -> TaskParse:
    """ParseTask(l): object, canonical relation and target of an instruction, with named issues."""
    words = tokens(text)
    if not words:
        return TaskParse(obj="", rel="", tgt="", template="none", issues=("empty",))
    issues: list[str] = []
    if any(w in NEGATIONS for w in words):
        issues.append("negation")
    if any(w in ARTICULATED for w in words):
        issues.append("articulated")
    first = _find_verb(words, ACTION_VERBS)
    found = None
    template = "none"
    if first is not None and words[first] in PICK_VERBS:
        found, template = _pick_place(words, first), "pick_place"
    elif first is not None and words[first] in PLACE_VERBS:
        found, template = _place(words, first), "place"
    elif first is not None:
        issues.append("not_pick_place")
    if found is None:
        return _fallback(words, first, issues)
    x, rel, y, verbs_used, template_issues = found
    issues += template_issues
    prefix = words[:first]
    if any(w in ACTION_VERBS for w in prefix) or relation_spans(prefix):
        issues.append("prefix_clause")
    if sum(w in ACTION_VERBS for w in words) > verbs_used:
        issues.append("multi_task")
    y = _strip_trailing_politeness(y)
    issues += _object_issues(x) + _target_issues(y)
    return TaskParse(
        obj=phrase(" ".join(x)), rel=rel, tgt=phrase(" ".join(y)), template=template, issues=_dedupe(issues)
    )


def _fallback(words: list[str], first: int | None, issues: list[str]) -> TaskParse:
    """No template matched: object before the last relation, target after it (paper's fallback)."""
    issues.append("no_template")
    spans = relation_spans(words)
    if not spans or "not_pick_place" in issues:
        return TaskParse(obj="", rel="", tgt="", template="none", issues=_dedupe(issues))
    start, end, rel = spans[-1]
    begin = first + 1 if first is not None and first < start else 0
    obj, tgt = phrase(" ".join(words[begin:start])), phrase(" ".join(_strip_trailing_politeness(words[end:])))
    return TaskParse(obj=obj, rel=rel, tgt=tgt, template="fallback", issues=_dedupe(issues))


def _dedupe(items: list[str]) -> tuple[str, ...]:
    return tuple(dict.fromkeys(items))


def signature(text: str) -> Signature:
    """sig(u) = (c_obj, c_rel, c_tgt) of any instruction, from ParseTask."""
    return task_signature(parse_task(text))


def task_signature(parse: TaskParse) -> Signature:
    """The signature of an existing parse."""
    return Signature(obj=parse.obj, rel=parse.rel, tgt=parse.tgt)


def parse_context(context: ContextFields) -> Signature:
    """ParseContext(h): the stored context's object, canonical relation and target, normalised.

    A relation outside the alias map parses as "" (the checker then reports an unparseable context).
    """
    return Signature(obj=phrase(context.object), rel=canonical_relation(context.relation), tgt=phrase(context.target))


def context_string(obj: str, tgt: str) -> str:
    """The literal ordered string `obj -> tgt` used by m_ctx (paper Eq. 3)."""
    return f"{obj} -> {tgt}"
