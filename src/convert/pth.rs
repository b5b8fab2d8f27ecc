//! PyTorch's `.pth` checkpoints (the zip format of `torch.save`), read without Python:
//! `<root>/data.pkl` is a pickle whose tensors point at raw storages `<root>/data/<key>`.
//!
//! The pickle machine here knows the opcodes `torch.save` emits (protocol 2, and the
//! framing opcodes of 4) and the few globals a checkpoint holds: `OrderedDict`,
//! `torch._utils._rebuild_tensor_v2` / `_rebuild_parameter` and the storage types. Any
//! other global becomes an opaque value, which is fine outside the state dict (mmcv's
//! `meta`) and an error inside it. Nothing in the file is executed.

use std::collections::BTreeMap;
use std::io::Read;

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// A pickled value, as far as checkpoints need.
#[derive(Clone, Debug)]
enum V {
    None,
    Bool,
    Int(i64),
    Float,
    Str(String),
    Bytes,
    List(Vec<V>),
    Tuple(Vec<V>),
    Dict(Vec<(V, V)>),
    Global(String, String),
    Storage {
        dtype: String,
        key: String,
    },
    Tensor(TensorRef),
    /// Anything else (an unknown global applied to arguments).
    Opaque(String),
    Mark,
}

#[derive(Clone, Debug)]
struct TensorRef {
    dtype: String,
    key: String,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

fn bad(what: impl std::fmt::Display) -> Error {
    Error::Io(format!("pickle: {what}"))
}

struct Reader<'a> {
    b: &'a [u8],
    i: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8]> {
        let s = self
            .b
            .get(self.i..self.i + n)
            .ok_or_else(|| bad("truncated"))?;
        self.i += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        let s = self.take(2)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self) -> Result<u32> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn line(&mut self) -> Result<String> {
        let start = self.i;
        while self.u8()? != b'\n' {}
        Ok(String::from_utf8_lossy(&self.b[start..self.i - 1]).into_owned())
    }
    fn string(&mut self, n: usize) -> Result<String> {
        Ok(String::from_utf8_lossy(self.take(n)?).into_owned())
    }
}

fn as_usize(v: &V) -> Result<usize> {
    match v {
        V::Int(i) if *i >= 0 => Ok(*i as usize),
        o => Err(bad(format!("expected a size, got {o:?}"))),
    }
}

fn usizes(v: &V) -> Result<Vec<usize>> {
    match v {
        V::Tuple(t) | V::List(t) => t.iter().map(as_usize).collect(),
        o => Err(bad(format!("expected a shape, got {o:?}"))),
    }
}

/// Applies a callable to its arguments (REDUCE, NEWOBJ).
fn call(f: V, args: V) -> Result<V> {
    let args = match args {
        V::Tuple(a) => a,
        o => return Err(bad(format!("arguments are not a tuple: {o:?}"))),
    };
    Ok(match f {
        V::Global(m, n) if m == "collections" && n == "OrderedDict" => V::Dict(Vec::new()),
        V::Global(m, n) if m == "torch._utils" && n == "_rebuild_tensor_v2" => {
            let [storage, offset, size, stride, ..] = args.as_slice() else {
                return Err(bad(
                    "_rebuild_tensor_v2 needs (storage, offset, size, stride, ...)",
                ));
            };
            let V::Storage { dtype, key } = storage else {
                return Err(bad(format!("_rebuild_tensor_v2 of {storage:?}")));
            };
            V::Tensor(TensorRef {
                dtype: dtype.clone(),
                key: key.clone(),
                offset: as_usize(offset)?,
                size: usizes(size)?,
                stride: usizes(stride)?,
            })
        }
        V::Global(m, n) if m == "torch._utils" && n == "_rebuild_parameter" => args
            .into_iter()
            .next()
            .ok_or_else(|| bad("_rebuild_parameter without data"))?,
        V::Global(m, n) => V::Opaque(format!("{m}.{n}")),
        o => V::Opaque(format!("{o:?}")),
    })
}

/// Runs the pickle and returns its value.
fn unpickle(b: &[u8]) -> Result<V> {
    let mut r = Reader { b, i: 0 };
    let mut stack: Vec<V> = Vec::new();
    let mut memo: BTreeMap<u32, V> = BTreeMap::new();
    let pop = |s: &mut Vec<V>| s.pop().ok_or_else(|| bad("stack underflow"));
    let pop_mark = |s: &mut Vec<V>| -> Result<Vec<V>> {
        let at = s
            .iter()
            .rposition(|v| matches!(v, V::Mark))
            .ok_or_else(|| bad("no mark"))?;
        let items = s.split_off(at + 1);
        s.pop();
        Ok(items)
    };
    loop {
        let op = r.u8()?;
        match op {
            0x80 => {
                r.u8()?;
            }
            0x95 => {
                r.take(8)?;
            }
            b'.' => return pop(&mut stack),
            b'}' => stack.push(V::Dict(Vec::new())),
            b']' => stack.push(V::List(Vec::new())),
            b')' => stack.push(V::Tuple(Vec::new())),
            b'(' => stack.push(V::Mark),
            b'N' => stack.push(V::None),
            0x88 => stack.push(V::Bool),
            0x89 => stack.push(V::Bool),
            b'K' => stack.push(V::Int(r.u8()? as i64)),
            b'M' => stack.push(V::Int(r.u16()? as i64)),
            b'J' => stack.push(V::Int(r.u32()? as i32 as i64)),
            0x8a => {
                let n = r.u8()? as usize;
                let s = r.take(n)?;
                if n > 8 {
                    return Err(bad("integer wider than 64 bits"));
                }
                let mut v: i64 = 0;
                for (i, &byte) in s.iter().enumerate() {
                    v |= (byte as i64) << (8 * i);
                }
                if n > 0 && n < 8 && s[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(V::Int(v));
            }
            b'G' => {
                r.take(8)?;
                stack.push(V::Float);
            }
            b'X' => {
                let n = r.u32()? as usize;
                stack.push(V::Str(r.string(n)?));
            }
            0x8c | b'U' => {
                let n = r.u8()? as usize;
                stack.push(V::Str(r.string(n)?));
            }
            b'T' => {
                let n = r.u32()? as usize;
                stack.push(V::Str(r.string(n)?));
            }
            b'B' => {
                let n = r.u32()? as usize;
                r.take(n)?;
                stack.push(V::Bytes);
            }
            b'C' => {
                let n = r.u8()? as usize;
                r.take(n)?;
                stack.push(V::Bytes);
            }
            b'q' => {
                let k = r.u8()? as u32;
                memo.insert(
                    k,
                    stack
                        .last()
                        .cloned()
                        .ok_or_else(|| bad("BINPUT on empty stack"))?,
                );
            }
            b'r' => {
                let k = r.u32()?;
                memo.insert(
                    k,
                    stack
                        .last()
                        .cloned()
                        .ok_or_else(|| bad("LONG_BINPUT on empty stack"))?,
                );
            }
            0x94 => {
                let k = memo.len() as u32;
                memo.insert(
                    k,
                    stack
                        .last()
                        .cloned()
                        .ok_or_else(|| bad("MEMOIZE on empty stack"))?,
                );
            }
            b'h' => {
                let k = r.u8()? as u32;
                stack.push(
                    memo.get(&k)
                        .cloned()
                        .ok_or_else(|| bad(format!("memo {k} unset")))?,
                );
            }
            b'j' => {
                let k = r.u32()?;
                stack.push(
                    memo.get(&k)
                        .cloned()
                        .ok_or_else(|| bad(format!("memo {k} unset")))?,
                );
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(V::Tuple(items));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err(bad("stack underflow"));
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(V::Tuple(items));
            }
            b'a' => {
                let v = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(V::List(l)) => l.push(v),
                    _ => return Err(bad("APPEND to a non-list")),
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack)?;
                match stack.last_mut() {
                    Some(V::List(l)) => l.extend(items),
                    _ => return Err(bad("APPENDS to a non-list")),
                }
            }
            b's' => {
                let v = pop(&mut stack)?;
                let k = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(V::Dict(d)) => d.push((k, v)),
                    _ => return Err(bad("SETITEM on a non-dict")),
                }
            }
            b'u' => {
                let items = pop_mark(&mut stack)?;
                if items.len() % 2 != 0 {
                    return Err(bad("SETITEMS with an odd count"));
                }
                let mut it = items.into_iter();
                let Some(V::Dict(d)) = stack.last_mut() else {
                    return Err(bad("SETITEMS on a non-dict"));
                };
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
            }
            b'c' => {
                let m = r.line()?;
                let n = r.line()?;
                stack.push(V::Global(m, n));
            }
            0x93 => {
                let n = pop(&mut stack)?;
                let m = pop(&mut stack)?;
                match (m, n) {
                    (V::Str(m), V::Str(n)) => stack.push(V::Global(m, n)),
                    _ => return Err(bad("STACK_GLOBAL of non-strings")),
                }
            }
            b'Q' => {
                let pid = pop(&mut stack)?;
                let V::Tuple(t) = pid else {
                    return Err(bad("persistent id is not a tuple"));
                };
                match t.as_slice() {
                    [V::Str(tag), V::Global(_, ty), V::Str(key), ..] if tag == "storage" => stack
                        .push(V::Storage {
                            dtype: ty.clone(),
                            key: key.clone(),
                        }),
                    other => return Err(bad(format!("unknown persistent id {other:?}"))),
                }
            }
            b'R' | 0x81 => {
                let args = pop(&mut stack)?;
                let f = pop(&mut stack)?;
                stack.push(call(f, args)?);
            }
            b'b' => {
                // BUILD: set an object's state. State dicts carry `_metadata` this way;
                // the engine needs none of it.
                pop(&mut stack)?;
            }
            other => {
                return Err(bad(format!(
                    "unsupported opcode 0x{other:02x} at byte {}",
                    r.i - 1
                )))
            }
        }
    }
}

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
