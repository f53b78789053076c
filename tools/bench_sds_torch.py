#!/usr/bin/env python3
"""Times one SDS step of zero123-xl's shapes in PyTorch/diffusers on the CPU, the step
`skelgs bench sds` times in ours, with random weights (no download):

- the VAE encoder's forward to the latent mean of a 256² image (2x - 1), scaled;
- the noisy latent at t = 500 and the UNet on the batch [cond, uncond] (8 input
  channels: the noisy latent with the input view's latent, or with zeros; the
  conditioning one token of 768, zeros for uncond), no gradient;
- classifier-free guidance (scale 5) and the SDS gradient w (eps_cfg - noise), sent
  back through the encoder to the image (input gradient only: the weights are frozen).

Shapes: UNet [320, 640, 1280, 1280], three cross-attention levels, 2 layers, 8 heads,
cross dim 768, latent 32²; VAE [128, 256, 512, 512], 2 layers. Single process, the
thread count of ours (--threads, default 2).

    pip install torch diffusers
    python3 tools/bench_sds_torch.py --threads 2 --iters 3
    RAYON_NUM_THREADS=2 target/release/skelgs bench sds --iters 3
"""

import argparse
import resource
import time

import torch
from diffusers import AutoencoderKL, UNet2DConditionModel


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=3, help="timed steps after one warm-up")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    t0 = time.perf_counter()
    unet = UNet2DConditionModel(
        sample_size=32,
        in_channels=8,
        out_channels=4,
        block_out_channels=(320, 640, 1280, 1280),
        down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
        up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
        layers_per_block=2,
        attention_head_dim=8,
        cross_attention_dim=768,
    ).eval()
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        block_out_channels=(128, 256, 512, 512),
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        layers_per_block=2,
        latent_channels=4,
        norm_num_groups=32,
        sample_size=256,
    ).eval()
    for p in list(unet.parameters()) + list(vae.parameters()):
        p.requires_grad_(False)
    load_s = time.perf_counter() - t0

    # ᾱ of SD's scaled-linear schedule.
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, 1000, dtype=torch.float64) ** 2
    alphas_cumprod = torch.cumprod(1 - betas, 0)
    t, guidance = 500, 5.0
    ab = alphas_cumprod[t].item()

    image = torch.rand(1, 3, 256, 256)
    with torch.no_grad():
        cond_latent = vae.encode(image * 2 - 1).latent_dist.mean
    ehs = torch.randn(1, 1, 768)
    noise = torch.randn(1, 4, 32, 32)

    def step():
        x = image.clone().requires_grad_(True)
        t_enc = time.perf_counter()
        latent = vae.encode(x * 2 - 1).latent_dist.mean * 0.18215
        enc_s = time.perf_counter() - t_enc
        t_unet = time.perf_counter()
        with torch.no_grad():
            noisy = ab**0.5 * latent.detach() + (1 - ab) ** 0.5 * noise
            sample = torch.cat(
                [
                    torch.cat([noisy, cond_latent], 1),
                    torch.cat([noisy, torch.zeros_like(cond_latent)], 1),
                ]
            )
            context = torch.cat([ehs, torch.zeros_like(ehs)])
            eps = unet(sample, t, encoder_hidden_states=context).sample
            eps_cond, eps_uncond = eps[:1], eps[1:]
            eps_cfg = eps_uncond + guidance * (eps_cond - eps_uncond)
            grad = (1 - ab) * (eps_cfg - noise)
        unet_s = time.perf_counter() - t_unet
        t_bwd = time.perf_counter()
        latent.backward(grad)
        bwd_s = time.perf_counter() - t_bwd
        assert torch.isfinite(x.grad).all()
        return enc_s, unet_s, bwd_s

    times = []
    for i in range(args.iters + 1):
        t_step = time.perf_counter()
        parts = step()
        dt = time.perf_counter() - t_step
        if i > 0:
            times.append((dt, parts))
    # The median step, and the minima (the figures least disturbed by other work on
    # the machine), as `skelgs bench sds` reports them.
    steps = sorted(dt for dt, _ in times)
    enc_s, unet_s, bwd_s = (min(p[i] for _, p in times) for i in range(3))
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9
    print(
        f"PyTorch {torch.__version__} (diffusers), zero123-xl shapes, random weights, "
        f"{torch.get_num_threads()} threads"
    )
    print(f"  load                          {load_s:8.2f} s")
    print(f"  SDS step, median of {len(steps)}        {steps[len(steps) // 2]:8.2f} s")
    print(f"  SDS step, min of {len(steps)}           {steps[0]:8.2f} s")
    print(f"    UNet, batch [cond, uncond]  {unet_s:8.2f} s")
    print(f"    VAE encoder forward         {enc_s:8.2f} s")
    print(f"    encoder backward            {bwd_s:8.2f} s")
    print(f"peak memory (resident)          {peak_gb:8.2f} GB")


if __name__ == "__main__":
    main()
