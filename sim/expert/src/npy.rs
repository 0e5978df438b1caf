//! Minimal reader and writer of NumPy `.npy` files (format version 1.0).
//!
//! Layout (NumPy's `format.py`): the magic `\x93NUMPY`, version bytes `1 0`, a
//! little-endian `u16` header length, then an ASCII Python dict
//! `{'descr': '<f4', 'fortran_order': False, 'shape': (T, 8, 2), }` padded with spaces
//! and ended by `\n` so that the data starts at a multiple of 64 bytes; the data follow
//! in C order. Only the two element types the driving data and the model fixtures use
//! are supported: `|u1` (`u8`) and `<f4` (little-endian `f32`). `np.load` reads what
//! [`write`] writes, and [`read`] reads what `np.save` writes for these types.

use std::path::Path;

use thiserror::Error;

/// Errors reading or writing a `.npy` file.
#[derive(Debug, Error)]
pub enum NpyError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// The file is not a `.npy` file this reader understands.
    #[error("{path}: not a supported .npy file: {reason}")]
    Format { path: String, reason: String },
    /// Shape and data length disagree.
    #[error("shape {shape:?} holds {expected} elements, data has {got}")]
    Length {
        shape: Vec<usize>,
        expected: usize,
        got: usize,
    },
}

/// An element type of a `.npy` array.
pub trait Element: Copy {
    /// NumPy's `descr` string.
    const DESCR: &'static str;
    /// Bytes per element.
    const SIZE: usize;
    /// Appends the little-endian bytes of `self`.
    fn put(self, out: &mut Vec<u8>);
    /// Reads one element from `SIZE` little-endian bytes.
    fn get(b: &[u8]) -> Self;
}

impl Element for u8 {
    const DESCR: &'static str = "|u1";
    const SIZE: usize = 1;
    fn put(self, out: &mut Vec<u8>) {
        out.push(self);
    }
    fn get(b: &[u8]) -> Self {
        b[0]
    }
}

impl Element for f32 {
    const DESCR: &'static str = "<f4";
    const SIZE: usize = 4;
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
    fn get(b: &[u8]) -> Self {
        f32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
}

/// An array read from a `.npy` file: its shape and its elements in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

/// The bytes of a `.npy` file holding `data` with `shape`.
pub fn encode<T: Element>(shape: &[usize], data: &[T]) -> Result<Vec<u8>, NpyError> {
    let expected: usize = shape.iter().product();
    if expected != data.len() {
        return Err(NpyError::Length {
            shape: shape.to_vec(),
            expected,
            got: data.len(),
        });
    }
    let dims = match shape.len() {
        0 => String::new(),
        1 => format!("{},", shape[0]),
        _ => shape
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", "),
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': ({dims}), }}",
        T::DESCR
    );
    // magic (6) + version (2) + length (2) + header + '\n' is a multiple of 64.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * T::SIZE);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &x in data {
        x.put(&mut out);
    }
    Ok(out)
}

/// Writes `data` with `shape` to `path`.
pub fn write<T: Element>(path: &Path, shape: &[usize], data: &[T]) -> Result<(), NpyError> {
    let bytes = encode(shape, data)?;
    std::fs::write(path, bytes).map_err(|source| NpyError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Parses the bytes of a `.npy` file (`name` is used in errors).
pub fn decode<T: Element>(name: &str, bytes: &[u8]) -> Result<Array<T>, NpyError> {
    let bad = |reason: String| NpyError::Format {
        path: name.to_string(),
        reason,
    };
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("missing the \\x93NUMPY magic".into()));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(bad(format!("unsupported version {v}"))),
    };
    let header = bytes
        .get(start..start + hlen)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| bad("truncated or non-UTF-8 header".into()))?;
    let field = |key: &str| -> Option<&str> {
        let i = header.find(&format!("'{key}'"))? + key.len() + 2;
        let rest = header[i..].trim_start().strip_prefix(':')?.trim_start();
        Some(rest)
    };
    let descr = field("descr")
        .and_then(|r| r.strip_prefix('\'')?.split('\'').next())
        .ok_or_else(|| bad("no 'descr'".into()))?;
    if descr != T::DESCR {
        return Err(bad(format!("element type {descr}, expected {}", T::DESCR)));
    }
    if field("fortran_order").is_some_and(|r| r.starts_with("True")) {
        return Err(bad("Fortran order is not supported".into()));
    }
    let shape_text = field("shape")
        .and_then(|r| r.strip_prefix('(')?.split(')').next())
        .ok_or_else(|| bad("no 'shape'".into()))?;
    let shape: Vec<usize> = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|e| bad(format!("bad shape ({shape_text}): {e}")))?;
    let n: usize = shape.iter().product();
    let body = &bytes[start + hlen..];
    if body.len() != n * T::SIZE {
        return Err(bad(format!(
            "shape {shape:?} needs {} data bytes, file has {}",
            n * T::SIZE,
            body.len()
        )));
    }
    let data = body.chunks_exact(T::SIZE).map(T::get).collect();
    Ok(Array { shape, data })
}

/// Reads a `.npy` file.
pub fn read<T: Element>(path: &Path) -> Result<Array<T>, NpyError> {
    let bytes = std::fs::read(path).map_err(|source| NpyError::Io {
        path: path.display().to_string(),
        source,
    })?;
    decode(&path.display().to_string(), &bytes)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_alignment() {
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        let bytes = encode(&[2, 3, 4], &data).unwrap();
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let back: Array<f32> = decode("x", &bytes).unwrap();
        assert_eq!(back.shape, vec![2, 3, 4]);
        assert_eq!(back.data, data);
        let one = encode(&[3], &[1u8, 2, 3]).unwrap();
        let h = std::str::from_utf8(&one[10..10 + 54]).unwrap();
        assert!(h.contains("'shape': (3,)"), "{h}");
        let b: Array<u8> = decode("y", &one).unwrap();
        assert_eq!(b.data, vec![1, 2, 3]);
    }

    #[test]
    fn bad_files_are_errors() {
        assert!(encode(&[2, 2], &[1.0f32]).is_err());
        assert!(decode::<f32>("z", b"not numpy").is_err());
        let bytes = encode(&[4], &[1u8, 2, 3, 4]).unwrap();
        // Wrong element type.
        assert!(decode::<f32>("z", &bytes).is_err());
        // Truncated data.
        assert!(decode::<u8>("z", &bytes[..bytes.len() - 1]).is_err());
    }
}
