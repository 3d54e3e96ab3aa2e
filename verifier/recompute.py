"""R1: rebuild the interface a trace names and re-run every route (`town verify --recompute`).

This is the one part of the verifier that imports `town_core`. It refuses, with a usage error,
when the memory, encoder weights or manifest at hand do not hash to what the run header records:
a recomputation against other inputs would prove nothing. Decisions (candidates and their clip
ranks, order, checks, state, capsule, prompts, hashes) must match exactly; similarities, scores
and margins within `FLOAT_TOLERANCE`. A route whose recomputed margins (`Route.margins`) are so
small that values within that tolerance could decide otherwise is reproduced here, but might not be
elsewhere: it gets an R1 warning (an `R1Warning` finding), not a silent pass.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from schema.errors import UsageError
from schema.hashing import sha256_json
from schema.records import Route, RunHeader

# How far a recomputed similarity (or score, or margin) may stray from the logged one. Measured
# over the 1,105 distinct LIBERO-Plus instructions against the 48 memory entries (53,040 pairs),
# float32 MiniLM similarities differ from float64 ones by at most 6.6e-7, and float32 with 2 threads
# from float32 with 1 by at most 5.4e-7; float64 traces recompute exactly. A margin (a gap between
# two such values) can therefore close by up to twice this: `margin_warnings`.
FLOAT_TOLERANCE = 1e-6
_FLOAT_FIELDS = frozenset({"similarity", "score", "retrieval", "clip_order", "score_order"})
_IGNORED = {"seq", "route_id", "timings"}


class R1Warning(str):
    """An R1 finding that is a warning (a margin inside the tolerance), not a violation."""

    warning = True


class RecomputeError(UsageError):
    """The inputs at hand are not the ones the trace was produced with."""


@dataclass(frozen=True)
class RecomputeInputs:
    """What the verifier is given to rebuild the interface."""

    # Memory file; None means the embedded default memory.
    memory: str | None = None
    # Local checkpoint for an open_clip encoder.
    checkpoint: str | None = None
    # task_prior manifest file, when the trace names a manifest that is not built in.
    manifest: str | None = None


# Header fields that differ between the files of one configuration (shards, runs, numbering).
_PER_FILE = {"run_id", "created_unix_ns", "shard", "route_prefix", "first_route", "routes_copied"}
# Interfaces rebuilt in this process, by (configuration, inputs): loading the encoder and indexing the
# memory is most of R1's cost, so every file of one configuration shares them. A few configurations at most.
_INTERFACES: dict[tuple[str, RecomputeInputs], Any] = {}
_MAX_INTERFACES = 8


def shipped_configuration_problems(header: RunHeader) -> list[str]:
    """Where the header's frozen configuration is not the one this version ships (paper Eq. 5, K, Top-2).

    Rebuilding the interface from the header's own coefficients would reproduce a consistently
    reconfigured trace; the shipped values are what the header's method and profile mean.
    """
    from town_core.config import TownConfig

    shipped = TownConfig()
    problems = []
    if header.coefficients != shipped.coefficients:
        changed = [name for name, value in header.coefficients if getattr(shipped.coefficients, name) != value]
        problems.append(f"run header coefficients differ from the shipped ones in {', '.join(changed)}")
    for name, logged, value in (("top_k", header.top_k, shipped.top_k),
                                ("max_checks", header.max_checks, shipped.max_checks)):  # fmt: skip
        if logged != value:
            problems.append(f"run header {name} is {logged}, the shipped configuration's is {value}")
    return problems


class Recomputer:
    """Re-runs routes with an interface rebuilt from each run header, shared by every file of a configuration."""

    def __init__(self, inputs: RecomputeInputs) -> None:
        self.inputs = inputs
        self._reported: set[str] = set()

    def __call__(self, route: Route, header: RunHeader) -> list[str]:
        """Reasons `route` is not what the rebuilt interface produces for its inputs.

        The header's departures from the shipped configuration are reported once per file, with
        its first route.
        """
        key = _configuration_key(header)
        reasons = []
        interface = _interface(header, key, self.inputs)
        if key not in self._reported:
            self._reported.add(key)
            reasons += shipped_configuration_problems(header) + rebuilt_header_problems(header, interface.header)
        again = interface.resolve(route.instruction, label=route.label, input_id=route.input_id).route
        logged, recomputed = route.model_dump(mode="json"), again.model_dump(mode="json")
        if logged.get("margins") is None:
            recomputed.pop("margins", None)  # written before schema 1.3 recorded margins
            logged.pop("margins", None)
        found: list[str] = reasons + diff_routes(logged, recomputed)
        return found + margin_warnings(again, header.coefficients.alpha_clip)


def rebuilt_header_problems(header: RunHeader, rebuilt: RunHeader) -> list[str]:
    """Where the header's memory and encoder do not describe the ones rebuilt from its hashes (entries, dim, id)."""
    problems = []
    for name, logged, again in (
        ("memory.entries", header.memory and header.memory.entries, rebuilt.memory and rebuilt.memory.entries),
        ("encoder.dim", header.encoder and header.encoder.dim, rebuilt.encoder and rebuilt.encoder.dim),
        ("encoder.encoder_id", header.encoder and header.encoder.encoder_id,
         rebuilt.encoder and rebuilt.encoder.encoder_id),
    ):  # fmt: skip
        if logged != again:
            problems.append(f"run header {name} is {logged!r}, the rebuilt interface's is {again!r}")
    return problems


def margin_warnings(route: Route, alpha_clip: float) -> list[str]:
    """R1 warnings for the margins of `route` (recomputed) that values within the tolerance could close.

    Two similarities, each within FLOAT_TOLERANCE of its logged value, can close a gap of up to
    twice that; a score moves with its similarity times alpha_clip.
    """
    margins = route.margins
    if margins is None:
        return []
    similarity_limit = 2 * FLOAT_TOLERANCE
    score_limit = 2 * FLOAT_TOLERANCE * abs(alpha_clip)
    what = {
        "retrieval": "which memory entries make the top K",
        "clip_order": "the candidates' clip ranks",
        "score_order": "the reranked order",
    }
    found: list[str] = []
    for name, value, limit in (("retrieval", margins.retrieval, similarity_limit),
                               ("clip_order", margins.clip_order, similarity_limit),
                               ("score_order", margins.score_order, score_limit)):  # fmt: skip
        if value is not None and value <= limit:
            found.append(R1Warning(
                f"margins.{name} {value:.3g} is within {limit:.3g} (R1's float tolerance on both sides): "
                f"{what[name]} may differ where floats round otherwise"
            ))  # fmt: skip
    return found


def _configuration_key(header: RunHeader) -> str:
    return sha256_json(header.model_dump(mode="json", exclude=_PER_FILE))


def _interface(header: RunHeader, key: str, inputs: RecomputeInputs) -> Any:
    cached = _INTERFACES.get((key, inputs))
    if cached is None:
        if len(_INTERFACES) >= _MAX_INTERFACES:
            _INTERFACES.pop(next(iter(_INTERFACES)))
        cached = _INTERFACES[(key, inputs)] = build_interface(header, inputs)
    return cached


# Encoders loaded in this process, by (spec, checkpoint): one load per process, whatever the files.
_ENCODERS: dict[tuple[str, str | None], Any] = {}


def build_interface(header: RunHeader, inputs: RecomputeInputs) -> Any:
    """A TownInterface configured as `header` says, after checking every hash it records."""
    from town_core.admission import load_manifest
    from town_core.config import TownConfig
    from town_core.encoders import CachedEncoder, build_encoder
    from town_core.interface import TownInterface
    from town_core.memory import load_memory

    memory = load_memory(inputs.memory)
    if header.memory is not None and memory.sha256 != header.memory.sha256:
        raise RecomputeError(
            f"memory {memory.source} hashes to {memory.sha256[:12]}..., the trace was made with "
            f"{header.memory.sha256[:12]}... ({header.memory.source}); pass --memory with that file"
        )
    config = TownConfig.from_header(header, memory=inputs.memory, checkpoint=inputs.checkpoint,
                                    manifest=inputs.manifest)  # fmt: skip
    if config.admission == "task_prior":
        found = load_manifest(config.manifest or "five-suite")
        if sha256_json(found.model_dump(mode="json")) != header.admission.manifest_sha256:
            raise RecomputeError(f"manifest {config.manifest} does not hash to the trace's manifest_sha256")
    encoder = None
    if header.encoder is not None:
        encoder = _ENCODERS.get((config.encoder, config.encoder_checkpoint))
        if encoder is None:
            encoder = CachedEncoder(build_encoder(config.encoder, config.encoder_checkpoint))
            _ENCODERS[(config.encoder, config.encoder_checkpoint)] = encoder
        if encoder.info.weights_sha256 != header.encoder.weights_sha256:
            raise RecomputeError(
                f"encoder {header.encoder.encoder_id} weights at hand hash to {encoder.info.weights_sha256[:12]}..., "
                f"the trace's to {header.encoder.weights_sha256[:12]}..."
            )
    return TownInterface(config, memory=memory, encoder=encoder, run_id=header.run_id)


def diff_routes(logged: Any, again: Any, path: str = "") -> list[str]:
    """Where two dumped routes differ: floats of `_FLOAT_FIELDS` within tolerance, the rest exactly."""
    if isinstance(logged, dict) and isinstance(again, dict):
        reasons: list[str] = []
        for key in sorted(set(logged) | set(again)):
            if not path and key in _IGNORED:
                continue
            reasons += diff_routes(logged.get(key), again.get(key), f"{path}.{key}" if path else key)
        return reasons
    if isinstance(logged, list) and isinstance(again, list):
        if len(logged) != len(again):
            return [f"{path}: {len(logged)} logged, {len(again)} recomputed"]
        return [r for i, (a, b) in enumerate(zip(logged, again, strict=True)) for r in diff_routes(a, b, f"{path}.{i}")]
    if path.rsplit(".", 1)[-1] in _FLOAT_FIELDS and isinstance(logged, float) and isinstance(again, float):
        return [] if abs(logged - again) <= FLOAT_TOLERANCE else [f"{path}: logged {logged!r}, recomputed {again!r}"]
    if logged != again:
        return [f"{path}: logged {_short(logged)}, recomputed {_short(again)}"]
    return []


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
