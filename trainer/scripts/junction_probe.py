"""Is the junction decision in the policy's inputs? Frames, words in order, odometry.

A diagnostic for issue 5, outside the product, beside `view_probe.py` (whose
data loading and CNN it reuses). The failure breakdown and the street-aligned
demonstrations leave one failure standing: at a junction the policies take
the wrong street. Whether to turn here, and which way, needs three things a
step-wise policy has only in part: the instruction in order ("the second
intersection", "then left"), how far along the route it is, and the view.
This probe fits the same small classifier of the expert's action at step t
on the 3 history latents (the policy's own frames) with, one set per row,

* `bow`: the instruction as a bag of words (the other probes' text),
* `seq`: the instruction's words in order, read by a bidirectional GRU
  (64-wide embeddings, 128 per direction), so "left ... right" differs from
  "right ... left",
* `odo`: the odometry every current policy gets (`--odometry-conditioning`:
  the distance flown and the yaw turned, both summed over the episode's
  poses up to t, the turned yaw unsigned as in `Odometry::from_poses`),
* `heading`: the signed heading relative to the start yaw, in (-180, 180]
  (not sent today; a flight stack's IMU knows it), beside `odo`,

and `-frames` to drop the frames. Odometry scalars enter scaled (metres /
100, degrees / 180) with sin / cos of the heading.

Reported per split, beside the first action on all steps and on the start
turn: `onsets`, the steps after the start turn where the expert begins a
turn (its action is a turn, the previous one was not): the decision "this
is the junction, turn now", and `late`, every turn step after the first
forward move. A second table splits the onsets: the expert's turn, a
forward move instead (too early or late, or no turn here), the turn the
other way (the wrong street). The epoch is the one with the best held-out first-action
accuracy on the last 5 % of the train episodes, per seed.

    pip install torch numpy safetensors
    python3 trainer/scripts/junction_probe.py --work models/action-only-small-12000-b3-hist-odo.work \\
        --inputs bow,bow+odo,seq+odo,seq+odo+heading,seq+odo+heading-frames --threads 1

Seeded (`--seeds`, torch.manual_seed each); single runs swing by several
points from epoch to epoch on the turn steps, so compare seeds' means.
Figures in trainer/README.md.
"""
import argparse, math, time
import numpy as np
import torch

from policy_probe import bag_of_words, words
from view_probe import FORWARD, TURNS, fit, holdout, load, normalised, predict


def odometry(e, t):
    """Distance flown (m), unsigned yaw turned (deg) and signed heading from the start (deg) at step t."""
    pos, yaw = np.array(e["pos"][: t + 1]), np.array(e["yaw"][: t + 1])
    dist = float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()) if t > 0 else 0.0
    d = np.mod(np.diff(yaw), 2 * math.pi)
    turned = float(np.degrees(np.minimum(d, 2 * math.pi - d)).sum()) if t > 0 else 0.0
    heading = math.degrees(math.atan2(math.sin(yaw[-1] - yaw[0]), math.cos(yaw[-1] - yaw[0])))
    return dist, turned, heading


def samples(eps, vocab, token_ids, max_tokens):
    """Per step: history frame indices, bag of words, word ids, odometry, action, start / onset / late flags."""
    idx, bows, toks, odo, acts, start, onset, late, off = [], [], [], [], [], [], [], [], 0
    for e in eps:
        n, a = len(e["action"]), e["action"]
        bow = bag_of_words(e["gpt_instruction"], vocab)
        ids = [token_ids.get(w, 1) for w in words(e["gpt_instruction"])][:max_tokens]
        ids = ids + [0] * (max_tokens - len(ids))
        first_forward = next((t for t, x in enumerate(a) if x in FORWARD), n - 1)
        for t in range(n):
            idx.append([off + max(t - k, 0) for k in (2, 1, 0)])
            bows.append(bow)
            toks.append(ids)
            dist, turned, heading = odometry(e, t)
            h = math.radians(heading)
            odo.append([dist / 100, turned / 180, heading / 180, math.sin(h), math.cos(h)])
            acts.append(a[t])
            start.append(t <= first_forward)
            late.append(t > first_forward and a[t] in TURNS)
            onset.append(t > first_forward and a[t] in TURNS and a[t - 1] not in TURNS)
        off += n
    return dict(idx=np.array(idx), bow=np.array(bows), tok=np.array(toks), odo=np.array(odo, np.float32),
                act=np.array(acts), start=np.array(start), onset=np.array(onset), late=np.array(late))


class Probe(torch.nn.Module):
    """Latent CNN (as view_probe's) and / or text (bag of words or GRU) and / or odometry -> 256 -> 10."""

    def __init__(self, inputs, channels, vocab, n_tokens, hidden=256):
        super().__init__()
        self.inputs = inputs
        width = 0
        if "frames" in inputs:
            self.trunk = torch.nn.Sequential(
                torch.nn.Conv2d(3 * channels, 32, 3, padding=1), torch.nn.ReLU(),
                torch.nn.Conv2d(32, 64, 3, stride=2, padding=1), torch.nn.ReLU(), torch.nn.Flatten())
            width += 64 * 16
        if "bow" in inputs:
            width += vocab
        if "seq" in inputs:
            self.embed = torch.nn.Embedding(n_tokens, 64, padding_idx=0)
            self.gru = torch.nn.GRU(64, 128, batch_first=True, bidirectional=True)
            width += 256
        if "odo" in inputs:
            width += 2
        if "heading" in inputs:
            width += 3
        self.head = torch.nn.Sequential(torch.nn.Linear(width, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 10))

    def forward(self, frames, bow, tok, odo):
        parts = []
        if "frames" in self.inputs:
            parts.append(self.trunk(frames))
        if "bow" in self.inputs:
            parts.append(bow)
        if "seq" in self.inputs:
            lengths = (tok > 0).sum(1).clamp(min=1)
            packed = torch.nn.utils.rnn.pack_padded_sequence(self.embed(tok), lengths, batch_first=True, enforce_sorted=False)
            _, h = self.gru(packed)
            parts.append(torch.cat([h[0], h[1]], 1))
        if "odo" in self.inputs:
            parts.append(odo[:, :2])
        if "heading" in self.inputs:
            parts.append(odo[:, 2:])
        return self.head(torch.cat(parts, 1))


def accuracies(pred, s):
    """First action on all steps, the start turn, later turns, turn onsets; then what the onsets got
    instead: the share predicted as a forward move, and as the turn the other way."""
    right = pred == s["act"]
    onset_pred, onset_act = pred[s["onset"]], s["act"][s["onset"]]
    opposite = np.where(onset_act == TURNS[0], TURNS[1], TURNS[0])
    return (right.mean(), right[s["start"]].mean(), right[s["late"]].mean(), right[s["onset"]].mean(),
            np.isin(onset_pred, FORWARD).mean(), (onset_pred == opposite).mean())


def run(inputs, seed, a, raw, vocab, token_ids, max_tokens):
    spec = set(inputs.replace("-frames", "").split("+"))
    if not inputs.endswith("-frames"):
        spec.add("frames")
    c = raw["train"][1].shape[1] // 64
    frames = {s: raw[s][1].reshape(len(raw[s][1]), c, 8, 8).astype(np.float32) for s in raw}
    frames = normalised(frames)
    sets = {s: samples(raw[s][0], vocab, token_ids, max_tokens) for s in raw}
    tr, ho = holdout(raw["train"][0], len(sets["train"]["act"]))

    def batch(s, rows):
        d = sets[s]
        f = frames[s][torch.tensor(d["idx"][rows].reshape(-1))].reshape(len(rows), 3 * c, 8, 8)
        return f, torch.tensor(d["bow"][rows]), torch.tensor(d["tok"][rows]), torch.tensor(d["odo"][rows])

    def sub(s, rows):
        return {k: v[rows] for k, v in sets[s].items()}

    def evaluate():
        row = {"held-out": accuracies(predict(net, batch, "train", ho), sub("train", ho))}
        row.update({s: accuracies(predict(net, batch, s, np.arange(len(sets[s]["act"]))), sets[s]) for s in ("easy", "hard")})
        return row

    torch.manual_seed(seed)
    net = Probe(spec, c, len(vocab), len(token_ids) + 2)
    best, t0 = None, time.time()
    for epoch, row in fit(net, batch, sets["train"]["act"], tr, a.epochs, a.batch, evaluate):
        print(f"{inputs} seed {seed} epoch {epoch} ({time.time() - t0:.0f} s): " + ", ".join(
            f"{s} " + " / ".join(f"{x:.3f}" for x in r[:4]) for s, r in row.items()), flush=True)
        if best is None or row["held-out"][0] > best[1]["held-out"][0]:
            best = (epoch, row)
    return best


def table_row(inputs, bests):
    """The seeds' mean of each figure at each seed's chosen epoch, with the epochs."""
    epochs = ", ".join(str(e) for e, _ in bests)
    cells = []
    for split in bests[0][1]:
        figures = np.array([row[split] for _, row in bests])
        mean, sd = figures.mean(0), figures.std(0)
        cells.append([f"{100 * m:.1f}" + (f" ±{100 * d:.1f}" if len(bests) > 1 else "") for m, d in zip(mean, sd)])
    main = f"| {inputs} | {epochs} | " + " | ".join(" / ".join(c[:4]) for c in cells) + " |"
    onsets = f"| {inputs} | " + " | ".join(" / ".join([c[3], c[4], c[5]]) for c in cells) + " |"
    return main, onsets


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data", help="holds train/, easy/, hard/ from sim-client datagen")
    ap.add_argument("--train", default=None, help="the train dataset folder (default DATA/train)")
    ap.add_argument("--work", required=True, help="trainer work dir with latents/{train,test-easy,test-hard}")
    ap.add_argument("--inputs", default="bow,bow+odo,seq+odo,seq+odo+heading,seq+odo+heading-frames",
                    help="comma-separated rows: '+'-joined bow, seq, odo, heading; a '-frames' suffix drops the frames")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seeds", default="0", help="comma-separated torch seeds; the table gives their mean and spread (±sd)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    train = a.train or f"{a.data}/train"
    raw = {"train": load(train, "train", a.work, "train"),
           "easy": load(f"{a.data}/easy", "easy", a.work, "test-easy"),
           "hard": load(f"{a.data}/hard", "hard", a.work, "test-hard")}
    vocab, token_ids, max_tokens = {}, {}, 0
    for e in raw["train"][0]:
        ws = words(e["gpt_instruction"])
        max_tokens = max(max_tokens, len(ws))
        for w in ws:
            vocab.setdefault(w, len(vocab))
            token_ids.setdefault(w, len(token_ids) + 2)  # 0 pads, 1 is an unknown word
    seeds = [int(x) for x in a.seeds.split(",")]
    rows = [table_row(i, [run(i, seed, a, raw, vocab, token_ids, max_tokens) for seed in seeds]) for i in a.inputs.split(",")]
    print(f"train: {train}; first action / start turn / later turns / turn onsets, in percent")
    print("| inputs (+ frames unless -frames) | epochs | held-out train episodes | TEST-EASY | TEST-HARD |")
    print("|---|---|---|---|---|")
    print("\n".join(r[0] for r in rows))
    print("at the turn onsets: the expert's turn / a forward move / the turn the other way, in percent")
    print("| inputs | held-out train episodes | TEST-EASY | TEST-HARD |")
    print("|---|---|---|---|")
    print("\n".join(r[1] for r in rows))


if __name__ == "__main__":
    main()
