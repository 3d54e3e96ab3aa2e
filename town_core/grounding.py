"""The strict capsule of one memory entry, if the instruction grounds it (schema.grounding states the rule).

A form is a ladder, richest first: `template` tries the entry's own task wording, then its
qualified object, then its plain object; `qualified` starts at the qualified object; `canonical`
only tries the plain object. The route takes the first rung the instruction grounds, so the
capsule keeps every qualifier the instruction gives and never asserts one it does not.
"""

from __future__ import annotations

from dataclasses import dataclass

from schema.grounding import align, capsule_required, template_consistent, template_required, template_text
from schema.records import CAPSULE_FORMS, Capsule, CapsuleForm, Grounding, Signature
from town_core.memory import MemoryEntry
from town_core.parser import parse_task, signature
from town_core.render import render_capsule
from town_core.text import phrase


@dataclass(frozen=True)
class EntryWording:
    """What a memory entry offers each capsule form: its context and its own task wording."""

    context: Signature
    # The object with the entry's qualifier ("black bowl between plate and ramekin"); None if it has none.
    qualified_object: str | None
    # The entry's task wording; the template form uses its words (`schema.grounding.template_text`).
    description: str

    @classmethod
    def of(cls, entry: MemoryEntry, context: Signature) -> EntryWording:
        """The wording of `entry`, whose parsed context is `context`."""
        parsed = parse_task(entry.description).obj
        core = context.obj
        qualified = parsed if core and parsed != core and parsed.startswith(core + " ") else None
        return cls(context=context, qualified_object=qualified, description=entry.description)


def ladder(form: str) -> tuple[CapsuleForm, ...]:
    """The forms a configured form tries, richest first ("qualified" -> qualified, canonical)."""
    return CAPSULE_FORMS[CAPSULE_FORMS.index(form) :]


def grounded_capsule(instruction: str, wording: EntryWording, form: str) -> tuple[Capsule, Grounding] | None:
    """The richest capsule of `wording` up to `form` that `instruction` grounds, with its grounding."""
    ctx = wording.context
    for rung in ladder(form):
        if rung == "template":
            text = template_text(wording.description)
            required = template_required(text)
            fields = (ctx.obj, ctx.rel, ctx.tgt)
            if align(text, required) is None or not template_consistent(text, ctx.obj, ctx.tgt):
                # The wording itself must have the instruction's shape: fillers only where an
                # instruction may have them, so a memory cannot append "... and then pick it up";
                # and it must say what the entry's context says.
                continue
        else:
            obj = wording.qualified_object if rung == "qualified" else ctx.obj
            rendered = render_capsule(obj or "", ctx.rel, ctx.tgt) if obj else None
            if rendered is None:
                continue
            text, required, fields = rendered, capsule_required(obj or "", ctx.rel, ctx.tgt), (phrase(obj or ""),
                                                                                             ctx.rel, ctx.tgt)
        found = align(instruction, required)
        if found is None:
            continue
        capsule = Capsule(object=fields[0], relation=fields[1], target=fields[2], text=text,
                          fields_from="grounded", form=rung, signature=signature(text))  # fmt: skip
        return capsule, Grounding(form=rung, required=required, matched=found.matched, preamble=found.preamble)
    return None
