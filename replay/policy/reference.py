"""The frozen reference policy: a deterministic stand-in for a VLA fine-tuned on one template.

It sees only what a VLA sees, the observation (the overhead camera's RGB-D image and the gripper's
proprioception) and the prompt, and it has fixed parameters, hashed into `parameter_sha256`:
- language: it unwraps the prompt from its renderer's template and reads the instruction with a
  fixed grammar (`replay.policy.grammar`): LIBERO's templates in full, else a brittle keyword
  fallback, else nothing. An instruction it cannot read leaves the arm parked, which is how an
  out-of-distribution prompt fails a fine-tuned policy;
- vision: colour-threshold detection (`replay.sim.perception`) through the camera it was "trained"
  with (the nominal overhead camera), so camera pose, light, background and sensor noise act on
  it through perception, as they act on a VLA through its image encoder;
- control: a scripted pick-and-place (`replay.sim.scripted`) to the detected object and target.

This is a stand-in that exercises the toolkit (prompt authority, traces, verification, replay),
not evidence about real VLAs: its reaction to prompt form is designed in (a full template match
works, appended text mostly breaks it), where a real VLA's must be measured.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from replay.policy.grammar import GRAMMAR_VERSION, grammar_fingerprint, parse_command, unwrap_prompt
from replay.sim.instructions import ObjectRef, PickPlace
from replay.sim.perception import NOMINAL_PALETTE, Detection, detect
from replay.sim.scene import nominal_camera
from replay.sim.scripted import PARK_POSE, PickPlaceController, Target

POLICY_ID = "town-reference-policy/1"
# Where "table center" is, in the table frame the policy was built for.
TABLE_CENTER = (0.0, 0.0)
# Park tolerance: the arm must be out of the camera's view before the policy looks.
PARK_TOLERANCE = 0.01
# Steps to wait parked before looking again (objects settle after a release).
SETTLE_STEPS = 5
# Two items into one container go to either side of its centre (x offsets, m), not on top of each other.
SHARED_DROP_OFFSETS = (-0.045, 0.045)

Phase = Literal["park", "look", "act", "idle"]


class ReferencePolicy:
    """Deterministic and frozen; call `reset()` before each episode (PromptLockedPolicy does)."""

    def __init__(self, renderer: str = "openvla-oft", image_size: int = 128) -> None:
        """The policy for prompts rendered by `renderer`, reading `image_size` square images."""
        self.renderer = renderer
        self.camera = nominal_camera(image_size, image_size)
        self.policy_id = POLICY_ID
        self.parameter_sha256 = _parameter_hash(renderer, image_size)
        self.reset()

    def reset(self) -> None:
        """Forget the episode: its plan, phase and controller."""
        self._steps: list[PickPlace] | None = None
        self._phase: Phase = "park"
        self._controller: PickPlaceController | None = None
        self._parked_for = 0
        self._shared = False
        self._done_steps = 0

    def infer(self, observation: Mapping[str, Any], prompt: str) -> tuple[float, ...]:
        """The next action (x, y, z, yaw, grip) for `observation` under `prompt`."""
        proprio = tuple(float(p) for p in observation["proprio"])
        if self._steps is None:
            text = unwrap_prompt(prompt, self.renderer)
            plan = parse_command(text) if text is not None else None
            self._steps = list(plan.steps) if plan is not None else []
            self._shared = len(self._steps) == 2 and self._steps[0].target == self._steps[1].target
            self._done_steps = 0
            if not self._steps:
                self._phase = "idle"
        if self._phase == "act":
            assert self._controller is not None
            action = self._controller.action(proprio)
            if not self._controller.done:
                return tuple(action)
            self._steps.pop(0)
            self._done_steps += 1
            self._controller = None
            self._phase = "park" if self._steps else "idle"
            self._parked_for = 0
        if self._phase == "park":
            if _distance(proprio[:3], PARK_POSE[:3]) > PARK_TOLERANCE:
                return tuple(PARK_POSE)
            self._parked_for += 1
            if self._parked_for < SETTLE_STEPS:
                return tuple(PARK_POSE)
            self._phase = "look"
        if self._phase == "look":
            detections = detect(observation["image"], observation["depth"], self.camera, NOMINAL_PALETTE)
            step = self._steps[0]
            pick = _resolve(step.obj, detections, exclude=None)
            place = _resolve(step.target, detections, exclude=pick)
            if pick is None or place is None:
                self._phase = "idle"
            else:
                dx = SHARED_DROP_OFFSETS[self._done_steps] if self._shared and step.relation == "in" else 0.0
                self._controller = PickPlaceController(
                    Target(pick.x, pick.y, pick.z_top, pick.cls, step.relation, yaw=pick.yaw),
                    Target(place.x + dx, place.y, place.z_top, place.cls, step.relation),
                )
                self._phase = "act"
                return tuple(self._controller.action(proprio))
        return tuple(PARK_POSE)


def _parameter_hash(renderer: str, image_size: int) -> str:
    camera = nominal_camera(image_size, image_size)
    params = {
        "policy_id": POLICY_ID,
        "renderer": renderer,
        "image_size": image_size,
        "grammar": [GRAMMAR_VERSION, grammar_fingerprint()],
        "palette": {k: [float(c) for c in v] for k, v in sorted(NOMINAL_PALETTE.items())},
        "camera": [camera.fovy, [float(c) for c in camera.pos], [float(c) for c in np.ravel(camera.xmat)]],
        "park": [float(c) for c in PARK_POSE],
        "table_center": TABLE_CENTER,
        "park_tolerance": PARK_TOLERANCE,
        "settle_steps": SETTLE_STEPS,
        "shared_drop_offsets": SHARED_DROP_OFFSETS,
    }
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()


def _distance(a: Sequence[float], b: Sequence[float]) -> float:
    return math.sqrt(sum((float(x) - float(y)) ** 2 for x, y in zip(a, b, strict=True)))


def _resolve(ref: ObjectRef, detections: list[Detection], exclude: Detection | None) -> Detection | None:
    """The detection `ref` names: by class, then by side, then by its location clause."""
    found = [d for d in detections if d.cls == ref.name and d is not exclude]
    if not found:
        return None
    if ref.side is not None:
        found.sort(key=lambda d: d.x)
        return found[0] if ref.side == "left" else found[-1]
    if ref.location is None or len(found) == 1:
        # Several candidates and nothing to tell them apart: the largest blob, as a VLA would pick one.
        return max(found, key=lambda d: (d.pixels, -d.x, -d.y))
    loc = ref.location
    if loc.kind == "table_center":
        return min(found, key=lambda d: math.dist((d.x, d.y), TABLE_CENTER))
    anchors = [_nearest_anchor(name, found, detections) for name in loc.anchors]
    if loc.kind == "on":
        # Stacked: the higher one; an anchor hidden under it is not seen at all.
        return max(found, key=lambda d: d.z_top)
    if any(a is None for a in anchors):
        return None
    points = [(a.x, a.y) for a in anchors if a is not None]
    if loc.kind == "between" and len(points) == 2:
        mid = ((points[0][0] + points[1][0]) / 2, (points[0][1] + points[1][1]) / 2)
        return min(found, key=lambda d: math.dist((d.x, d.y), mid))
    return min(found, key=lambda d: min(math.dist((d.x, d.y), p) for p in points))


def _nearest_anchor(name: str, candidates: list[Detection], detections: list[Detection]) -> Detection | None:
    anchors = [d for d in detections if d.cls == name and d not in candidates]
    if not anchors:
        return None
    return min(anchors, key=lambda a: min(math.dist((a.x, a.y), (c.x, c.y)) for c in candidates))
