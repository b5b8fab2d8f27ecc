//! DETR's normalised sine positional encoding (mmdet's `SinePositionalEncoding` with
//! `normalize=True`, no padding), computed on the host at plan time.
//!
//! For a map of H x W and `width` channels (`f = width / 2` per axis):
//! `y = (row + 1) / (H + 1e-6) * 2 pi`, `x = (col + 1) / (W + 1e-6) * 2 pi`,
//! `dim_t[i] = temperature^(2 floor(i / 2) / f)`; channels `0..f` are y, `f..` are x, each
//! alternating `sin(p / dim_t[2k])`, `cos(p / dim_t[2k + 1])`.

use crate::tensor::HostTensor;

/// The encoding as tokens: [H * W, width], row-major over the map.
pub fn sine_position(h: usize, w: usize, width: usize, temperature: f32) -> HostTensor {
    let f = width / 2;
    let scale = 2.0 * std::f32::consts::PI;
    let dim_t: Vec<f32> = (0..f)
        .map(|i| temperature.powf((2 * (i / 2)) as f32 / f as f32))
        .collect();
    let axis = |p: f32, out: &mut Vec<f32>| {
        for (i, d) in dim_t.iter().enumerate() {
            let a = p / d;
            out.push(if i % 2 == 0 { a.sin() } else { a.cos() });
        }
    };
    let mut v = Vec::with_capacity(h * w * width);
    for row in 0..h {
        let y = (row + 1) as f32 / (h as f32 + 1e-6) * scale;
        for col in 0..w {
            let x = (col + 1) as f32 / (w as f32 + 1e-6) * scale;
            axis(y, &mut v);
            axis(x, &mut v);
        }
    }
    HostTensor::new(&[h * w, width], v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_channels_follow_the_formula() {
        let p = sine_position(2, 3, 8, 10000.0);
        assert_eq!(p.shape, [6, 8]);
        let two_pi = 2.0 * std::f32::consts::PI;
        // Token (row 1, col 2): y = 2 / 2 * 2 pi, x = 3 / 3 * 2 pi (up to the 1e-6).
        let t = &p.data[5 * 8..];
        let (y, x) = (2.0 / (2.0 + 1e-6) * two_pi, 3.0 / (3.0 + 1e-6) * two_pi);
        let want = [
            y.sin(),
            y.cos(),
            (y / 100.0).sin(),
            (y / 100.0).cos(),
            x.sin(),
            x.cos(),
            (x / 100.0).sin(),
            (x / 100.0).cos(),
        ];
        for (g, w) in t.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{t:?} vs {want:?}");
        }
    }
}
