"""The OT-Drive inference path of tqt's `models/segmentors/tqt_eva_clip.py` (final ORFD
configuration, eval mode, after `switch_to_deploy()`), as one module whose state_dict
keys are a tqt checkpoint's.

`forward(rgb, normal)` takes the preprocessed inputs [3, S, S] and returns a dict of
every DESIGN.md §2 dump, in the engine's layouts (maps [C, H, W], tokens [N, C]).
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from .context import ContextDecoder
from .eva import EVAVisionTransformer
from .head import TqtHead


def sinkhorn(cost, nu, eps, max_iter, thresh):
    """tqt's `SinkhornDistance` in the scaling form: u = v = 0, K = exp(-C/eps),
    u = mu/(K v + 1e-8), v = nu/(K^T u + 1e-8), stop when sum|u - u_prev| < thresh; the plan
    u K v row-normalised with + 1e-8. cost [N, M], nu [M] -> plan [N, M]."""
    n = cost.shape[0]
    mu = torch.full((n,), 1.0 / n)
    u, v = torch.zeros(n), torch.zeros_like(nu)
    k = torch.exp(-cost / eps)
    for _ in range(max_iter):
        prev = u
        u = mu / (k @ v + 1e-8)
        v = nu / (k.T @ u + 1e-8)
        if (u - prev).abs().sum().item() < thresh:
            break
    pi = u[:, None] * k * v[None, :]
    return pi / (pi.sum(-1, keepdim=True) + 1e-8)


def soft_union_nu(s_rgb, s_sne, t):
    """The shared target masses: softmax per branch at temperature t, element-wise max,
    log (clamped at 1e-8), then tqt's 'prob' prior: softmax(l / t) summed over pixels,
    normalised (+ 1e-8), + 1e-6, normalised again. Scores [K, H, W] -> nu [K]."""
    p = torch.max(F.softmax(s_rgb / t, 0), F.softmax(s_sne / t, 0))
    l = torch.log(p.clamp(min=1e-8))
    mass = F.softmax(l / t, 0).flatten(1).sum(-1)
    nu = mass / (mass.sum() + 1e-8) + 1e-6
    return nu / nu.sum()


class TqtEvaClip(nn.Module):
    def __init__(self, c, pos_grid=None):
        super().__init__()
        self.c = c
        w, e = c.width, c.embed_dim
        self.backbone = EVAVisionTransformer(c, pos_grid)
        self.sne_backbone = EVAVisionTransformer(c, pos_grid)
        # patch_fpn: ConvTranspose 2x2 s2 / Conv 3x3 s2, then BN (eval), then exact GELU.
        self.patch_expand1 = nn.Sequential(nn.ConvTranspose2d(w, w, 2, 2), nn.BatchNorm2d(w), nn.GELU())
        self.patch_expand2 = nn.Sequential(nn.ConvTranspose2d(w, w, 2, 2), nn.BatchNorm2d(w), nn.GELU())
        self.patch_merge1 = nn.Sequential(nn.Conv2d(w, w, 3, 2, 1), nn.BatchNorm2d(w), nn.GELU())
        self.context_decoder = ContextDecoder(c)
        self.context_decoder_sne = ContextDecoder(c)
        self.text_proj = nn.Linear(e, w)
        self.decode_head = TqtHead(c)
        self.tau = nn.Parameter(torch.tensor(0.07))
        self.gamma = nn.Parameter(torch.zeros(e))
        self.gamma_sne = nn.Parameter(torch.zeros(e))
        self.ot_score_prior_temperature = nn.Parameter(torch.tensor(0.1))
        # switch_to_deploy()'s caches: scene prototypes and attribute text embeddings.
        self.register_buffer("cached_prototypes", torch.zeros(c.scenes, c.anchors, e))
        for name in ("weather", "light", "road"):
            self.register_buffer(f"cached_{name}_embs", torch.zeros(len(getattr(c, name)), e))

    def pyramid(self, feature, with_p1):
        g, w = self.c.grid, self.c.width
        p3 = feature.T.reshape(1, w, g, g)
        p2 = self.patch_expand1(p3)
        p1 = self.patch_expand2(p2)[0] if with_p1 else None
        p4 = self.patch_merge1(p3)
        return [p1, p2[0], p3[0], p4[0]]

    def scene_anchor(self, cls, dumps):
        """SAG: per attribute softmax(cos(cls, embs) / tau); the joint as the outer product
        (index w*|L|*|R| + l*|R| + r); the anchor text sum_k joint_k prototypes_k."""
        probs = []
        for name in ("weather", "light", "road"):
            embs = getattr(self, f"cached_{name}_embs")
            logits = F.normalize(cls, dim=-1) @ F.normalize(embs, dim=-1).T
            p = F.softmax(logits / self.tau, -1)[0]
            dumps[f"sag.{name}"] = p
            probs.append(p)
        joint = torch.einsum("w,l,r->wlr", *probs).flatten()
        dumps["sag.joint"] = joint
        anchor = torch.einsum("k,kae->ae", joint, self.cached_prototypes)
        dumps["sag.anchor"] = anchor
        return anchor

    def ot_fusion(self, levels, sne_levels, scores, text, dumps):
        """Levels p2..p4: both branches transported onto text_proj(T) with the shared
        soft-union prior; the mean of the two barycentric projections replaces the RGB level."""
        c = self.c
        t = self.text_proj(text)
        tn = F.normalize(t, dim=-1)
        temp = self.ot_score_prior_temperature
        for lv in (2, 3, 4):
            f_rgb, f_sne = levels[lv - 1], sne_levels[lv - 1]
            ch, h, w = f_rgb.shape
            s = [F.interpolate(x[None], size=(h, w), mode="bilinear", align_corners=False)[0] for x in scores]
            nu = soft_union_nu(s[0], s[1], temp)
            dumps[f"ot.l{lv}.nu"] = nu
            aligned = []
            for name, f in (("rgb", f_rgb), ("sne", f_sne)):
                rows = f.flatten(1).T
                cost = 1 - F.normalize(rows, dim=-1) @ tn.T
                plan = sinkhorn(cost, nu, c.ot_eps, c.ot_max_iter, c.ot_thresh)
                dumps[f"ot.l{lv}.plan_{name}"] = plan
                aligned.append(plan @ t)
            fused = (0.5 * (aligned[0] + aligned[1])).T.reshape(ch, h, w)
            dumps[f"ot.l{lv}.fused"] = fused
            levels[lv - 1] = fused
        return levels

    @torch.no_grad()
    def forward(self, rgb, normal, frame_size=None):
        c = self.c
        g = c.grid
        dumps = {"input.rgb": rgb, "input.normal": normal}
        r_cls, r_tok, r_feat = self.backbone(rgb[None])
        s_cls, s_tok, s_feat = self.sne_backbone(normal[None])
        for branch, cls, tok, feat in (("rgb", r_cls, r_tok, r_feat), ("sne", s_cls, s_tok, s_feat)):
            dumps[f"{branch}.cls"] = cls[0]
            dumps[f"{branch}.tokens"] = tok
            dumps[f"{branch}.block{c.feature_block}"] = feat
        levels = self.pyramid(r_feat, True)
        sne_levels = self.pyramid(s_feat, False)
        for i in range(4):
            dumps[f"rgb.p{i + 1}"] = levels[i]
        for i in (2, 4):
            dumps[f"sne.p{i}"] = sne_levels[i - 1]

        anchor = self.scene_anchor(r_cls, dumps)
        d = self.context_decoder(anchor[None], torch.cat([r_cls, r_tok])[None])[0]
        d_sne = self.context_decoder_sne(anchor[None], torch.cat([s_cls, s_tok])[None])[0]
        text = anchor + self.gamma * d + self.gamma_sne * d_sne
        dumps["text.refined"] = text
        scores = []
        for branch, tok in (("rgb", r_tok), ("sne", s_tok)):
            s = (F.normalize(tok, dim=-1) @ F.normalize(text, dim=-1).T).T.reshape(c.anchors, g, g)
            dumps[f"score.{branch}"] = s
            scores.append(s)
        levels = self.ot_fusion(levels, sne_levels, scores, text, dumps)
        self.decode_head(levels, text, frame_size or (c.image_size, c.image_size), dumps)
        return dumps
