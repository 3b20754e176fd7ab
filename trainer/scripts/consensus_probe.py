#!/usr/bin/env python3
"""How far is one sampled action from the policy's mode? A consensus probe.

A diagnostic for issue 5, outside the product. `sim-client --consensus N`
executes the most frequent valid first action of N sampled chunks; it lifts
action-only policies (TEST-EASY SR 9 -> 25 %) but not WorldFly (1 of 40
goals either way). This script asks a running `worldfly-server` for N plans
per dataset sample (the trainer's samples, as in `input_ablation.py`), each
with its own sampler seed, and reports on the expert's own states:

* `single`: how often one draw's first action is the expert's (mean over the
  N draws);
* `consensus`: how often the most frequent valid first action is (the
  sim-client's rule: ties go to the one drawn first, and when no draw is
  valid the first draw's off-table vector stands);
* `agreement`: the share of the N draws that pick the mode (1 = the policy
  always samples the same action here);
* `off-table`: the share of draws that decode to no primitive, and the share
  of samples where every draw does.

With `--at-fork` the states are a policy's instead of the expert's: each
episode of a `sim-client takeover` dataset at its fork, the pose a served
policy flew to, labelled with the A* expert's action from there.

    target/release/worldfly-server --model MODEL_DIR --addr 127.0.0.1:50061 &
    python3 trainer/scripts/consensus_probe.py --addr 127.0.0.1:50061 --data data/easy --samples 200 --draws 8

Seeded (--seed): the samples, and the draws' seeds (`seed * 1_000_003 + i`
for draw 0 of sample i, as in `input_ablation.py`, then + j * 7_919 for draw
j). A model trained with `--odometry-conditioning` gets each sample's
odometry. Requests go one at a time, so batching cannot change an answer.
"""
import argparse
import os
import random
import sys
import tempfile
from collections import Counter

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from input_ablation import (  # noqa: E402
    connect, expert_chunk, frames_of, generate_stubs, load_samples, odometry_of, plan, write_json)


def mode_of(first_actions):
    """The sim-client's consensus pick among first actions (None = off-table)."""
    votes = Counter(a for a in first_actions if a is not None)
    if not votes:
        return None
    best = max(votes.values())
    return next(a for a in first_actions if a is not None and votes[a] == best)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--addr", required=True, help="host:port of a running worldfly-server")
    ap.add_argument("--data", required=True, help="a datagen split directory, e.g. data/easy")
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--draws", type=int, default=8, help="sampled chunks per sample (sim-client --consensus N)")
    ap.add_argument("--at-fork", action="store_true",
                    help="--data is a `sim-client takeover` dataset: probe each takeover episode at its fork "
                         "(a pose a policy flew to, with the expert's action from it)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--denoising-steps", type=int, default=0, help="0 = the model's default")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args()
    if args.samples < 1:
        raise SystemExit("--samples must be at least 1")
    if not 2 <= args.draws <= 64:
        raise SystemExit(f"--draws must be between 2 and 64 (sim-client --consensus), got {args.draws}")

    rng = random.Random(args.seed)
    _, samples = load_samples(args.data, args.samples, rng, at_fork=args.at_fork)
    single_ok = consensus_ok = agreement = off_table = all_off_table = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        pb, pb_grpc = generate_stubs(tmp)
        planner, info = connect(args.addr, pb, pb_grpc)
        for i, (ep, t) in enumerate(samples):
            frames = frames_of(pb, args.data, ep, t)
            odometry = odometry_of(pb, ep, t) if info.odometry_conditioning else None
            base = args.seed * 1_000_003 + i
            firsts = [plan(planner, pb, ep["gpt_instruction"], frames, base + j * 7_919, args.denoising_steps, odometry)[0]
                      for j in range(args.draws)]
            expert = expert_chunk(ep, t)[0]
            mode = mode_of(firsts)
            single_ok += sum(a == expert for a in firsts) / args.draws
            consensus_ok += mode == expert
            agreement += (sum(a == mode for a in firsts) / args.draws) if mode is not None else 0.0
            invalid = sum(a is None for a in firsts)
            off_table += invalid / args.draws
            all_off_table += invalid == args.draws
            if (i + 1) % 50 == 0 or i + 1 == len(samples):
                print(f"{i + 1}/{len(samples)} samples", file=sys.stderr, flush=True)

    n = len(samples)
    result = {
        "model_id": info.model_id, "variant": info.variant, "data": args.data, "samples": n,
        "draws": args.draws, "seed": args.seed, "at_fork": args.at_fork,
        "single_first_action_accuracy": single_ok / n,
        "consensus_first_action_accuracy": consensus_ok / n,
        "mode_agreement": agreement / n,
        "off_table_draws": off_table / n,
        "samples_all_off_table": all_off_table / n,
    }
    print(f"model {info.model_id} ({info.variant}), {n} samples of {args.data}, {args.draws} draws each, seed {args.seed}")
    print(f"first action right: one draw {100 * result['single_first_action_accuracy']:.1f} %, "
          f"consensus {100 * result['consensus_first_action_accuracy']:.1f} %; "
          f"draws agreeing with the mode {100 * result['mode_agreement']:.1f} %; "
          f"off-table draws {100 * result['off_table_draws']:.1f} %, "
          f"samples with every draw off-table {100 * result['samples_all_off_table']:.1f} %")
    if args.json:
        write_json(args.json, result)


if __name__ == "__main__":
    main()
