//! Replays every input under `fuzz/corpus/<target>/` (the fuzzers' minimised corpus and
//! the seeds) and `fuzz/artifacts/<target>/` (any crash a fuzzer found, kept once fixed)
//! through the same entry points the fuzz targets call: none may panic. The seeds that
//! are valid inputs must still be accepted, so the replay also checks the parsers work.

use std::path::Path;

use otdrive::fuzzing::TARGETS;

#[test]
fn every_committed_fuzz_input_is_parsed_without_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut total = 0;
    for (name, parse) in TARGETS {
        let mut files = 0;
        for dir in ["corpus", "artifacts"] {
            let Ok(entries) = std::fs::read_dir(root.join(dir).join(name)) else {
                continue; // no crash found for this target: no artifacts folder
            };
            for e in entries {
                let path = e.unwrap().path();
                let bytes = std::fs::read(&path).unwrap();
                let accepted = std::panic::catch_unwind(|| parse(&bytes))
                    .unwrap_or_else(|_| panic!("{name}: {} panicked", path.display()));
                let stem = path.file_name().unwrap().to_string_lossy();
                // Seeds named valid-* are well-formed inputs the parser must accept.
                if stem.starts_with("valid-") {
                    assert!(accepted, "{name}: {} was refused", path.display());
                }
                files += 1;
            }
        }
        assert!(files > 0, "{name}: no corpus under fuzz/corpus/{name}");
        total += files;
    }
    eprintln!("{total} fuzz inputs replayed");
}
