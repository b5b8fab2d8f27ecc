"""The authors' inference path (tools/reference) timed on a GPU with PyTorch, the
baseline of the paper's FPS figures: eager FP16 and `torch.compile` FP16 (autocast), one
512x512 frame at batch 1, random weights. Called by tools/device-check.sh where torch is
importable; CI never runs it.

    python3 tools/reference/bench_torch.py [--iters 20] [--device cuda]

Prints one line per mode: `torch eager fp16: 12.3 FPS (81.3 ms)`; a mode that fails
prints why and the others still run. The network's input preprocessing and D2NT are not
included (the engine's FPS includes them; they are under 0.1% of its frame).
"""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torch  # noqa: E402

from tqt_ref.config import REAL  # noqa: E402
from tqt_ref.model import TqtEvaClip  # noqa: E402


def seconds_per_frame(fn, x, n, iters, sync):
    for _ in range(3):  # warm-up, and compilation for torch.compile
        fn(x, n)
    sync()
    t = time.perf_counter()
    for _ in range(iters):
        fn(x, n)
    sync()
    return (time.perf_counter() - t) / iters


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--device", default="cuda")
    a = ap.parse_args()
    dev = torch.device(a.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        print("torch: skipped, CUDA is not available to torch here")
        return 0
    torch.manual_seed(0)
    torch.set_default_device(dev)  # the reference makes a few tensors of its own
    model = TqtEvaClip(REAL).eval()
    with torch.no_grad():
        for b in model.buffers():  # cached prototypes and embeddings: not all zero
            b.copy_(torch.randn_like(b))
    s = REAL.image_size
    x, n = torch.randn(3, s, s), torch.rand(3, s, s)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else a.device

    def run(m):
        def f(x, n):
            with torch.no_grad(), torch.autocast(dev.type, dtype=torch.float16):
                return m(x, n)
        return f

    modes = [("eager", lambda: run(model)), ("torch.compile", lambda: run(torch.compile(model)))]
    for mode, make in modes:
        try:
            spf = seconds_per_frame(make(), x, n, a.iters, sync)
            print(f"torch {mode} fp16 on {name}: {1.0 / spf:.2f} FPS ({spf * 1e3:.1f} ms)")
        except Exception as e:  # report and go on: one failing mode must not hide the other
            print(f"torch {mode} fp16: failed: {type(e).__name__}: {str(e).splitlines()[0][:200]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
