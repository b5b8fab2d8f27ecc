//! EVA02's position table resized to the engine's token grid, as the tqt code does on
//! load (`resize_eva_pos_embed`): the grid of patch entries through PyTorch's
//! `F.interpolate(mode='bicubic', align_corners=False)`, the CLS entry kept.
//!
//! Bicubic with a = -0.75, source `(dst + 0.5) * in / out - 0.5` (not clamped), taps
//! read with the index clamped to the grid.

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

const A: f32 = -0.75;

fn cubic1(x: f32) -> f32 {
    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
}

fn cubic2(x: f32) -> f32 {
    ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
}

/// The four taps (first index, weights) of output index `d` resizing `n_in` to `n_out`.
fn taps(d: usize, n_in: usize, n_out: usize) -> (isize, [f32; 4]) {
    let src = (d as f32 + 0.5) * (n_in as f32 / n_out as f32) - 0.5;
    let x0 = src.floor();
    let t = src - x0;
    (
        x0 as isize - 1,
        [cubic2(t + 1.0), cubic1(t), cubic1(1.0 - t), cubic2(2.0 - t)],
    )
}

/// Resizes a [g0 * g0, dim] grid of vectors (row-major) to [g * g, dim].
pub fn resize_grid(tokens: &[f32], g0: usize, dim: usize, g: usize) -> Vec<f32> {
    let at = |y: isize, x: isize, c: usize| {
        let (y, x) = (
            y.clamp(0, g0 as isize - 1) as usize,
            x.clamp(0, g0 as isize - 1) as usize,
        );
        tokens[(y * g0 + x) * dim + c]
    };
    let mut out = vec![0f32; g * g * dim];
    for oy in 0..g {
        let (y0, wy) = taps(oy, g0, g);
        for ox in 0..g {
            let (x0, wx) = taps(ox, g0, g);
            for c in 0..dim {
                // Rows first, then the column: PyTorch's order of the separable sums.
                let mut v = 0f32;
                for (i, wyi) in wy.iter().enumerate() {
                    let row: f32 = (0..4)
                        .map(|j| wx[j] * at(y0 + i as isize, x0 + j as isize, c))
                        .sum();
                    v += wyi * row;
                }
                out[(oy * g + ox) * dim + c] = v;
            }
        }
    }
    out
}

/// A position table [1 + g0 * g0, dim] (CLS first) resized to [1 + g * g, dim].
pub fn resize_pos_embed(pe: &HostTensor, g: usize, key: &str) -> Result<HostTensor> {
    let (n, dim) = match pe.shape.as_slice() {
        [1, n, d] | [n, d] => (*n, *d),
        _ => {
            return Err(Error::Config(format!(
                "`{key}` {:?} is not a [1, N, D] table",
                pe.shape
            )))
        }
    };
    let g0 = ((n - 1) as f64).sqrt().round() as usize;
    if n == 0 || g0 * g0 != n - 1 {
        return Err(Error::Config(format!(
            "`{key}` has {n} entries: not 1 + a square grid"
        )));
    }
    let mut data = pe.data[..dim].to_vec();
    if g0 == g {
        data.extend_from_slice(&pe.data[dim..]);
    } else {
        data.extend(resize_grid(&pe.data[dim..], g0, dim, g));
    }
    Ok(HostTensor::new(&[1 + g * g, dim], data))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::json_f32s;

    #[test]
    fn matches_torch_bicubic_up_and_down() {
        // tests/fixtures/bicubic_torch.json: tools/make_bicubic_fixture.py.
        let fx: serde_json::Value =
            serde_json::from_str(include_str!("../../tests/fixtures/bicubic_torch.json")).unwrap();
        let nums = |k: &str| json_f32s(&fx, k);
        let (g0, dim) = (
            fx["grid"].as_u64().unwrap() as usize,
            fx["dim"].as_u64().unwrap() as usize,
        );
        for g in [8, 3] {
            let got = resize_grid(&nums("tokens"), g0, dim, g);
            let want = nums(&format!("resized_{g}"));
            let worst = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            // f32 on both sides, sums in the same order.
            assert!(worst < 1e-5, "{g0} -> {g}: worst {worst}");
        }
    }

    #[test]
    fn cls_is_kept_and_bad_tables_are_named() {
        let pe = HostTensor::new(&[1, 5, 2], (0..10).map(|v| v as f32).collect());
        let r = resize_pos_embed(&pe, 3, "pos").unwrap();
        assert_eq!(r.shape, [10, 2]);
        assert_eq!(&r.data[..2], &[0.0, 1.0]);
        let bad = HostTensor::new(&[1, 6, 2], vec![0.0; 12]);
        assert!(resize_pos_embed(&bad, 3, "pos")
            .unwrap_err()
            .to_string()
            .contains("`pos`"));
    }
}
