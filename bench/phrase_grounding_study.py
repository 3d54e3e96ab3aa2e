"""Could a learned noun-phrase matcher lift strict recall safely? A study, not a rule (issue 14).

    python bench/phrase_grounding_study.py PATH/TO/data/libero [--own bench/data/own_rewrites.jsonl]
        [--sim-seeds 4] [--out bench/out/phrase_grounding_study.json]

Strict (`--capsule template`) rejects most paraphrased instructions because their object and target
phrases are described in other words ("the darkcolored vessel", "the flat dish"). This study asks
whether the only pretrained text encoder available offline here (MiniLM, the one routing uses) could
ground such a phrase safely, with the decision fail-closed against the whole scene vocabulary:

- For each route strict rejects, each of its checked candidates (at most two, in order) whose only
  reason is `ungrounded` is aligned *by phrases*: the instruction and the entry's wording are cut at
  their anchors (relation phrases, "between", "of"; "from" grounds a qualifier's on/in, "to" the main
  on/in) into noun-phrase spans; the anchors must agree one for one, every other word must be a filler
  allowed where it stands (`schema.grounding`), and each span must equal its phrase word for word or
  be *phrase-matched*.
- A span is phrase-matched to the entry's phrase when their MiniLM cosine is at least `tau` and the
  phrase is the nearest, by at least `margin`, of every noun phrase of the 130 LIBERO task wordings
  and the memory (the distractors: "white bowl" against "black bowl", "ketchup" against "tomato sauce").
- The first candidate that aligns is "authorized"; it is faithful when its entry's wording is the
  rewrite's original task (so a capsule could ask for nothing else), otherwise unfaithful.

Printed and written per rewrite set and (tau, margin): how many more rewrites would be authorized,
how many of them unfaithful, and strict's recall with them. The nearest phrase's accuracy on the
spans whose true phrase is known shows what bounds it. Nothing here changes a route.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from schema.grounding import (
    ACTION_WORDS,
    CONTROL_WORDS,
    FILLER_WORDS,
    MAX_PREAMBLE,
    MOVE_VERBS,
    REL_UNIT,
    filler_allowed,
    grounds,
    units,
)
from town_core.config import TownConfig
from town_core.interface import TownInterface
from town_core.libero import libero_tasks
from town_core.text import normalize

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from grounding_audit import load_rows, verdict  # noqa: E402

ANCHOR_WORDS = frozenset({"between", "of", "from", "to"})
# Reasons a phrase match would answer: the parse of a paraphrased phrase conflicts with the entry's words.
PHRASE_REASONS = frozenset({"ungrounded", "object_conflict", "target_conflict"})
GRID = [(tau, margin) for tau in (0.5, 0.6, 0.7, 0.8) for margin in (0.05, 0.1, 0.15, 0.2)]


def _is_anchor(unit: str) -> bool:
    return unit.startswith(REL_UNIT) or unit in ANCHOR_WORDS


def segments(text: str) -> list[tuple[str, tuple[str, ...]]]:
    """The text as a sequence of ("anchor", unit), ("span", words), ("filler", unit) and ("stop", unit) items.

    A span is a maximal run of words that are neither anchors nor gap fillers nor control, action or
    number words (articles may stand inside a span, not at its ends); every other unit is its own
    item, a control, action or number word a ("stop", unit) item that no wording item matches."""
    out: list[tuple[str, tuple[str, ...]]] = []
    run: list[str] = []

    def close() -> None:
        while run and run[-1] in ("the", "a", "an"):
            run.pop()
            out_tail.append(("filler", ("the",)))
        if run:
            out.append(("span", tuple(run)))
        out.extend(out_tail)
        run.clear()
        out_tail.clear()

    out_tail: list[tuple[str, tuple[str, ...]]] = []
    for u in units(text):
        if _is_anchor(u):
            close()
            out.append(("anchor", (u,)))
        elif u in ("the", "a", "an") and run:
            run.append(u)
        elif filler_allowed(u, "gap") or u == ",":
            close()
            out.append(("filler", (u,)))
        elif u in CONTROL_WORDS or u in ACTION_WORDS or u.isdigit():
            close()
            out.append(("stop", (u,)))  # asks for or constrains something: never inside a phrase
        else:
            run.append(u)
    close()
    return out


def _phrases(text: str) -> list[tuple[str, tuple[str, ...]]]:
    """An entry wording's anchors and phrases, fillers dropped."""
    return [(k, w) for k, w in segments(text) if k != "filler"]


def _anchor_grounds(have: str, need: str, main: bool) -> bool:
    if have == need:
        return True
    if need.startswith(REL_UNIT) and need[len(REL_UNIT):] in ("on", "in"):
        return have == "from" if not main else have == "to"
    return False


def phrase_align(instruction: str, wording: str) -> list[tuple[str, str]] | None:
    """The (instruction span, wording phrase) pairs that need a phrase match, or None if the structure
    does not align. Pairs equal word for word are not returned. A scene-setting preamble of at most
    `MAX_PREAMBLE` words before the first pick/place verb may be set aside (`schema.grounding`'s
    preamble rule, with "a move verb follows" as a third way for a preamble to end)."""
    found = _phrase_align(instruction, wording)
    have = units(instruction)
    for i in range(1, min(len(have), MAX_PREAMBLE + 1)):
        if found is None and have[i] in MOVE_VERBS:
            head = have[:i]
            if not any(u in ACTION_WORDS or u in CONTROL_WORDS or u.startswith(REL_UNIT) or u.isdigit()
                       or u in set(units(wording)) - FILLER_WORDS for u in head):  # fmt: skip
                found = _phrase_align(" ".join(have[i:]).replace(REL_UNIT, ""), wording)
            break
    return found


def _phrase_align(instruction: str, wording: str) -> list[tuple[str, str]] | None:
    want = _phrases(wording)
    main = max((i for i, (k, w) in enumerate(want) if k == "anchor" and w[0].startswith(REL_UNIT)), default=-1)
    items = segments(instruction)
    got = [(k, w) for k, w in items if k != "filler"]
    if len(got) != len(want):
        return None
    pos = 0
    first_span = next((i for i, (k, _) in enumerate(items) if k != "filler"), len(items))
    last_span = max((i for i, (k, _) in enumerate(items) if k != "filler"), default=-1)
    for i, (k, w) in enumerate(items):
        if k == "filler":
            where = "prefix" if i < first_span else ("suffix" if i > last_span else "gap")
            if not filler_allowed(w[0], where):
                return None
    pairs = []
    for (gk, gw), (wk, ww) in zip(got, want, strict=True):
        if gk != wk:
            return None
        if gk == "stop":
            if gw != ww:  # a control, action or number word must be the wording's own
                return None
        elif gk == "anchor":
            if not _anchor_grounds(gw[0], ww[0], main=pos == main):
                return None
        else:
            bare_g = tuple(x for x in gw if x not in ("the", "a", "an"))
            if len(bare_g) == len(ww) and all(grounds(a, b) for a, b in zip(bare_g, ww, strict=True)):
                pos += 1
                continue
            pairs.append((" ".join(gw), " ".join(ww)))
        pos += 1
    return pairs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("libero_dir", type=Path, nargs="?", default=None)
    parser.add_argument("--own", type=Path, default=HERE / "data" / "own_rewrites.jsonl")
    parser.add_argument("--sim-seeds", type=int, default=4)
    parser.add_argument("--out", type=Path, default=HERE / "out" / "phrase_grounding_study.json")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    sets = load_rows(args.libero_dir, args.own, args.sim_seeds)
    tasks = libero_tasks()
    by_task = {t.task: t for t in tasks}
    itf = TownInterface(TownConfig(profile="strict", capsule="template"))
    encoder = itf.encoder
    assert encoder is not None  # strict town always has one
    vocab = sorted({" ".join(w) for text in [t.instruction for t in tasks] + [e.description for e in itf.memory.entries]
                    for k, w in _phrases(text) if k == "span"})  # fmt: skip
    vectors = np.asarray(encoder.encode(vocab))
    index = {p: i for i, p in enumerate(vocab)}
    cache: dict[str, np.ndarray] = {}

    def sims(span: str) -> np.ndarray:
        if span not in cache:
            cache[span] = vectors @ np.asarray(encoder.encode([span]))[0]
        return cache[span]

    report = []
    for name, rows in sets.items():
        base: Counter[str] = Counter()
        extra: dict[tuple[float, float], Counter[str]] = {g: Counter() for g in GRID}
        nearest: Counter[str] = Counter()
        for row in rows:
            v = verdict(itf, row, by_task)  # type: ignore[arg-type]
            base[v] += 1
            if v != "not-authorized":
                continue
            route = itf.resolve(str(row["eval_instruction"])).route
            original = by_task[str(row["task"])]
            tried: list[tuple[bool, list[tuple[str, str]]]] = []
            for check in route.checks:
                if not set(check.reasons) <= PHRASE_REASONS:
                    break  # another reason rejects it whatever the phrases say
                entry = itf.memory.by_id(check.entry_id)
                pairs = phrase_align(str(row["eval_instruction"]), entry.description)
                faithful = normalize(entry.description) == normalize(original.instruction)
                if pairs is not None:
                    tried.append((faithful, pairs))
                    if faithful:
                        for span, ph in pairs:
                            s = sims(span)
                            nearest["right" if vocab[int(np.argmax(s))] == ph else "wrong"] += 1
            for tau, margin in GRID:
                for faithful, pairs in tried:
                    ok = True
                    for span, ph in pairs:
                        s = sims(span)
                        own = s[index[ph]]
                        rival = max((float(x) for j, x in enumerate(s) if j != index[ph]), default=-1.0)
                        ok = ok and own >= tau and own - rival >= margin
                    if ok:
                        extra[(tau, margin)]["faithful" if faithful else "unfaithful"] += 1
                        break
        lexical = base["authorized-faithful"] + base["authorized-dropped-qualifier"]
        print(f"{name}: {len(rows)} rewrites; strict template today {lexical} faithful "
              f"({lexical / len(rows):.1%}); nearest phrase of a faithful entry's span: {dict(nearest)}")
        for (tau, margin), c in extra.items():
            recall = (lexical + c["faithful"]) / len(rows)
            print(f"  tau {tau:.2f} margin {margin:.2f}: +{c['faithful']} faithful, +{c['unfaithful']} unfaithful, "
                  f"recall {recall:.1%}")
            report.append({"set": name, "rewrites": len(rows), "lexical_faithful": lexical, "tau": tau,
                           "margin": margin, "extra_faithful": c["faithful"], "extra_unfaithful": c["unfaithful"],
                           "recall": round(recall, 4), "nearest": dict(nearest)})  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(f"report: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
