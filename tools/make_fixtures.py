"""Writes the tiny-config conformance fixtures under tests/fixtures/tiny/:

- `tqt_tiny.pth`: seeded random weights for the tiny config in tqt's key layout, as an
  mmcv-style checkpoint (a dict with `state_dict` and `meta`), float32. Besides the keys
  the inference path reads it carries a few training-only ones (`text_encoder.*`,
  `contexts_*`, `reg_E0.*`), which the converter must report as ignored, and EVA02's
  pretraining-style 14x14 `pos_embed`, which it must resize bicubically;
- `tqt_tiny.safetensors`: the same state dict as float16 tensors (every learned value
  is float16-exact, so both files convert to the same engine weights; the RoPE tables
  stay float32, verbatim);
- `rgb.png` (8-bit) and `normal.png` (16-bit, (n + 1) / 2 x 65535), 128x128, the config's
  input size, so preprocessing runs without resizing;
- `golden.safetensors`: every DESIGN.md §2 dump of the PyTorch reference
  (tools/reference/) on those inputs, float32, with the attention-mask margins (the
  smallest |mask logit| each decoder layer thresholds) in the metadata.

    pip install torch numpy
    python3 tools/make_fixtures.py [--seed 7]

Deterministic for a seed (torch's CPU generator). Rerun it after changing the reference,
then run `cargo test --release conformance`.
"""
import argparse
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "reference"))
from tqt_ref.config import TINY  # noqa: E402
from tqt_ref.io import preprocess, read_png, write_png, write_safetensors  # noqa: E402
from tqt_ref.model import TqtEvaClip  # noqa: E402

OUT = os.path.join(HERE, "..", "tests", "fixtures", "tiny")
POS_GRID = 14  # EVA02's pretraining table; the reference and the converter resize it


def deform_offsets_bias(heads, levels, points):
    """mmcv's MultiScaleDeformableAttention init: head h points along angle 2 pi h / heads,
    scaled so the larger coordinate is 1, times (point + 1)."""
    th = torch.arange(heads, dtype=torch.float32) * (2 * math.pi / heads)
    g = torch.stack([th.cos(), th.sin()], -1)
    g = g / g.abs().max(-1, keepdim=True).values
    g = g[:, None, None, :].repeat(1, levels, points, 1)
    g = g * torch.arange(1, points + 1, dtype=torch.float32)[None, None, :, None]
    return g.flatten()


def draw(name, t, gen):
    """A sensible random value for the state-dict entry `name` of shape like `t`."""
    n = lambda std: std * torch.randn(t.shape, generator=gen)
    leaf = name.rsplit(".", 1)[-1]
    if t.dtype == torch.int64:
        return torch.zeros_like(t)
    if "rope.freqs" in name:
        return t.clone()  # fixed tables
    if name == "tau":
        # As soft as a trained model's attribute distributions: CLIP's cosines between an
        # image and its prompts differ by a few hundredths, which tau 0.07 turns into logits
        # apart by under 1; random 24-d embeddings' cosines differ by tenths, so 0.5 keeps
        # the same softness (tau 0.07 here makes them near one-hot and 14x as sensitive to
        # the CLS embedding's f16 rounding: see the README's conformance section).
        return torch.tensor(0.5)
    if name == "ot_score_prior_temperature":
        return torch.tensor(0.1)
    if name in ("gamma", "gamma_sne"):
        return n(1.0).clamp(-2, 2)
    if leaf == "running_var":
        return 1 + 0.1 * torch.rand(t.shape, generator=gen)
    if leaf == "running_mean":
        return n(0.1)
    if name.startswith("cached_") or name.endswith(("embed.weight", "encoding.weight")):
        return n(1.0)
    if name.endswith("sampling_offsets.bias"):
        c = TINY
        return deform_offsets_bias(c.dec_heads, 3, c.points) + n(0.25)
    if t.dim() == 1 and leaf == "weight":  # LayerNorm, GroupNorm, BatchNorm scales
        return 1 + n(0.1)
    if t.dim() == 1:  # biases, q_bias, v_bias
        return n(0.02)
    if name.endswith(("cls_token", "pos_embed")):
        return n(0.02)
    # Linear [out, in], Conv2d [out, in, k, k]; ConvTranspose2d is [in, out, k, k].
    fan_in = t.shape[0] if name.startswith("patch_expand") else t[0].numel()
    return n(1 / math.sqrt(fan_in))


def weights(model, gen):
    sd = {}
    for k, v in model.state_dict().items():
        x = draw(k, v, gen)
        # Learned values f16-exact, so FP16 weights lose nothing; RoPE tables verbatim.
        sd[k] = x.half().float() if x.is_floating_point() and "rope.freqs" not in k else x
    return sd


def training_only(gen):
    """Keys a trained tqt checkpoint holds that inference never reads."""
    e = TINY.embed_dim
    shapes = {
        "text_encoder.positional_embedding": (13, e),
        "text_encoder.token_embedding.weight": (40, e),
        "contexts_traversable": (1, 4, e),
        "contexts_notraversable": (1, 4, e),
        "reg_E0.patch_embed.proj.weight": (8, 3, 4, 4),
    }
    return {k: (0.02 * torch.randn(s, generator=gen)).half().float() for k, s in shapes.items()}


def inputs(gen, s):
    """A smooth RGB scene with noise, and unit normals from a smooth height field."""
    yy, xx = torch.meshgrid(torch.linspace(0, 1, s), torch.linspace(0, 1, s), indexing="ij")
    phase = 6 * torch.rand(3, generator=gen)
    rgb = torch.stack([128 + 90 * torch.sin(4 * xx + 3 * yy + p) for p in phase], -1)
    rgb = (rgb + 20 * torch.randn(rgb.shape, generator=gen)).round().clamp(0, 255).to(torch.uint8)
    hgt = F.interpolate(torch.randn(1, 1, 9, 9, generator=gen), size=(s, s), mode="bicubic", align_corners=False)[0, 0]
    gy, gx = torch.gradient(hgt * 8)
    nrm = F.normalize(torch.stack([-gx, -gy, torch.ones_like(gx)], -1), dim=-1)
    png = ((nrm + 1) / 2 * 65535).round().clamp(0, 65535).numpy().astype(np.uint16)
    return rgb.numpy(), png


def margins(c, dumps):
    """Smallest |mask logit| each decoder layer thresholds at sigmoid 0.5 (prediction i
    resized to the level layer i reads), as the authors' margins.json records."""
    g = c.grid
    sizes = [(g // 2, g // 2), (g, g), (2 * g, 2 * g)]
    out = {}
    for i in range(c.decoder_layers):
        m = F.interpolate(dumps[f"dec.{i}.mask"][None], size=sizes[i % 3], mode="bilinear", align_corners=False)
        out[f"dec.{i}.attn_mask_logit_min_abs"] = m.abs().min().item()
    p = dumps["seg.prob"]
    out["seg.argmax_margin_min"] = (p[1] - p[0]).abs().min().item()
    out["seg.frac_class1"] = (p[1] > p[0]).float().mean().item()
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    gen = torch.Generator().manual_seed(args.seed)
    c = TINY
    model = TqtEvaClip(c, pos_grid=POS_GRID).eval()
    sd = weights(model, gen)
    model.load_state_dict(sd, strict=True)
    rgb, normal = inputs(gen, c.image_size)
    os.makedirs(OUT, exist_ok=True)
    write_png(os.path.join(OUT, "rgb.png"), rgb)
    write_png(os.path.join(OUT, "normal.png"), normal)
    # Read back what was written, so the golden run sees exactly the files.
    x, n = preprocess(read_png(os.path.join(OUT, "rgb.png")), read_png(os.path.join(OUT, "normal.png")), c)
    dumps = model(x, n)
    full = {**sd, **training_only(gen)}
    meta = {"mmseg_version": "0.x (tqt)", "config": "tiny OT-Drive fixture, tools/make_fixtures.py",
            "CLASSES": list(c.class_names), "seed": args.seed}
    torch.save({"state_dict": full, "meta": meta}, os.path.join(OUT, "tqt_tiny.pth"))
    f16_exact = lambda v: v.is_floating_point() and torch.equal(v.half().float(), v)
    write_safetensors(os.path.join(OUT, "tqt_tiny.safetensors"),
                      {k: v.half() if f16_exact(v) else v for k, v in full.items()})
    m = margins(c, dumps)
    write_safetensors(os.path.join(OUT, "golden.safetensors"),
                      {k: v.float().contiguous() for k, v in sorted(dumps.items())},
                      {"source": f"tools/reference (torch {torch.__version__}), seed {args.seed}",
                       "margins": json.dumps(m)})
    print(json.dumps(m, indent=1))
    for f in sorted(os.listdir(OUT)):
        print(f"{f:24s} {os.path.getsize(os.path.join(OUT, f)):>9d} bytes")


if __name__ == "__main__":
    main()
