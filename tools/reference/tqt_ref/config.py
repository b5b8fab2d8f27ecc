"""Dimensions of the two configurations, mirroring the engine's `src/config.rs`.

`REAL` is the authors' final ORFD-512 configuration (EVA02-CLIP-B/16 at 512x512); `TINY`
keeps every path of it at small widths for fixtures (128x128 input, an 8x8 token grid).
"""
from dataclasses import dataclass, field, replace


@dataclass(frozen=True)
class Config:
    name: str = "eva02_b16_512"
    image_size: int = 512
    patch_size: int = 16
    # EVA02 backbone (both branches)
    width: int = 768
    depth: int = 12
    heads: int = 12
    mlp_hidden: int = 2048
    embed_dim: int = 512
    backbone_ln_eps: float = 1e-6
    feature_block: int = 7
    rope_pt_seq_len: float = 16.0
    rope_theta: float = 10000.0
    # DenseCLIP context decoders
    cd_width: int = 256
    cd_layers: int = 3
    cd_heads: int = 4
    cd_mlp_hidden: int = 1024
    # Scene Anchor Generator: attribute values in the order of the cached embeddings
    weather: tuple = ("sunny", "snowy", "foggy", "rainy")
    light: tuple = ("daytime", "dusk", "nighttime")
    road: tuple = ("paved", "unpaved")
    anchors: int = 2
    # OT fusion (Sinkhorn in the scaling form), levels 2..4 = p2, p3, p4
    ot_eps: float = 0.05
    ot_max_iter: int = 50
    ot_thresh: float = 0.1
    # Mask2Former decode head
    dec_width: int = 256
    dec_heads: int = 8
    dec_ffn_hidden: int = 1536
    pixel_layers: int = 6
    decoder_layers: int = 9
    points: int = 4
    gn_groups: int = 32
    # CLIP normalisation of 0..255 RGB
    rgb_mean: tuple = (0.48145466 * 255, 0.4578275 * 255, 0.40821073 * 255)
    rgb_std: tuple = (0.26862954 * 255, 0.26130258 * 255, 0.27577711 * 255)
    class_names: tuple = ("notraversable", "traversable")

    @property
    def grid(self):
        return self.image_size // self.patch_size

    @property
    def scenes(self):
        return len(self.weather) * len(self.light) * len(self.road)


REAL = Config()

TINY = replace(
    REAL,
    name="tiny",
    image_size=128,
    width=32,
    depth=4,
    heads=2,
    mlp_hidden=48,
    embed_dim=24,
    feature_block=2,
    cd_width=16,
    cd_layers=2,
    cd_heads=2,
    cd_mlp_hidden=32,
    dec_width=32,
    dec_heads=2,
    dec_ffn_hidden=48,
    pixel_layers=2,
    decoder_layers=3,
    gn_groups=8,
)

PRESETS = {c.name: c for c in (REAL, TINY)}
