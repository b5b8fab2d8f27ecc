//! Every dimension, layer count, eps, temperature and attribute list of the model, in one
//! place. Stored in the weight file's `__metadata__` under `otdrive.config` as JSON.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Metadata key of the serialised config in a weight file.
pub const METADATA_KEY: &str = "otdrive.config";

/// One EVA02-CLIP backbone (both branches share the shape).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BackboneConfig {
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    /// SwiGLU hidden size.
    pub mlp_hidden: usize,
    /// `head` output: the CLIP embedding size.
    pub embed_dim: usize,
    pub ln_eps: f32,
    /// Index of the block whose output (before any norm) feeds the pyramid.
    pub feature_block: usize,
    /// EVA02 RoPE: positions are `arange(grid) / grid * pt_seq_len`.
    pub rope_pt_seq_len: f32,
    pub rope_theta: f32,
}

/// DenseCLIP-style context decoder (one for RGB, one for normals).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContextDecoderConfig {
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp_hidden: usize,
    pub ln_eps: f32,
}

/// The scene attributes of the Scene Anchor Generator, in the order of the cached
/// embeddings; scene k = (w, l, r) has index w * |light| * |road| + l * |road| + r.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneConfig {
    pub weather: Vec<String>,
    pub light: Vec<String>,
    pub road: Vec<String>,
    /// Text anchors per scene (the classes' prompts).
    pub anchors: usize,
}

impl SceneConfig {
    /// Number of joint scenes.
    pub fn scenes(&self) -> usize {
        self.weather.len() * self.light.len() * self.road.len()
    }
}

/// OT fusion at the pyramid levels it names.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OtConfig {
    pub eps: f32,
    pub max_iter: u32,
    pub thresh: f32,
    /// Weight of the RGB plan in the fused feature (0.5: the mean).
    pub lambda: f32,
    /// Pyramid levels fused (1 = p1, the finest).
    pub levels: Vec<usize>,
}

/// The Mask2Former-style decode head: the pixel decoder (deformable attention over the
/// three coarsest levels p4, p3, p2, then an FPN step onto p1) and the transformer decoder
/// (one query per text anchor).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecodeHeadConfig {
    pub width: usize,
    /// Heads of every attention in the head (deformable, cross and self).
    pub heads: usize,
    pub ffn_hidden: usize,
    pub pixel_layers: usize,
    pub decoder_layers: usize,
    /// Sampling points per level of the deformable attention.
    pub points: usize,
    pub gn_groups: usize,
    pub gn_eps: f32,
    pub ln_eps: f32,
    /// Sine positional encoding: `temperature^(2 (i / 2) / (width / 2))`.
    pub pos_temperature: f32,
}

/// The whole model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub name: String,
    /// Square network input, pixels.
    pub image_size: usize,
    pub patch_size: usize,
    pub backbone: BackboneConfig,
    pub context: ContextDecoderConfig,
    pub scene: SceneConfig,
    pub ot: OtConfig,
    pub decode: DecodeHeadConfig,
    /// CLIP normalisation of 0..255 RGB.
    pub rgb_mean: [f32; 3],
    pub rgb_std: [f32; 3],
    pub class_names: Vec<String>,
}

fn names(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

impl Config {
    /// The real model: EVA02-CLIP-B/16 at 512x512, as trained on ORFD.
    #[allow(clippy::excessive_precision)] // CLIP's mean and std, digit for digit as published
    pub fn eva02_b16_512() -> Self {
        Config {
            name: "eva02_b16_512".into(),
            image_size: 512,
            patch_size: 16,
            backbone: BackboneConfig {
                width: 768,
                depth: 12,
                heads: 12,
                mlp_hidden: 2048,
                embed_dim: 512,
                ln_eps: 1e-6,
                feature_block: 7,
                rope_pt_seq_len: 16.0,
                rope_theta: 10000.0,
            },
            context: ContextDecoderConfig {
                width: 256,
                layers: 3,
                heads: 4,
                mlp_hidden: 1024,
                ln_eps: 1e-5,
            },
            scene: SceneConfig {
                weather: names(&["sunny", "snowy", "foggy", "rainy"]),
                light: names(&["daytime", "dusk", "nighttime"]),
                road: names(&["paved", "unpaved"]),
                anchors: 2,
            },
            ot: OtConfig {
                eps: 0.05,
                max_iter: 50,
                thresh: 0.1,
                lambda: 0.5,
                levels: vec![2, 3, 4],
            },
            decode: DecodeHeadConfig {
                width: 256,
                heads: 8,
                ffn_hidden: 1536,
                pixel_layers: 6,
                decoder_layers: 9,
                points: 4,
                gn_groups: 32,
                gn_eps: 1e-5,
                ln_eps: 1e-5,
                pos_temperature: 10000.0,
            },
            rgb_mean: [
                0.481_454_66 * 255.0,
                0.457_827_5 * 255.0,
                0.408_210_73 * 255.0,
            ],
            rgb_std: [
                0.268_629_54 * 255.0,
                0.261_302_58 * 255.0,
                0.275_777_11 * 255.0,
            ],
            class_names: names(&["notraversable", "traversable"]),
        }
    }

    /// Every path of the real model at small widths, for tests: 2 heads x 16, 4 blocks,
    /// 128x128 input (an 8x8 token grid).
    pub fn tiny() -> Self {
        let mut c = Config::eva02_b16_512();
        c.name = "tiny".into();
        c.image_size = 128;
        c.backbone = BackboneConfig {
            width: 32,
            depth: 4,
            heads: 2,
            mlp_hidden: 48,
            embed_dim: 24,
            feature_block: 2,
            ..c.backbone
        };
        c.context = ContextDecoderConfig {
            width: 16,
            layers: 2,
            heads: 2,
            mlp_hidden: 32,
            ln_eps: 1e-5,
        };
        c.decode = DecodeHeadConfig {
            width: 32,
            heads: 2,
            ffn_hidden: 48,
            pixel_layers: 2,
            decoder_layers: 3,
            gn_groups: 8,
            ..c.decode
        };
        c
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "eva02_b16_512" => Ok(Config::eva02_b16_512()),
            "tiny" => Ok(Config::tiny()),
            other => Err(Error::Config(format!(
                "unknown config preset `{other}` (known: eva02_b16_512, tiny)"
            ))),
        }
    }

    /// Token grid side: image_size / patch_size.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Per-head width of the backbone.
    pub fn head_dim(&self) -> usize {
        self.backbone.width / self.backbone.heads
    }

    /// Checks the relations between dimensions the kernels rely on.
    pub fn validate(&self) -> Result<()> {
        let b = &self.backbone;
        let c = &self.context;
        let d = &self.decode;
        let checks = [
            (
                self.patch_size > 0 && self.image_size.is_multiple_of(self.patch_size),
                "image_size must be a multiple of patch_size",
            ),
            (
                b.heads > 0 && b.width.is_multiple_of(b.heads),
                "backbone width must divide by its heads",
            ),
            (
                (b.width / b.heads.max(1)).is_multiple_of(4),
                "backbone head_dim must be a multiple of 4",
            ),
            (
                b.feature_block < b.depth,
                "feature_block must be a block index",
            ),
            (
                c.heads > 0
                    && c.width.is_multiple_of(c.heads)
                    && (c.width / c.heads.max(1)).is_multiple_of(4),
                "context width must divide by heads into multiples of 4",
            ),
            (
                !self.scene.weather.is_empty()
                    && !self.scene.light.is_empty()
                    && !self.scene.road.is_empty(),
                "every scene attribute needs a value",
            ),
            (
                self.ot.levels.iter().all(|&l| (1..=4).contains(&l)),
                "OT levels are pyramid levels 1..=4",
            ),
            (self.ot.eps > 0.0, "OT eps must be positive"),
            (
                d.heads > 0
                    && d.width.is_multiple_of(d.heads)
                    && (d.width / d.heads.max(1)).is_multiple_of(4),
                "decode width must divide by heads into multiples of 4",
            ),
            (
                d.gn_groups > 0 && d.width.is_multiple_of(d.gn_groups),
                "decode width must divide by gn_groups",
            ),
            (
                d.width.is_multiple_of(4),
                "decode width must be a multiple of 4 (sine encoding: sin/cos pairs per axis)",
            ),
            (
                self.grid().is_multiple_of(2) && d.points > 0,
                "the token grid must be even (p4 is half of it) and points positive",
            ),
            (
                (1..=crate::ops::seg_map::MAX_QUERIES).contains(&self.scene.anchors)
                    && self.class_names.len() == self.scene.anchors,
                "one query per class, at most 16",
            ),
        ];
        for (ok, what) in checks {
            if !ok {
                return Err(Error::Config(format!("config `{}`: {what}", self.name)));
            }
        }
        Ok(())
    }

    /// JSON for the weight file's metadata.
    pub fn to_json(&self) -> String {
        // A plain data struct: serialisation cannot fail.
        serde_json::to_string(self).expect("config serialises")
    }

    /// Reads and validates a config from JSON.
    pub fn from_json(text: &str) -> Result<Self> {
        let c: Config = serde_json::from_str(text)
            .map_err(|e| Error::Config(format!("{METADATA_KEY}: {e}")))?;
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip_through_json() {
        for c in [Config::eva02_b16_512(), Config::tiny()] {
            c.validate().unwrap();
            assert_eq!(Config::from_json(&c.to_json()).unwrap(), c);
        }
        let real = Config::eva02_b16_512();
        assert_eq!(
            (real.grid(), real.head_dim(), real.scene.scenes()),
            (32, 64, 24)
        );
        let tiny = Config::tiny();
        assert_eq!((tiny.grid(), tiny.head_dim()), (8, 16));
    }

    #[test]
    fn inconsistent_dims_are_named() {
        let mut c = Config::tiny();
        c.backbone.heads = 3;
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("tiny") && e.contains("divide by its heads"),
            "{e}"
        );
        let e = Config::from_json("{\"name\": 1}").unwrap_err().to_string();
        assert!(e.contains(METADATA_KEY), "{e}");
        assert!(Config::preset("huge")
            .unwrap_err()
            .to_string()
            .contains("unknown config preset `huge`"));
    }
}
