//! What the CPU references share: splitting output rows over the machine's cores (each
//! row is computed by the same plain loop whichever thread runs it, so results do not
//! depend on the number of threads), and a dot product the compiler can vectorise.

/// Calls `f(row_index, row)` for every `row_len`-long row of `out`, in parallel.
pub fn for_each_row(out: &mut [f32], row_len: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let rows = out.len().checked_div(row_len).unwrap_or(0);
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(rows.max(1));
    if threads <= 1 || rows < 2 {
        for (i, row) in out.chunks_mut(row_len.max(1)).enumerate() {
            f(i, row);
        }
        return;
    }
    let per = rows.div_ceil(threads);
    std::thread::scope(|s| {
        for (t, chunk) in out.chunks_mut(per * row_len).enumerate() {
            let f = &f;
            s.spawn(move || {
                for (i, row) in chunk.chunks_mut(row_len).enumerate() {
                    f(t * per + i, row);
                }
            });
        }
    });
}

/// `sum(a[i] * b[i])` in f32 with eight interleaved partial sums (lane i % 8), added
/// up at the end: the order a SIMD unit sums in, which a plain sequential f32 sum forbids
/// the compiler to use.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    let mut acc = [0f32; 8];
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dot_matches_an_f64_sum() {
        for n in [0, 1, 7, 8, 9, 768, 1001] {
            let a: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0)
                .collect();
            let b: Vec<f32> = (0..n)
                .map(|i| ((i * 53 % 89) as f32 - 44.0) / 30.0)
                .collect();
            let want: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            let got = dot(&a, &b) as f64;
            assert!(
                (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                "n {n}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn every_row_is_visited_once_with_its_index() {
        for (rows, len) in [(0, 3), (1, 4), (7, 3), (1000, 1)] {
            let mut v = vec![0f32; rows * len];
            for_each_row(&mut v, len, |i, row| {
                row.iter_mut().for_each(|x| *x += i as f32 + 1.0)
            });
            for (i, row) in v.chunks(len.max(1)).enumerate() {
                assert!(row.iter().all(|&x| x == i as f32 + 1.0), "row {i}: {row:?}");
            }
        }
    }
}
