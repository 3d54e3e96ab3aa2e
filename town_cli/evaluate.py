"""`town eval [--sign KEYFILE]`: `replay.cli.run_eval_command`, then the traces it wrote signed.

`replay` must not import the verifier, and signing verifies each trace first; so the composition
root wraps the evaluation: it checks the key and the signature files before the run, runs it,
then signs every trace `summary.json` names (`town_cli.keys.sign_traces`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from schema.cli_support import EXIT_OK
from schema.errors import FileFieldError
from schema.outputs import OutputExistsError


def summary_traces(out: Path) -> list[Path]:
    """The traces `out/summary.json` names (bare file names in `out`), in its order."""
    from replay.evaluate import SUMMARY_NAME
    from schema.jsonsafe import loads_bounded

    path = out / SUMMARY_NAME
    try:
        data = loads_bounded(path.read_text(encoding="utf-8"), where=str(path))
    except (OSError, ValueError) as err:  # UnicodeDecodeError, JSONDecodeError, a number of over 4300 digits
        raise FileFieldError(str(path), "<json>", f"cannot read the evaluation's summary: {err}") from err
    names = data.get("traces") if isinstance(data, dict) else None
    if not isinstance(names, list) or not all(isinstance(n, str) and n and Path(n).name == n for n in names):
        raise FileFieldError(str(path), "traces", "expected a list of trace file names")
    return [out / name for name in names]


def run(args: argparse.Namespace) -> int:
    """`town eval`; with `--sign`, each trace it wrote is verified and signed afterwards."""
    from replay.cli import run_eval_command

    if args.sign is None:
        return run_eval_command(args)
    from schema.signing import SIGNATURE_SUFFIX, load_signing_key
    from town_cli.keys import print_signed, sign_traces

    key = load_signing_key(args.sign)  # a missing or wrong key before the run, not after it
    out = Path(args.out)
    if not args.force and out.is_dir():
        # Signatures an earlier evaluation left: the new ones would replace them, which needs --force.
        for stale in sorted(out.glob(f"eval-*.mcap{SIGNATURE_SUFFIX}")):
            raise OutputExistsError(stale)
    code = run_eval_command(args)
    if code != EXIT_OK:
        return code
    print_signed(sign_traces(summary_traces(out), key, force=args.force))
    return EXIT_OK
