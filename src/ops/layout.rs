//! Data movement between ops: transposing a matrix (tokens [N, C] to a feature map
//! [C, N] and back), taking a range of rows (patch tokens without CLS), and stacking rows
//! (CLS before the patch tokens), or the tokens of several maps (the pixel decoder's
//! levels). Values are copied exactly.

use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/copy.wgsl");
const CONCAT: &str = include_str!("../../shaders/concat.wgsl");
/// Parts one dispatch of [`concat_rows`] stacks (concat.wgsl's x0 to x3).
const CONCAT_PARTS: usize = 4;

/// `vec4`: elements move four at a time (`T` is `vec4` of the dtype, or for f16 the two
/// u32 words that hold four: the same 8 bytes, which lavapipe moves as two components
/// instead of four, 1.5 to 1.7 times as fast on Mesa 22.3 and the same on Mesa 26).
fn source(transpose: bool, t: DType, vec4: bool) -> ShaderSource {
    ShaderSource::new("copy", "main", &[SHADER])
        .bool("TRANSPOSE", transpose)
        .alias("T", &element(t, vec4))
}

/// The element copy.wgsl and concat.wgsl move: one of `t`, or four (see [`source`]).
fn element(t: DType, vec4: bool) -> String {
    match vec4 {
        true if t == DType::F16 => "vec2<u32>".to_string(),
        true => format!("vec4<{}>", t.wgsl()),
        false => t.wgsl().to_string(),
    }
}

fn concat_source(t: DType, vec4: bool, maps: bool) -> ShaderSource {
    ShaderSource::new("concat", "main", &[CONCAT])
        .alias("T", &element(t, vec4))
        .bool("MAPS", maps)
}

/// Every variant the ops below create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut v = Vec::new();
    for t in [DType::F16, DType::F32] {
        v.push(source(true, t, false));
        v.push(source(false, t, false));
        v.push(source(false, t, true));
        v.push(concat_source(t, false, false));
        v.push(concat_source(t, true, false));
        v.push(concat_source(t, false, true));
    }
    v
}

/// A [rows, cols] view of a tensor: the first dim against all the others, so tokens
/// [N, C] are N rows and a feature map [C, H, W] is C rows of H*W.
fn as_matrix(pb: &PlanBuilder, x: TensorId, op: &'static str) -> Result<(usize, usize)> {
    let s = pb.shape(x);
    match s.len() {
        0 => Err(shape_err(op, format!("`{}` is a scalar", pb.label(x)))),
        _ => Ok((s[0], s[1..].iter().product())),
    }
}

/// Copies a rows x cols block of `x` into `y` at the given offsets and strides (in
/// elements); four elements at a time where every one of those is a multiple of 4 and
/// both tensors start 16-byte aligned, not transposing.
#[allow(clippy::too_many_arguments)]
fn copy(
    pb: &mut PlanBuilder,
    label: &str,
    x: TensorId,
    y: TensorId,
    rows: usize,
    cols: usize,
    src: (usize, usize),
    dst: (usize, usize),
    transpose: bool,
) -> Result<()> {
    let dims = [rows, cols, src.0, src.1, dst.0, dst.1];
    let vec4 = !transpose
        && dims[1..].iter().all(|d| d.is_multiple_of(4))
        && pb.vec4_aligned(x)
        && pb.vec4_aligned(y);
    let unit = if vec4 { 4 } else { 1 };
    let params = dims
        .iter()
        .enumerate()
        .map(|(i, &v)| if i == 0 { v as u32 } else { (v / unit) as u32 })
        .collect();
    let groups = grid_1d(pb.ctx(), ((rows * cols / unit) as u32).div_ceil(WG_1D));
    pb.dispatch(
        label,
        source(transpose, pb.dtype(x), vec4),
        vec![Bind::Params(params), Bind::Read(x), Bind::Write(y)],
        groups,
    )
}

/// `x` viewed as [d0, rest] → [rest, d0]; `out_shape` reshapes the result (its element
/// count must match): tokens [1024, 768] → a feature map [768, 32, 32], and back. A
/// vector's transpose ([1, n] or [n, 1]) is a view of `x`, recording no dispatch.
pub fn transpose(pb: &mut PlanBuilder, x: TensorId, out_shape: &[usize]) -> Result<TensorId> {
    let (rows, cols) = as_matrix(pb, x, "transpose")?;
    if out_shape.iter().product::<usize>() != rows * cols {
        return Err(shape_err(
            "transpose",
            format!(
                "{:?} transposed cannot be viewed as {out_shape:?}",
                pb.shape(x)
            ),
        ));
    }
    let label = format!("transpose({})", pb.short(x));
    if rows == 1 || cols == 1 {
        // A vector's transpose has its memory unchanged: a view, no dispatch.
        return Ok(pb.view(&label, x, out_shape));
    }
    let y = pb.temp(&label, out_shape, pb.dtype(x));
    copy(pb, &label, x, y, rows, cols, (cols, 0), (rows, 0), true)?;
    Ok(y)
}

/// Rows `start..start + count` of `x` [rows, C]: a view of `x`'s memory where the
/// adapter can bind it there ([`PlanBuilder::view_rows`]), else a copy.
pub fn slice_rows(
    pb: &mut PlanBuilder,
    x: TensorId,
    start: usize,
    count: usize,
) -> Result<TensorId> {
    let (rows, cols) = as_matrix(pb, x, "slice_rows")?;
    if count == 0 || start + count > rows {
        return Err(shape_err(
            "slice_rows",
            format!("rows {start}..{} of {:?}", start + count, pb.shape(x)),
        ));
    }
    let label = format!("rows({}, {start}..{})", pb.short(x), start + count);
    if let Some(v) = pb.view_rows(&label, x, start, count) {
        return Ok(pb.view(&label, v, &[count, cols]));
    }
    let y = pb.temp(&label, &[count, cols], pb.dtype(x));
    copy(
        pb,
        &label,
        x,
        y,
        count,
        cols,
        (cols, start * cols),
        (cols, 0),
        false,
    )?;
    Ok(y)
}

/// A copy of `x` in memory of its own, by the copy kernel (what [`slice_rows`] runs
/// where it cannot view): the memory-bound reference of the kernel benchmarks.
pub fn copy_of(pb: &mut PlanBuilder, x: TensorId) -> Result<TensorId> {
    let (rows, cols) = as_matrix(pb, x, "copy")?;
    let label = format!("copy({})", pb.short(x));
    let shape = pb.shape(x).to_vec();
    let y = pb.temp(&label, &shape, pb.dtype(x));
    copy(pb, &label, x, y, rows, cols, (cols, 0), (cols, 0), false)?;
    Ok(y)
}

/// The rows of every part, stacked: [sum rows, C]; one dispatch per four parts
/// (`shaders/concat.wgsl`).
pub fn concat_rows(pb: &mut PlanBuilder, parts: &[TensorId]) -> Result<TensorId> {
    stack(pb, parts, false)
}

/// The tokens of every map [C, ...] (its pixels as rows [n, C]), stacked: [sum n, C];
/// one dispatch per four maps. The same as [`transpose`] of each, then [`concat_rows`].
pub fn concat_tokens(pb: &mut PlanBuilder, maps: &[TensorId]) -> Result<TensorId> {
    stack(pb, maps, true)
}

/// [`concat_rows`], or with `maps` [`concat_tokens`].
fn stack(pb: &mut PlanBuilder, parts: &[TensorId], maps: bool) -> Result<TensorId> {
    let op = if maps { "concat_tokens" } else { "concat_rows" };
    let dims: Vec<(usize, usize)> = parts
        .iter()
        .map(|&p| as_matrix(pb, p, op).map(|(r, c)| if maps { (c, r) } else { (r, c) }))
        .collect::<Result<_>>()?;
    let cols = dims.first().map(|d| d.1).unwrap_or(0);
    let t = parts.first().map(|&p| pb.dtype(p));
    if parts.is_empty()
        || dims.iter().any(|d| d.1 != cols)
        || parts.iter().any(|&p| Some(pb.dtype(p)) != t)
    {
        let shapes: Vec<Vec<usize>> = parts.iter().map(|&p| pb.shape(p).to_vec()).collect();
        return Err(shape_err(
            op,
            format!("parts {shapes:?} need equal widths and dtypes"),
        ));
    }
    let total: usize = dims.iter().map(|d| d.0).sum();
    let label = format!(
        "{}({})",
        if maps { "concat_tokens" } else { "concat" },
        parts
            .iter()
            .map(|&p| pb.short(p))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let y = pb.temp(&label, &[total, cols], pb.dtype(parts[0]));
    // Four parts a dispatch, four elements an invocation where every part allows.
    let mut row0 = 0;
    for (group, dims) in parts.chunks(CONCAT_PARTS).zip(dims.chunks(CONCAT_PARTS)) {
        let vec4 = !maps
            && cols.is_multiple_of(4)
            && pb.vec4_aligned(y)
            && group.iter().all(|&p| pb.vec4_aligned(p));
        let unit = if vec4 { 4 } else { 1 };
        let rows: usize = dims.iter().map(|d| d.0).sum();
        // Each part's first row, counted from the group's; `rows` for absent parts.
        let mut firsts = [rows as u32; CONCAT_PARTS];
        let mut at = 0;
        for (i, d) in dims.iter().enumerate() {
            firsts[i] = at as u32;
            at += d.0;
        }
        let mut params = vec![(cols / unit) as u32, rows as u32, row0 as u32];
        params.extend(&firsts[1..]);
        let mut binds = vec![Bind::Params(params)];
        binds.extend(
            (0..CONCAT_PARTS).map(|i| group.get(i).map_or(Bind::Unused, |&p| Bind::Read(p))),
        );
        binds.push(Bind::Write(y));
        let groups = grid_1d(pb.ctx(), ((rows * cols / unit) as u32).div_ceil(WG_1D));
        pb.dispatch(
            &label,
            concat_source(pb.dtype(y), vec4, maps),
            binds,
            groups,
        )?;
        row0 += rows;
    }
    Ok(y)
}

/// The same elements under another shape: a view of `x`'s memory (no dispatch).
pub fn reshape(pb: &mut PlanBuilder, x: TensorId, shape: &[usize]) -> Result<TensorId> {
    let n: usize = pb.shape(x).iter().product();
    if shape.iter().product::<usize>() != n || n == 0 {
        return Err(shape_err(
            "reshape",
            format!("{:?} cannot be viewed as {shape:?}", pb.shape(x)),
        ));
    }
    let label = format!("reshape({})", pb.short(x));
    Ok(pb.view(&label, x, shape))
}

/// CPU reference of [`transpose`].
pub fn transpose_ref(x: &HostTensor, out_shape: &[usize]) -> HostTensor {
    let rows = x.shape[0];
    let cols = x.numel() / rows;
    let mut y = vec![0f32; x.numel()];
    for r in 0..rows {
        for c in 0..cols {
            y[c * rows + r] = x.data[r * cols + c];
        }
    }
    HostTensor::new(out_shape, y)
}

/// CPU reference of [`slice_rows`].
pub fn slice_rows_ref(x: &HostTensor, start: usize, count: usize) -> HostTensor {
    let cols = x.numel() / x.shape[0];
    HostTensor::new(
        &[count, cols],
        x.data[start * cols..(start + count) * cols].to_vec(),
    )
}

/// CPU reference of [`concat_tokens`]: each map transposed, then stacked.
pub fn concat_tokens_ref(maps: &[&HostTensor]) -> HostTensor {
    let tokens: Vec<HostTensor> = maps
        .iter()
        .map(|m| {
            let n = m.numel() / m.shape[0];
            transpose_ref(m, &[n, m.shape[0]])
        })
        .collect();
    concat_rows_ref(&tokens.iter().collect::<Vec<_>>())
}

/// CPU reference of [`concat_rows`].
pub fn concat_rows_ref(parts: &[&HostTensor]) -> HostTensor {
    let cols = parts[0].numel() / parts[0].shape[0];
    let data: Vec<f32> = parts.iter().flat_map(|p| p.data.iter().copied()).collect();
    HostTensor::new(&[data.len() / cols, cols], data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{gpu, run_plan, seed, Rng};

    #[test]
    fn cls_concat_slice_and_transpose_copy_exactly() {
        // EVA02 at 512: CLS + 1024 patch tokens of 768; odd sizes; and 12 channels, whose
        // rows, like 768's, move four elements at a time.
        let mut rng = Rng::new(seed());
        for (n, c, grid) in [(1024, 768, 32), (49, 5, 7), (9, 12, 3)] {
            let cls = rng.tensor(&[1, c], 1.0, DType::F16);
            let tokens = rng.tensor(&[n, c], 1.0, DType::F16);
            let mut pb = PlanBuilder::new(gpu());
            let (ci, ti) = (
                pb.input("cls", &[1, c], DType::F16),
                pb.input("tokens", &[n, c], DType::F16),
            );
            let all = concat_rows(&mut pb, &[ci, ti]).unwrap();
            let patches = slice_rows(&mut pb, all, 1, n).unwrap();
            let map = transpose(&mut pb, patches, &[c, grid, grid]).unwrap();
            let flat = reshape(&mut pb, map, &[c, grid * grid]).unwrap();
            let back = transpose(&mut pb, flat, &[n, c]).unwrap();
            for t in [all, map, back] {
                pb.keep(t);
            }
            let plan = pb.finish().unwrap();
            let got_back = run_plan(&plan, &[(ci, &cls), (ti, &tokens)], back);
            let want_all = concat_rows_ref(&[&cls, &tokens]);
            let same = |a: &HostTensor, b: &HostTensor| a.shape == b.shape && a.data == b.data;
            assert!(
                same(&plan.read(gpu(), all).unwrap(), &want_all),
                "concat_rows"
            );
            let want_map = transpose_ref(&slice_rows_ref(&want_all, 1, n), &[c, grid, grid]);
            assert!(
                same(&plan.read(gpu(), map).unwrap(), &want_map),
                "slice_rows + transpose"
            );
            assert!(same(&got_back, &tokens), "transposing back");
        }
    }

    #[test]
    fn a_vectors_transpose_is_a_view_of_the_same_values() {
        // The scene anchors' distributions [1, n] as columns, and a column back to a row.
        let mut rng = Rng::new(seed());
        for (shape, out) in [([1, 7], [7, 1]), ([5, 1], [1, 5])] {
            let x = rng.tensor(&shape, 1.0, DType::F32);
            let mut pb = PlanBuilder::new(gpu());
            let xi = pb.input("x", &shape, DType::F32);
            let y = transpose(&mut pb, xi, &out).unwrap();
            assert_eq!(pb.len(), 0, "no dispatch for {shape:?}");
            assert_eq!(pb.shape(y), out);
            pb.keep(y);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(xi, &x)], y);
            assert_eq!(got, transpose_ref(&x, &out));
        }
    }

    #[test]
    fn concat_of_many_parts_copies_exactly() {
        // The pixel decoder's three levels (rows of 256, four at a time), and six parts
        // of odd rows and 7 columns (one at a time), over two dispatches.
        let mut rng = Rng::new(seed());
        for (rows, c) in [(&[3600, 900, 240][..], 256), (&[5, 1, 9, 2, 13, 3][..], 7)] {
            let parts: Vec<HostTensor> = rows
                .iter()
                .map(|&r| rng.tensor(&[r, c], 1.0, DType::F16))
                .collect();
            let mut pb = PlanBuilder::new(gpu());
            let ids: Vec<TensorId> = parts
                .iter()
                .enumerate()
                .map(|(i, p)| pb.input(&format!("part{i}"), &p.shape, DType::F16))
                .collect();
            let all = concat_rows(&mut pb, &ids).unwrap();
            assert_eq!(pb.len(), rows.len().div_ceil(CONCAT_PARTS));
            pb.keep(all);
            let plan = pb.finish().unwrap();
            let inputs: Vec<(TensorId, &HostTensor)> = ids.iter().copied().zip(&parts).collect();
            let got = run_plan(&plan, &inputs, all);
            let want = concat_rows_ref(&parts.iter().collect::<Vec<_>>());
            assert_eq!(got.shape, want.shape);
            assert!(got.data == want.data, "concat of {rows:?} x {c}");
        }
    }

    #[test]
    fn the_tokens_of_many_maps_stack_exactly() {
        // The pixel decoder's three levels [256, 16, 16], [256, 32, 32], [256, 64, 64]
        // (coarse first); and five maps of 7 channels and odd sizes, over two dispatches.
        let mut rng = Rng::new(seed());
        let real: Vec<Vec<usize>> = vec![vec![256, 16, 16], vec![256, 32, 32], vec![256, 64, 64]];
        let odd: Vec<Vec<usize>> = [5, 1, 9, 2, 13].iter().map(|&n| vec![7, n]).collect();
        for shapes in [real, odd] {
            let maps: Vec<HostTensor> = shapes
                .iter()
                .map(|s| rng.tensor(s, 1.0, DType::F16))
                .collect();
            let mut pb = PlanBuilder::new(gpu());
            let ids: Vec<TensorId> = maps
                .iter()
                .enumerate()
                .map(|(i, m)| pb.input(&format!("map{i}"), &m.shape, DType::F16))
                .collect();
            let all = concat_tokens(&mut pb, &ids).unwrap();
            assert_eq!(pb.len(), shapes.len().div_ceil(CONCAT_PARTS));
            pb.keep(all);
            let plan = pb.finish().unwrap();
            let inputs: Vec<(TensorId, &HostTensor)> = ids.iter().copied().zip(&maps).collect();
            let got = run_plan(&plan, &inputs, all);
            let want = concat_tokens_ref(&maps.iter().collect::<Vec<_>>());
            assert_eq!(got, want, "tokens of {shapes:?}");
        }
    }

    #[test]
    fn out_of_range_rows_are_an_error() {
        let mut pb = PlanBuilder::new(gpu());
        let x = pb.input("x", &[10, 4], DType::F16);
        let e = slice_rows(&mut pb, x, 5, 6).unwrap_err().to_string();
        assert!(
            e.starts_with("slice_rows:") && e.contains("5..11") && e.contains("[10, 4]"),
            "{e}"
        );
        let y = pb.input("y", &[2, 3], DType::F16);
        assert!(concat_rows(&mut pb, &[x, y])
            .unwrap_err()
            .to_string()
            .contains("equal widths"));
    }
}
