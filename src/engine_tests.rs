//! The engine's tests: frames in flight, shared weights and threads, memory bounds and
//! refusals, a lost device, repeated and odd frames.

use super::*;
use crate::model::network;
use crate::testing::gpu;

fn input_message(e: Error) -> String {
    match e {
        Error::Input(m) => m,
        e => panic!("not Error::Input: {e:?}"),
    }
}

#[test]
fn two_frames_in_flight_give_what_one_at_a_time_gives_and_tickets_are_checked() {
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &network::specs(&c), 3);
    let frames = [1, 2, 3].map(|s| Frame::synthetic(45, 80, s));
    let mut e = Engine::new(gpu(), &weights, &frames[0]).unwrap();
    let want: Vec<Output> = frames.iter().map(|f| e.run(f).unwrap()).collect();
    // Two in flight, redeemed out of order; a third is refused until one is.
    let t1 = e.submit(&frames[0]).unwrap();
    let t2 = e.submit(&frames[1]).unwrap();
    assert_eq!(e.in_flight(), 2);
    let m = input_message(e.submit(&frames[2]).unwrap_err());
    assert!(m.contains("2 frames are already in flight"), "{m}");
    let id2 = t2.id();
    let got2 = e.wait(t2).unwrap();
    let t3 = e.submit(&frames[2]).unwrap();
    let got1 = e.wait(t1).unwrap();
    let got3 = e.wait(t3).unwrap();
    for (got, want) in [(&got1, &want[0]), (&got2, &want[1]), (&got3, &want[2])] {
        assert_eq!(got.prob.data, want.prob.data);
        assert_eq!(got.road, want.road);
    }
    // A ticket waited for, or never handed out, is refused.
    for id in [id2, 99] {
        let m = input_message(e.wait(Ticket::from_id(id)).unwrap_err());
        assert!(m.contains(&format!("ticket {id} is not in flight")), "{m}");
    }
    assert_eq!(e.in_flight(), 0);
    // A frame of another size is refused before anything is submitted.
    let m = input_message(e.submit(&Frame::synthetic(46, 80, 1)).unwrap_err());
    assert!(m.contains("build another Engine"), "{m}");
}

#[test]
fn engines_sharing_weights_hold_one_copy_and_run_alike_on_two_threads() {
    // A context of its own, so that only these engines' bytes are counted.
    let ctx = Arc::new(GpuContext::new().unwrap());
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &network::specs(&c), 5);
    let frame = Frame::synthetic(45, 80, 5);
    let shared = GpuWeights::new();
    let b0 = ctx.bytes_created();
    let mut a = Engine::with_weights(&ctx, &weights, &shared, &frame).unwrap();
    let b1 = ctx.bytes_created();
    let mut b = Engine::with_weights(&ctx, &weights, &shared, &frame).unwrap();
    let b2 = ctx.bytes_created();
    let mut alone = Engine::new(&ctx, &weights, &frame).unwrap();
    let b3 = ctx.bytes_created();
    eprintln!(
        "bytes: first engine {}, second sharing {}, weights {}",
        b1 - b0,
        b2 - b1,
        shared.bytes()
    );
    // The second engine allocates all that the first did but the weights; one
    // that does not share allocates as much as the first.
    assert!(shared.bytes() > 0);
    assert_eq!((b1 - b0) - (b2 - b1), shared.bytes());
    assert_eq!(b3 - b2, b1 - b0);
    let want = alone.run(&frame).unwrap();
    let (fa, fb) = (frame.clone(), frame.clone());
    let ta = std::thread::spawn(move || a.run(&fa).unwrap());
    let tb = std::thread::spawn(move || b.run(&fb).unwrap());
    for got in [ta.join().unwrap(), tb.join().unwrap()] {
        assert_eq!(got.prob.data, want.prob.data);
        assert_eq!(got.weather, want.weather);
    }
}

#[test]
fn an_engine_moves_to_another_thread_and_fills_caller_buffers() {
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &network::specs(&c), 3);
    let frame = Frame::synthetic(45, 80, 4);
    let mut e = Engine::new(gpu(), &weights, &frame).unwrap();
    let want = e.run(&frame).unwrap();
    let f = frame.clone();
    let got = std::thread::spawn(move || e.run(&f).unwrap())
        .join()
        .unwrap();
    assert_eq!(got.prob.data, want.prob.data);
    // Caller buffers, poisoned first.
    let n = 45 * 80;
    let mut p = vec![f32::NAN; n];
    got.probability_into(&mut p).unwrap();
    assert_eq!(p, got.prob.data[n..2 * n]);
    let mut mono = vec![7u8; n];
    got.mask_into(&mut mono).unwrap();
    for (i, &m) in mono.iter().enumerate() {
        assert_eq!(m, if got.traversable(i) { 255 } else { 0 });
    }
    let mut rgb = vec![7u8; 3 * n];
    got.overlay_into(&frame.rgb, &mut rgb).unwrap();
    // A traversable pixel is 55% itself and 45% green; any other is itself.
    for i in [0, n / 2, n - 1] {
        let px = &frame.rgb.data[3 * i..3 * i + 3];
        let green = got.traversable(i);
        for ch in 0..3 {
            let tint = [px[ch], [0.0, 255.0, 0.0][ch]][green as usize];
            assert_eq!(rgb[3 * i + ch], (0.55 * px[ch] + 0.45 * tint).round() as u8);
        }
    }
    let m = input_message(got.mask_into(&mut mono[1..]).unwrap_err());
    assert!(
        m.contains("mask: a buffer of 3599 for a 80x45 frame, which needs 3600"),
        "{m}"
    );
    let m = input_message(got.probability_into(&mut p[..10]).unwrap_err());
    assert!(m.contains("needs 3600"), "{m}");
    let m = input_message(got.overlay_into(&frame.rgb, &mut rgb[..9]).unwrap_err());
    assert!(m.contains("needs 10800"), "{m}");
}

/// Each input's and intermediate's bytes in a tiny plan for a frame of `h` x `w`.
fn plan_bytes(w8: &Weights, h: usize, w: usize) -> Vec<(String, u64)> {
    let e = Engine::new(gpu(), w8, &Frame::synthetic(h, w, 0)).unwrap();
    e.model
        .plan
        .tensor_bytes()
        .map(|(l, b)| (l.to_string(), b))
        .collect()
}

#[test]
fn frame_sized_buffers_stay_within_the_bytes_per_pixel_bound() {
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &network::specs(&c), 1);
    // Two frames of 4x the pixels: the same plan, buffers that grow with the frame 4x.
    let (small, big) = (plan_bytes(&weights, 61, 97), plan_bytes(&weights, 122, 194));
    assert_eq!(small.len(), big.len());
    let mut worst = (0.0, String::new());
    for ((label, a), (_, b)) in small.iter().zip(&big) {
        if a == b {
            continue; // at the network's own resolution
        }
        // Padding to 4 bytes aside, a frame-sized buffer grows with the pixels.
        assert!(
            (*b as f64 - 4.0 * *a as f64).abs() <= 12.0,
            "`{label}`: {a} -> {b} bytes"
        );
        let per_pixel = *b as f64 / (122.0 * 194.0);
        if per_pixel > worst.0 {
            worst = (per_pixel, label.clone());
        }
    }
    eprintln!(
        "largest frame-sized buffer: `{}`, {:.2} bytes per pixel",
        worst.1, worst.0
    );
    // The bound is the largest such buffer, to within its 4-byte padding.
    assert!(worst.0 <= FRAME_BYTES_PER_PIXEL as f64 + 1e-3, "{worst:?}");
    assert!(
        worst.0 > FRAME_BYTES_PER_PIXEL as f64 - 0.5,
        "{worst:?}: the bound is loose"
    );
}

#[test]
fn a_frame_past_the_adapters_buffers_is_refused_naming_the_largest_it_takes() {
    // lavapipe's 128 MiB binding limit and a 9000x9000 frame (issue 14).
    let e = check_frame_size(9000, 9000, 134217728, "llvmpipe").unwrap_err();
    let Error::FrameTooLarge {
        max_pixels,
        max_width,
        max_height,
        ..
    } = e
    else {
        panic!("{e:?}")
    };
    assert_eq!(max_pixels, 134217728 / FRAME_BYTES_PER_PIXEL);
    assert!(max_width * max_height <= max_pixels as usize && max_width == max_height);
    let text = e.to_string();
    assert!(
        text.contains("9000x9000") && text.contains("llvmpipe"),
        "{text}"
    );
    assert!(check_frame_size(720, 1280, 134217728, "llvmpipe").is_ok());
    // On this adapter, through Engine::new: one pixel row past its limit.
    let ctx = gpu();
    let w = 4096;
    let h = (ctx.max_binding_bytes() / FRAME_BYTES_PER_PIXEL) as usize / w + 1;
    if h * w > 40_000_000 {
        eprintln!("skipped: this adapter binds {} bytes; a frame past it would need more host memory than this test takes", ctx.max_binding_bytes());
        return;
    }
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &network::specs(&c), 1);
    let frame = Frame::synthetic(h, w, 0);
    // Refused by the size check, which Engine::new runs before recording anything.
    let e = Engine::new(ctx, &weights, &frame).err().expect("refused");
    assert!(matches!(e, Error::FrameTooLarge { .. }), "{e}");
}

#[test]
fn a_destroyed_device_is_device_lost_and_a_new_context_runs_the_same_frame() {
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &network::specs(&c), 2);
    let frame = Frame::synthetic(45, 80, 0);
    // A context of its own: the shared one must outlive this test.
    let ctx = Arc::new(GpuContext::new().unwrap());
    let mut engine = Engine::new(&ctx, &weights, &frame).unwrap();
    let want = engine.run(&frame).unwrap();
    ctx.device.destroy();
    let e = engine.run(&frame).unwrap_err();
    assert!(matches!(e, Error::DeviceLost { .. }), "{e:?}");
    assert!(e.to_string().contains("new GpuContext"), "{e}");
    drop(engine);
    let fresh = Arc::new(GpuContext::new().unwrap());
    let got = Engine::new(&fresh, &weights, &frame)
        .unwrap()
        .run(&frame)
        .unwrap();
    // The same plan on the same adapter: the same bits.
    assert_eq!(got.prob.data, want.prob.data);
}

#[test]
fn two_hundred_frames_through_one_engine_allocate_nothing_and_repeat_bit_for_bit() {
    // Issue 14's soak in CI (the 10,000-frame run is `cargo bench --bench soak`).
    let s = crate::testing::soak(200).unwrap();
    eprintln!("{s:?}");
    assert_eq!(s.mismatches, 0, "outputs changed for the same input");
    assert_eq!(s.buffers.0, s.buffers.1, "buffers created per frame");
    assert_eq!(s.bytes.0, s.bytes.1);
}

#[test]
fn tiny_odd_and_depthless_frames_give_finite_maps_of_their_size() {
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &network::specs(&c), 3);
    let mut zero = Frame::synthetic(9, 14, 0);
    if let NormalSource::Depth { depth, .. } = &mut zero.normal {
        depth.data.fill(0.0); // no depth anywhere: D2NT's zero normals
    }
    for frame in [Frame::synthetic(1, 1, 0), Frame::synthetic(5, 7, 0), zero] {
        let (h, w) = frame.size().unwrap();
        let out = Engine::new(gpu(), &weights, &frame)
            .unwrap()
            .run(&frame)
            .unwrap();
        assert_eq!(out.prob.shape, [2, h, w]);
        assert!(out.prob.data.iter().all(|v| v.is_finite()), "{h}x{w}");
    }
}
