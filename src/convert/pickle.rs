//! The pickle machine of `.pth` checkpoints (pth.rs): it knows the opcodes `torch.save`
//! emits (protocol 2, and the framing opcodes of 4) and the few globals a checkpoint
//! holds: `OrderedDict`, `torch._utils._rebuild_tensor_v2` / `_rebuild_parameter` and the
//! storage types. Any other global becomes an opaque value, which is fine outside the
//! state dict (mmcv's `meta`) and an error inside it. Nothing in the file is executed.

use std::collections::BTreeMap;

use crate::error::{Error, Result};

/// A pickled value, as far as checkpoints need.
#[derive(Clone, Debug)]
pub(super) enum V {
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
pub(super) struct TensorRef {
    pub(super) dtype: String,
    pub(super) key: String,
    pub(super) offset: usize,
    pub(super) size: Vec<usize>,
    pub(super) stride: Vec<usize>,
}

pub(super) fn bad(what: impl std::fmt::Display) -> Error {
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
pub(super) fn unpickle(b: &[u8]) -> Result<V> {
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
