"""Writes tests/fixtures/sinkhorn_pot.json: POT's log-domain Sinkhorn plan for a small
cosine-cost problem, the target of `converges_to_pots_sinkhorn_log_without_cap_and_1e8_terms`.

    pip install pot numpy
    python3 tools/make_sinkhorn_fixture.py

Deterministic (seed 0). The costs are 1 - cos between random 16-d features and two
anchors, as OT-Drive's; mu is uniform and nu a soft-union-like prior.
"""
import json
import pathlib

import numpy as np
import ot

rng = np.random.default_rng(0)
n, m, dim, eps = 64, 2, 16, 0.05
x = rng.standard_normal((n, dim))
t = rng.standard_normal((m, dim))
x /= np.linalg.norm(x, axis=1, keepdims=True)
t /= np.linalg.norm(t, axis=1, keepdims=True)
cost = (1.0 - x @ t.T).astype(np.float32).astype(np.float64)
mu = np.full(n, 1.0 / n)
nu = np.array([0.3, 0.7])
plan = ot.sinkhorn(mu, nu, cost, eps, method="sinkhorn_log", numItermax=100000, stopThr=1e-12)

out = {
    "source": f"ot.sinkhorn(method='sinkhorn_log', reg={eps}, stopThr=1e-12), POT {ot.__version__}",
    "n": n,
    "m": m,
    "eps": eps,
    "cost": [float(c) for c in cost.ravel()],
    "nu": [float(v) for v in nu],
    "plan": [float(p) for p in plan.ravel()],
}
path = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "sinkhorn_pot.json"
path.write_text(json.dumps(out, indent=1) + "\n")
print(f"wrote {path}")
