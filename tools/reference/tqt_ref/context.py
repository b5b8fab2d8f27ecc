"""DenseCLIP's ContextDecoder (`context_decoder.*`, `context_decoder_sne.*`): the anchor
text attends to the image's [CLS; tokens] embeddings.

text [B, anchors, E], visual [B, 1 + G*G, E] -> text update [B, anchors, E].
"""
import torch.nn as nn


class Attention(nn.Module):
    """q/k/v projections without bias, `proj` with bias, scale head_dim^-0.5."""

    def __init__(self, width, heads):
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(width, width, bias=False)
        self.k_proj = nn.Linear(width, width, bias=False)
        self.v_proj = nn.Linear(width, width, bias=False)
        self.proj = nn.Linear(width, width)

    def forward(self, q, k, v):
        b, n, w = q.shape
        split = lambda t: t.reshape(b, t.shape[1], self.heads, -1).transpose(1, 2)
        q, k, v = split(self.q_proj(q)), split(self.k_proj(k)), split(self.v_proj(v))
        attn = (q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5
        x = (attn.softmax(-1) @ v).transpose(1, 2).reshape(b, n, w)
        return self.proj(x)


class DecoderLayer(nn.Module):
    def __init__(self, width, heads, hidden):
        super().__init__()
        self.self_attn = Attention(width, heads)
        self.cross_attn = Attention(width, heads)
        self.norm1 = nn.LayerNorm(width)
        self.norm2 = nn.LayerNorm(width)
        self.norm3 = nn.LayerNorm(width)
        # Linear, GELU, Dropout, Linear: the indices 0 and 3 are the checkpoint's.
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Dropout(0.0), nn.Linear(hidden, width))

    def forward(self, x, mem):
        h = self.norm1(x)
        x = x + self.self_attn(h, h, h)
        x = x + self.cross_attn(self.norm2(x), mem, mem)
        return x + self.mlp(self.norm3(x))


class ContextDecoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        e, w = c.embed_dim, c.cd_width
        self.memory_proj = nn.Sequential(nn.LayerNorm(e), nn.Linear(e, w), nn.LayerNorm(w))
        self.text_proj = nn.Sequential(nn.LayerNorm(e), nn.Linear(e, w))
        self.decoder = nn.ModuleList(DecoderLayer(w, c.cd_heads, c.cd_mlp_hidden) for _ in range(c.cd_layers))
        self.out_proj = nn.Sequential(nn.LayerNorm(w), nn.Linear(w, e))

    def forward(self, text, visual):
        mem = self.memory_proj(visual)
        x = self.text_proj(text)
        for layer in self.decoder:
            x = layer(x, mem)
        return self.out_proj(x)
