"""PyTorch eager reference of the `small` denoiser, for the side-by-side speed
check of issue 4 ("a full plan is at least as fast as a straightforward PyTorch
eager implementation of the same configuration on the same machine").

Same architecture as model/src/transformer (read from a config.json): world
branch over L_h + K frames of patch tokens, action branch over the projected
history patches + K action tokens, adaLN (6 x width) from the tau embedding in
every block, self-attention, branch cross-attention in every N-th layer (keys
and values from the other branch's normed block input), text cross-attention
(keys/values computed once per request, as ours), GELU-tanh MLP, adaLN heads.
Random weights: only the time matters. Times the 10-step Euler loop at batch 1
(the `denoise` part of `worldfly-model bench`'s full plan), one step at batch 1
and 8, and a full plan without the text encoder: the conv VAE encoder of the
config's `codec` (model/src/codec/conv_vae.rs: conv_in, per level ResBlocks and
a stride-2 conv, mid ResBlock, GroupNorm, SiLU, conv_out) on the 3 history
frames, then the 10-step loop. Ours also runs the T5 text encoder (~2 ms) in
its full plan.

    python3 model/bench/torch_eager_denoiser.py models/worldfly-small-450/config.json --threads 1
"""
import argparse, json, math, statistics, time
import torch
import torch.nn as nn
import torch.nn.functional as F


class Block(nn.Module):
    def __init__(s, d, heads, text_dim, ratio, other):
        super().__init__()
        s.h = heads
        s.ada = nn.Linear(d, 6 * d)
        s.qkv, s.o = nn.Linear(d, 3 * d), nn.Linear(d, d)
        s.tq, s.tkv, s.tout = nn.Linear(d, d), nn.Linear(text_dim, 2 * d), nn.Linear(d, d)
        s.fc1, s.fc2 = nn.Linear(d, ratio * d), nn.Linear(ratio * d, d)
        s.coupled = other is not None
        if s.coupled:
            s.bq, s.bkv, s.bo = nn.Linear(d, d), nn.Linear(other, 2 * d), nn.Linear(d, d)

    def heads(s, x):
        b, n, d = x.shape
        return x.view(b, n, s.h, d // s.h).transpose(1, 2)

    def attn(s, q, k, v, bias=None):
        a = (q @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
        if bias is not None:
            a = a + bias
        y = a.softmax(-1) @ v
        b, h, n, hd = y.shape
        return y.transpose(1, 2).reshape(b, n, h * hd)

    def norm(s, x):
        return F.layer_norm(x, x.shape[-1:], eps=1e-6)

    def text_kv(s, text):
        k, v = s.tkv(text).chunk(2, -1)
        return s.heads(k), s.heads(v)


def modulate(x, shift, scale):
    return x * (1 + scale) + shift


class Denoiser(nn.Module):
    def __init__(s, c):
        super().__init__()
        s.c = c
        p, C = c["patch_size"], c["latent_channels"]
        s.pd = C * p * p
        s.tpf = (c["latent_height"] // p) * (c["latent_width"] // p)
        dw, da, td, T = c["d_world"], c["d_act"], c["text_dim"], c["time_embed_dim"]
        s.w_embed, s.a_hist, s.a_act = nn.Linear(s.pd, dw), nn.Linear(s.pd, da), nn.Linear(c["action_dim"], da)
        s.w_pos = nn.Parameter(torch.randn(1, (c["history_length"] + c["chunk_length"]) * s.tpf, dw) * 0.02)
        s.a_pos = nn.Parameter(torch.randn(1, c["history_length"] * s.tpf + c["chunk_length"], da) * 0.02)
        s.w_t = nn.Sequential(nn.Linear(T, dw), nn.SiLU(), nn.Linear(dw, dw), nn.SiLU())
        s.a_t = nn.Sequential(nn.Linear(T, da), nn.SiLU(), nn.Linear(da, da), nn.SiLU())
        N = c["coupling_every"]
        s.wb = nn.ModuleList(); s.ab = nn.ModuleList()
        for i in range(c["num_layers"]):
            coupled = (i + 1) % N == 0
            s.wb.append(Block(dw, c["world_heads"], td, c["mlp_ratio"], da if coupled else None))
            s.ab.append(Block(da, c["act_heads"], td, c["mlp_ratio"], dw if coupled else None))
        s.w_head_ada, s.w_head = nn.Linear(dw, 2 * dw), nn.Linear(dw, s.pd)
        s.a_head_ada, s.a_head = nn.Linear(da, 2 * da), nn.Linear(da, c["action_dim"])

    def temb(s, tau):
        half = s.c["time_embed_dim"] // 2
        f = torch.exp(-math.log(10000) * torch.arange(half) / half)
        a = tau[:, None] * 1000 * f[None]
        return torch.cat([a.cos(), a.sin()], -1)

    def forward(s, hist_w, hist_a, text_kv, fut, act, tau):
        K = s.c["chunk_length"]
        xw = torch.cat([hist_w, s.w_embed(fut)], 1) + s.w_pos
        xa = torch.cat([hist_a, s.a_act(act)], 1) + s.a_pos
        e = s.temb(tau); tw, ta = s.w_t(e), s.a_t(e)
        for wb, ab, (wkv, akv) in zip(s.wb, s.ab, text_kv):
            mw = wb.ada(tw)[:, None].chunk(6, -1); ma = ab.ada(ta)[:, None].chunk(6, -1)
            if wb.coupled:
                src_w, src_a = wb.norm(xw), ab.norm(xa)
            hw = xw + mw[2] * wb.o(wb.attn(*[wb.heads(t) for t in wb.qkv(modulate(wb.norm(xw), mw[0], mw[1])).chunk(3, -1)]))
            ha = xa + ma[2] * ab.o(ab.attn(*[ab.heads(t) for t in ab.qkv(modulate(ab.norm(xa), ma[0], ma[1])).chunk(3, -1)]))
            if wb.coupled:
                k, v = wb.bkv(src_a).chunk(2, -1); hw = hw + wb.bo(wb.attn(wb.heads(wb.bq(wb.norm(hw))), wb.heads(k), wb.heads(v)))
                k, v = ab.bkv(src_w).chunk(2, -1); ha = ha + ab.bo(ab.attn(ab.heads(ab.bq(ab.norm(ha))), ab.heads(k), ab.heads(v)))
            hw = hw + wb.tout(wb.attn(wb.heads(wb.tq(wb.norm(hw))), *wkv))
            ha = ha + ab.tout(ab.attn(ab.heads(ab.tq(ab.norm(ha))), *akv))
            xw = hw + mw[5] * wb.fc2(F.gelu(wb.fc1(modulate(wb.norm(hw), mw[3], mw[4])), approximate="tanh"))
            xa = ha + ma[5] * ab.fc2(F.gelu(ab.fc1(modulate(ab.norm(ha), ma[3], ma[4])), approximate="tanh"))
        sw, cw = s.w_head_ada(tw)[:, None].chunk(2, -1)
        sa, ca = s.a_head_ada(ta)[:, None].chunk(2, -1)
        nh = s.c["history_length"] * s.tpf
        vw = s.w_head(modulate(F.layer_norm(xw[:, nh:], xw.shape[-1:], eps=1e-6), sw, cw))
        va = s.a_head(modulate(F.layer_norm(xa[:, nh:], xa.shape[-1:], eps=1e-6), sa, ca))
        return vw, va


class Res(nn.Module):
    """Pre-activation residual block: GroupNorm -> SiLU -> conv, twice, 1x1 skip conv if widths differ."""

    def __init__(s, i, o, groups):
        super().__init__()
        s.n1, s.c1 = nn.GroupNorm(groups, i, eps=1e-6), nn.Conv2d(i, o, 3, padding=1)
        s.n2, s.c2 = nn.GroupNorm(groups, o, eps=1e-6), nn.Conv2d(o, o, 3, padding=1)
        s.skip = nn.Conv2d(i, o, 1) if i != o else None

    def forward(s, x):
        h = s.c2(F.silu(s.n2(s.c1(F.silu(s.n1(x))))))
        return (s.skip(x) if s.skip is not None else x) + h


class FrameEncoder(nn.Module):
    """The conv VAE encoder; returns the posterior mean (what a plan uses)."""

    def __init__(s, vc):
        super().__init__()
        base, mult, g = vc["base_channels"], vc["channel_multipliers"], vc["norm_groups"]
        s.lc = vc["latent_channels"]
        s.conv_in = nn.Conv2d(3, base * mult[0], 3, padding=1)
        layers, ch = [], base * mult[0]
        for i, m in enumerate(mult):
            for _ in range(vc["num_res_blocks"]):
                layers.append(Res(ch, base * m, g))
                ch = base * m
            if i + 1 < len(mult):
                layers.append(nn.Conv2d(ch, ch, 3, stride=2, padding=1))
        s.body, s.mid = nn.Sequential(*layers), Res(ch, ch, g)
        s.norm, s.out = nn.GroupNorm(g, ch, eps=1e-6), nn.Conv2d(ch, 2 * s.lc, 3, padding=1)

    def forward(s, frames):
        h = s.mid(s.body(s.conv_in(frames * 2 - 1)))
        return s.out(F.silu(s.norm(h)))[:, : s.lc]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--text-tokens", type=int, default=24)
    ap.add_argument("--iters", type=int, default=10)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    c = json.load(open(a.config))
    m = Denoiser(c).eval()
    K, L = c["chunk_length"], c["history_length"]

    def inputs(b):
        text = torch.randn(b, a.text_tokens, c["text_dim"])
        hist = torch.randn(b, L * m.tpf, m.pd)
        with torch.no_grad():
            kv = [(wb.text_kv(text), ab.text_kv(text)) for wb, ab in zip(m.wb, m.ab)]
            return m.w_embed(hist), m.a_hist(hist), kv

    def med(f, n):
        f()
        ts = []
        for _ in range(n):
            t = time.perf_counter(); f(); ts.append(time.perf_counter() - t)
        return statistics.median(ts)

    with torch.inference_mode():
        for b in (1, 8):
            hw, ha, kv = inputs(b)
            fut, act, tau = torch.randn(b, K * m.tpf, m.pd), torch.randn(b, K, c["action_dim"]), torch.full((b,), 0.5)
            t = med(lambda: m(hw, ha, kv, fut, act, tau), a.iters * 4)
            print(f"torch eager denoising step, batch {b}: {t * 1e3:.2f} ms ({a.threads} threads)")
        hw, ha, kv = inputs(1)

        def plan():
            fut, act = torch.randn(1, K * m.tpf, m.pd), torch.randn(1, K, c["action_dim"])
            for i in range(10):
                tau = torch.full((1,), 1 - i / 10)
                vw, va = m(hw, ha, kv, fut, act, tau)
                fut, act = fut - vw / 10, act - va / 10

        print(f"torch eager 10-step Euler loop, batch 1: {med(plan, a.iters) * 1e3:.1f} ms ({a.threads} threads)")

        vc = c["codec"]["config"]
        enc = FrameEncoder(vc).eval()
        frames = torch.rand(L, 3, *vc["image_size"])

        def full_plan():
            enc(frames)
            plan()

        print(f"torch eager frame encode, {L} frames: {med(lambda: enc(frames), a.iters) * 1e3:.1f} ms ({a.threads} threads)")
        print(f"torch eager full plan (encode {L} frames + 10-step loop, no text encoder), batch 1: {med(full_plan, a.iters) * 1e3:.1f} ms ({a.threads} threads)")


if __name__ == "__main__":
    main()
