//! Splitting a CPU reference's output rows over the machine's cores. Each row is
//! computed by the same plain loop whichever thread runs it, so results do not depend on
//! the number of threads.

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

#[cfg(test)]
mod tests {
    use super::*;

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
