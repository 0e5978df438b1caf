//! Authentication of envelopes: HMAC-SHA256 (RFC 2104, FIPS 180-4) with the mission key.
//!
//! The tag covers a canonical byte string built from the header fields and the body
//! (see [`signing_input`]), so a client in any language can compute it without
//! reproducing a particular CBOR encoder's choices.

use std::path::Path;

use hmac::{Hmac, Mac};
use sha2::Sha256;

/// Length of the authentication tag, bytes.
pub const TAG_LEN: usize = 32;

/// Domain-separation prefix of the signing input.
pub const SIGNING_DOMAIN: &[u8] = b"rgd-envelope-v1";

type HmacSha256 = Hmac<Sha256>;

/// Errors reading a mission key.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("cannot read mission key file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("mission key file {path} must hold 64 hexadecimal digits (32 bytes), {detail}")]
    Format { path: String, detail: String },
}

/// The 32-byte mission key shared by ground, rover and link.
#[derive(Clone)]
pub struct MissionKey([u8; 32]);

impl std::fmt::Debug for MissionKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("MissionKey(..)")
    }
}

impl MissionKey {
    pub fn from_bytes(bytes: [u8; 32]) -> Self {
        Self(bytes)
    }

    /// A fresh random key.
    pub fn generate() -> Self {
        let mut k = [0u8; 32];
        rand::fill(&mut k);
        Self(k)
    }

    /// Parses 64 hex digits (surrounding whitespace ignored).
    pub fn from_hex(text: &str, path_for_errors: &str) -> Result<Self, KeyError> {
        let t = text.trim();
        let bytes = hex::decode(t).map_err(|e| KeyError::Format {
            path: path_for_errors.to_string(),
            detail: format!("not hexadecimal: {e}"),
        })?;
        let arr: [u8; 32] = bytes.as_slice().try_into().map_err(|_| KeyError::Format {
            path: path_for_errors.to_string(),
            detail: format!("got {} bytes", bytes.len()),
        })?;
        Ok(Self(arr))
    }

    /// Reads a key file (64 hex digits).
    pub fn load(path: &Path) -> Result<Self, KeyError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| KeyError::Read {
            path: p.clone(),
            source,
        })?;
        Self::from_hex(&text, &p)
    }

    /// The key as 64 hex digits, for writing a key file.
    pub fn to_hex(&self) -> String {
        hex::encode(self.0)
    }

    /// HMAC-SHA256 of `data`.
    pub fn tag(&self, data: &[u8]) -> [u8; TAG_LEN] {
        // HMAC accepts keys of any length, so this cannot fail.
        let mut mac = match HmacSha256::new_from_slice(&self.0) {
            Ok(m) => m,
            Err(_) => unreachable!("HMAC takes keys of any length"),
        };
        mac.update(data);
        mac.finalize().into_bytes().into()
    }

    /// Constant-time check of a tag.
    pub fn verify(&self, data: &[u8], tag: &[u8]) -> bool {
        let mut mac = match HmacSha256::new_from_slice(&self.0) {
            Ok(m) => m,
            Err(_) => return false,
        };
        mac.update(data);
        mac.verify_slice(tag).is_ok()
    }
}

/// Header fields covered by the tag, in signing order.
pub struct SignedFields<'a> {
    pub version: u16,
    pub id: &'a [u8; 16],
    pub seq: u64,
    pub sender: &'a str,
    pub t: f64,
    pub priority: u8,
    pub lifetime: f64,
    pub kind: &'a str,
    pub body: &'a [u8],
}

/// The canonical byte string the tag is computed over:
///
/// ```text
/// "rgd-envelope-v1"            15 bytes ASCII
/// version                      u16 big-endian
/// id                           16 bytes
/// seq                          u64 big-endian
/// len(sender) || sender        u8 length, UTF-8 bytes
/// t                            f64 IEEE-754 big-endian
/// priority                     u8
/// lifetime                     f64 IEEE-754 big-endian
/// len(kind) || kind            u8 length, UTF-8 bytes
/// len(body) || body            u32 big-endian length, bytes
/// ```
pub fn signing_input(f: &SignedFields<'_>) -> Vec<u8> {
    let mut out = Vec::with_capacity(96 + f.body.len());
    out.extend_from_slice(SIGNING_DOMAIN);
    out.extend_from_slice(&f.version.to_be_bytes());
    out.extend_from_slice(f.id);
    out.extend_from_slice(&f.seq.to_be_bytes());
    push_short(&mut out, f.sender.as_bytes());
    out.extend_from_slice(&f.t.to_be_bytes());
    out.push(f.priority);
    out.extend_from_slice(&f.lifetime.to_be_bytes());
    push_short(&mut out, f.kind.as_bytes());
    out.extend_from_slice(&(f.body.len() as u32).to_be_bytes());
    out.extend_from_slice(f.body);
    out
}

fn push_short(out: &mut Vec<u8>, s: &[u8]) {
    let n = s.len().min(255);
    out.push(n as u8);
    out.extend_from_slice(&s[..n]);
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn tag_verifies_and_detects_changes() {
        let key = MissionKey::from_bytes([0x0b; 32]);
        let t = key.tag(b"Hi There");
        assert!(key.verify(b"Hi There", &t));
        assert!(!key.verify(b"Hi there", &t));
        // Known answer, computed independently with Python's hmac module:
        // hmac.new(b"\x0b"*32, b"Hi There", hashlib.sha256).hexdigest()
        assert_eq!(hex::encode(t), KNOWN_TAG);
    }

    const KNOWN_TAG: &str = "198a607eb44bfbc69903a0f1cf2bbdc5ba0aa3f3d9ae3c1c7a3b1696a0b68cf7";

    #[test]
    fn key_file_errors_say_what_is_wrong() {
        let e = MissionKey::from_hex("zz", "k.hex").unwrap_err().to_string();
        assert!(e.contains("not hexadecimal"), "{e}");
        let e = MissionKey::from_hex("abcd", "k.hex")
            .unwrap_err()
            .to_string();
        assert!(e.contains("got 2 bytes"), "{e}");
        let k = MissionKey::generate();
        let back = MissionKey::from_hex(&k.to_hex(), "x").unwrap();
        assert_eq!(back.tag(b"x"), k.tag(b"x"));
    }
}
