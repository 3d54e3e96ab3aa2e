"""The paper's prompt-form controls (its Table 2), as methods of the interface.

They separate prompt form from semantics: a canonical capsule that names a wrong object, one that
names a wrong target (both well-formed `put <object> <relation> <target>` instructions that command
the wrong task), and a length-matched meaningless append (the form of `raw_append` without its
content). The wrong field comes from the retrieved candidates, in clip-rank order (see
`wrong_field`), so a control route logs the same retrieval as every other method and the verifier
can recompute its choice from the trace.
"""

from __future__ import annotations

import hashlib

from schema.records import CONTROL_METHODS, Signature

__all__ = ["CONTROL_METHODS", "control_fields", "meaningless_text", "wrong_field"]

# Nonce words from the psycholinguistics literature: pronounceable, meaning nothing, naming no object.
NONCE_WORDS = ("blick", "dax", "wug", "fep", "toma", "zorp", "kiv", "lun", "mip", "gazzer", "tupa", "rif")


def wrong_field(task: Signature, contexts: list[Signature], method: str) -> tuple[int, str] | None:
    """The 1-based rank (in the given order) and text of the wrong object (or target) for a control.

    The first context whose same field is non-empty and differs from the task's; failing that, the
    first whose other field names something the task does not (a top-K of one kind of task may share
    every target). None when no candidate offers one: the control route is rejected and runs Base.
    """
    own, other = ("obj", "tgt") if method == "capsule_wrong_object" else ("tgt", "obj")
    for field, excluded in ((own, (getattr(task, own),)), (other, (task.obj, task.tgt))):
        for rank, context in enumerate(contexts, start=1):
            value = getattr(context, field)
            if value and not any(_overlaps(value, e) for e in excluded):
                return rank, value
    return None


def _overlaps(a: str, b: str) -> bool:
    # "black bowl" and "black bowl next to ramekin" name the same object (a location clause follows).
    return a == b or a.startswith(b + " ") or b.startswith(a + " ")


def control_fields(task: Signature, wrong: str, method: str) -> Signature:
    """The task's own parse with its object (or target) replaced by `wrong`."""
    if method == "capsule_wrong_object":
        return Signature(obj=wrong, rel=task.rel, tgt=task.tgt)
    return Signature(obj=task.obj, rel=task.rel, tgt=wrong)


def meaningless_text(length: int, key: str) -> str:
    """Exactly `length` characters of nonce words, chosen deterministically from `key`.

    Full words are nonce words separated by single spaces; the last word may be cut short to
    match the length. Never ends in a space, so the append is `instruction + " " + text`.
    """
    if length <= 0:
        return ""
    salt = 0
    while True:
        words: list[str] = []
        while sum(len(w) + 1 for w in words) <= length:
            digest = hashlib.sha256(f"{key}\x00{salt}\x00{len(words)}".encode()).digest()
            words.append(NONCE_WORDS[digest[0] % len(NONCE_WORDS)])
        text = " ".join(words)[:length]
        # A cut right after a separator would end in a space: draw another sequence (a few tries at most).
        if not text.endswith(" "):
            return text
        salt += 1
