"""The targets every bench script measures, in one place.

Each script calls :func:`report` where it measures a target: the line is printed there and appended to
``build/bench/targets.jsonl``; ``make bench`` empties that file first and ends with this module run as a
script, which prints every target of the run in one table (``python bench/targets.py``).  A script run on
its own adds its rows to the file too: each row says which script measured it, and when.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGETS_FILE = ROOT / "build" / "bench" / "targets.jsonl"


def report(issue: str, what: str, goal: str, measured: str, met: bool) -> None:
    """Print one target's line and keep it for the run's summary."""
    print(f"  {'met    ' if met else 'NOT met'}  {what:52s} {goal:26s} measured {measured}", flush=True)
    TARGETS_FILE.parent.mkdir(parents=True, exist_ok=True)
    with TARGETS_FILE.open("a", encoding="utf-8") as f:
        f.write(json.dumps({"script": Path(sys.argv[0]).name, "issue": issue, "what": what, "goal": goal,
                            "measured": measured, "met": bool(met),
                            "time": time.strftime("%Y-%m-%d %H:%M:%S")}) + "\n")


def main() -> int:
    if not TARGETS_FILE.exists():
        print(f"no targets measured ({TARGETS_FILE} does not exist): run `make bench`")
        return 1
    rows = [json.loads(line) for line in TARGETS_FILE.read_text(encoding="utf-8").splitlines() if line.strip()]
    print(f"\nevery target of this run ({TARGETS_FILE.relative_to(ROOT)}): "
          f"{sum(r['met'] for r in rows)} of {len(rows)} met")
    for r in rows:
        print(f"  {'met    ' if r['met'] else 'NOT met'}  issue {r['issue']:>2s}  {r['what']:52s} {r['goal']:26s} "
              f"measured {r['measured']}  ({r['script']}, {r.get('time', '?')})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
