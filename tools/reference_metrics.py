#!/usr/bin/env python3
"""Store the offline metrics of every shipped scenario x controller as the regression
reference of `tests/test_reference_metrics.py` (tests/data/reference_metrics.json),
printing what changed against the stored file.

Run it only when a change is *meant* to alter the closed loop's results, and say so in
the commit: the test then pins the new figures. A change that only reorganises code (e.g.
a faster loop) must leave them equal to 1e-9 relative without re-running this. The
headline figures are also bounded by the hand-maintained tests/data/guarded_figures.json,
which this tool never writes.

    python tools/reference_metrics.py               # compute, print the changes, store any
    python tools/reference_metrics.py --check       # compute, print the changes, exit 1 if any
    python tools/reference_metrics.py --diff-git HEAD~1   # stored at HEAD~1 -> working copy
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from rollservo_sim.regression import agree, reference_metrics

ROOT = Path(__file__).resolve().parents[1]
PATH = ROOT / "tests" / "data" / "reference_metrics.json"
NAME = PATH.relative_to(ROOT).as_posix()
ABSENT = "absent"
"""Shown for a metric that one of the two references does not have."""

Reference = dict[str, dict[str, Any]]


def changes(old: Reference, new: Reference) -> list[str]:
    """One line per case removed or added and per metric of a common case that is not the
    same figure in both (`agree`): old -> new and, for two numbers, the relative change."""
    lines = [f"removed {case}" for case in sorted(old.keys() - new.keys())]
    lines += [f"added {case}" for case in sorted(new.keys() - old.keys())]
    for case in sorted(old.keys() & new.keys()):
        for key in sorted(old[case].keys() | new[case].keys()):
            a, b = old[case].get(key, ABSENT), new[case].get(key, ABSENT)
            if not agree(key, a, b):
                relative = (
                    f" ({100 * (b - a) / abs(a):+.3g} %)"
                    if isinstance(a, float) and isinstance(b, float) and a
                    else ""
                )
                lines.append(f"{case} {key}: {_shown(a)} -> {_shown(b)}{relative}")
    return lines


def _shown(value: float | str | None) -> str:
    return "nan" if value is None else str(value)


def _report(title: str, old: Reference, new: Reference) -> bool:
    """Print the changes from `old` to `new` under `title` ("unchanged" if none); whether
    there were any."""
    lines = changes(old, new)
    print(f"{NAME}, {title}:", *(lines or ["unchanged"]), sep="\n  ")
    return bool(lines)


def _stored() -> Reference:
    return json.loads(PATH.read_text(encoding="utf-8")) if PATH.exists() else {}


def _stored_at(rev: str) -> Reference | None:
    """The reference as committed at git revision `rev`; None (said why) if there is none."""
    try:
        proc = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{rev}:{NAME}"],
            capture_output=True,
            text=True,
            check=False,
        )
    except FileNotFoundError:
        print(f"{NAME}: git is not available, no diff against {rev}")
        return None
    if proc.returncode != 0:
        print(f"{NAME}: not at {rev} ({proc.stderr.strip()}), no diff")
        return None
    return json.loads(proc.stdout)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--check",
        action="store_true",
        help="compute and print the changes against the stored file; exit 1 "
        "if there are any; write nothing",
    )
    mode.add_argument(
        "--diff-git",
        metavar="REV",
        help="print the changes from the file as committed at git revision REV "
        "to the working copy; compute nothing",
    )
    args = parser.parse_args(argv)
    if args.diff_git:
        old = _stored_at(args.diff_git)
        if old is not None:
            _report(f"{args.diff_git} -> working copy", old, _stored())
        return 0
    rows = reference_metrics()
    changed = _report("stored -> computed", _stored(), rows)
    if args.check:
        return 1 if changed else 0
    if not changed:
        return 0
    PATH.write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {NAME}: {len(rows)} scenario x controller runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
