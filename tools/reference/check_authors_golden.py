"""Checks this reference against the tensors recorded from the authors' own forward pass
(`../shared/golden`, see its README): regenerates their random-weight checkpoint with
their `make_weights.py` in a temporary folder, loads it with strict key matching (so every
module and parameter name here is a tqt state_dict key), runs their two 512x512 PNGs and
compares every mapped tensor.

    python3 tools/reference/check_authors_golden.py [GOLDEN_DIR]

Needs torch and numpy; writes about 865 MB to a temporary folder and removes it.
"""
import os
import subprocess
import sys
import tempfile

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from tqt_ref.config import REAL  # noqa: E402
from tqt_ref.io import load_state_dict, preprocess, read_png, read_safetensors  # noqa: E402
from tqt_ref.model import TqtEvaClip  # noqa: E402


def golden_to_dump():
    """golden name -> (dump name, how the dump is cut to the golden's layout)."""
    m = {
        "input.rgb@r32": ("input.rgb", "rows32"), "input.sne@r32": ("input.normal", "rows32"),
        "sag.joint_probs": ("sag.joint", None), "text.anchor_sag": ("sag.anchor", None),
        "text.anchor_after_cd": ("text.refined", None),
        "score.img": ("score.rgb", None), "score.sne": ("score.sne", None),
        "pd.mask_features@c16": ("pixel.mask_features", "c16"),
        "seg.logits_128": ("seg.logits128", None), "seg.logits_out": ("seg.prob", None),
    }
    for b in ("rgb", "sne"):
        m[f"{b}.cls"] = (f"{b}.cls", None)
        m[f"{b}.patch_emb@c16"] = (f"{b}.tokens", "tokens16")
        m[f"{b}.block7@c16"] = (f"{b}.block7", "tokens16")
    for g, d in (("l0", "p1"), ("l1", "p2"), ("l3", "p4")):
        m[f"rgb.pyr.{g}@c16"] = (f"rgb.{d}", "c16")
    for g, d in (("l1", "p2"), ("l3", "p4")):
        m[f"sne.pyr.{g}@c16"] = (f"sne.{d}", "c16")
    for a in ("weather", "light", "road"):
        m[f"sag.{a}.probs"] = (f"sag.{a}", None)
    for i in (1, 2, 3):
        lv = i + 1  # the recording counts the OT levels from 1 at p2
        m[f"ot.l{i}.img.nu"] = (f"ot.l{lv}.nu", None)
        m[f"ot.l{i}.sne.nu"] = (f"ot.l{lv}.nu", None)
        m[f"ot.l{i}.img.pi_norm"] = (f"ot.l{lv}.plan_rgb", None)
        m[f"ot.l{i}.sne.pi_norm"] = (f"ot.l{lv}.plan_sne", None)
        m[f"ot.l{i}.fused@c16"] = (f"ot.l{lv}.fused", "c16")
    for i in range(3):
        m[f"pd.memory.l{i}@c16"] = (f"pixel.memory.{i}", "c16")
    for i in range(10):
        m[f"dec.layer{i}.cls"] = (f"dec.{i}.class", None)
        m[f"dec.layer{i}.mask"] = (f"dec.{i}.mask", None)
    return m


def cut(t, how, grid):
    if how == "rows32":
        return t[:, :32]
    if how == "c16":
        return t[:16]
    if how == "tokens16":
        return t.T[:16].reshape(16, grid, grid)
    return t


def main(golden_dir):
    golden = read_safetensors(os.path.join(golden_dir, "golden.safetensors"))
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = os.path.join(tmp, "weights.safetensors")
        subprocess.run([sys.executable, os.path.join(golden_dir, "make_weights.py"), ckpt], check=True)
        sd = load_state_dict(ckpt)
    model = TqtEvaClip(REAL).eval()
    model.load_state_dict(sd, strict=True)  # every tqt key, and no other
    del sd
    rgb = read_png(os.path.join(golden_dir, "rgb.png"))
    normal = read_png(os.path.join(golden_dir, "normal.png"))
    x, n = preprocess(rgb, normal, REAL)
    dumps = model(x, n)
    worst, rows = (0.0, ""), []
    for g, (d, how) in golden_to_dump().items():
        want = golden[g].reshape(golden[g].shape[1:]) if golden[g].shape[0] == 1 else golden[g]
        got = cut(dumps[d], how, REAL.grid).reshape(want.shape)
        rel = ((got - want).norm() / want.norm().clamp(min=1e-30)).item()
        mx = (got - want).abs().max().item()
        rows.append(f"{g:28s} {d:22s} rel-L2 {rel:.2e}  max-abs {mx:.2e}")
        worst = max(worst, (rel, g))
    print("\n".join(rows))
    print(f"worst rel-L2: {worst[0]:.2e} ({worst[1]})")
    return 0 if worst[0] < 1e-4 else 1


if __name__ == "__main__":
    here = os.path.dirname(os.path.abspath(__file__))
    default = os.path.join(here, "..", "..", "..", "shared", "golden")
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else default))
