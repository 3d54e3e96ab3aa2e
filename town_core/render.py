"""Prompt renderers P and the capsule renderer.

A prompt renderer is fixed per backbone and named in the run header; the Base prompt is
P(l) of the exact instruction bytes. The capsule is `put the <object> <relation> the <target>`.
"""

from __future__ import annotations

from collections.abc import Callable

from schema.errors import UnknownNameError


def _openvla_oft(u: str) -> str:
    # OpenVLA-OFT's LIBERO evaluation lower-cases the task and does not strip it.
    return f"In: What action should the robot take to {u.lower()}?\nOut:"


def _verbatim(u: str) -> str:
    return u


# pi05: openpi sends the instruction bytes as the observation's "prompt" field, unchanged.
RENDERERS: dict[str, Callable[[str], str]] = {"openvla-oft": _openvla_oft, "pi05": _verbatim, "identity": _verbatim}
DEFAULT_RENDERER = "openvla-oft"


def prompt_renderer(name: str) -> Callable[[str], str]:
    """The renderer registered under `name` (UnknownNameError with a suggestion otherwise)."""
    try:
        return RENDERERS[name]
    except KeyError:
        raise UnknownNameError("renderer", name, sorted(RENDERERS)) from None


def render_capsule(obj: str, rel: str, tgt: str) -> str | None:
    """`put the <obj> <rel> the <tgt>` from normalised fields; None when a field is empty."""
    if not (obj and rel and tgt):
        return None
    return f"put the {obj} {rel} the {tgt}"
