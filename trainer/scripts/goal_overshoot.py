#!/usr/bin/env python3
"""Do the policies stop short of the goal, or fly past it? A run diagnostic.

A diagnostic for issue 5, outside the product. The trained policies reach
the goal's radius during an episode far more often than they end there
(OSR >> SR). This reads the `episodes.jsonl` of finished `sim-client` runs
and, for every episode that came within the success radius at some step but
did not succeed, reports how it ended, how many steps it flew on after its
closest approach to the goal, and where it ended:

    python3 trainer/scripts/goal_overshoot.py runs/ao6000-b3-hist-easy-c8 [RUN_DIR ...]

Distances are horizontal (the UAV keeps its altitude here), the radius is
the run's `success_radius` from `summary.json`. No dependencies beyond
Python 3; deterministic (it only reads files).
"""
import argparse
import json
import math
import statistics
import sys
from pathlib import Path


def overshoot(record):
    """(steps flown after the closest approach, closest, final distance)."""
    goal = record["goal"][:2]
    dist = [math.dist(p[:2], goal) for p in record["positions"]]
    closest = min(range(len(dist)), key=dist.__getitem__)
    return len(dist) - 1 - closest, dist[closest], dist[-1]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="sim-client --out directories")
    args = parser.parse_args()
    for run in args.runs:
        episodes = run / "episodes.jsonl"
        if not episodes.is_file():
            sys.exit(f"{run}: no episodes.jsonl (not a finished sim-client run directory)")
        radius = json.loads((run / "summary.json").read_text())["success_radius"]
        records = [json.loads(line) for line in episodes.read_text().splitlines() if line.strip()]
        passed = [r for r in records if r["oracle_success"] and not r["success"]]
        ended = {}
        for r in passed:
            ended[r["ended_by"]] = ended.get(r["ended_by"], 0) + 1
        rows = [overshoot(r) for r in passed]
        print(f"{run}: {len(records)} episodes, {sum(r['success'] for r in records)} successes, "
              f"{len(passed)} more came within {radius:g} m of the goal and did not succeed")
        if not rows:
            continue
        print(f"  they ended by {dict(sorted(ended.items()))}")
        after = [a for a, _, _ in rows]
        final = [f for _, _, f in rows]
        print(f"  steps flown after the closest approach: median {statistics.median(after):g}, "
              f"range {min(after)}-{max(after)}; within 2 steps: {sum(a <= 2 for a in after)}")
        print(f"  final distance to the goal: median {statistics.median(final):.1f} m, "
              f"range {min(final):.1f}-{max(final):.1f} m")


if __name__ == "__main__":
    main()
