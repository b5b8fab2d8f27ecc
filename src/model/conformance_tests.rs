//! Conformance to the PyTorch reference (`tools/reference/`) on the tiny config, from the
//! fixtures `tools/make_fixtures.py` commits under `tests/fixtures/tiny/`: both checkpoint
//! formats converted, the PNG inputs through each executor's own preprocessing, and every
//! dump compared with the reference's (issue 5).

use std::path::{Path, PathBuf};

use crate::convert::{convert, Converted, Source};
use crate::model::dump;
use crate::model::golden_tests as golden;
use crate::model::network::tests::{compare, cpu_frame, gpu_frame, Bounds, Input};
use crate::model::weights::Weights;
use crate::testing::{gpu, scratch_dir};

const CHECKPOINTS: [&str; 2] = ["tqt_tiny.pth", "tqt_tiny.safetensors"];

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny")
}

fn converted(name: &str) -> Converted {
    convert(&Source::read(&fixtures().join(name)).unwrap(), None).unwrap()
}

#[test]
fn both_fixture_checkpoints_convert_to_byte_identical_weight_files() {
    // The .pth holds float32 values, the .safetensors the same values as float16.
    let tmp = scratch_dir("conformance-formats");
    let mut files = Vec::new();
    for name in CHECKPOINTS {
        let conv = converted(name);
        assert_eq!(conv.weights.config.as_ref().unwrap().name, "tiny", "{name}");
        for key in [
            "text_encoder.positional_embedding",
            "contexts_traversable",
            "reg_E0.patch_embed.proj.weight",
            "backbone.blocks.0.attn.rope.freqs_cos",
        ] {
            assert!(
                conv.ignored.iter().any(|k| k == key),
                "{name}: `{key}` not reported as ignored"
            );
        }
        let out = tmp.join(format!("{name}.weights.safetensors"));
        conv.weights.save(&out).unwrap();
        files.push(std::fs::read(&out).unwrap());
    }
    std::fs::remove_dir_all(&tmp).unwrap();
    assert!(
        files[0] == files[1],
        "the two formats gave different weight files ({} and {} bytes)",
        files[0].len(),
        files[1].len()
    );
}

#[test]
fn tiny_fixture_on_both_executors_matches_the_pytorch_reference() {
    // Through the weight file, as a user runs it: convert, save, load.
    let tmp = scratch_dir("conformance-run");
    let file = tmp.join("tiny.safetensors");
    converted(CHECKPOINTS[0]).weights.save(&file).unwrap();
    let weights = Weights::load(&file).unwrap();
    std::fs::remove_dir_all(&tmp).unwrap();
    let c = weights.config.clone().unwrap();
    let input = Input::Camera(golden::frame(&fixtures()));
    let want = dump::read(&fixtures().join("golden.safetensors")).unwrap();

    eprintln!("CPU reference vs PyTorch:");
    let cpu = compare(
        &c,
        &weights,
        &cpu_frame(&c, &weights, &input),
        &want,
        &Bounds::F32,
    );
    eprintln!("GPU plan vs PyTorch:");
    let gpu = compare(
        &c,
        &weights,
        &gpu_frame(gpu(), &c, &weights, &input),
        &want,
        &Bounds::F16,
    );
    assert_eq!(
        cpu.flips.iter().sum::<usize>(),
        0,
        "the f32 reference flipped mask entries"
    );
    eprintln!(
        "worst feature rel-L2: CPU {:.2e} ({}), GPU {:.2e} ({}); seg.prob max-abs: CPU {:.2e}, GPU {:.2e}",
        cpu.feature.0, cpu.feature.1, gpu.feature.0, gpu.feature.1, cpu.output, gpu.output
    );
}
