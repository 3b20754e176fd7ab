"""Would a finer view tell the policy more? The VAE latents against the pixels.

A diagnostic for issue 5, outside the product, beside `policy_probe.py`
(whose data loading it reuses). The failure breakdown (`sim-client report`)
says the policies leave the route where the view must say how far to turn.
Every policy reads a frame as the 8 x 8 x 8 VAE latent of a 64 x 64 render;
this probe asks whether that latent has lost what the turn needs, by fitting
the same small classifier of the expert's action at step t on

* `latent`: the 3 history latents (the policy's own input), and
* `pixels-N`: the 3 history frames as N x N RGB pixels (the dataset's 224 x
  224 renders resized with Pillow's bilinear filter, which averages over the
  source pixels when shrinking, as the model's triangle filter does),

each with the instruction as a bag of words. The classifier is a small CNN
over the 3 frames stacked as channels (early fusion, so it can see the
rotation between them), a 3 x 3 convolution at full resolution and then
stride-2 convolutions down to 4 x 4 x 64, and a one-hidden-layer head with
the bag of words. The same architecture, optimiser, seed and epochs for
every view; the epoch reported is the one with the best accuracy on 5 % of
the train episodes held out (the last ones), so the test splits choose
nothing.

`--train` swaps the train dataset, e.g. the street-aligned demonstrations
of `sim-client datagen --off-axis-cost 2` (with its own latent cache in
`--work`): the held-out accuracy then says how readable those
demonstrations are from the view. The test splits keep the benchmark's
expert, so their accuracy falls wherever the two experts differ.

Reported per split: the first action's accuracy (all steps), on the steps
where the expert turns, and on the start turn (the steps up to and
including the expert's first forward move: turn on, or go?), where most
closed-loop episodes leave the route.

    pip install torch numpy safetensors pillow
    python3 trainer/scripts/view_probe.py --data data --work models/action-only-small-12000-b3-hist-odo.work \\
        --views latent,pixels-32,pixels-64 --epochs 8

Seeded (torch.manual_seed(0)); figures in trainer/README.md.
"""
import argparse, json, os, time
import numpy as np
import torch
from PIL import Image

from safetensors.numpy import load_file

from policy_probe import bag_of_words, words

FORWARD = (1, 8, 9)
TURNS = (2, 3)


def load(folder, split, work, cache):
    """A dataset's episodes (`folder/{split}.json`) and its latents from the work dir's cache."""
    eps = json.load(open(f"{folder}/{split}.json"))
    idx = json.load(open(f"{work}/latents/{cache}/index.json"))
    lat = np.concatenate([load_file(f"{work}/latents/{cache}/{s}")["latents"] for s in idx["shards"]])
    if idx["total_frames"] != sum(len(e["action"]) for e in eps):
        raise SystemExit(f"{work}/latents/{cache} has {idx['total_frames']} frames, {folder}/{split}.json other episodes")
    return eps, lat.reshape(idx["total_frames"], -1), folder


def pixels(folder, eps, size, cache_dir):
    """Every frame of a dataset as uint8 [frames, 3, size, size], cached as .npy."""
    path = os.path.join(cache_dir, f"{os.path.basename(os.path.normpath(folder))}-{size}.npy")
    if os.path.exists(path):
        return np.load(path)
    out = []
    for e in eps:
        for i in range(len(e["action"])):
            im = Image.open(f"{folder}/{e['image_path']}/{i:03d}.png").convert("RGB")
            out.append(np.asarray(im.resize((size, size), Image.BILINEAR)).transpose(2, 0, 1))
    arr = np.stack(out)
    np.save(path + ".tmp.npy", arr)
    os.replace(path + ".tmp.npy", path)
    return arr


def samples(eps, vocab):
    """Per step: the frame indices of o_{t-2}, o_{t-1}, o_t, the bag of words, the expert's action, the start-turn flag."""
    idx, bows, acts, start, off = [], [], [], [], 0
    for e in eps:
        n = len(e["action"])
        bow = bag_of_words(e["gpt_instruction"], vocab)
        first_forward = next((t for t, a in enumerate(e["action"]) if a in FORWARD), n - 1)
        for t in range(n):
            idx.append([off + max(t - k, 0) for k in (2, 1, 0)])
            bows.append(bow)
            acts.append(e["action"][t])
            start.append(t <= first_forward)
        off += n
    return np.array(idx), np.array(bows), np.array(acts), np.array(start)


class Probe(torch.nn.Module):
    """3 frames stacked as channels -> conv 3x3 -> stride-2 convs to 4x4x64 -> [.., bag of words] -> 256 -> 10."""

    def __init__(self, channels, size, vocab, hidden=256):
        super().__init__()
        layers, c = [torch.nn.Conv2d(3 * channels, 32, 3, padding=1), torch.nn.ReLU()], 32
        while size > 4:
            layers += [torch.nn.Conv2d(c, 64, 3, stride=2, padding=1), torch.nn.ReLU()]
            c, size = 64, size // 2
        self.trunk = torch.nn.Sequential(*layers, torch.nn.Flatten())
        self.head = torch.nn.Sequential(torch.nn.Linear(c * 16 + vocab, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 10))

    def forward(self, frames, bow):
        return self.head(torch.cat([self.trunk(frames), bow], 1))


def normalised(frames):
    """Every split's frames as tensors, scaled per channel by the train split's mean and spread."""
    mu = frames["train"].mean((0, 2, 3), keepdims=True)
    sd = frames["train"].std((0, 2, 3), keepdims=True) + 1e-3
    return {s: torch.tensor((f - mu) / sd) for s, f in frames.items()}


def holdout(train_eps, n_steps):
    """Train and held-out step rows: the last 5 % of the train episodes choose the epoch."""
    n_hold = max(1, len(train_eps) // 20)
    hold_from = sum(len(e["action"]) for e in train_eps[:-n_hold])
    return np.arange(hold_from), np.arange(hold_from, n_steps)


def predict(net, batch, s, rows):
    """The classifier's argmax action on split s's rows, in batches of 512, in eval mode."""
    net.eval()
    with torch.no_grad():
        out = [net(*batch(s, rows[i : i + 512])).argmax(1).numpy() for i in range(0, len(rows), 512)]
    net.train()
    return np.concatenate(out)


def fit(net, batch, acts, rows, epochs, batch_size, evaluate):
    """AdamW (lr 1e-3, weight decay 0.01) on the cross-entropy of the expert's action over the train
    `rows`, shuffled each epoch by torch's generator; yields (epoch, evaluate()) after every epoch."""
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.01)
    acts = torch.tensor(acts)
    for epoch in range(1, epochs + 1):
        perm = rows[torch.randperm(len(rows)).numpy()]
        for i in range(0, len(perm), batch_size):
            r = perm[i : i + batch_size]
            loss = torch.nn.functional.cross_entropy(net(*batch("train", r)), acts[r])
            opt.zero_grad(); loss.backward(); opt.step()
        yield epoch, evaluate()


def accuracies(pred, acts, start):
    turn = np.isin(acts, TURNS)
    right = pred == acts
    return right.mean(), right[turn].mean(), right[start].mean()


def run_view(view, a, raw, vocab):
    if view == "latent":
        frames = {s: raw[s][1] for s in raw}
        c, size = raw["train"][1].shape[1] // 64, 8
        frames = {s: f.reshape(len(f), c, size, size).astype(np.float32) for s, f in frames.items()}
    else:
        size = int(view.split("-")[1])
        frames = {s: pixels(raw[s][2], raw[s][0], size, a.cache).astype(np.float32) / 255.0 for s in raw}
        c = 3
    frames = normalised(frames)
    sets = {s: samples(raw[s][0], vocab) for s in raw}
    tr, ho = holdout(raw["train"][0], len(sets["train"][2]))

    def batch(s, rows):
        idx, bow, _, _ = sets[s]
        f = frames[s][torch.tensor(idx[rows].reshape(-1))].reshape(len(rows), 3 * c, size, size)
        return f, torch.tensor(bow[rows])

    def evaluate():
        row = {"held-out": accuracies(predict(net, batch, "train", ho), sets["train"][2][ho], sets["train"][3][ho])}
        row.update({s: accuracies(predict(net, batch, s, np.arange(len(sets[s][2]))), sets[s][2], sets[s][3]) for s in ("easy", "hard")})
        return row

    torch.manual_seed(0)
    net = Probe(c, size, len(vocab))
    best, t0 = None, time.time()
    for epoch, row in fit(net, batch, sets["train"][2], tr, a.epochs, a.batch, evaluate):
        print(f"{view} epoch {epoch} ({time.time() - t0:.0f} s): " + ", ".join(
            f"{s} first {r[0]:.3f} turns {r[1]:.3f} start {r[2]:.3f}" for s, r in row.items()), flush=True)
        if best is None or row["held-out"][0] > best[1]["held-out"][0]:
            best = (epoch, row)
    epoch, row = best
    return f"| {view} | {epoch} | " + " | ".join(f"{r[0]:.3f} / {r[1]:.3f} / {r[2]:.3f}" for r in row.values()) + " |"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data", help="holds train/, easy/, hard/ from sim-client datagen")
    ap.add_argument("--train", default=None, help="the train dataset folder (default DATA/train), e.g. data/train-aligned")
    ap.add_argument("--work", required=True, help="trainer work dir with latents/{train,test-easy,test-hard} (the train cache of --train)")
    ap.add_argument("--views", default="latent,pixels-32,pixels-64", help="comma-separated: latent, pixels-N (N a power of 2, at least 8)")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", default="/tmp/view-probe", help="where the resized frames are cached")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    os.makedirs(a.cache, exist_ok=True)
    train = a.train or f"{a.data}/train"
    raw = {"train": load(train, "train", a.work, "train"),
           "easy": load(f"{a.data}/easy", "easy", a.work, "test-easy"),
           "hard": load(f"{a.data}/hard", "hard", a.work, "test-hard")}
    vocab = {}
    for e in raw["train"][0]:
        for w in words(e["gpt_instruction"]):
            vocab.setdefault(w, len(vocab))
    rows = [run_view(v, a, raw, vocab) for v in a.views.split(",")]
    for s in raw:
        start = samples(raw[s][0], vocab)[3].mean()
        print(f"{s}: {start:.3f} of the steps are start-turn steps")
    print(f"train: {train}; first action / on expert turns / on the start turn")
    print("| view | epoch | held-out train episodes | TEST-EASY | TEST-HARD |")
    print("|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
