"""Writes tests/fixtures/deform_attn_torch.json: multi-scale deformable attention computed
with PyTorch's `F.grid_sample(bilinear, padding_mode='zeros', align_corners=False)`, the
formulation of mmcv's `multi_scale_deformable_attn_pytorch`. The target of
`ops::deform_attn` tests `matches_torch_grid_sample_fixture`.

    pip install torch numpy
    python3 tools/make_deform_attn_fixture.py

Deterministic (seed 0). Three non-square levels, 2 heads of 8, 4 points; offsets are
large enough that many sampling points fall outside their map (zero padding).
"""
import json
import pathlib

import numpy as np
import torch
import torch.nn.functional as F

g = torch.Generator().manual_seed(0)
levels = [(6, 9), (4, 5), (3, 2)]  # (H, W), in value order
heads, dim, points = 2, 8, 4
nq = 7
nv = sum(h * w for h, w in levels)
value = torch.randn(nv, heads * dim, generator=g)
offsets = torch.randn(nq, heads, len(levels), points, 2, generator=g) * 1.2
logits = torch.randn(nq, heads, len(levels) * points, generator=g)
refs = torch.rand(nq, 2, generator=g)

# softmax jointly over levels x points, per head
weights = logits.softmax(-1).view(nq, heads, len(levels), points)
out = torch.zeros(nq, heads, dim)
start = 0
for l, (h, w) in enumerate(levels):
    v = value[start:start + h * w].view(h, w, heads, dim).permute(2, 3, 0, 1)  # heads, dim, H, W
    start += h * w
    norm = torch.tensor([w, h], dtype=torch.float32)
    loc = refs[:, None, None, :] + offsets[:, :, l] / norm  # nq, heads, points, 2
    grid = (2 * loc - 1).permute(1, 0, 2, 3)  # heads, nq, points, 2
    s = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    # s: heads, dim, nq, points
    out += (s * weights[:, :, l].permute(1, 0, 2)[:, None]).sum(-1).permute(2, 0, 1)

outside = 0
for l, (h, w) in enumerate(levels):
    loc = refs[:, None, None, :] + offsets[:, :, l] / torch.tensor([w, h], dtype=torch.float32)
    px = loc[..., 0] * w - 0.5
    py = loc[..., 1] * h - 0.5
    outside += int(((px < 0) | (py < 0) | (px > w - 1) | (py > h - 1)).sum())

fixture = {
    "source": f"torch {torch.__version__} F.grid_sample(bilinear, zeros, align_corners=False)",
    "levels": levels,
    "heads": heads,
    "points": points,
    "points_partly_outside": outside,
    "value": value.flatten().tolist(),
    "offsets": offsets.flatten().tolist(),
    "logits": logits.flatten().tolist(),
    "refs": refs.flatten().tolist(),
    "out": out.flatten().tolist(),
}
path = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "deform_attn_torch.json"
path.write_text(json.dumps(fixture) + "\n")
print(f"wrote {path}: {outside} of {nq * heads * len(levels) * points} points partly outside")
