//! Tests of plans: reuse without allocation, and the errors a bad graph gets.

use super::*;
use crate::ops::elementwise::{unary, Unary};
use crate::ops::layer_norm::layer_norm;
use crate::ops::matmul::{matmul, Matmul};
use crate::testing::{gpu, Rng};

/// A chain x -> matmul -> gelu -> layer_norm -> scale: four temporaries.
fn chain(pb: &mut PlanBuilder) -> (TensorId, TensorId) {
    let mut rng = Rng::new(7);
    let x = pb.input("x", &[33, 40], DType::F16);
    let w = pb.constant("w", &rng.tensor(&[40, 24], 0.2, DType::F16), DType::F16);
    let g = pb.constant("g", &rng.tensor(&[24], 1.0, DType::F16), DType::F16);
    let h = matmul(pb, x, w, &Matmul::default()).unwrap();
    let h = unary(pb, h, Unary::Gelu, DType::F16).unwrap();
    let h = layer_norm(pb, h, g, g, 1e-5, None).unwrap();
    let y = unary(pb, h, Unary::Scale(0.5), DType::F32).unwrap();
    pb.keep(y);
    (x, y)
}

#[test]
fn running_a_built_plan_again_allocates_nothing() {
    // A context of its own, so no other test's buffers are counted.
    let ctx = GpuContext::new().unwrap();
    let mut pb = PlanBuilder::new(&ctx);
    let (x, y) = chain(&mut pb);
    let plan = pb.finish().unwrap();
    assert!(
        plan.arena.slot_bytes.len() < 4,
        "four chained temporaries need fewer than four buffers"
    );
    let input = Rng::new(8).tensor(&[33, 40], 1.0, DType::F16);
    plan.write(&ctx, x, &input.data).unwrap();
    let (buffers, pipelines) = (ctx.buffers_created(), ctx.pipelines.len());
    for _ in 0..2 {
        plan.run(&ctx).unwrap();
    }
    ctx.wait().unwrap();
    assert_eq!(ctx.buffers_created(), buffers, "run() created buffers");
    assert_eq!(ctx.pipelines.len(), pipelines, "run() compiled pipelines");
    let first = plan.read(&ctx, y).unwrap();
    plan.poison(&ctx);
    plan.run(&ctx).unwrap();
    assert_eq!(
        plan.read(&ctx, y).unwrap(),
        first,
        "a second run must give the same result"
    );
}

#[test]
fn binding_one_tensor_read_only_and_read_write_is_refused() {
    let mut pb = PlanBuilder::new(gpu());
    let t = pb.temp("t", &[4], DType::F32);
    let src = ShaderSource::new("any", "main", &[]);
    let e = pb
        .dispatch("bad", src, vec![Bind::Read(t), Bind::Write(t)], [1, 1, 1])
        .unwrap_err();
    assert!(
        e.to_string().contains("both read-only and read-write"),
        "{e}"
    );
}

#[test]
fn writing_an_input_and_reading_before_writing_are_refused() {
    let mut pb = PlanBuilder::new(gpu());
    let x = pb.input("x", &[4], DType::F32);
    let src = ShaderSource::new("any", "main", &[]);
    let e = pb
        .dispatch("w", src.clone(), vec![Bind::Write(x)], [1, 1, 1])
        .unwrap_err();
    assert!(e.to_string().contains("input or constant"), "{e}");
    let t = pb.temp("t", &[4], DType::F32);
    let u = pb.temp("u", &[4], DType::F32);
    pb.dispatch("r", src, vec![Bind::Read(t), Bind::Write(u)], [1, 1, 1])
        .unwrap();
    let e = pb
        .finish()
        .err()
        .expect("read before write must fail")
        .to_string();
    assert!(e.contains("reads `t` before any dispatch writes it"), "{e}");
}

#[test]
fn unkept_temporaries_cannot_be_read() {
    let mut pb = PlanBuilder::new(gpu());
    let x = pb.input("x", &[8], DType::F16);
    let h = unary(&mut pb, x, Unary::Gelu, DType::F16).unwrap();
    let y = unary(&mut pb, h, Unary::Silu, DType::F16).unwrap();
    pb.keep(y);
    let plan = pb.finish().unwrap();
    let e = plan.read(gpu(), h).unwrap_err().to_string();
    assert!(e.contains("was not kept"), "{e}");
}

#[test]
fn a_view_reads_its_root_keeps_it_alive_and_conflicts_with_it() {
    use crate::ops::layout::reshape;
    let mut rng = Rng::new(9);
    let mut pb = PlanBuilder::new(gpu());
    let x = pb.input("x", &[6, 4], DType::F32);
    let h = unary(&mut pb, x, Unary::Scale(2.0), DType::F32).unwrap();
    let before = pb.len();
    let v = reshape(&mut pb, h, &[3, 8]).unwrap();
    assert_eq!(pb.len(), before, "a reshape records no dispatch");
    assert_eq!(pb.shape(v), [3, 8]);
    // More temporaries after the view: the arena must not hand h's memory to them
    // while v is still to be read.
    let mut t = unary(&mut pb, x, Unary::Scale(3.0), DType::F32).unwrap();
    for _ in 0..3 {
        t = unary(&mut pb, t, Unary::Scale(1.0), DType::F32).unwrap();
    }
    let y = unary(&mut pb, v, Unary::Scale(0.5), DType::F32).unwrap();
    pb.keep(y);
    pb.keep(t);
    // Reading the view while writing its root in one dispatch is refused.
    let src = ShaderSource::new("any", "main", &[]);
    let e = pb
        .dispatch("bad", src, vec![Bind::Read(v), Bind::Write(h)], [1, 1, 1])
        .unwrap_err();
    assert!(
        e.to_string().contains("both read-only and read-write"),
        "{e}"
    );
    let plan = pb.finish().unwrap();
    let input = rng.tensor(&[6, 4], 1.0, DType::F32);
    plan.write(gpu(), x, &input.data).unwrap();
    plan.poison(gpu());
    plan.run(gpu()).unwrap();
    let got = plan.read(gpu(), y).unwrap();
    assert_eq!(got.shape, [3, 8]);
    assert_eq!(got.data, input.data, "2x then 0.5x of the same elements");
}

#[test]
fn row_views_bind_inside_their_root_where_aligned() {
    let mut rng = Rng::new(10);
    let align = gpu().limits.min_storage_buffer_offset_alignment as usize;
    // Rows of exactly one alignment unit of f32, so every row start is aligned; and a
    // row of 3 f32, whose odd starts are not.
    let cols = align / 4;
    let mut pb = PlanBuilder::new(gpu());
    let x = pb.input("x", &[7, cols], DType::F32);
    let h = unary(&mut pb, x, Unary::Scale(2.0), DType::F32).unwrap();
    let v = pb.view_rows("rows 2..5", h, 2, 3).expect("aligned rows");
    let vv = pb
        .view_rows("row 1 of those", v, 1, 1)
        .expect("a view of a view");
    let before = pb.len();
    assert_eq!(pb.shape(v), [3, cols]);
    assert_eq!(pb.len(), before, "a view records no dispatch");
    let y = unary(&mut pb, v, Unary::Scale(0.5), DType::F32).unwrap();
    let z = unary(&mut pb, vv, Unary::Scale(1.0), DType::F32).unwrap();
    pb.keep(y);
    pb.keep(z);
    let odd = pb.input("odd", &[8, 3], DType::F32);
    assert!(pb.view_rows("unaligned", odd, 1, 2).is_none());
    assert!(pb.view_rows("past the end", h, 5, 3).is_none());
    let plan = pb.finish().unwrap();
    let input = rng.tensor(&[7, cols], 1.0, DType::F32);
    plan.write(gpu(), x, &input.data).unwrap();
    plan.poison(gpu());
    plan.run(gpu()).unwrap();
    assert_eq!(
        plan.read(gpu(), y).unwrap().data,
        input.data[2 * cols..5 * cols]
    );
    let doubled: Vec<f32> = input.data[3 * cols..4 * cols]
        .iter()
        .map(|v| 2.0 * v)
        .collect();
    assert_eq!(plan.read(gpu(), z).unwrap().data, doubled);
}

#[test]
fn dispatches_whose_outputs_nothing_uses_are_dropped() {
    // x -> a (kept) and x -> b -> c (read by nothing): b and c's dispatches go, and a view
    // of a root read later keeps the dispatch that writes the root.
    let mut pb = PlanBuilder::new(gpu());
    let x = pb.input("x", &[6, 8], DType::F16);
    let a = unary(&mut pb, x, Unary::Gelu, DType::F16).unwrap();
    let b = unary(&mut pb, x, Unary::Silu, DType::F16).unwrap();
    let _c = unary(&mut pb, b, Unary::Sigmoid, DType::F16).unwrap();
    let r = unary(&mut pb, x, Unary::OneMinus, DType::F16).unwrap();
    let rows = pb
        .view_rows("rows", r, 0, 6)
        .expect("the whole tensor is aligned");
    let d = unary(&mut pb, rows, Unary::Scale(2.0), DType::F32).unwrap();
    pb.keep(a);
    pb.keep(d);
    let plan = pb.finish().unwrap();
    let ops: Vec<&str> = plan.paths().map(|(l, _)| l).collect();
    assert_eq!(ops.len(), 3, "{ops:?}");
    assert!(
        ops.iter()
            .all(|l| !l.starts_with("Silu") && !l.starts_with("Sigmoid")),
        "{ops:?}"
    );
    let input = Rng::new(9).tensor(&[6, 8], 1.0, DType::F16);
    plan.write(gpu(), x, &input.data).unwrap();
    plan.poison(gpu());
    plan.run(gpu()).unwrap();
    let want: Vec<f32> = input.data.iter().map(|v| 2.0 * (1.0 - v)).collect();
    let got = plan.read(gpu(), d).unwrap();
    let worst = got
        .data
        .iter()
        .zip(&want)
        .map(|(g, w)| (g - w).abs())
        .fold(0.0, f32::max);
    // 1 - x written as f16 (half an ulp of values up to ~4), doubled.
    assert!(worst <= 4e-3, "the kept chain ran: worst {worst}");
}
