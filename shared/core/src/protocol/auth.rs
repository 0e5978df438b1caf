//! Authentication of envelopes: HMAC-SHA256 (RFC 2104, FIPS 180-4) with the key of each
//! association (end to end ground-rover, and each party's hop key with the link).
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
/// Prefix of the hop tag's input (before the signing input), so that a hop tag is never
/// a valid end-to-end tag even under the same key.
pub const HOP_DOMAIN: &[u8] = b"rgd-hop-v1";

type HmacSha256 = Hmac<Sha256>;

/// Errors reading a key or a key file.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("cannot read key file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("key file {path}: {detail}")]
    Format { path: String, detail: String },
}

/// A 32-byte key (one association's: see [`KeyFile`]).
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
            detail: format!("a key is 64 hexadecimal digits (32 bytes); not hexadecimal: {e}"),
        })?;
        let arr: [u8; 32] = bytes.as_slice().try_into().map_err(|_| KeyError::Format {
            path: path_for_errors.to_string(),
            detail: format!(
                "a key is 64 hexadecimal digits (32 bytes); got {} bytes",
                bytes.len()
            ),
        })?;
        Ok(Self(arr))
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

/// The keys one party holds: a key file of `name = <64 hex digits>` lines (blank lines
/// and `#` comments allowed). Keys per association (docs/protocol.md, "Keys"):
///
/// | file        | names                    | held by |
/// |-------------|--------------------------|---------|
/// | ground.keys | `command`, `hop`         | the ground (consoles, station) |
/// | rover.keys  | `command`, `hop`         | the rover |
/// | link.keys   | `ground_hop`, `rover_hop`| the link |
///
/// `command` (ground <-> rover, end to end) signs commands, answers and telemetry; the
/// link never holds it. `hop` is the key a party shares with the link: it signs the hop
/// tag of every bundle offered to the link, the hop acknowledgements, and (by the link)
/// the link's reports and status to that party.
#[derive(Clone, Debug)]
pub struct KeyFile {
    path: String,
    keys: Vec<(String, MissionKey)>,
}

impl KeyFile {
    pub fn parse(text: &str, path: &str) -> Result<KeyFile, KeyError> {
        let mut keys: Vec<(String, MissionKey)> = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let Some((name, hex)) = line.split_once('=') else {
                return Err(KeyError::Format {
                    path: path.to_string(),
                    detail: format!(
                        "line {}: expected `name = <64 hex digits>` (names: command, hop, ground_hop, rover_hop)",
                        n + 1
                    ),
                });
            };
            let name = name.trim().to_string();
            if keys.iter().any(|(k, _)| *k == name) {
                return Err(KeyError::Format {
                    path: path.to_string(),
                    detail: format!("line {}: key `{name}` given twice", n + 1),
                });
            }
            let key = MissionKey::from_hex(hex, &format!("{path} line {}", n + 1))?;
            keys.push((name, key));
        }
        Ok(KeyFile {
            path: path.to_string(),
            keys,
        })
    }

    pub fn load(path: &Path) -> Result<KeyFile, KeyError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| KeyError::Read {
            path: p.clone(),
            source,
        })?;
        Self::parse(&text, &p)
    }

    /// The key called `name`.
    pub fn key(&self, name: &str) -> Result<MissionKey, KeyError> {
        self.keys
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.clone())
            .ok_or_else(|| KeyError::Format {
                path: self.path.clone(),
                detail: format!(
                    "it has no `{name}` key (it has: {})",
                    self.keys
                        .iter()
                        .map(|(k, _)| k.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            })
    }

    /// Writes a key file (owner read/write only).
    pub fn write(path: &Path, keys: &[(&str, &MissionKey)]) -> std::io::Result<()> {
        let mut text =
            String::from("# rgd key file: name = 64 hex digits (docs/protocol.md, Keys)\n");
        for (name, k) in keys {
            text.push_str(&format!("{name} = {}\n", k.to_hex()));
        }
        std::fs::write(path, text)?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))?;
        }
        Ok(())
    }
}

/// What the ground and the rover each hold: the end-to-end command key and their hop key
/// with the link.
#[derive(Clone, Debug)]
pub struct Keyring {
    pub command: MissionKey,
    pub hop: MissionKey,
}

impl Keyring {
    /// Reads a ground or rover key file (`command` and `hop`).
    pub fn load(path: &Path) -> Result<Keyring, KeyError> {
        let f = KeyFile::load(path)?;
        Ok(Keyring {
            command: f.key("command")?,
            hop: f.key("hop")?,
        })
    }
}

/// Every key of a mission, for whoever sets the mission up (a rehearsal, a test) to hand
/// out: each party gets only its own file.
#[derive(Clone, Debug)]
pub struct MissionKeys {
    pub command: MissionKey,
    pub ground_link: MissionKey,
    pub rover_link: MissionKey,
}

/// Paths of the three key files.
#[derive(Clone, Debug)]
pub struct KeyPaths {
    pub ground: std::path::PathBuf,
    pub rover: std::path::PathBuf,
    pub link: std::path::PathBuf,
}

impl MissionKeys {
    pub fn generate() -> Self {
        Self {
            command: MissionKey::generate(),
            ground_link: MissionKey::generate(),
            rover_link: MissionKey::generate(),
        }
    }

    pub fn ground(&self) -> Keyring {
        Keyring {
            command: self.command.clone(),
            hop: self.ground_link.clone(),
        }
    }

    pub fn rover(&self) -> Keyring {
        Keyring {
            command: self.command.clone(),
            hop: self.rover_link.clone(),
        }
    }

    /// Writes `ground.keys`, `rover.keys` and `link.keys` into `dir`.
    pub fn write(&self, dir: &Path) -> std::io::Result<KeyPaths> {
        let p = KeyPaths {
            ground: dir.join("ground.keys"),
            rover: dir.join("rover.keys"),
            link: dir.join("link.keys"),
        };
        KeyFile::write(
            &p.ground,
            &[("command", &self.command), ("hop", &self.ground_link)],
        )?;
        KeyFile::write(
            &p.rover,
            &[("command", &self.command), ("hop", &self.rover_link)],
        )?;
        KeyFile::write(
            &p.link,
            &[
                ("ground_hop", &self.ground_link),
                ("rover_hop", &self.rover_link),
            ],
        )?;
        Ok(p)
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

    #[test]
    fn key_files_name_what_is_missing_or_wrong() {
        let k = MissionKeys::generate();
        let d = std::env::temp_dir().join(format!("rgd-keys-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = k.write(&d).unwrap();
        let g = Keyring::load(&p.ground).unwrap();
        assert_eq!(g.command.tag(b"x"), k.command.tag(b"x"));
        assert_eq!(g.hop.tag(b"x"), k.ground_link.tag(b"x"));
        // The link's file has no command key: the link cannot sign commands.
        let e = Keyring::load(&p.link).unwrap_err().to_string();
        assert!(
            e.contains("no `command` key") && e.contains("ground_hop"),
            "{e}"
        );
        let e = KeyFile::parse("command 00", "f").unwrap_err().to_string();
        assert!(e.contains("line 1"), "{e}");
        let two = format!(
            "hop = {}\nhop = {}\n",
            k.command.to_hex(),
            k.command.to_hex()
        );
        let e = KeyFile::parse(&two, "f").unwrap_err().to_string();
        assert!(e.contains("twice"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
