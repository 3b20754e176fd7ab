"""How a closed-loop flight leaves the expert's route: flew on, turned the other way, or turned too soon?

A diagnostic for issue 5, outside the product, beside `junction_probe.py`.
`sim-client report` says where a flight first leaves a 6 m corridor around
the A* expert's path (at the start turn, at a later turn, on a straight);
this script says what the policy did there, from the run's
`episodes.jsonl` and the split's demonstrations (`datagen`'s JSON):

* the departure: the first pose more than 6 m from the expert's path
  (distance to its polyline in the horizontal plane), and the last pose
  before it, where the flight was still on the route;
* the expert's turn there: its signed heading change over its next
  `--ahead` metres (20) from its path point nearest that last pose;
* the policy's turn: its signed heading change from that pose over its
  own next `--ahead` metres (or to its end).

Each departure is then `flew on` (the expert turns by 45 degrees or more,
the policy by less), `other way` (both turn, opposite signs), `same way`
(both turn the same way: a different amount or place), `turned early`
(the expert flies on, the policy turns), or, where neither turns, by the
policy's heading against the expert's at that last pose: `askew` (30 or
60 degrees off), split into `on axis` (the policy flies along a street
axis, a multiple of 90 degrees from the start yaw, where the expert cuts
a corner diagonally: a turn begun too late or not at all) and `off axis`
(the policy flies diagonally, off the street's axes), `parallel` (within 15 degrees: a lateral
offset) or `crossways` (75 degrees or more). `start` separates the
departures before the policy's first forward move (their turn in place is
already behind the last pose, so they count mostly as `flew on`).

    python3 trainer/scripts/departures.py --data data runs/ao12000-b3-hist-odo-c8 runs/main

Each run is a prefix: RUN-easy and RUN-hard are read when they exist.
"""
import argparse, json, math, os
import numpy as np

FORWARD_MIN_M = 2.5  # a pose change of at least this many metres is a move, not a turn in place


def wrap(d):
    return math.degrees(math.atan2(math.sin(d), math.cos(d)))


def distance_to_path(p, path):
    """Distance from point p (x, y) to the polyline path [n >= 2, 2], and the nearest vertex index."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-9), 0, 1)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    i = int(d.argmin())
    nearest = i if t[i] < 0.5 else i + 1
    return float(d[i]), nearest


def turn_ahead(pos, yaw, i, ahead):
    """Signed heading change from pose i over the next `ahead` metres of the track (or to its end)."""
    flown, j = 0.0, i
    while j + 1 < len(pos) and flown < ahead:
        flown += float(np.linalg.norm(pos[j + 1] - pos[j]))
        j += 1
    return wrap(yaw[j] - yaw[i])


def off_axis(yaw, start_yaw):
    """Not within 15 degrees of a multiple of 90 from the start yaw (which looks down a street)."""
    r = abs(wrap(yaw - start_yaw)) % 90
    return 15 < r < 75


def classify(record, expert, corridor, ahead, threshold):
    ppos, pyaw = np.array(record["positions"])[:, :2], np.array(record["yaws"])
    epos, eyaw = np.array(expert["pos"])[:, :2], np.array(expert["yaw"])
    if len(epos) < 2:
        return None
    k = next((i for i, p in enumerate(ppos) if distance_to_path(p, epos)[0] > corridor), None)
    if k is None:
        return None
    last = k - 1
    moved = np.linalg.norm(np.diff(ppos[: last + 1], axis=0), axis=1) >= FORWARD_MIN_M if last > 0 else np.array([])
    start = not moved.any()
    j = distance_to_path(ppos[last], epos)[1]
    de, dp = turn_ahead(epos, eyaw, j, ahead), turn_ahead(ppos, pyaw, last, ahead)
    if abs(de) >= threshold:
        kind = "flew on" if abs(dp) < threshold else ("other way" if de * dp < 0 else "same way")
    elif abs(dp) >= threshold:
        kind = "turned early"
    else:
        err = abs(wrap(pyaw[last] - eyaw[min(j, len(eyaw) - 1)]))
        if err < 15:
            kind = "parallel"
        elif err < 75:
            kind = "askew, off axis" if off_axis(pyaw[last], eyaw[0]) else "askew, on axis"
        else:
            kind = "crossways"
    return ("start" if start else "later"), kind


KINDS = ["flew on", "other way", "same way", "turned early", "askew, on axis", "askew, off axis", "parallel", "crossways"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="run prefixes: RUN-easy / RUN-hard directories with episodes.jsonl")
    ap.add_argument("--data", default="data", help="holds easy/easy.json and hard/hard.json (datagen)")
    ap.add_argument("--corridor", type=float, default=6.0, help="metres from the expert's path that count as on the route")
    ap.add_argument("--ahead", type=float, default=20.0, help="metres over which a turn is measured")
    ap.add_argument("--threshold", type=float, default=45.0, help="degrees of heading change that make a turn")
    a = ap.parse_args()
    experts = {}
    for split in ("easy", "hard"):
        for e in json.load(open(f"{a.data}/{split}/{split}.json")):
            experts[e["id"]] = e
    print(f"departures from a {a.corridor:g} m corridor around the expert's path, turns over {a.ahead:g} m, "
          f"{a.threshold:g} degrees or more; episodes (all splits found), failed episodes only")
    print("| run | failed | left the route | at the start: " + " / ".join(KINDS) + " | later: " + " / ".join(KINDS) + " |")
    print("|---|---:|---:|---|---|")
    for run in a.runs:
        counts = {(w, k): 0 for w in ("start", "later") for k in KINDS}
        failed = left = 0
        for split in ("easy", "hard"):
            path = f"{run}-{split}/episodes.jsonl"
            if not os.path.exists(path):
                continue
            for line in open(path):
                r = json.loads(line)
                if r["success"]:
                    continue
                failed += 1
                c = classify(r, experts[r["id"]], a.corridor, a.ahead, a.threshold)
                if c:
                    left += 1
                    counts[c] += 1
        cells = [" / ".join(str(counts[(w, k)]) for k in KINDS) for w in ("start", "later")]
        print(f"| {os.path.basename(run)} | {failed} | {left} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
