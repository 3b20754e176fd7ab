"""How much of the expert's action is predictable from what the policy sees?

A diagnostic for issue 5 (the trained policies sit at the action marginal),
outside the product: it reads a trainer work directory's latent cache (the
VAE latents every policy trains on) and the datasets' instructions, and fits
small PyTorch models on exactly the policy's inputs (the 3 history latents,
oldest first, the first frame repeated at the start, and the instruction as a
bag of words):

* `classify`: a linear and a one-hidden-layer classifier of the expert's
  action at step t. An upper-bound-ish reference for "is the information
  there": it predicts the argmax, which a sampled policy cannot beat.
* `flow`: the paper's objective on the same inputs with an MLP in place of
  the transformer: flow matching on the K = 4 normalised action vectors
  (the `cells` targets of `model/src/flow.rs`), uniform or Beta tau, Euler
  sampling in 10 steps at several action noise scales, nearest-primitive
  decoding. Shows how many training samples flow matching needs here.

    pip install torch numpy safetensors
    python3 trainer/scripts/policy_probe.py classify --data data --work models/work-long
    python3 trainer/scripts/policy_probe.py flow --data data --work models/work-long --epochs 15
    # which input carries the action: blank the others (their training mean)
    python3 trainer/scripts/policy_probe.py classify --data data --work models/work-long --epochs 1 --inputs frames

Seeded (torch.manual_seed(0), one thread); figures in trainer/README.md.
"""
import argparse, json, re, time
import numpy as np
import torch
from safetensors.numpy import load_file

SPLITS = [("train", "train"), ("easy", "test-easy"), ("hard", "test-hard")]


def load_split(data, work, split, cache):
    eps = json.load(open(f"{data}/{split}/{split}.json"))
    idx = json.load(open(f"{work}/latents/{cache}/index.json"))
    lat = np.concatenate([load_file(f"{work}/latents/{cache}/{s}")["latents"] for s in idx["shards"]])
    return eps, lat.reshape(idx["total_frames"], -1)


def words(text):
    return re.findall(r"[a-z]+", text.lower())


def bag_of_words(text, vocab):
    """1 for every vocabulary word the text has."""
    bow = np.zeros(len(vocab), np.float32)
    for w in words(text):
        if w in vocab:
            bow[vocab[w]] = 1
    return bow


def features(eps, lat, vocab, chunk=4):
    """Per step: [3 history latents, bag of words], the next `chunk` actions (Stop-padded)."""
    X, Y, off = [], [], 0
    for e in eps:
        n = len(e["action"])
        bow = bag_of_words(e["gpt_instruction"], vocab)
        for t in range(n):
            X.append(np.concatenate([lat[off + max(t - k, 0)] for k in (2, 1, 0)] + [bow]))
            Y.append([e["action"][t + i] if t + i < n else 0 for i in range(chunk)])
        off += n
    if off != lat.shape[0]:
        raise SystemExit(f"latent cache has {lat.shape[0]} frames, the dataset {off}: another dataset?")
    return torch.tensor(np.array(X)), torch.tensor(np.array(Y))


def datasets(a):
    raw = {s: load_split(a.data, a.work, s, c) for s, c in SPLITS}
    vocab = {}
    for e in raw["train"][0]:
        for w in words(e["gpt_instruction"]):
            vocab.setdefault(w, len(vocab))
    sets = {s: features(*raw[s], vocab) for s in raw}
    mu, sd = sets["train"][0].mean(0), sets["train"][0].std(0) + 1e-3
    # --inputs: which parts the model may read; the others are set to their
    # training mean (0 after standardising), so they carry no information.
    frame = raw["train"][1].shape[1]
    keep = torch.zeros(3 * frame + len(vocab))
    if a.inputs in ("all", "frames"):
        keep[: 3 * frame] = 1
    if a.inputs == "current-frame":
        keep[2 * frame : 3 * frame] = 1
    if a.inputs in ("all", "instruction"):
        keep[3 * frame :] = 1
    return {s: ((x - mu) / sd * keep, y) for s, (x, y) in sets.items()}


# Normalised `cells` targets per primitive (model/src/flow.rs): two-level
# components at -1 / +1, the forward component's four levels at -1, -1/3, 1/3, 1.
TARGETS = torch.full((10, 8), -1.0)
for p, d, v in [(0, 0, 1), (1, 1, -1 / 3), (8, 1, 1 / 3), (9, 1, 1), (2, 2, 1), (3, 3, 1), (4, 4, 1), (5, 5, 1), (6, 6, 1), (7, 7, 1)]:
    TARGETS[p, d] = v
# Forward 3 / 6 / 9 m count as one coarse class (speed, not direction).
COARSE = torch.tensor([0, 1, 2, 3, 4, 5, 6, 7, 1, 1])
TURNS = torch.tensor([2, 3])


def accuracy(pred, ys):
    """First action right, overall / coarse / on the samples whose expert turns."""
    turn = torch.isin(ys, TURNS)
    return (f"{(pred == ys).float().mean():.3f} (coarse {(COARSE[pred] == COARSE[ys]).float().mean():.3f}, "
            f"turns {(pred[turn] == ys[turn]).float().mean():.3f} of {int(turn.sum())})")


def classify(a):
    sets = datasets(a)
    x, y = sets["train"]
    for hidden in (0, 256):
        torch.manual_seed(0)
        d = x.shape[1]
        net = torch.nn.Linear(d, 10) if hidden == 0 else torch.nn.Sequential(torch.nn.Linear(d, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 10))
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.01)
        for _ in range(a.epochs):
            perm = torch.randperm(len(x))
            for i in range(0, len(x), 256):
                j = perm[i : i + 256]
                loss = torch.nn.functional.cross_entropy(net(x[j]), y[j, 0])
                opt.zero_grad(); loss.backward(); opt.step()
        with torch.no_grad():
            row = []
            for s, (xs, ys) in sets.items():
                pred = net(xs).argmax(1)
                row.append(f"{s} {accuracy(pred, ys[:, 0])}")
        print(f"classifier hidden={hidden}, {a.epochs} epochs: first-action accuracy " + ", ".join(row), flush=True)
    for s, (_, ys) in sets.items():
        p = torch.bincount(ys[:, 0], minlength=10).float() / len(ys)
        print(f"{s}: majority class {p.max():.3f}, sampling the marginal {(p * p).sum():.3f}")


class FlowMlp(torch.nn.Module):
    def __init__(self, d, h=256, k=4, predict="velocity"):
        super().__init__()
        self.k = k
        self.predict = predict
        self.cond = torch.nn.Sequential(torch.nn.Linear(d, h), torch.nn.ReLU(), torch.nn.Linear(h, h), torch.nn.ReLU())
        self.vel = torch.nn.Sequential(torch.nn.Linear(h + 8 * k + 64, h), torch.nn.ReLU(), torch.nn.Linear(h, h), torch.nn.ReLU(), torch.nn.Linear(h, 8 * k))

    def forward(self, x, a, tau):
        f = torch.exp(-9.2 * torch.arange(32) / 32)
        e = torch.cat([torch.cos(tau[:, None] * 1000 * f), torch.sin(tau[:, None] * 1000 * f)], 1)
        return self.vel(torch.cat([self.cond(x), a.flatten(1), e], 1)).view(-1, self.k, 8)


def sample(net, x, steps=10, scale=1.0, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        a = torch.randn(len(x), net.k, 8, generator=g) * scale
        for i in range(steps):
            tau = torch.full((len(x),), 1 - i / steps)
            out = net(x, a, tau)
            # x0 prediction: the velocity (x_tau - x0) / tau of the straight path.
            v = out if net.predict == "velocity" else (a - out) / tau[:, None, None]
            a = a - v / steps
    return ((a[:, :, None] - TARGETS[None, None]) ** 2).sum(-1).argmin(-1)


def flow(a):
    sets = datasets(a)
    x, y = sets["train"]
    torch.manual_seed(0)
    net = FlowMlp(x.shape[1], predict=a.predict)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.01)
    t0, seen = time.time(), 0
    # "beta": tau ~ Beta(a, 1), density proportional to tau^(a-1), more weight
    # near tau = 1 (pure noise), where the action must come from the inputs.
    tau_beta = torch.distributions.Beta(a.beta_a, 1.0)
    for ep in range(a.epochs):
        perm = torch.randperm(len(x))
        for i in range(0, len(x) - a.batch + 1, a.batch):
            j = perm[i : i + a.batch]
            target = TARGETS[y[j]]
            eps = torch.randn_like(target)
            tau = torch.rand(len(j)) if a.tau == "uniform" else tau_beta.sample((len(j),))
            xt = (1 - tau[:, None, None]) * target + tau[:, None, None] * eps
            goal = eps - target if net.predict == "velocity" else target
            loss = ((net(x[j], xt, tau) - goal) ** 2).mean()
            opt.zero_grad(); loss.backward(); opt.step()
            seen += len(j)
        if ep % 3 == 2 or ep == a.epochs - 1:
            row = []
            for s in ("easy", "hard"):
                pred = sample(net, sets[s][0])[:, 0]
                row.append(f"{s} {accuracy(pred, sets[s][1][:, 0])}")
            print(f"epoch {ep + 1} ({seen} samples, {time.time() - t0:.0f} s): first-action accuracy " + ", ".join(row), flush=True)
    # Noise scale 1.0 is the last epoch's line above (same sampler, same seed).
    for scale in (0.5, 0.0):
        row = []
        for s in ("easy", "hard"):
            pred, ys = sample(net, sets[s][0], scale=scale)[:, 0], sets[s][1][:, 0]
            row.append(f"{s} {accuracy(pred, ys)}")
        print(f"action noise scale {scale}: first-action accuracy " + ", ".join(row))
    if a.votes > 1:
        # A sampled policy draws from p(action | inputs); the classifier takes
        # its argmax. The most frequent primitive among K independent samples
        # (noise seeds 1..K) estimates that argmax from the flow model.
        row = []
        for s in ("easy", "hard"):
            preds = torch.stack([sample(net, sets[s][0], seed=k + 1)[:, 0] for k in range(a.votes)])
            pred = torch.mode(preds, 0).values
            row.append(f"{s} {accuracy(pred, sets[s][1][:, 0])}")
        print(f"most frequent of {a.votes} samples: first-action accuracy " + ", ".join(row))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=["classify", "flow"])
    ap.add_argument("--data", default="data", help="holds train/, easy/, hard/ from sim-client datagen")
    ap.add_argument("--work", default="models/work-long", help="trainer work dir with latents/{train,test-easy,test-hard}")
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--tau", choices=["uniform", "beta"], default="uniform")
    ap.add_argument("--beta-a", type=float, default=1.5, help="a of Beta(a, 1) for --tau beta")
    ap.add_argument("--predict", choices=["velocity", "x0"], default="velocity",
                    help="what the MLP outputs: the velocity eps - x0 (the paper's loss) or x0 itself (MSE on x0; sampled through v = (x_tau - x0) / tau)")
    ap.add_argument("--inputs", choices=["all", "frames", "current-frame", "instruction"], default="all",
                    help="which inputs the model reads (the others are blanked): all, the 3 history frames, only the newest frame, or only the instruction")
    ap.add_argument("--votes", type=int, default=1, help="also report the most frequent first action of K samples")
    a = ap.parse_args()
    torch.set_num_threads(1)
    classify(a) if a.what == "classify" else flow(a)


if __name__ == "__main__":
    main()
