"""Writes tests/fixtures/bicubic_torch.json: PyTorch's F.interpolate(bicubic,
align_corners=False) of a small position-embedding grid, the target of
`convert::pos_embed` tests (the converter resizes EVA02's 14x14 table that way, as
`resize_eva_pos_embed` in the tqt code does).

    pip install torch
    python3 tools/make_bicubic_fixture.py

Deterministic (seed 0): a 5x5 grid of 3-d vectors resized up to 8x8 and down to 3x3.
"""
import json
import pathlib

import torch
import torch.nn.functional as F

g = torch.Generator().manual_seed(0)
src = torch.randn(1, 3, 5, 5, generator=g)
out = {"source": f"torch {torch.__version__} F.interpolate(bicubic, align_corners=False)",
       "grid": 5, "dim": 3,
       # tokens [grid * grid, dim], row-major over the grid
       "tokens": src[0].permute(1, 2, 0).reshape(-1).tolist()}
for size in (8, 3):
    r = F.interpolate(src, size=(size, size), mode="bicubic", align_corners=False)
    out[f"resized_{size}"] = r[0].permute(1, 2, 0).reshape(-1).tolist()
path = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "bicubic_torch.json"
path.write_text(json.dumps(out) + "\n")
print(f"wrote {path}")
