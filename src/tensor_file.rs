//! safetensors files as this runtime reads and writes them: reads of regular files only, their
//! size checked against the header before the data is read; a layout check that names what is
//! wrong (a name given twice, bytes after the last tensor, a truncated file) before the
//! safetensors crate parses; and a writer whose bytes depend only on the tensors and metadata
//! (names and metadata keys in sorted order).

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use safetensors::Dtype;

use crate::error::{Error, Result};

/// The longest header accepted: far beyond any real file's (the default model's is ~40 KiB).
const MAX_HEADER: u64 = 64 << 20;

/// The bytes of the safetensors file at `path`, at most `max_bytes` long. Anything but a
/// regular file (a folder, a FIFO, a device such as /dev/zero) is refused without being opened,
/// and a file whose length disagrees with its header is refused before its data is read.
/// `fault` turns a message into this kind of file's error.
pub fn read(path: &Path, max_bytes: u64, fault: fn(String) -> Error) -> Result<Vec<u8>> {
    // A file that cannot be read is a fault of the input it was to be (`scene:`, `weights
    // file:`), under the same prefix as every other fault of it.
    let io = |source: std::io::Error| fault(format!("{} cannot be read: {source}", path.display()));
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() {
        let kind = if meta.is_dir() {
            "a folder"
        } else {
            "not a regular file (a FIFO, socket or device)"
        };
        return Err(fault(format!("{} is {kind}", path.display())));
    }
    let size = meta.len();
    if size > max_bytes {
        return Err(fault(format!(
            "{} is {size} bytes, beyond the {max_bytes} this reader accepts",
            path.display()
        )));
    }
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut bytes = Vec::new();
    let head = 8.min(size);
    (&mut file).take(head).read_to_end(&mut bytes).map_err(io)?;
    if let Some(n) = header_len(&bytes) {
        if n <= size.saturating_sub(8) && n <= MAX_HEADER {
            (&mut file).take(n).read_to_end(&mut bytes).map_err(io)?;
            if let Ok(end) = data_end(&bytes[8..]) {
                let want = (8 + n).checked_add(end);
                if want != Some(size) {
                    return Err(fault(size_mismatch(want, size)));
                }
            }
        }
    }
    // The rest, bounded by the size seen above even if the file grows meanwhile.
    (&mut file)
        .take(size - bytes.len() as u64)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    // The whole layout is checked by the reader of the bytes (`check_layout`).
    Ok(bytes)
}

fn header_len(bytes: &[u8]) -> Option<u64> {
    Some(u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?))
}

/// Why a file of `size` bytes is not the `want` its header describes (`None`: beyond u64).
fn size_mismatch(want: Option<u64>, size: u64) -> String {
    let Some(want) = want else {
        return format!(
            "the header's data offsets run past any file (beyond 2^64 bytes); the file holds {size}"
        );
    };
    if size < want {
        format!("the file is truncated: its header describes {want} bytes, the file holds {size}")
    } else {
        format!(
            "{} trailing bytes after the last tensor (the header describes {want} bytes, the file holds {size})",
            size - want
        )
    }
}

/// The header's entries, in file order: a JSON object read without merging repeated names.
struct Entries(Vec<(String, serde_json::Value)>);

impl<'de> serde::Deserialize<'de> for Entries {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = Entries;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Entries, A::Error> {
                let mut out = Vec::new();
                while let Some(entry) = map.next_entry()? {
                    out.push(entry);
                }
                Ok(Entries(out))
            }
        }
        d.deserialize_map(Visit)
    }
}

/// The end of the last tensor's data, from a header's text, or why the header is unusable.
fn data_end(header: &[u8]) -> std::result::Result<u64, String> {
    let text = std::str::from_utf8(header)
        .map_err(|_| "not a safetensors file (the header is not UTF-8 text)".to_string())?;
    let Entries(entries) = serde_json::from_str(text.trim_end_matches(' '))
        .map_err(|e| format!("not a safetensors file (the header is not a JSON object: {e})"))?;
    let mut seen = std::collections::HashSet::new();
    let mut end = 0u64;
    for (name, value) in &entries {
        if !seen.insert(name.as_str()) {
            return Err(format!("the header names '{name}' twice"));
        }
        if name == "__metadata__" {
            continue;
        }
        let offsets = value
            .get("data_offsets")
            .and_then(|o| o.as_array())
            .filter(|o| o.len() == 2)
            .and_then(|o| Some((o[0].as_u64()?, o[1].as_u64()?)))
            .filter(|(a, b)| a <= b)
            .ok_or_else(|| format!("tensor '{name}' has no valid data_offsets"))?;
        end = end.max(offsets.1);
    }
    Ok(end)
}

/// Checks of a whole file's bytes that the safetensors crate does not make, or makes with a
/// misleading message: a name given twice, a length that disagrees with the header.
pub fn check_layout(bytes: &[u8]) -> std::result::Result<(), String> {
    let Some(n) = header_len(bytes) else {
        return Err(format!(
            "the file is truncated or not a safetensors file ({} bytes, too short for a header length)",
            bytes.len()
        ));
    };
    let size = bytes.len() as u64;
    if n > MAX_HEADER {
        return Err(format!(
            "not a safetensors file (its first 8 bytes give a header of {n} bytes)"
        ));
    }
    if n > size - 8 {
        return Err(format!(
            "the file is truncated: its header length is {n} bytes, the file holds {size} in all"
        ));
    }
    let end = data_end(&bytes[8..8 + n as usize])?;
    let want = (8 + n).checked_add(end);
    if want != Some(size) {
        return Err(size_mismatch(want, size));
    }
    Ok(())
}

/// One tensor to write: name, dtype, shape and its little-endian bytes.
pub type Tensor = (String, Dtype, Vec<usize>, Vec<u8>);

fn dtype_name(d: Dtype) -> &'static str {
    match d {
        Dtype::F32 => "F32",
        Dtype::F16 => "F16",
        Dtype::F64 => "F64",
        Dtype::U8 => "U8",
        Dtype::I32 => "I32",
        Dtype::I64 => "I64",
        Dtype::U32 => "U32",
        _ => "UNSUPPORTED",
    }
}

/// A safetensors file's bytes, the same for the same tensors and metadata: tensors in name
/// order, metadata keys sorted, the header padded with spaces to a multiple of 8.
pub fn write(mut tensors: Vec<Tensor>, metadata: &BTreeMap<String, String>) -> Vec<u8> {
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        let meta: serde_json::Map<String, serde_json::Value> = metadata
            .iter()
            .map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone())))
            .collect();
        header.insert("__metadata__".into(), meta.into());
    }
    let mut offset = 0usize;
    for (name, dtype, shape, data) in &tensors {
        header.insert(
            name.clone(),
            serde_json::json!({
                "dtype": dtype_name(*dtype),
                "shape": shape,
                "data_offsets": [offset, offset + data.len()],
            }),
        );
        offset += data.len();
    }
    // Entries go in sorted: the same text whether serde_json's map sorts or keeps insertion order.
    let mut text = serde_json::Value::Object(header).to_string().into_bytes();
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + offset);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    for (.., data) in &tensors {
        out.extend_from_slice(data);
    }
    out
}

/// FNV-1a, 64 bits: a weights file's fingerprint, and the per-scene seed of `--pose-noise`
/// (simple enough to write again in any language).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}
