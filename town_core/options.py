"""The interface's command-line options, declared once for every command that builds a `TownConfig`.

`town route`, `town eval`, `town fuzz` and `town import` each take a subset: the profile group
(profile, renderer, memory) everywhere, the routing group (method, admission, manifest, encoder,
checkpoint) where the command resolves with one configurable method; `--threads` where it encodes.
"""

from __future__ import annotations

import argparse
from typing import Any

from schema.records import CAPSULE_FORMS, METHODS
from town_core.admission import GATES
from town_core.config import DEFAULT_CAPSULE_FORM, PROFILES, TownConfig
from town_core.render import DEFAULT_RENDERER, RENDERERS


def add_profile_arguments(p: argparse.ArgumentParser, *, renderer: str = DEFAULT_RENDERER) -> None:
    """--profile, --renderer (default `renderer`) and --memory."""
    p.add_argument("--profile", default="strict", help=f"one of {', '.join(PROFILES)} (default: strict)")
    p.add_argument("--renderer", default=renderer, help=f"one of {', '.join(sorted(RENDERERS))} (default: {renderer})")
    p.add_argument("--memory", default=None, help="memory JSON file (default: the embedded 48-entry LIBERO memory)")
    p.add_argument("--capsule", default=None, metavar="FORM",
                   help=f"strict: richest capsule form, one of {', '.join(reversed(CAPSULE_FORMS))} "
                        f"(default: {DEFAULT_CAPSULE_FORM})")  # fmt: skip


def add_routing_arguments(p: argparse.ArgumentParser) -> None:
    """--method, --admission, --manifest, --encoder and --checkpoint."""
    p.add_argument("--method", default="town", help=f"one of {', '.join(METHODS)} (default: town)")
    p.add_argument("--admission", default="always_on", help=f"one of {', '.join(GATES)} (default: always_on)")
    p.add_argument("--manifest", default=None, help="task_prior manifest: built-in name or path (default: five-suite)")
    p.add_argument("--encoder", default="minilm", help="minilm (default: float32), minilm:float64 or open_clip:<ARCH>")
    p.add_argument("--checkpoint", default=None, help="local checkpoint for an open_clip encoder")


def add_threads_argument(p: argparse.ArgumentParser) -> None:
    """--threads: torch's thread count for encoding (default `town_core.encoders.DEFAULT_THREADS`)."""
    from town_core.encoders import DEFAULT_THREADS

    p.add_argument(
        "--threads",
        type=_positive_int,
        default=DEFAULT_THREADS,
        metavar="N",
        help=f"torch threads for the text encoder (default: {DEFAULT_THREADS}; more only helps on idle cores)",
    )


# More threads than this only oversubscribe any machine; tens of thousands make thread creation fail inside
# the tokenizer's thread pool, which aborts the process (a Rust panic, no Python error to report).
MAX_THREADS = 256


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 and at most {MAX_THREADS}, got {text!r}") from None
    if not 1 <= value <= MAX_THREADS:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 and at most {MAX_THREADS}, got {value}")
    return value


def config_from_args(args: argparse.Namespace, **fixed: Any) -> TownConfig:
    """The TownConfig the parsed options name; `fixed` sets fields the command decides itself."""
    names = {"method": "method", "profile": "profile", "renderer": "renderer", "admission": "admission",
             "manifest": "manifest", "memory": "memory", "encoder": "encoder", "encoder_checkpoint": "checkpoint",
             "capsule": "capsule"}
    given = {field: getattr(args, option) for field, option in names.items() if getattr(args, option, None) is not None}
    return TownConfig(**{**given, **fixed})
