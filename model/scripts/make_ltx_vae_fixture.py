#!/usr/bin/env python3
"""Builds the LTX-Video VAE parity fixtures in model/tests/fixtures/ltx_vae_tiny/.

Three tiny randomly initialised diffusers `AutoencoderKLLTXVideo`s, one per
0.9.x layout, each with the block types and options of the real checkpoint's
config but small channel counts and one resnet per block:

  v0_9_0/  encoder: LTXVideoDownBlock3D x4 with conv (2,2,2) downsamplers;
           decoder: plain upsamplers, no timestep conditioning
           (Lightricks/LTX-Video 0.9.0 `vae/config.json`)
  v0_9_1/  same encoder; decoder with timestep conditioning, residual
           upsamplers with upsample_factor 2, noise injection flags
           (0.9.1: decoder_block_out_channels of 3 blocks, inject_noise
           [T, T, T, F])
  v0_9_5/  encoder: LTXVideo095DownBlock3D x4 with spatial / temporal /
           spatiotemporal space-to-depth downsamplers; decoder as 0.9.1 without
           noise injection (0.9.5 / 0.9.7 / 0.9.8 layout)

Every fixture is 64x64 frames with patch 4 and 32x spatial compression, as the
real VAE (224x224 -> 7x7; here 64x64 -> 2x2), 16 latent channels.

The noise injection of 0.9.1 draws torch.randn noise scaled by the learned
`per_channel_scale*` parameters; those are left at their initial zeros here so
the reference is deterministic (the Rust port loads them and uses its own
seeded generator, which cannot reproduce torch's stream).

`latents_mean` / `latents_std` are randomised so the per-channel
normalisation is tested, and LayerNorm affine parameters are perturbed so
they are not the identity.

Regenerate (from the repository root; deterministic for a given torch /
diffusers version; verified with diffusers 0.43.0, torch CPU):

    pip install torch diffusers safetensors
    python3 model/scripts/make_ltx_vae_fixture.py

Written per layout directory:
  config.json                          diffusers config (save_pretrained)
  diffusion_pytorch_model.safetensors  weights, diffusers key names, f32
  expected.safetensors                 reference tensors:
      images        [3, 3, 64, 64]  input frames in [0, 1]
      latent_mean   [3, 16, 2, 2]   posterior mean of vae.encode(2*images-1)
      recon         [3, 3, 64, 64]  vae.decode(latent_mean, temb) (raw, [-1, 1] scale)
      decode_in     [3, 16, 2, 2]   standard normal latents
      decode_out    [3, 3, 64, 64]  vae.decode(decode_in, temb)
      decode_timestep [1]           temb passed to decode (timestep-conditioned layouts)
"""

import json
import pathlib

import diffusers
import torch
from diffusers import AutoencoderKLLTXVideo
from safetensors.torch import save_file

SEED = 20261214
OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "ltx_vae_tiny"
SIZE = 64
DECODE_TIMESTEP = 0.05

LAYOUTS = {
    "v0_9_0": dict(
        block_out_channels=(8, 8, 16, 16),
        decoder_block_out_channels=(8, 8, 16, 16),
        layers_per_block=(1, 1, 1, 1, 1),
        decoder_layers_per_block=(1, 1, 1, 1, 1),
        spatio_temporal_scaling=(True, True, True, False),
        decoder_spatio_temporal_scaling=(True, True, True, False),
        timestep_conditioning=False,
    ),
    "v0_9_1": dict(
        block_out_channels=(8, 8, 16, 16),
        decoder_block_out_channels=(8, 16, 32),
        layers_per_block=(1, 1, 1, 1, 1),
        decoder_layers_per_block=(1, 1, 1, 1),
        spatio_temporal_scaling=(True, True, True, False),
        decoder_spatio_temporal_scaling=(True, True, True),
        decoder_inject_noise=(True, True, True, False),
        upsample_residual=(True, True, True),
        upsample_factor=(2, 2, 2),
        timestep_conditioning=True,
    ),
    "v0_9_5": dict(
        block_out_channels=(8, 8, 16, 16, 16),
        down_block_types=("LTXVideo095DownBlock3D",) * 4,
        downsample_type=("spatial", "temporal", "spatiotemporal", "spatiotemporal"),
        layers_per_block=(1, 1, 1, 1, 1),
        spatio_temporal_scaling=(True, True, True, True),
        decoder_block_out_channels=(8, 16, 32),
        decoder_layers_per_block=(1, 1, 1, 1),
        decoder_spatio_temporal_scaling=(True, True, True),
        decoder_inject_noise=(False, False, False, False),
        upsample_residual=(True, True, True),
        upsample_factor=(2, 2, 2),
        timestep_conditioning=True,
        spatial_compression_ratio=32,
        temporal_compression_ratio=8,
    ),
}


def images(gen: torch.Generator) -> torch.Tensor:
    """Three fixed frames in [0, 1]: a smooth scene, noise, a checkerboard."""
    ys, xs = torch.meshgrid(torch.linspace(0, 1, SIZE), torch.linspace(0, 1, SIZE), indexing="ij")
    disc = (((xs - 0.6) ** 2 + (ys - 0.4) ** 2) < 0.05).float()
    smooth = torch.stack([xs, ys * (1 - disc) + disc, 0.5 * (xs + ys) * (1 - 0.5 * disc)])
    noise = torch.rand(3, SIZE, SIZE, generator=gen)
    checker = (((torch.arange(SIZE)[:, None] // 8) + (torch.arange(SIZE)[None, :] // 8)) % 2).float()
    checker = torch.stack([checker, 1 - checker, 0.25 + 0.5 * checker])
    return torch.stack([smooth, noise, checker]).clamp(0, 1)


def build(name: str, cfg: dict, gen: torch.Generator):
    torch.manual_seed(SEED + sum(map(ord, name)))
    vae = AutoencoderKLLTXVideo(latent_channels=16, patch_size=4, **cfg).eval()
    with torch.no_grad():
        for pname, p in vae.named_parameters():
            if "per_channel_scale" in pname:
                continue  # noise injection stays off (see the module docs)
            if pname.endswith("norm3.weight"):
                p.copy_(1 + 0.2 * torch.randn(p.shape, generator=gen))
            elif pname.endswith("norm3.bias") or pname.endswith(".bias"):
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
        vae.latents_mean.copy_(0.3 * torch.randn(vae.latents_mean.shape, generator=gen))
        vae.latents_std.copy_(0.5 + 1.5 * torch.rand(vae.latents_std.shape, generator=gen))
    return vae


def main():
    gen = torch.Generator().manual_seed(SEED)
    frames = images(gen)
    OUT.mkdir(parents=True, exist_ok=True)
    for name, cfg in LAYOUTS.items():
        vae = build(name, cfg, gen)
        d = OUT / name
        vae.save_pretrained(str(d), safe_serialization=True)
        b = frames.shape[0]
        temb = torch.full((b,), DECODE_TIMESTEP) if cfg["timestep_conditioning"] else None
        with torch.no_grad():
            x = (2 * frames - 1).unsqueeze(2)  # [B, 3, 1, H, W]
            mean = vae.encode(x).latent_dist.mode()
            recon = vae.decode(mean, temb).sample
            dec_in = torch.randn(mean.shape, generator=gen)
            dec_out = vae.decode(dec_in, temb).sample
        assert mean.shape[2] == 1 and recon.shape[2] == 1, (mean.shape, recon.shape)
        tensors = {
            "images": frames.contiguous(),
            "latent_mean": mean[:, :, 0].contiguous(),
            "recon": recon[:, :, 0].contiguous(),
            "decode_in": dec_in[:, :, 0].contiguous(),
            "decode_out": dec_out[:, :, 0].contiguous(),
            "decode_timestep": torch.tensor([DECODE_TIMESTEP if temb is not None else 0.0]),
        }
        save_file(tensors, str(d / "expected.safetensors"))
        n = sum(p.numel() for p in vae.parameters())
        print(f"{name}: {n} parameters, latent {tuple(mean.shape)}, "
              f"recon range [{recon.min():.3f}, {recon.max():.3f}]")
    with open(OUT / "versions.json", "w") as f:
        json.dump({"diffusers": diffusers.__version__, "torch": torch.__version__, "seed": SEED}, f, indent=1)


if __name__ == "__main__":
    main()
