#!/usr/bin/env python3
"""Writes testdata/zero123pp/: a tiny random-weight Zero123++ of the real architecture
(SD2-style UNet with linear projections and v-prediction, AutoencoderKL, CLIP text
encoder with GELU, CLIPVisionModelWithProjection, CLIP tokenizer files, two CLIP image
processors (run as transformers' Pillow `CLIPImageProcessorPil`), the Euler-ancestral scheduler, `ramping_coefficients` in model_index.json),
runs the official custom pipeline (`diffusers-support/pipeline.py` of the public
SUDO-AI-3D/zero123plus repository, passed as an argument, not copied here) on a fixed
RGBA input with every random draw recorded, and saves the intermediates skelgs checks.

Run once from the repository root (CPU, under a minute):
    pip install torch torchvision diffusers "transformers>=5" safetensors pillow
    git clone https://github.com/SUDO-AI-3D/zero123plus /tmp/zero123plus
    python3 tools/make_zero123pp_fixture.py /tmp/zero123plus/diffusers-support/pipeline.py

The reference run is in float64 on weights reloaded from the written folder (the
scheduler's step upcasts to float32 as diffusers does); tensors are stored as float32.
"""
import importlib.util
import json
import os
import shutil
import sys

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file

OUT = "testdata/zero123pp"
SEED = 3003
WIDTH, HEIGHT = 32, 48  # the 2 × 3 grid (the real one is 640 × 960)
STEPS, GUIDANCE = 3, 4.0
MAX_LEN = 8  # tokenizer model_max_length (77 in the real model)

if len(sys.argv) != 2:
    sys.exit(__doc__)
spec = importlib.util.spec_from_file_location("zero123pp_pipeline", sys.argv[1])
official = importlib.util.module_from_spec(spec)
spec.loader.exec_module(official)

from diffusers import AutoencoderKL, EulerAncestralDiscreteScheduler, UNet2DConditionModel
from transformers import (CLIPImageProcessor, CLIPImageProcessorPil, CLIPTextConfig, CLIPTextModel, CLIPTokenizer,
                          CLIPVisionConfig, CLIPVisionModelWithProjection)

torch.manual_seed(SEED)
rng = np.random.default_rng(SEED)
shutil.rmtree(OUT, ignore_errors=True)
MODEL = f"{OUT}/model"


def randomise(module, std=0.2):
    """Random weights of a visible size (default inits leave zero convs and biases)."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.1 * torch.randn_like(p))
            else:
                fan = p[0].numel() if p.dim() > 1 else 1
                p.copy_(torch.randn_like(p) * (std if p.dim() == 1 else (1.0 / fan) ** 0.5))


# ------------------------------------------------------------------ the tiny model
unet = UNet2DConditionModel(
    sample_size=8, in_channels=4, out_channels=4, layers_per_block=2,
    block_out_channels=(32, 64), down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
    up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), attention_head_dim=[2, 4],
    cross_attention_dim=32, use_linear_projection=True, norm_num_groups=8,
    upcast_attention=True)
vae = AutoencoderKL(
    in_channels=3, out_channels=3, latent_channels=4, norm_num_groups=8, layers_per_block=1,
    block_out_channels=(16, 16, 32, 32),  # factor 8, as the real VAE
    down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4)
text = CLIPTextModel(CLIPTextConfig(
    vocab_size=16, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
    num_attention_heads=2, max_position_embeddings=MAX_LEN, hidden_act="gelu",
    projection_dim=16, bos_token_id=14, eos_token_id=15, pad_token_id=0))
vision = CLIPVisionModelWithProjection(CLIPVisionConfig(
    hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
    image_size=16, patch_size=4, projection_dim=32, hidden_act="gelu"))
for m in (unet, vae, text, vision):
    randomise(m)
    m.eval()

scheduler = EulerAncestralDiscreteScheduler(
    num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
    prediction_type="v_prediction", timestep_spacing="trailing", steps_offset=1)

# The tokenizer files as the SD2 folders ship them (vocab.json, merges.txt, maps).
os.makedirs(f"{MODEL}/tokenizer", exist_ok=True)
vocab = {"!": 0, "a</w>": 1, "b</w>": 2, "c</w>": 3, "a": 4, "b": 5, "c": 6}
vocab.update({f"x{i}</w>": i for i in range(7, 14)})
vocab.update({"<|startoftext|>": 14, "<|endoftext|>": 15})
with open(f"{MODEL}/tokenizer/vocab.json", "w") as f:
    json.dump(vocab, f)
with open(f"{MODEL}/tokenizer/merges.txt", "w") as f:
    f.write("#version: 0.2\n")
special = {"bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>",
           "pad_token": "!", "unk_token": "<|endoftext|>"}
with open(f"{MODEL}/tokenizer/special_tokens_map.json", "w") as f:
    json.dump(special, f)
with open(f"{MODEL}/tokenizer/tokenizer_config.json", "w") as f:
    json.dump({**special, "model_max_length": MAX_LEN, "do_lower_case": True,
               "tokenizer_class": "CLIPTokenizer"}, f)
tokenizer = CLIPTokenizer.from_pretrained(f"{MODEL}/tokenizer")

clip_proc = CLIPImageProcessor(
    size={"shortest_edge": 16}, crop_size={"height": 16, "width": 16}, resample=3,
    image_mean=[0.48145466, 0.4578275, 0.40821073], image_std=[0.26862954, 0.26130258, 0.27577711])
vae_proc = CLIPImageProcessor(
    size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}, resample=3,
    image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5])
ramp = [round(float(x), 6) for x in rng.uniform(0.0, 1.0, MAX_LEN)]

pipe = official.Zero123PlusPipeline(
    vae=vae, text_encoder=text, tokenizer=tokenizer, unet=unet, scheduler=scheduler,
    vision_encoder=vision, feature_extractor_clip=clip_proc, feature_extractor_vae=vae_proc,
    ramping_coefficients=ramp)
pipe.save_pretrained(MODEL, safe_serialization=True)
# The tokenizer as shipped (save_pretrained may rewrite it in the fast format).
shutil.rmtree(f"{MODEL}/tokenizer")
os.makedirs(f"{MODEL}/tokenizer")
for name, content in [("vocab.json", json.dumps(vocab)), ("merges.txt", "#version: 0.2\n"),
                      ("special_tokens_map.json", json.dumps(special)),
                      ("tokenizer_config.json", json.dumps({**special, "model_max_length": MAX_LEN,
                                                            "do_lower_case": True,
                                                            "tokenizer_class": "CLIPTokenizer"}))]:
    with open(f"{MODEL}/tokenizer/{name}", "w") as f:
        f.write(content)

# ------------------------------------------------------------------ the reference run
ref = official.Zero123PlusPipeline.from_pretrained(MODEL, torch_dtype=torch.float64)
ref.scheduler = EulerAncestralDiscreteScheduler.from_config(ref.scheduler.config)
# The Pillow processors (transformers 5 defaults to a torchvision resize; the pipeline was
# released with, and its users ran, the Pillow one).
for name in ["feature_extractor_vae", "feature_extractor_clip"]:
    setattr(ref, name, CLIPImageProcessorPil.from_pretrained(f"{MODEL}/{name}"))
for name in ["unet", "vae", "text_encoder", "vision_encoder"]:
    built = {"unet": unet, "vae": vae, "text_encoder": text, "vision_encoder": vision}[name]
    got = getattr(ref, name).state_dict()
    for k, v in built.state_dict().items():
        assert torch.equal(got[k].float(), v.float()), (name, k)

saved = {}
draws = []
noise_gen = torch.Generator().manual_seed(SEED)
real_randn, real_randn_like = torch.randn, torch.randn_like


def recorded(shape, dtype):
    x = real_randn(tuple(shape), generator=noise_gen, dtype=torch.float32)
    saved[f"noise.{len(draws)}"] = x.clone()
    draws.append(list(x.shape))
    return x.to(dtype or torch.float64)


torch.randn = lambda *size, generator=None, dtype=None, device=None, layout=None, **kw: recorded(
    size[0] if len(size) == 1 and not isinstance(size[0], int) else size, dtype)
torch.randn_like = lambda x, **kw: recorded(x.shape, x.dtype)

# Hooks: the condition latents, embeddings, the UNet's inputs and output at the first
# step, one block's reference hidden states, every step's latents.
orig_encode = ref.encode_condition_image
cond_lats = []
ref.encode_condition_image = lambda image: cond_lats.append(orig_encode(image)) or cond_lats[-1]
orig_prompt = ref.encode_prompt
prompts = []
ref.encode_prompt = lambda *a, **k: prompts.append(orig_prompt(*a, **k)) or prompts[-1]
orig_vision = ref.vision_encoder.forward
visions = []
ref.vision_encoder.forward = lambda *a, **k: visions.append(orig_vision(*a, **k)) or visions[-1]

REF_BLOCKS = ["down_blocks.0.attentions.0.transformer_blocks.0.attn1.processor",
              "mid_block.attentions.0.transformer_blocks.0.attn1.processor"]
orig_proc_call = official.ReferenceOnlyAttnProc.__call__


def proc_call(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None,
              mode="w", ref_dict=None, is_cfg_guidance=False):
    out = orig_proc_call(self, attn, hidden_states, encoder_hidden_states, attention_mask,
                         mode, ref_dict, is_cfg_guidance)
    if self.enabled and mode == "w" and self.name in REF_BLOCKS:
        key = f"step0.reference.{self.name.removesuffix('.processor')}"
        if key not in saved:
            saved[key] = ref_dict[self.name].clone()
    return out


official.ReferenceOnlyAttnProc.__call__ = proc_call
ref.prepare()
orig_unet_forward = ref.unet.forward
unet_calls = []


def unet_forward(sample, timestep, encoder_hidden_states, *a, **k):
    out = orig_unet_forward(sample, timestep, encoder_hidden_states, *a, **k)
    if not unet_calls:
        saved["step0.sample"] = sample.clone()
        saved["step0.encoder_hidden_states"] = encoder_hidden_states.clone()
        saved["step0.model_output"] = out[0].clone()
    unet_calls.append(float(timestep))
    return out


ref.unet.forward = unet_forward
orig_step = ref.scheduler.step
steps = []


def step(*a, **k):
    out = orig_step(*a, **k)
    saved[f"latents.{len(steps)}"] = out[0].clone()
    steps.append(1)
    return out


ref.scheduler.step = step

rgba = np.zeros((20, 24, 4), dtype=np.uint8)  # not square: the processors resize and crop
yy, xx = np.mgrid[0:20, 0:24]
rgba[..., 0] = (xx * 10).clip(0, 255)
rgba[..., 1] = (yy * 12).clip(0, 255)
rgba[..., 2] = rng.integers(0, 256, (20, 24))
rgba[..., 3] = np.where((xx - 12) ** 2 + (yy - 10) ** 2 < 64, 255, 0)
rgba[9, 3, 3] = 128  # one soft alpha pixel
Image.fromarray(rgba, "RGBA").save(f"{OUT}/input.png")
saved["input_rgba"] = torch.from_numpy(rgba.astype(np.float32))
image = Image.open(f"{OUT}/input.png")

with torch.no_grad():
    rgb = official.to_rgb_image(image)
    saved["pixels.vae"] = ref.feature_extractor_vae(images=rgb, return_tensors="pt").pixel_values
    saved["pixels.clip"] = ref.feature_extractor_clip(images=rgb, return_tensors="pt").pixel_values
    grid = ref(image, num_inference_steps=STEPS, guidance_scale=GUIDANCE, width=WIDTH,
               height=HEIGHT, output_type="pt").images

saved["cond_lat"] = cond_lats[0]
saved["negative_lat"] = cond_lats[1]
saved["image_embeds"] = visions[0].image_embeds
saved["text_embeds"] = prompts[0][0] if isinstance(prompts[0], tuple) else prompts[0]
saved["grid"] = grid
saved["timesteps"] = ref.scheduler.timesteps.clone()
saved["sigmas"] = ref.scheduler.sigmas.clone()
# The other spacings' schedules (the scheduler alone).
for spacing in ["linspace", "leading", "trailing"]:
    s = EulerAncestralDiscreteScheduler.from_config(ref.scheduler.config, timestep_spacing=spacing)
    s.set_timesteps(7)
    saved[f"schedule.{spacing}.timesteps"] = s.timesteps.clone()
    saved[f"schedule.{spacing}.sigmas"] = s.sigmas.clone()
    saved[f"schedule.{spacing}.init_noise_sigma"] = torch.tensor([float(s.init_noise_sigma)])
ids = tokenizer("", padding="max_length", max_length=MAX_LEN, truncation=True).input_ids
saved["token_ids"] = torch.tensor(ids, dtype=torch.float32)

save_file({k: v.detach().to(torch.float32).contiguous() for k, v in saved.items()},
          f"{OUT}/expected.safetensors")
with open(f"{OUT}/case.json", "w") as f:
    json.dump({"input": "input.png", "steps": STEPS, "guidance": GUIDANCE, "width": WIDTH,
               "height": HEIGHT, "noise_draws": draws, "timesteps": unet_calls,
               "reference_blocks": [b.removesuffix(".processor") for b in REF_BLOCKS],
               "versions": {"torch": torch.__version__,
                            "diffusers": __import__("diffusers").__version__,
                            "transformers": __import__("transformers").__version__}},
              f, indent=1)
print("noise draws", draws)
print("unet timesteps", unet_calls)
print("grid", tuple(grid.shape), float(grid.mean()))
