"""`town eval --jobs 2`: an error in a worker reaches the parent with its own class and fields.

The policy under evaluation returns NaN: bad data from the policy, a `NonFiniteActionError` (a
`DataError`, exit 2) naming the episode, the step and the field, whether one process ran the
episodes or two workers did.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pytest

from replay.evaluate import EvalConfig, run_eval
from schema.errors import NonFiniteActionError
from schema.hashing import sha256_text
from town_cli.main import main

SPEC = f"{__name__}:NanPolicy"
# Two work items, so that two workers each run one.
CONFIG = EvalConfig(suites=("object",), axes=("none",), methods=("base",), episodes_per_cell=2, policy=SPEC)


class NanPolicy:
    """A frozen policy whose every action holds NaN in its last field."""

    policy_id = "nan-policy"
    parameter_sha256 = sha256_text("nan-policy v1")

    def infer(self, observation: Mapping[str, Any], prompt: str) -> Sequence[float]:
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float("nan"))

    def reset(self) -> None:
        pass


def test_a_worker_raises_the_policy_s_error_in_the_parent(tmp_path: Path) -> None:
    with pytest.raises(NonFiniteActionError) as caught:
        run_eval(CONFIG, tmp_path / "eval", jobs=2, progress=False)
    err = caught.value
    assert err.episode_id.startswith("object/none/") and (err.t, err.index) == (0, 6)
    assert "step t=0: field 'action[6]': expected a finite number, the policy returned nan" in str(err)


def test_town_eval_exits_2_on_a_non_finite_action(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["eval", "--suites", "object", "--axes", "none", "--methods", "base", "--episodes-per-cell", "1",
            "--policy", SPEC, "--out", str(tmp_path / "eval")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("town eval: error: episode object/none/00000: step t=0: field 'action[6]'"), err
