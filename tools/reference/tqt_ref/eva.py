"""EVA02-CLIP-B/16 vision tower as tqt's `models/backbones/eva_clip/` builds it for
OT-Drive (`backbone.*` for RGB, `sne_backbone.*` for normals).

Pre-norm blocks: sub-LN attention (`inner_attn_ln`) with q/v biases and no k bias, 2-D
RoPE on the patch tokens only, and a SwiGLU MLP with `ffn_ln`. After the last block,
`norm` and `head` are applied to every token; the output of block `feature_block`
(before any norm) feeds the pyramid.

Shapes (batch 1): image [1, 3, S, S] -> tokens [1, 1 + G*G, width], G = S / 16.
"""
import torch
import torch.nn as nn
import torch.nn.functional as F


def rope_tables(grid, head_dim, pt_seq_len, theta):
    """EVA02's `VisionRotaryEmbeddingFast` tables [grid*grid, head_dim]: per axis
    1/theta^(arange(0, d, 2)/d) with d = head_dim/2, positions arange(grid)/grid*pt_seq_len,
    each angle repeated twice (interleaved); h angles first, then w."""
    d = head_dim // 2
    freqs = 1.0 / theta ** (torch.arange(0, d, 2).float() / d)
    t = torch.arange(grid).float() / grid * pt_seq_len
    f = torch.repeat_interleave(torch.outer(t, freqs), 2, dim=-1)  # [grid, d]
    full = torch.cat([f[:, None, :].expand(grid, grid, d), f[None, :, :].expand(grid, grid, d)], -1)
    full = full.reshape(grid * grid, head_dim)
    return full.cos(), full.sin()


class Rope(nn.Module):
    def __init__(self, grid, head_dim, pt_seq_len, theta):
        super().__init__()
        cos, sin = rope_tables(grid, head_dim, pt_seq_len, theta)
        self.register_buffer("freqs_cos", cos)
        self.register_buffer("freqs_sin", sin)

    def forward(self, t):
        """t: [B, heads, G*G, head_dim]; rotate_half maps pairs (x0, x1) to (-x1, x0)."""
        pairs = t.reshape(*t.shape[:-1], -1, 2)
        rot = torch.stack([-pairs[..., 1], pairs[..., 0]], -1).reshape(t.shape)
        return t * self.freqs_cos + rot * self.freqs_sin


class Attention(nn.Module):
    def __init__(self, c):
        super().__init__()
        w, self.heads = c.width, c.heads
        self.q_proj = nn.Linear(w, w, bias=False)
        self.k_proj = nn.Linear(w, w, bias=False)
        self.v_proj = nn.Linear(w, w, bias=False)
        self.q_bias = nn.Parameter(torch.zeros(w))
        self.v_bias = nn.Parameter(torch.zeros(w))
        self.rope = Rope(c.grid, w // c.heads, c.rope_pt_seq_len, c.rope_theta)
        self.inner_attn_ln = nn.LayerNorm(w, eps=c.backbone_ln_eps)
        self.proj = nn.Linear(w, w)

    def forward(self, x):
        b, n, w = x.shape
        split = lambda t: t.reshape(b, n, self.heads, -1).transpose(1, 2)
        q = split(F.linear(x, self.q_proj.weight, self.q_bias))
        k = split(F.linear(x, self.k_proj.weight))
        v = split(F.linear(x, self.v_proj.weight, self.v_bias))
        # RoPE on patch tokens only; the CLS token (index 0) is not rotated.
        q = torch.cat([q[:, :, :1], self.rope(q[:, :, 1:])], 2)
        k = torch.cat([k[:, :, :1], self.rope(k[:, :, 1:])], 2)
        attn = (q * q.shape[-1] ** -0.5) @ k.transpose(-2, -1)
        x = (attn.softmax(-1) @ v).transpose(1, 2).reshape(b, n, w)
        return self.proj(self.inner_attn_ln(x))


class SwiGLU(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.w1 = nn.Linear(c.width, c.mlp_hidden)
        self.w2 = nn.Linear(c.width, c.mlp_hidden)
        self.ffn_ln = nn.LayerNorm(c.mlp_hidden, eps=c.backbone_ln_eps)
        self.w3 = nn.Linear(c.mlp_hidden, c.width)

    def forward(self, x):
        return self.w3(self.ffn_ln(F.silu(self.w1(x)) * self.w2(x)))


class Block(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.norm1 = nn.LayerNorm(c.width, eps=c.backbone_ln_eps)
        self.attn = Attention(c)
        self.norm2 = nn.LayerNorm(c.width, eps=c.backbone_ln_eps)
        self.mlp = SwiGLU(c)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class PatchEmbed(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.proj = nn.Conv2d(3, c.width, c.patch_size, stride=c.patch_size)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


def resize_pos_embed(pos, grid):
    """[1, 1 + g*g, w] -> [1, 1 + grid*grid, w]: the patch entries bicubically
    (align_corners=False), CLS kept; what tqt does to EVA02's 14x14 pretraining table."""
    n = pos.shape[1] - 1
    g = int(round(n ** 0.5))
    if g == grid:
        return pos
    w = pos.shape[-1]
    patches = pos[:, 1:].reshape(1, g, g, w).permute(0, 3, 1, 2)
    patches = F.interpolate(patches, size=(grid, grid), mode="bicubic", align_corners=False)
    return torch.cat([pos[:, :1], patches.permute(0, 2, 3, 1).reshape(1, grid * grid, w)], 1)


class EVAVisionTransformer(nn.Module):
    def __init__(self, c, pos_grid=None):
        super().__init__()
        self.c = c
        pos_grid = pos_grid or c.grid
        self.patch_embed = PatchEmbed(c)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c.width))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pos_grid * pos_grid, c.width))
        # tqt's backbone holds a RoPE table of its own besides each block's; only the
        # blocks' are read.
        self.rope = Rope(c.grid, c.width // c.heads, c.rope_pt_seq_len, c.rope_theta)
        self.blocks = nn.ModuleList(Block(c) for _ in range(c.depth))
        self.norm = nn.LayerNorm(c.width, eps=c.backbone_ln_eps)
        self.head = nn.Linear(c.width, c.embed_dim)

    def forward(self, image):
        """Returns (cls [1, embed], tokens [G*G, embed], feature [G*G, width])."""
        x = self.patch_embed(image)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], 1)
        x = x + resize_pos_embed(self.pos_embed, self.c.grid)
        feature = None
        for i, blk in enumerate(self.blocks):
            x = blk(x)
            if i == self.c.feature_block:
                feature = x[0, 1:]
        x = self.head(self.norm(x))[0]
        return x[:1], x[1:], feature
