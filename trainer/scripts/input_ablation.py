#!/usr/bin/env python3
"""Does a served policy use its instruction and its frames? An input ablation.

A diagnostic for issue 5 (the trained policies sit at the action marginal),
outside the product. It asks a running `worldfly-server` for plans on
samples of a dataset written by `sim-client datagen` (the trainer's samples:
the instruction, the 3 frames up to step t with the first frame repeated at
the start, the expert's actions from t padded with Stop), three times per
sample, with the same sampling seed each time, so that only the input
differs:

* `true`: the sample as it is;
* `other instruction`: the instruction of another episode, same frames;
* `other frames`: the frames of another sample, same instruction;
* `other both`: that other instruction and those other frames, i.e. inputs
  unrelated to the sample: what sampling the learnt action marginal scores.

A model trained with `--odometry-conditioning` gets the sample's own
odometry (distance flown and yaw turned since the episode's start, as the
sim-client computes it) in every condition.

It reports, per condition, how often the first decoded action (and the whole
chunk) equals the expert's, and how often the first action differs from the
`true` condition's. A policy that ignores an input gives the same answers
with and without it (0 % changed, the same accuracy).

    target/release/worldfly-server --model MODEL_DIR --addr 127.0.0.1:50051 &
    python3 trainer/scripts/input_ablation.py --addr 127.0.0.1:50051 --data data/easy

Needs only grpcio and grpcio-tools (tests/python/requirements.txt). Seeded:
the samples and the plans' seeds come from --seed; requests go one at a time,
so batching cannot change an answer.
"""
import argparse
import json
import math
import os
import random
import sys
import tempfile

import grpc

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "python"))
from client import generate_stubs, png_size  # noqa: E402  (stubs from the .proto; PNG header check)

HISTORY = 3
CHUNK = 4
STOP = 0


def load_samples(data_dir, count, rng, at_fork=False):
    """(episode, t) pairs drawn uniformly over episodes, then over steps.

    With `at_fork` (a `sim-client takeover` dataset): `count` takeover
    episodes drawn without replacement, each at its fork step `expert_from`,
    the pose the policy flew to, labelled with the expert's action from it."""
    split = "train" if at_fork else os.path.basename(os.path.normpath(data_dir))
    episodes = json.load(open(os.path.join(data_dir, f"{split}.json")))
    if not episodes:
        raise SystemExit(f"--data {data_dir}: no episodes in {split}.json")
    if at_fork:
        forked = [e for e in episodes if "expert_from" in e]
        if not forked:
            raise SystemExit(f"--data {data_dir}: no takeover episodes (expert_from) in train.json")
        picked = rng.sample(forked, min(count, len(forked)))
        return episodes, [(ep, ep["expert_from"]) for ep in picked]
    samples = []
    for _ in range(count):
        ep = rng.choice(episodes)
        samples.append((ep, rng.randrange(len(ep["action"]))))
    return episodes, samples


def frames_of(pb, data_dir, ep, t):
    """The 3 PNG frames up to step t, oldest first, the first repeated at the start."""
    out = []
    for k in range(t - HISTORY + 1, t + 1):
        name = ep["index_list"][max(k, 0)]
        path = os.path.join(data_dir, ep["image_path"], f"{int(name):03}.png")
        with open(path, "rb") as f:
            data = f.read()
        w, h = png_size(data)
        out.append(pb.Frame(width=w, height=h, encoding=pb.FRAME_ENCODING_PNG, data=data))
    return out


def expert_chunk(ep, t):
    acts = ep["action"][t:t + CHUNK]
    return acts + [STOP] * (CHUNK - len(acts))


def odometry_of(pb, ep, t):
    """What the sim-client sends at step t: the distance flown, the yaw
    turned and the distance flown since the yaw last changed, over the poses
    0 ..= t (`worldfly_proto::Odometry::from_poses`). A model without
    odometry_leg ignores the leg distance."""
    pos, yaw = ep["pos"][:t + 1], ep["yaw"][:t + 1]
    steps = [math.dist(a, b) for a, b in zip(pos, pos[1:])]
    turned, leg_start = 0.0, 0
    for i, (a, b) in enumerate(zip(yaw, yaw[1:])):
        d = (b - a) % math.tau
        change = min(d, math.tau - d)
        turned += change
        if change > 1e-6:
            leg_start = i + 1
    return pb.Odometry(distance_m=sum(steps), turned_deg=math.degrees(turned),
                       leg_distance_m=sum(steps[leg_start:]))


def plan(planner, pb, instruction, frames, seed, steps, odometry=None):
    """The decoded chunk (None for an off-table vector). `odometry` goes out
    only when given: send it to a model whose Info says odometry_conditioning."""
    options = pb.PlanOptions(seed=seed, return_future_frames=False)
    if steps:
        options.denoising_steps = steps
    request = pb.PlanRequest(instruction=instruction, frames=frames, options=options, episode_id="input-ablation")
    if odometry is not None:
        request.odometry.CopyFrom(odometry)
    r = planner.Plan(request, timeout=120)
    return [a.primitive if a.valid else None for a in r.actions]


def connect(addr, pb, pb_grpc):
    """A Planner stub on a ready server and its Info, checked against the
    history and chunk lengths these probes assume."""
    channel = grpc.insecure_channel(addr)
    grpc.channel_ready_future(channel).result(timeout=60)
    planner = pb_grpc.PlannerStub(channel)
    info = planner.Info(pb.InfoRequest(), timeout=10)
    if (info.history_length, info.chunk_length) != (HISTORY, CHUNK):
        raise SystemExit(f"server has history {info.history_length}, chunk {info.chunk_length}; "
                         f"this probe assumes {HISTORY} and {CHUNK}")
    return planner, info


def write_json(path, value):
    """Writes `value` to `path` whole or not at all (temp file, then rename)."""
    with open(path + ".tmp", "w") as f:
        json.dump(value, f, indent=2)
    os.replace(path + ".tmp", path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--addr", required=True, help="host:port of a running worldfly-server")
    ap.add_argument("--data", required=True, help="a datagen split directory, e.g. data/easy")
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--denoising-steps", type=int, default=0, help="0 = the model's default")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args()
    if args.samples < 2:
        raise SystemExit("--samples must be at least 2 (frames are swapped between samples)")

    rng = random.Random(args.seed)
    episodes, samples = load_samples(args.data, args.samples, rng)
    with tempfile.TemporaryDirectory() as tmp:
        pb, pb_grpc = generate_stubs(tmp)
        planner, info = connect(args.addr, pb, pb_grpc)

        conditions = ["true", "other instruction", "other frames", "other both"]
        first_ok = {c: 0 for c in conditions}
        chunk_ok = {c: 0 for c in conditions}
        invalid = {c: 0 for c in conditions}
        changed = {c: 0 for c in conditions}
        for i, (ep, t) in enumerate(samples):
            # Another episode with a different instruction, and another sample's frames.
            other_ep = rng.choice([e for e in episodes if e["gpt_instruction"] != ep["gpt_instruction"]])
            j = (i + 1 + rng.randrange(len(samples) - 1)) % len(samples)
            oep, ot = samples[j]
            frames, other_frames = frames_of(pb, args.data, ep, t), frames_of(pb, args.data, oep, ot)
            inputs = {
                "true": (ep["gpt_instruction"], frames),
                "other instruction": (other_ep["gpt_instruction"], frames),
                "other frames": (ep["gpt_instruction"], other_frames),
                "other both": (other_ep["gpt_instruction"], other_frames),
            }
            seed = args.seed * 1_000_003 + i
            expert = expert_chunk(ep, t)
            # The sample's own odometry in every condition: it is the UAV's, not the frames'.
            odometry = odometry_of(pb, ep, t) if info.odometry_conditioning else None
            answers = {c: plan(planner, pb, *inputs[c], seed, args.denoising_steps, odometry) for c in conditions}
            if i == 0:
                again = plan(planner, pb, *inputs["true"], seed, args.denoising_steps, odometry)
                if again != answers["true"]:
                    raise SystemExit("the server is not deterministic for a fixed seed; the ablation needs it")
            for c in conditions:
                a = answers[c]
                first_ok[c] += a[0] == expert[0]
                chunk_ok[c] += sum(x == y for x, y in zip(a, expert))
                invalid[c] += a[0] is None
                changed[c] += a[0] != answers["true"][0]
            if (i + 1) % 50 == 0 or i + 1 == len(samples):
                print(f"{i + 1}/{len(samples)} samples", file=sys.stderr, flush=True)

    n = len(samples)
    result = {
        "model_id": info.model_id, "variant": info.variant, "data": args.data, "samples": n, "seed": args.seed,
        "conditions": {c: {
            "first_action_accuracy": first_ok[c] / n,
            "chunk_accuracy": chunk_ok[c] / (n * CHUNK),
            "first_action_invalid": invalid[c] / n,
            "first_action_changed_vs_true": changed[c] / n,
        } for c in conditions},
    }
    print(f"model {info.model_id} ({info.variant}), {n} samples of {args.data}, seed {args.seed}")
    print(f"{'condition':<18} {'first ok %':>10} {'chunk ok %':>10} {'invalid %':>9} {'changed %':>9}")
    for c, r in result["conditions"].items():
        print(f"{c:<18} {100 * r['first_action_accuracy']:>10.1f} {100 * r['chunk_accuracy']:>10.1f} "
              f"{100 * r['first_action_invalid']:>9.1f} {100 * r['first_action_changed_vs_true']:>9.1f}")
    if args.json:
        write_json(args.json, result)


if __name__ == "__main__":
    main()
