//! Issue 10's measurement: where the GPU plan's error against the f32 CPU reference
//! enters. One real-size frame (the authors' golden where present) on the CPU, then one
//! GPU frame per [`Precision`]: every step in f16, each candidate step alone in f32, all
//! in f32 but the GEMM inputs, and the engine's default. Run by hand on each adapter:
//!
//! ```text
//! cargo test --release --lib precision_table -- --ignored --nocapture
//! tools/mesa26.sh run target/release/deps/otdrive-HASH precision_table --ignored --nocapture
//! ```
//!
//! A row: the step in f32, the class logits' and mask logits' max-abs error against the
//! CPU reference per prediction, flipped attention-mask entries per layer, the final map's
//! max-abs against the CPU; then against the authors' golden the final map's max-abs,
//! mean-abs and argmax agreement, and the 128x128 map's max-abs; the frame's wall time.
//!
//! `OTDRIVE_CPU_DUMPS=FILE` keeps the CPU reference's dumps in FILE between runs (the
//! CPU frame takes minutes; its result does not depend on the adapter), and
//! `OTDRIVE_PRECISION_RUNS=all f16,default` runs only the rows named, and
//! `OTDRIVE_PRECISION_FEATURES=1` prints the feature dumps' errors for every row (not only
//! the first).

use std::path::PathBuf;

use crate::model::dump;
use crate::model::golden_tests as golden;
use crate::model::network::tests::{argmax_agreement, cpu_frame, gpu_frame_with, real_size_case};
use crate::model::precision::Precision;
use crate::tensor::HostTensor;
use crate::testing::{gpu, stats};

fn max_abs(a: &HostTensor, b: &HostTensor) -> f64 {
    stats(&a.data, &b.data).max_abs
}

#[test]
#[ignore = "a measurement (issue 10): one CPU and eleven GPU real-size frames, 15-30 minutes"]
fn precision_table() {
    let (c, weights, input, golden_dir) = real_size_case();
    let cache = std::env::var_os("OTDRIVE_CPU_DUMPS").map(PathBuf::from);
    let want = match cache.as_ref().filter(|p| p.exists()) {
        Some(p) => dump::read(p).unwrap(),
        None => {
            let d = cpu_frame(&c, &weights, &input);
            if let Some(p) = &cache {
                dump::write(p, &d).unwrap();
            }
            d
        }
    };
    // The golden's output maps: (seg.logits128, seg.prob).
    let golden_maps = golden_dir.as_ref().map(|dir| {
        let g = dump::read(&dir.join("golden.safetensors")).unwrap();
        let as_dump = |d: &str, n: &str| HostTensor::new(&want[d].shape, g[n].data.clone());
        (
            as_dump("seg.logits128", "seg.logits_128"),
            as_dump("seg.prob", "seg.logits_out"),
        )
    });
    let mut runs = vec![("all f16", Precision::F16)];
    for step in Precision::STEPS {
        runs.push((step, Precision::only(step).unwrap()));
    }
    // All in f32 but the GEMM inputs: the default where GEMMs run on cooperative matrices.
    let f16_gemm_in = Precision {
        gemm_in: false,
        ..Precision::F32
    };
    runs.push(("f16 GEMM inputs", f16_gemm_in));
    runs.push(("default", Precision::for_context(gpu())));
    if let Ok(only) = std::env::var("OTDRIVE_PRECISION_RUNS") {
        runs.retain(|(name, _)| only.split(',').any(|o| o == *name));
    }
    eprintln!("adapter: {} ({})", gpu().info.name, gpu().info.driver_info);
    let layers = c.decode.decoder_layers;
    for (name, p) in runs {
        let t = std::time::Instant::now();
        let got = gpu_frame_with(gpu(), &c, &weights, &input, p);
        let per_layer = |what: &str| -> Vec<String> {
            (0..=layers)
                .map(|i| {
                    let n = format!("dec.{i}.{what}");
                    format!("{:.1e}", max_abs(&got[&n], &want[&n]))
                })
                .collect()
        };
        if p == Precision::F16 || std::env::var_os("OTDRIVE_PRECISION_FEATURES").is_some() {
            // Where the error stands before the decoder: every feature dump, in order.
            for (n, w) in &want {
                if !n.starts_with("dec.") && !n.starts_with("seg.") {
                    let s = stats(&got[n].data, &w.data);
                    eprintln!("  {n}: rel-L2 {:.2e}, max-abs {:.2e}", s.rel_l2, s.max_abs);
                }
            }
        }
        let flips = golden::flipped_mask_entries(&c, &got, &want);
        let fin = max_abs(&got["seg.prob"], &want["seg.prob"]);
        let mut line = format!(
            "| {name} | {} | {} | {flips:?} | {fin:.2e} |",
            per_layer("class").join(" "),
            per_layer("mask").join(" "),
        );
        if let Some((g128, g)) = &golden_maps {
            let s = stats(&got["seg.prob"].data, &g.data);
            let s128 = stats(&got["seg.logits128"].data, &g128.data);
            line += &format!(
                " {:.2e} / {:.2e} / {:.3}% | {:.2e} |",
                s.max_abs,
                s.mean_abs,
                100.0 * argmax_agreement(&got["seg.prob"], g),
                s128.max_abs
            );
        }
        eprintln!("{line}  ({:.0?})", t.elapsed());
    }
}
