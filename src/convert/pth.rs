//! PyTorch's `.pth` checkpoints (the zip format of `torch.save`), read without Python:
//! `<root>/data.pkl` is a pickle (run by pickle.rs, which executes nothing) whose tensors
//! point at raw storages `<root>/data/<key>`; this file opens the archive, finds the state
//! dict and gathers each tensor's elements from its storage.

use std::collections::BTreeMap;
use std::io::Read;

use super::pickle::{bad, unpickle, TensorRef, V};
use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// Decodes one little-endian element to f32.
type Decode = fn(&[u8]) -> f32;

/// Element size and decoder of a storage type, or `None` for integer storages.
fn decoder(dtype: &str) -> Option<(usize, Decode)> {
    match dtype {
        "FloatStorage" => Some((4, |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))),
        "HalfStorage" => Some((2, |b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())),
        "BFloat16Storage" => Some((2, |b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())),
        "DoubleStorage" => Some((8, |b| {
            f64::from_le_bytes(b[..8].try_into().expect("8 bytes")) as f32
        })),
        _ => None,
    }
}

/// The display name of a storage type's dtype, as safetensors spells it.
fn dtype_name(storage: &str) -> String {
    match storage {
        "FloatStorage" => "F32",
        "HalfStorage" => "F16",
        "BFloat16Storage" => "BF16",
        "DoubleStorage" => "F64",
        other => other,
    }
    .to_string()
}

/// Most elements a checkpoint tensor may have (2^31: 8 GiB as f32, far past any tqt weight).
const MAX_ELEMENTS: usize = 1 << 31;

/// Gathers a tensor's elements (row-major over `size`) from its storage's bytes.
fn materialise(t: &TensorRef, bytes: &[u8], key: &str) -> Result<HostTensor> {
    let (es, dec) = decoder(&t.dtype).ok_or_else(|| {
        Error::Io(format!(
            "`{key}` is a {}; floating-point tensors must be float, half or bfloat16",
            t.dtype
        ))
    })?;
    if t.size.len() != t.stride.len() {
        return Err(bad(format!(
            "`{key}`: size {:?} and stride {:?} differ in rank",
            t.size, t.stride
        )));
    }
    // A size from the file is not trusted: its product may overflow, or (with stride-0
    // views) ask for far more elements than the storage holds.
    let n = t
        .size
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .filter(|&n| n <= MAX_ELEMENTS)
        .ok_or_else(|| {
            bad(format!(
                "`{key}`: size {:?} is over {MAX_ELEMENTS} elements",
                t.size
            ))
        })?;
    let mut out = Vec::with_capacity(n.min(bytes.len() / es + 1));
    let mut idx = vec![0usize; t.size.len()];
    for _ in 0..n {
        // Saturating: an offset or stride past any storage fails the lookup below.
        let e = idx
            .iter()
            .zip(&t.stride)
            .fold(t.offset, |a, (i, s)| a.saturating_add(i.saturating_mul(*s)));
        let b = bytes
            .get(e.saturating_mul(es)..e.saturating_add(1).saturating_mul(es))
            .ok_or_else(|| {
                Error::Io(format!(
                    "`{key}` reaches past its storage (truncated file?)"
                ))
            })?;
        out.push(dec(b));
        for d in (0..idx.len()).rev() {
            idx[d] += 1;
            if idx[d] < t.size[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    Ok(HostTensor::new(&t.size, out))
}

/// Reads a `.pth` file's state dict: (key, tensor, dtype name), `num_batches_tracked`
/// and other integer buffers left out. The dict is `state_dict` when the top level has
/// one (mmcv), else the top level itself.
pub fn read(bytes: &[u8], what: &str) -> Result<Vec<(String, HostTensor, String)>> {
    let io = |e: &dyn std::fmt::Display| Error::Io(format!("{what}: {e}"));
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes)).map_err(|e| io(&e))?;
    let pkl = (0..zip.len())
        .filter_map(|i| zip.name_for_index(i).map(str::to_string))
        .find(|n| n.ends_with("data.pkl"))
        .ok_or_else(|| io(&"no data.pkl: not a torch.save zip archive"))?;
    let root = pkl.trim_end_matches("data.pkl").to_string();
    let mut entry = |name: &str| -> Result<Vec<u8>> {
        let mut f = zip.by_name(name).map_err(|e| io(&format!("{name}: {e}")))?;
        let mut v = Vec::new();
        f.read_to_end(&mut v)
            .map_err(|e| io(&format!("{name}: {e}")))?;
        Ok(v)
    };
    let top = unpickle(&entry(&pkl)?).map_err(|e| io(&e))?;
    let V::Dict(items) = top else {
        return Err(io(&"the pickle is not a dict"));
    };
    let dict = match items
        .iter()
        .find(|(k, _)| matches!(k, V::Str(s) if s == "state_dict"))
    {
        Some((_, V::Dict(d))) => d.clone(),
        Some(_) => return Err(io(&"`state_dict` is not a dict")),
        None => items,
    };
    let mut out = Vec::new();
    let mut storages: BTreeMap<String, Vec<u8>> = BTreeMap::new();
    for (k, v) in dict {
        let V::Str(key) = k else { continue };
        match v {
            V::Tensor(t) => {
                if decoder(&t.dtype).is_none() && key.ends_with("num_batches_tracked") {
                    continue;
                }
                if !storages.contains_key(&t.key) {
                    let data = entry(&format!("{root}data/{}", t.key))?;
                    storages.insert(t.key.clone(), data);
                }
                let tensor = materialise(&t, &storages[&t.key], &key).map_err(|e| io(&e))?;
                out.push((key, tensor, dtype_name(&t.dtype)));
            }
            V::Opaque(what) => {
                return Err(io(&format!(
                    "`{key}` in the state dict is a {what}, not a tensor"
                )));
            }
            _ => return Err(io(&format!("`{key}` in the state dict is not a tensor"))),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_torch_save_with_views_dtypes_and_mmcv_meta() {
        // tests/fixtures/small.pth and small.json: tools/make_pth_fixture.py.
        let bytes = include_bytes!("../../tests/fixtures/small.pth");
        let fx: serde_json::Value =
            serde_json::from_str(include_str!("../../tests/fixtures/small.json")).unwrap();
        let got = read(bytes, "small.pth").unwrap();
        let want = fx["tensors"].as_object().unwrap();
        assert_eq!(got.len(), want.len(), "num_batches_tracked is left out");
        for (key, t, _) in &got {
            let w = &want[key.strip_prefix("module.").unwrap()];
            let shape: Vec<usize> = w["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as usize)
                .collect();
            let values: Vec<f32> = w["values"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect();
            assert_eq!(t.shape, shape, "{key}");
            assert_eq!(t.data, values, "{key}");
        }
        let dtypes: Vec<&str> = got.iter().map(|(_, _, d)| d.as_str()).collect();
        assert!(dtypes.contains(&"F16") && dtypes.contains(&"BF16") && dtypes.contains(&"F32"));
    }

    #[test]
    fn truncated_and_foreign_files_are_errors() {
        let bytes = include_bytes!("../../tests/fixtures/small.pth");
        for cut in [bytes.len() / 2, 40] {
            let e = read(&bytes[..cut], "cut.pth").unwrap_err().to_string();
            assert!(e.starts_with("cut.pth:"), "{e}");
        }
        assert!(read(b"not a zip", "x.pth").is_err());
        assert!(unpickle(&[0x80, 2, b'}', 0xff])
            .unwrap_err()
            .to_string()
            .contains("0xff"));
    }

    /// A zip archive of `entries` (stored, uncompressed), as torch.save writes them.
    fn zip_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
        let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
        let opt = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        for (name, data) in entries {
            w.start_file(*name, opt).unwrap();
            std::io::Write::write_all(&mut w, data).unwrap();
        }
        w.finish().unwrap().into_inner()
    }

    /// small.pth's entries, with `edit` applied to each (name, bytes).
    fn small_edited(edit: impl Fn(&str, Vec<u8>) -> Vec<u8>) -> Vec<u8> {
        let bytes = include_bytes!("../../tests/fixtures/small.pth");
        let mut z = zip::ZipArchive::new(std::io::Cursor::new(&bytes[..])).unwrap();
        let mut entries = Vec::new();
        for i in 0..z.len() {
            let mut f = z.by_index(i).unwrap();
            let mut v = Vec::new();
            f.read_to_end(&mut v).unwrap();
            let name = f.name().to_string();
            let v = edit(&name, v);
            entries.push((name, v));
        }
        let refs: Vec<(&str, &[u8])> = entries
            .iter()
            .map(|(n, v)| (n.as_str(), v.as_slice()))
            .collect();
        zip_of(&refs)
    }

    #[test]
    fn a_global_outside_the_allow_list_is_refused_without_running_it() {
        // {"w": os.system("touch MARKER")}: a pickle that would run a command if executed.
        let marker =
            std::env::temp_dir().join(format!("otdrive-pickle-ran-{}", std::process::id()));
        let cmd = format!("touch {}", marker.display());
        let mut pkl = b"\x80\x02}X\x01\x00\x00\x00wcos\nsystem\nX".to_vec();
        pkl.extend_from_slice(&(cmd.len() as u32).to_le_bytes());
        pkl.extend_from_slice(cmd.as_bytes());
        pkl.extend_from_slice(b"\x85Rs.");
        let e = read(&zip_of(&[("ckpt/data.pkl", &pkl)]), "evil.pth")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("evil.pth:") && e.contains("os") && e.contains("system"),
            "{e}"
        );
        assert!(!marker.exists(), "the pickle's global was executed");
        // Under state_dict as well.
        let mut sd = b"\x80\x02}X\n\x00\x00\x00state_dict".to_vec();
        sd.extend_from_slice(&pkl[2..pkl.len() - 1]);
        sd.extend_from_slice(b"s.");
        let e = read(&zip_of(&[("ckpt/data.pkl", &sd)]), "evil2.pth")
            .unwrap_err()
            .to_string();
        assert!(e.contains("system"), "{e}");
        assert!(!marker.exists());
    }

    #[test]
    fn an_archive_without_data_pkl_and_a_short_storage_are_errors() {
        let e = read(&zip_of(&[("ckpt/version", b"3")]), "nopkl.pth")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("nopkl.pth:") && e.contains("data.pkl"), "{e}");
        // Storage 3 (120 bytes) cut to 60: its tensor reaches past it.
        let short = small_edited(|n, v| {
            if n.ends_with("data/3") {
                v[..60].to_vec()
            } else {
                v
            }
        });
        let e = read(&short, "short.pth").unwrap_err().to_string();
        assert!(e.contains("reaches past its storage"), "{e}");
        // A size whose product overflows is refused before anything is allocated.
        let huge = small_edited(|n, v| {
            if !n.ends_with("data.pkl") {
                return v;
            }
            // The pickled sizes are small ints (BININT1 `K n`); make the first tensor's
            // size huge by widening its first dimension to a BININT of 2^31 - 1.
            let at = v
                .windows(2)
                .position(|w| w == b"K\x02")
                .expect("a size of 2");
            let mut out = v[..at].to_vec();
            out.extend_from_slice(b"J\xff\xff\xff\x7f");
            out.extend_from_slice(&v[at + 2..]);
            out
        });
        let e = read(&huge, "huge.pth").unwrap_err().to_string();
        assert!(e.starts_with("huge.pth:") && e.contains("is over"), "{e}");
    }
}
