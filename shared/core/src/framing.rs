//! Length- and CRC-framed CBOR records: the on-disk format of the rover's command
//! journal and the link's custody journal.
//!
//! ```text
//! u32 LE  length of the CBOR record
//! u32 LE  CRC-32 (IEEE) of the CBOR record
//! ...     the CBOR record
//! ```
//!
//! [`scan`] reads every intact frame and resynchronises after a damaged one (on the next
//! offset where a frame's length, CRC and decoding all check out), so one flipped byte
//! costs one record, not the rest of the file.

use serde::Serialize;
use serde::de::DeserializeOwned;

/// One record as a frame.
pub fn frame<T: Serialize>(rec: &T) -> std::io::Result<Vec<u8>> {
    let mut body = Vec::new();
    ciborium::into_writer(rec, &mut body)
        .map_err(|e| std::io::Error::other(format!("encoding a record: {e}")))?;
    let mut f = Vec::with_capacity(body.len() + 8);
    f.extend_from_slice(&(body.len() as u32).to_le_bytes());
    f.extend_from_slice(&crc32(&body).to_le_bytes());
    f.extend_from_slice(&body);
    Ok(f)
}

/// The record of the frame at `off` and the frame's length, when the frame is
/// complete, at most `max` bytes, its CRC matches and it decodes.
pub fn frame_at<T: DeserializeOwned>(b: &[u8], off: usize, max: usize) -> Option<(T, usize)> {
    let h = b.get(off..off.checked_add(8)?)?;
    let len = u32::from_le_bytes([h[0], h[1], h[2], h[3]]) as usize;
    let crc = u32::from_le_bytes([h[4], h[5], h[6], h[7]]);
    if len > max {
        return None;
    }
    let body = b.get(off + 8..off + 8 + len)?;
    if crc32(body) != crc {
        return None;
    }
    Some((ciborium::from_reader(body).ok()?, 8 + len))
}

/// What [`scan`] read.
#[derive(Debug)]
pub struct Scan<T> {
    pub records: Vec<T>,
    /// Length of the clean prefix (every frame intact up to here).
    pub clean_len: usize,
    /// Bytes in intact frames.
    pub intact_bytes: u64,
    /// Damaged stretches skipped before a later intact frame.
    pub skipped: usize,
    /// Bytes after the last intact frame that are no frame (a torn tail, or damage at
    /// the end).
    pub tail_bytes: usize,
}

/// Reads every intact frame of `b`, resynchronising after a damaged one.
pub fn scan<T: DeserializeOwned>(b: &[u8], max: usize) -> Scan<T> {
    let mut s = Scan {
        records: Vec::new(),
        clean_len: 0,
        intact_bytes: 0,
        skipped: 0,
        tail_bytes: 0,
    };
    let mut off = 0usize;
    let mut clean = true;
    while off < b.len() {
        if let Some((rec, n)) = frame_at(b, off, max) {
            s.records.push(rec);
            s.intact_bytes += n as u64;
            off += n;
            if clean {
                s.clean_len = off;
            }
            continue;
        }
        match (off + 1..b.len()).find(|&o| frame_at::<T>(b, o, max).is_some()) {
            Some(next) => {
                s.skipped += 1;
                clean = false;
                off = next;
            }
            None => {
                s.tail_bytes = b.len() - off;
                break;
            }
        }
    }
    s
}

/// CRC-32 (IEEE 802.3, as zlib's).
fn crc32(data: &[u8]) -> u32 {
    crc32fast::hash(data)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn crc_is_the_ieee_one_and_damage_is_skipped() {
        // zlib.crc32(b"123456789") == 0xcbf43926
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
        let mut b = Vec::new();
        for i in 0..5u32 {
            b.extend(frame(&i).unwrap());
        }
        let n = b.len() / 5;
        b[2 * n + 8] ^= 0xff; // the body of the third frame
        let s: Scan<u32> = scan(&b, 1 << 20);
        assert_eq!(s.records, vec![0, 1, 3, 4]);
        assert_eq!((s.skipped, s.clean_len, s.tail_bytes), (1, 2 * n, 0));
        b.extend_from_slice(&[9, 0, 0, 0, 1]);
        let s: Scan<u32> = scan(&b, 1 << 20);
        assert_eq!(s.tail_bytes, 5);
    }
}
