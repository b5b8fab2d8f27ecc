"""Writes tests/fixtures/small.pth and small.json: a tiny mmcv-style checkpoint saved with
torch.save (the zip format), and the values it holds, for `convert::pth` tests.

    pip install torch
    python3 tools/make_pth_fixture.py

The checkpoint is {"meta": {...}, "state_dict": OrderedDict} with `module.` prefixes, f32,
f16 and bf16 tensors, a transposed view and a slice of a larger storage (strides and a
storage offset), two tensors sharing one storage, a 0-d scalar, and an int64
num_batches_tracked; meta holds strings, numbers, None, booleans, lists and tuples.
"""
import collections
import json
import pathlib

import torch

g = torch.Generator().manual_seed(0)
big = torch.randn(6, 5, generator=g)
sd = collections.OrderedDict()
sd["module.a.weight"] = torch.randn(3, 4, generator=g)
sd["module.a.bias"] = torch.randn(4, generator=g).half()
sd["module.b.weight"] = torch.randn(2, 3, generator=g).bfloat16()
sd["module.view.t"] = big.t()              # strides (1, 5)
sd["module.view.slice"] = big[2:4, 1:4]    # offset 11, strides (5, 1)
sd["module.view.same"] = big               # shares the storage above
sd["module.tau"] = torch.tensor(0.07)
sd["module.bn.num_batches_tracked"] = torch.tensor(12)
meta = {"mmseg_version": "0.x", "epoch": 3, "lr": 1e-5, "none": None, "flag": True,
        "classes": ("notraversable", "traversable"), "palette": [[0, 0, 0], [255, 0, 0]]}
here = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures"
torch.save({"meta": meta, "state_dict": sd}, here / "small.pth")
values = {k[len("module."):]: {"shape": list(v.shape), "values": v.float().flatten().tolist()}
          for k, v in sd.items() if not k.endswith("num_batches_tracked")}
(here / "small.json").write_text(json.dumps({"source": f"torch {torch.__version__}", "tensors": values}) + "\n")
print("wrote", here / "small.pth")
