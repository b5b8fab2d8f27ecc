use super::*;
use crate::testing::{assert_close, assert_same_bits, gpu, json_f32s, run_plan, seed, Rng};

/// Random inputs for `opt` with `nq` queries; offsets of `spread` pixels push some
/// sampling points outside their maps.
fn inputs(opt: &DeformAttn, nq: usize, head_dim: usize, spread: f32, t: DType) -> [HostTensor; 4] {
    let mut rng = Rng::new(seed());
    let (h, s) = (opt.heads, opt.samples());
    let refs = HostTensor::new(&[nq, 2], (0..2 * nq).map(|_| rng.uniform()).collect());
    [
        rng.tensor(&[opt.values(), h * head_dim], 1.0, t),
        rng.tensor(&[nq, h * s * 2], spread, t),
        rng.tensor(&[nq, h * s], 1.0, t),
        refs,
    ]
}

/// `kernel`: how the value is read, and how many lanes share a query and head.
fn run_gpu(opt: &DeformAttn, x: &[HostTensor; 4], t: DType, kernel: (Reads, Lanes)) -> HostTensor {
    let mut pb = PlanBuilder::new(gpu());
    let ids = [
        pb.input("value", &x[0].shape, t),
        pb.input("offsets", &x[1].shape, t),
        pb.input("logits", &x[2].shape, t),
        pb.input("refs", &x[3].shape, DType::F32),
    ];
    let (so, sl) = (&x[1].shape, &x[2].shape);
    let dims = opt.check(&x[0].shape, so, sl, &x[3].shape).unwrap();
    let rows = [(x[0].shape[1], 0), (so[1], 0), (sl[1], 0)];
    let out = record(&mut pb, ids, dims, rows, opt, (Some(kernel.0), kernel.1)).unwrap();
    pb.keep(out);
    let plan = pb.finish().unwrap();
    let feed: Vec<(TensorId, &HostTensor)> = ids.iter().copied().zip(x.iter()).collect();
    run_plan(&plan, &feed, out)
}

/// Every read of `t` on every lane count.
fn kernels(t: DType) -> Vec<(Reads, Lanes)> {
    let reads = Reads::choices(t).iter();
    reads.flat_map(|&r| Lanes::ALL.map(|l| (r, l))).collect()
}

/// Each row's value, offsets, then logits, one row: the packed layout (a query per value
/// row).
fn pack(parts: &[HostTensor]) -> HostTensor {
    let nq = parts[0].shape[0];
    let width: usize = parts.iter().map(|p| p.shape[1]).sum();
    let mut d = Vec::with_capacity(nq * width);
    for q in 0..nq {
        for p in parts {
            d.extend_from_slice(&p.data[q * p.shape[1]..][..p.shape[1]]);
        }
    }
    HostTensor::new(&[nq, width], d)
}

/// [`run_gpu`] through [`deform_attn_packed`], the adapter's reads: the value packed in
/// front of the offsets and logits (`in_packed`), or a tensor of its own.
fn run_gpu_packed(
    opt: &DeformAttn,
    x: &[HostTensor; 4],
    t: DType,
    head_dim: usize,
    in_packed: bool,
) -> HostTensor {
    let packed = pack(&x[usize::from(!in_packed)..3]);
    let mut pb = PlanBuilder::new(gpu());
    let (vi, pi, ri) = (
        pb.input("value", &x[0].shape, t),
        pb.input("packed", &packed.shape, t),
        pb.input("refs", &x[3].shape, DType::F32),
    );
    let value = (!in_packed).then_some(vi);
    let out = deform_attn_packed(&mut pb, value, pi, ri, opt, head_dim).unwrap();
    pb.keep(out);
    let plan = pb.finish().unwrap();
    let mut feed = vec![(pi, &packed), (ri, &x[3])];
    if !in_packed {
        feed.push((vi, &x[0]));
    }
    run_plan(&plan, &feed, out)
}

#[test]
fn cpu_reference_matches_torch_grid_sample_fixture() {
    // tests/fixtures/deform_attn_torch.json: tools/make_deform_attn_fixture.py, PyTorch's
    // F.grid_sample(bilinear, zeros, align_corners=False) on three non-square levels.
    let fx: serde_json::Value =
        serde_json::from_str(include_str!("../../tests/fixtures/deform_attn_torch.json")).unwrap();
    let nums = |k: &str| json_f32s(&fx, k);
    let levels: Vec<(usize, usize)> = fx["levels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| {
            (
                l[0].as_u64().unwrap() as usize,
                l[1].as_u64().unwrap() as usize,
            )
        })
        .collect();
    let opt = DeformAttn {
        heads: fx["heads"].as_u64().unwrap() as usize,
        points: fx["points"].as_u64().unwrap() as usize,
        levels,
    };
    assert!(fx["points_partly_outside"].as_u64().unwrap() > 0);
    let refs = nums("refs");
    let nq = refs.len() / 2;
    let (h, s) = (opt.heads, opt.samples());
    let value = nums("value");
    let row = value.len() / opt.values();
    let x = [
        HostTensor::new(&[opt.values(), row], value),
        HostTensor::new(&[nq, h * s * 2], nums("offsets")),
        HostTensor::new(&[nq, h * s], nums("logits")),
        HostTensor::new(&[nq, 2], refs),
    ];
    let want = HostTensor::new(&[nq, row], nums("out"));
    let got = deform_attn_ref(&x[0], &x[1], &x[2], &x[3], &opt).unwrap();
    // Both f32; the sums run in a different order.
    assert_close("deform_attn_ref vs torch", &got, &want, 1e-5, 1e-5);
    // The GPU kernel in f32 on the same fixture, with each of its reads and lanes.
    for k in kernels(DType::F32) {
        let gpu_out = run_gpu(&opt, &x, DType::F32, k);
        assert_close(
            &format!("deform_attn gpu f32 {k:?} vs torch"),
            &gpu_out,
            &want,
            1e-5,
            1e-5,
        );
    }
}

#[test]
fn matches_reference_at_the_pixel_decoders_shapes() {
    // The real pixel decoder: 16x16, 32x32, 64x64, 8 heads x 32, 4 points, 5376 queries;
    // and an odd geometry (levels not multiples of anything, 3 queries short of a
    // workgroup multiple).
    let cases = [
        (
            DeformAttn {
                heads: 8,
                points: 4,
                levels: vec![(16, 16), (32, 32), (64, 64)],
            },
            32,
            None,
        ),
        (
            DeformAttn {
                heads: 3,
                points: 3,
                levels: vec![(5, 7), (3, 2), (9, 4)],
            },
            16,
            Some(61),
        ),
    ];
    for (opt, head_dim, nq) in cases {
        let nq = nq.unwrap_or(opt.values());
        let x = inputs(&opt, nq, head_dim, 4.0, DType::F16);
        let want = deform_attn_ref(&x[0], &x[1], &x[2], &x[3], &opt).unwrap();
        let mut one = None;
        for k in kernels(DType::F16) {
            let got = run_gpu(&opt, &x, DType::F16, k);
            // f16 output of an f32 sum of a dozen f16 terms.
            let what = format!("deform_attn {:?} {k:?}", opt.levels);
            assert_close(&what, &got, &want, 2e-3, 1e-2);
            // Every lane count sums each channel's terms in the same order, so the
            // outputs agree bit for bit with one lane's of the same read.
            match k.1 {
                Lanes::One => one = Some(got),
                _ => assert_same_bits(&what, &got, one.as_ref().unwrap()),
            }
        }
        // The offsets and logits packed into one [Nq, 3 heads L P] beside the value: the
        // same kernel at other strides, so the same bound.
        let got = run_gpu_packed(&opt, &x, DType::F16, head_dim, false);
        let what = format!("deform_attn_packed {:?}, value apart", opt.levels);
        assert_close(&what, &got, &want, 2e-3, 1e-2);
        // And the value in front of them, one [Nq, heads (head_dim + 3 L P)] (the pixel
        // decoder's layout, so a query per value row); unpacking is exact.
        let (x, want) = match nq == opt.values() {
            true => (x, want),
            false => {
                let x = inputs(&opt, opt.values(), head_dim, 4.0, DType::F16);
                let want = deform_attn_ref(&x[0], &x[1], &x[2], &x[3], &opt).unwrap();
                (x, want)
            }
        };
        let packed = pack(&x[..3]);
        assert_eq!(
            unpack(&opt, &packed, head_dim),
            [0, 1, 2].map(|i| x[i].clone())
        );
        let got = run_gpu_packed(&opt, &x, DType::F16, head_dim, true);
        let what = format!("deform_attn_packed {:?}", opt.levels);
        assert_close(&what, &got, &want, 2e-3, 1e-2);
    }
}

#[test]
fn points_far_outside_every_map_give_zero() {
    let opt = DeformAttn {
        heads: 2,
        points: 2,
        levels: vec![(4, 4), (2, 2)],
    };
    // Every read at both dtypes.
    for t in [DType::F16, DType::F32] {
        let mut x = inputs(&opt, 5, 8, 1.0, t);
        for v in x[1].data.iter_mut() {
            *v = 1e4 * v.signum();
        }
        for k in kernels(t) {
            let got = run_gpu(&opt, &x, t, k);
            let zero = got.data.iter().all(|&v| v == 0.0);
            assert!(zero, "{t:?} {k:?}: {:?}", &got.data[..8]);
        }
    }
}

#[test]
fn reference_points_are_pixel_centres() {
    let r = reference_points(&[(2, 4)]);
    assert_eq!(r.shape, [8, 2]);
    assert_eq!(&r.data[..4], &[0.125, 0.25, 0.375, 0.25]);
    assert_eq!(&r.data[14..], &[0.875, 0.75]);
}

#[test]
fn bad_shapes_are_errors() {
    let opt = DeformAttn {
        heads: 2,
        points: 4,
        levels: vec![(4, 4)],
    };
    let mut pb = PlanBuilder::new(gpu());
    let v = pb.input("v", &[15, 16], DType::F16);
    let o = pb.input("o", &[3, 16], DType::F16);
    let l = pb.input("l", &[3, 8], DType::F16);
    let r = pb.input("r", &[3, 2], DType::F32);
    let e = deform_attn(&mut pb, v, o, l, r, &opt)
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("deform_attn:") && e.contains("[15, 16]"),
        "{e}"
    );
}

#[test]
fn a_packed_input_of_the_wrong_width_or_rows_is_an_error() {
    let opt = DeformAttn {
        heads: 2,
        points: 4,
        levels: vec![(4, 4)],
    };
    let mut pb = PlanBuilder::new(gpu());
    // 16 value rows, 2 heads x 8 channels, 4 samples: 16 + 16 offsets + 8 logits a row.
    let r = pb.input("r", &[16, 2], DType::F32);
    let narrow = pb.input("p", &[16, 39], DType::F16);
    let e = deform_attn_packed(&mut pb, None, narrow, r, &opt, 8)
        .unwrap_err()
        .to_string();
    assert!(e.contains("packed [16, 39]") && e.contains("= 40"), "{e}");
    // A query per value row: 3 queries cannot be 16 rows of value.
    let (r3, few) = (
        pb.input("r3", &[3, 2], DType::F32),
        pb.input("f", &[3, 40], DType::F16),
    );
    let e = deform_attn_packed(&mut pb, None, few, r3, &opt, 8)
        .unwrap_err()
        .to_string();
    assert!(e.contains("the 16 value rows"), "{e}");
    // Beside a value of its own, the packed rows hold the offsets and logits alone.
    let v = pb.input("v", &[16, 16], DType::F16);
    let e = deform_attn_packed(&mut pb, Some(v), narrow, r, &opt, 8)
        .unwrap_err()
        .to_string();
    assert!(e.contains("packed [16, 39]") && e.contains("= 24"), "{e}");
}
