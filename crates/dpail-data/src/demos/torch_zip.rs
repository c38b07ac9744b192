//! Reading `torch.save` archives without PyTorch: a zip file (stored, uncompressed) whose
//! `*/data.pkl` is a pickle (protocol 2) of a dict of `torch._utils._rebuild_tensor_v2` calls,
//! each naming a storage file `*/data/<key>` of raw little-endian values. Only what such files
//! use is understood; anything else is refused with the opcode or the construct named.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum TorchFileError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not a readable zip archive (torch.save writes one): {source}")]
    Zip {
        path: String,
        source: zip::result::ZipError,
    },
    #[error("{path}: {reason}")]
    Format { path: String, reason: String },
}

/// One float32 tensor, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(String, String),
    /// The result of REDUCE: a callable applied to arguments (kept, not run).
    Call(Box<Value>, Vec<Value>),
    /// A persistent id (torch's storage reference).
    PersistentId(Box<Value>),
    Mark,
}

/// Runs the pickle's opcodes that torch.save emits into a value tree.
fn unpickle(bytes: &[u8]) -> Result<Value, String> {
    let mut stack: Vec<Value> = Vec::new();
    let mut memo: BTreeMap<u64, Value> = BTreeMap::new();
    let mut i = 0usize;
    let take = |i: &mut usize, n: usize| -> Result<&[u8], String> {
        let s = bytes
            .get(*i..*i + n)
            .ok_or_else(|| "pickle ends inside an opcode's argument".to_string())?;
        *i += n;
        Ok(s)
    };
    let pop = |stack: &mut Vec<Value>| {
        stack
            .pop()
            .ok_or_else(|| "pickle stack underflow".to_string())
    };
    let pop_mark = |stack: &mut Vec<Value>| -> Result<Vec<Value>, String> {
        let at = stack
            .iter()
            .rposition(|v| *v == Value::Mark)
            .ok_or_else(|| "pickle has no MARK to pop to".to_string())?;
        let items = stack.split_off(at + 1);
        stack.pop();
        Ok(items)
    };
    let le = |s: &[u8]| s.iter().rev().fold(0u64, |a, &b| (a << 8) | b as u64);
    loop {
        let op = *take(&mut i, 1)?.first().expect("one byte");
        match op {
            0x80 => {
                take(&mut i, 1)?;
            } // PROTO
            0x95 => {
                take(&mut i, 8)?;
            } // FRAME
            b'.' => return pop(&mut stack), // STOP
            b'}' => stack.push(Value::Dict(Vec::new())),
            b']' => stack.push(Value::List(Vec::new())),
            b')' => stack.push(Value::Tuple(Vec::new())),
            b'(' => stack.push(Value::Mark),
            b'N' => stack.push(Value::None),
            0x88 => stack.push(Value::Bool(true)),
            0x89 => stack.push(Value::Bool(false)),
            b'J' => {
                let v = le(take(&mut i, 4)?) as u32 as i32;
                stack.push(Value::Int(v as i64));
            }
            b'K' => stack.push(Value::Int(le(take(&mut i, 1)?) as i64)),
            b'M' => stack.push(Value::Int(le(take(&mut i, 2)?) as i64)),
            0x8a => {
                // LONG1: little-endian two's complement of n bytes.
                let n = le(take(&mut i, 1)?) as usize;
                let s = take(&mut i, n)?;
                if n > 8 {
                    return Err("LONG1 wider than 64 bits".into());
                }
                let mut v = le(s) as i64;
                if n > 0 && n < 8 && s[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Value::Int(v));
            }
            b'G' => {
                let s = take(&mut i, 8)?;
                stack.push(Value::Float(f64::from_be_bytes(
                    s.try_into().expect("8 bytes"),
                )));
            }
            b'X' | 0x8c => {
                let n = if op == b'X' {
                    le(take(&mut i, 4)?) as usize
                } else {
                    le(take(&mut i, 1)?) as usize
                };
                let s = take(&mut i, n)?;
                let s = std::str::from_utf8(s).map_err(|_| "a string is not UTF-8".to_string())?;
                stack.push(Value::Str(s.to_string()));
            }
            b'c' => {
                let mut line = || -> Result<String, String> {
                    let end = bytes[i..]
                        .iter()
                        .position(|&b| b == b'\n')
                        .ok_or_else(|| "GLOBAL without a newline".to_string())?;
                    let s = String::from_utf8_lossy(&bytes[i..i + end]).into_owned();
                    i += end + 1;
                    Ok(s)
                };
                let module = line()?;
                let name = line()?;
                stack.push(Value::Global(module, name));
            }
            b'q' => {
                let k = le(take(&mut i, 1)?);
                memo.insert(k, stack.last().cloned().ok_or("BINPUT on an empty stack")?);
            }
            b'r' => {
                let k = le(take(&mut i, 4)?);
                memo.insert(
                    k,
                    stack
                        .last()
                        .cloned()
                        .ok_or("LONG_BINPUT on an empty stack")?,
                );
            }
            0x94 => {
                let k = memo.len() as u64;
                memo.insert(k, stack.last().cloned().ok_or("MEMOIZE on an empty stack")?);
            }
            b'h' | b'j' => {
                let k = if op == b'h' {
                    le(take(&mut i, 1)?)
                } else {
                    le(take(&mut i, 4)?)
                };
                stack.push(
                    memo.get(&k)
                        .cloned()
                        .ok_or(format!("memo {k} is not set"))?,
                );
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Value::Tuple(items));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err("pickle stack underflow".into());
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Value::Tuple(items));
            }
            b'Q' => {
                let pid = pop(&mut stack)?;
                stack.push(Value::PersistentId(Box::new(pid)));
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let f = pop(&mut stack)?;
                let Value::Tuple(args) = args else {
                    return Err("REDUCE arguments are not a tuple".into());
                };
                stack.push(Value::Call(Box::new(f), args));
            }
            b's' | b'u' => {
                let items = if op == b's' {
                    let v = pop(&mut stack)?;
                    let k = pop(&mut stack)?;
                    vec![k, v]
                } else {
                    pop_mark(&mut stack)?
                };
                if items.len() % 2 != 0 {
                    return Err("SETITEMS with an odd number of items".into());
                }
                match stack.last_mut() {
                    Some(Value::Dict(d)) => {
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            d.push((k, v));
                        }
                    }
                    // collections.OrderedDict() built by REDUCE: keep the items on the call.
                    Some(Value::Call(_, args)) => {
                        args.push(Value::Dict(
                            items
                                .chunks(2)
                                .map(|kv| (kv[0].clone(), kv[1].clone()))
                                .collect(),
                        ));
                    }
                    _ => return Err("SETITEMS without a dict beneath".into()),
                }
            }
            b'a' | b'e' => {
                let items = if op == b'a' {
                    vec![pop(&mut stack)?]
                } else {
                    pop_mark(&mut stack)?
                };
                match stack.last_mut() {
                    Some(Value::List(l)) => l.extend(items),
                    _ => return Err("APPEND without a list beneath".into()),
                }
            }
            other => return Err(format!("unsupported pickle opcode 0x{other:02x}")),
        }
    }
}

/// The dict's entries, whether a plain dict or `collections.OrderedDict` built by REDUCE.
fn dict_items(v: &Value) -> Option<Vec<(Value, Value)>> {
    match v {
        Value::Dict(d) => Some(d.clone()),
        Value::Call(f, args) if matches!(&**f, Value::Global(m, n) if m == "collections" && n == "OrderedDict") => {
            Some(
                args.iter()
                    .filter_map(|a| match a {
                        Value::Dict(d) => Some(d.clone()),
                        _ => None,
                    })
                    .flatten()
                    .collect(),
            )
        }
        _ => None,
    }
}

fn int(v: &Value) -> Option<i64> {
    match v {
        Value::Int(i) => Some(*i),
        _ => None,
    }
}

fn ints(v: &Value) -> Option<Vec<usize>> {
    match v {
        Value::Tuple(t) => t
            .iter()
            .map(|x| int(x).and_then(|i| usize::try_from(i).ok()))
            .collect(),
        _ => None,
    }
}

/// Every float32 tensor of a `torch.save`d dict, by key.
pub fn read_tensors(path: &Path) -> Result<BTreeMap<String, Tensor>, TorchFileError> {
    let p = path.display().to_string();
    let fmt = |reason: String| TorchFileError::Format {
        path: p.clone(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(|source| TorchFileError::Io {
        path: p.clone(),
        source,
    })?;
    let mut zip = zip::ZipArchive::new(file).map_err(|source| TorchFileError::Zip {
        path: p.clone(),
        source,
    })?;
    let pkl_name = zip
        .file_names()
        .filter_map(Result::ok)
        .find(|n| n.ends_with("/data.pkl") || n == "data.pkl")
        .map(|n| n.into_owned())
        .ok_or_else(|| fmt("no data.pkl in the archive (not a torch.save file)".into()))?;
    let prefix = pkl_name.trim_end_matches("data.pkl").to_string();
    let mut read = |name: &str| -> Result<Vec<u8>, TorchFileError> {
        let mut f = zip.by_name(name).map_err(|source| TorchFileError::Zip {
            path: format!("{p} ({name})"),
            source,
        })?;
        let mut buf = Vec::new();
        f.read_to_end(&mut buf)
            .map_err(|source| TorchFileError::Io {
                path: format!("{p} ({name})"),
                source,
            })?;
        Ok(buf)
    };
    let root = unpickle(&read(&pkl_name)?).map_err(|e| fmt(format!("data.pkl: {e}")))?;
    let items = dict_items(&root).ok_or_else(|| fmt("data.pkl does not hold a dict".into()))?;
    let mut out = BTreeMap::new();
    for (k, v) in items {
        let Value::Str(key) = k else {
            return Err(fmt("a dict key is not a string".into()));
        };
        let bad = |what: &str| fmt(format!("entry '{key}': {what}"));
        let Value::Call(f, args) = v else {
            return Err(bad("not a tensor"));
        };
        if !matches!(&*f, Value::Global(m, n) if m == "torch._utils" && n == "_rebuild_tensor_v2") {
            return Err(bad("not built by torch._utils._rebuild_tensor_v2"));
        }
        let (Some(Value::PersistentId(pid)), Some(offset), Some(shape), Some(stride)) = (
            args.first(),
            args.get(1).and_then(int),
            args.get(2).and_then(ints),
            args.get(3).and_then(ints),
        ) else {
            return Err(bad(
                "rebuild arguments are not (storage, offset, shape, stride, …)",
            ));
        };
        let Value::Tuple(pid) = &**pid else {
            return Err(bad("storage reference is not a tuple"));
        };
        let (Some(Value::Global(_, dtype)), Some(Value::Str(file_key)), Some(numel)) =
            (pid.get(1), pid.get(2), pid.get(4).and_then(int))
        else {
            return Err(bad(
                "storage reference is not ('storage', type, key, device, size)",
            ));
        };
        if dtype != "FloatStorage" {
            return Err(bad(&format!(
                "storage {dtype}: only float32 (FloatStorage) is read"
            )));
        }
        let n: usize = shape.iter().product();
        // Row-major strides only (what torch.save writes for a contiguous tensor).
        let mut want = vec![1usize; shape.len()];
        for d in (0..shape.len().saturating_sub(1)).rev() {
            want[d] = want[d + 1] * shape[d + 1];
        }
        if n > 1 && stride != want {
            return Err(bad(&format!(
                "strides {stride:?} are not row-major for {shape:?}"
            )));
        }
        let bytes = read(&format!("{prefix}data/{file_key}"))?;
        let offset = usize::try_from(offset).map_err(|_| bad("negative storage offset"))?;
        if bytes.len() != numel as usize * 4 || offset + n > numel as usize {
            return Err(bad(&format!(
                "storage {file_key} holds {} bytes; the tensor needs {n} floats from {offset} of {numel}",
                bytes.len()
            )));
        }
        let data: Vec<f32> = bytes[offset * 4..(offset + n) * 4]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        out.insert(key, Tensor { shape, data });
    }
    Ok(out)
}
