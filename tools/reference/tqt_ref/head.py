"""The decode head (`decode_head.*`): tqt's Mask2Former-style `tqtHead`, with its pixel
decoder (`AttntqdmMSDeformAttnPixelDecoder`) and transformer decoder, in mmcv's layer
orders (pixel decoder: deformable self-attention, norm, cross-attention to the text, norm,
FFN, norm; transformer decoder: masked cross-attention, norm, self-attention, norm, FFN,
norm).

Batch 1 throughout. Maps are [C, H, W]; token sequences [N, C].
"""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def sine_position(h, w, width, temperature=10000.0):
    """mmdet's SinePositionalEncoding(num_feats=width/2, normalize=True) of an unpadded
    h x w map, as tokens [h*w, width]: y channels first, then x."""
    f = width // 2
    y = torch.arange(1, h + 1, dtype=torch.float32)[:, None].expand(h, w) / (h + 1e-6) * 2 * math.pi
    x = torch.arange(1, w + 1, dtype=torch.float32)[None, :].expand(h, w) / (w + 1e-6) * 2 * math.pi
    dim_t = temperature ** (2 * (torch.arange(f) // 2) / f)

    def axis(p):
        p = p[..., None] / dim_t
        return torch.stack([p[..., 0::2].sin(), p[..., 1::2].cos()], -1).flatten(-2)

    return torch.cat([axis(y), axis(x)], -1).reshape(h * w, width)


class ConvGN(nn.Module):
    """mmcv's ConvModule(conv, GN)."""

    def __init__(self, cin, cout, k, bias, groups):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, padding=k // 2, bias=bias)
        self.gn = nn.GroupNorm(groups, cout)

    def forward(self, x):
        return self.gn(self.conv(x[None]))[0]


class MHA(nn.Module):
    """mmcv's MultiheadAttention: identity + attn(query + query_pos, key + key_pos, value)."""

    def __init__(self, width, heads):
        super().__init__()
        self.heads = heads
        self.attn = nn.MultiheadAttention(width, heads)

    def forward(self, q, k, v, identity, mask=None):
        if mask is not None:  # [Q, K] bool, True = hidden; the same for every head
            mask = mask.repeat(self.heads, 1, 1)
        out = self.attn(q[:, None], k[:, None], v[:, None], attn_mask=mask, need_weights=False)[0]
        return identity + out[:, 0]


class FFN(nn.Module):
    """mmcv's FFN: identity + Linear(ReLU(Linear(x)))."""

    def __init__(self, width, hidden):
        super().__init__()
        self.layers = nn.Sequential(nn.Sequential(nn.Linear(width, hidden), nn.ReLU()), nn.Linear(hidden, width))

    def forward(self, x):
        return x + self.layers(x)


class MSDeformAttn(nn.Module):
    """mmcv's MultiScaleDeformableAttention, sampled with grid_sample (bilinear, zeros,
    align_corners=False); the softmax runs over levels x points per head."""

    def __init__(self, width, heads, levels, points):
        super().__init__()
        self.heads, self.levels, self.points = heads, levels, points
        self.sampling_offsets = nn.Linear(width, heads * levels * points * 2)
        self.attention_weights = nn.Linear(width, heads * levels * points)
        self.value_proj = nn.Linear(width, width)
        self.output_proj = nn.Linear(width, width)

    def forward(self, query, pos, ref, sizes):
        n, w = query.shape
        hs, lv, pt = self.heads, self.levels, self.points
        qp = query + pos
        value = self.value_proj(query).reshape(n, hs, w // hs)
        off = self.sampling_offsets(qp).reshape(n, hs, lv, pt, 2)
        aw = self.attention_weights(qp).reshape(n, hs, lv * pt).softmax(-1).reshape(n, hs, lv, pt)
        norm = torch.tensor([[wl, hl] for hl, wl in sizes], dtype=torch.float32)
        loc = ref[:, None, None, None, :] + off / norm[None, None, :, None, :]
        out = torch.zeros(hs, w // hs, n)
        start = 0
        for l, (hl, wl) in enumerate(sizes):
            v = value[start:start + hl * wl].permute(1, 2, 0).reshape(hs, w // hs, hl, wl)
            start += hl * wl
            grid = (2 * loc[:, :, l] - 1).permute(1, 0, 2, 3)  # [heads, n, points, 2]
            s = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            out += (s * aw[:, :, l].permute(1, 0, 2)[:, None]).sum(-1)
        return query + self.output_proj(out.permute(2, 0, 1).reshape(n, w))


class PixelLayer(nn.Module):
    def __init__(self, c):
        super().__init__()
        w = c.dec_width
        self.attentions = nn.ModuleList([MSDeformAttn(w, c.dec_heads, 3, c.points), MHA(w, c.dec_heads)])
        self.ffns = nn.ModuleList([FFN(w, c.dec_ffn_hidden)])
        self.norms = nn.ModuleList(nn.LayerNorm(w) for _ in range(3))

    def forward(self, query, pos, ref, sizes, text_key, text_value):
        query = self.norms[0](self.attentions[0](query, pos, ref, sizes))
        query = self.norms[1](self.attentions[1](query + pos, text_key, text_value, query))
        return self.norms[2](self.ffns[0](query))


class PixelEncoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.layers = nn.ModuleList(PixelLayer(c) for _ in range(c.pixel_layers))
        self.post_norm = nn.LayerNorm(c.dec_width)


class PixelDecoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        w, cin = c.dec_width, c.width
        self.c = c
        self.input_convs = nn.ModuleList(ConvGN(cin, w, 1, True, c.gn_groups) for _ in range(3))
        self.level_encoding = nn.Embedding(3, w)
        self.text_proj = nn.Linear(c.embed_dim, w)
        self.text_pos_embed = nn.Embedding(c.anchors, w)
        self.encoder = PixelEncoder(c)
        self.lateral_convs = nn.ModuleList([ConvGN(cin, w, 1, False, c.gn_groups)])
        self.output_convs = nn.ModuleList([ConvGN(w, w, 3, False, c.gn_groups)])
        self.mask_feature = nn.Conv2d(w, w, 1)

    def forward(self, levels, text, dumps):
        """levels: p1..p4 [C, H, W]; text [anchors, E]. Returns (mask_features [w, H1, W1],
        memory tokens per level, coarse first, and their sizes)."""
        w = self.c.dec_width
        feats = [levels[3], levels[2], levels[1]]  # p4, p3, p2: coarse first
        sizes = [tuple(f.shape[-2:]) for f in feats]
        tokens, pos, refs = [], [], []
        for i, (f, (h, ww)) in enumerate(zip(feats, sizes)):
            tokens.append(self.input_convs[i](f).flatten(1).T)
            pos.append(sine_position(h, ww, w) + self.level_encoding.weight[i])
            ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(ww) + 0.5, indexing="ij")
            refs.append(torch.stack([xs.flatten() / ww, ys.flatten() / h], -1))
        query, pos, ref = torch.cat(tokens), torch.cat(pos), torch.cat(refs)
        text_value = self.text_proj(text)
        text_key = text_value + self.text_pos_embed.weight
        for layer in self.encoder.layers:
            query = layer(query, pos, ref, sizes, text_key, text_value)
        query = self.encoder.post_norm(query)
        memory, start = [], 0
        for i, (h, ww) in enumerate(sizes):
            m = query[start:start + h * ww]
            start += h * ww
            dumps[f"pixel.memory.{i}"] = m.T.reshape(w, h, ww)
            memory.append(m)
        finest = memory[-1].T.reshape(1, w, *sizes[-1])
        y = self.lateral_convs[0](levels[0])
        y = y + F.interpolate(finest, size=y.shape[-2:], mode="bilinear", align_corners=False)[0]
        y = F.relu(self.output_convs[0](y))
        mask_features = self.mask_feature(y[None])[0]
        dumps["pixel.mask_features"] = mask_features
        return mask_features, memory, sizes


class DecoderLayer(nn.Module):
    def __init__(self, c):
        super().__init__()
        w = c.dec_width
        self.attentions = nn.ModuleList([MHA(w, c.dec_heads), MHA(w, c.dec_heads)])
        self.ffns = nn.ModuleList([FFN(w, c.dec_ffn_hidden)])
        self.norms = nn.ModuleList(nn.LayerNorm(w) for _ in range(3))


class TransformerDecoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(c) for _ in range(c.decoder_layers))
        self.post_norm = nn.LayerNorm(c.dec_width)


class TqtHead(nn.Module):
    def __init__(self, c):
        super().__init__()
        w = c.dec_width
        self.c = c
        self.pixel_decoder = PixelDecoder(c)
        self.transformer_decoder = TransformerDecoder(c)
        self.text_proj = nn.Sequential(nn.Linear(c.embed_dim, w), nn.ReLU(), nn.Linear(w, w))
        self.query_embed = nn.Embedding(c.anchors, w)
        self.level_embed = nn.Embedding(3, w)
        self.cls_embed = nn.Linear(w, len(c.class_names) + 1)
        self.mask_embed = nn.Sequential(nn.Linear(w, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU(), nn.Linear(w, w))

    def predict(self, query, mask_features, hide_at):
        """Class logits [Q, C+1], mask logits [Q, H1, W1], and the keys to hide at the
        level `hide_at` (sigmoid < 0.5; a query hiding every key hides none)."""
        h = self.transformer_decoder.post_norm(query)
        cls = self.cls_embed(h)
        mask = torch.einsum("qc,chw->qhw", self.mask_embed(h), mask_features)
        hide = None
        if hide_at is not None:
            small = F.interpolate(mask[None], size=hide_at, mode="bilinear", align_corners=False)[0]
            hide = small.flatten(1).sigmoid() < 0.5
            hide[hide.all(-1)] = False
        return cls, mask, hide

    def forward(self, levels, text, frame_size, dumps):
        """Returns seg.prob [C, frame_size]; dumps every decoder tensor."""
        c = self.c
        mask_features, memory, sizes = self.pixel_decoder(levels, text, dumps)
        src = [m + self.level_embed.weight[l] for l, m in enumerate(memory)]
        key = [s + sine_position(h, w, c.dec_width) for s, (h, w) in zip(src, sizes)]
        query = self.text_proj(text)
        qpos = self.query_embed.weight
        n = c.decoder_layers
        cls, mask, hide = self.predict(query, mask_features, sizes[0])
        dumps["dec.0.class"], dumps["dec.0.mask"] = cls, mask
        for i, layer in enumerate(self.transformer_decoder.layers):
            l = i % len(sizes)
            query = layer.norms[0](layer.attentions[0](query + qpos, key[l], src[l], query, hide))
            qp = query + qpos
            query = layer.norms[1](layer.attentions[1](qp, qp, query, query))
            query = layer.norms[2](layer.ffns[0](query))
            cls, mask, hide = self.predict(query, mask_features, sizes[(i + 1) % len(sizes)] if i + 1 < n else None)
            dumps[f"dec.{i + 1}.class"], dumps[f"dec.{i + 1}.mask"] = cls, mask
        probs = cls.softmax(-1)[:, :-1]
        seg = torch.einsum("qc,qhw->chw", probs, mask.sigmoid())
        dumps["seg.logits128"] = seg
        prob = F.interpolate(seg[None], size=frame_size, mode="bilinear", align_corners=False)[0]
        dumps["seg.prob"] = prob
        return prob
