//! The envelope around every payload, its encoding and its checks.

use serde::{Deserialize, Serialize};

use super::auth::{HOP_DOMAIN, Keyring, MissionKey, SignedFields, TAG_LEN, signing_input};
use super::payload::{Payload, PayloadKind};
use super::{MAX_ENVELOPE_BYTES, SCHEMA_VERSION};

/// 16-byte message identifier, unique per message (random), kept across
/// retransmissions and duplicates so that receivers can deduplicate.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct MessageId(#[serde(with = "serde_bytes")] pub [u8; 16]);

/// Process tags mixed into a rehearsal seed for each process's own seeded streams.
pub const SEED_GROUND: u64 = 0x6772_6f75_6e64;
pub const SEED_LINK: u64 = 0x6c69_6e6b;
pub const SEED_ROVER: u64 = 0x0072_6f76_6572;

/// Mixes two seeds (splitmix64 of their combination): the stream of `b` under `a`.
pub fn mix_seed(a: u64, b: u64) -> u64 {
    let mut z = a.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ b.wrapping_add(0x632B_E59B_D9B4_E019);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The process's seeded message-id generator (lock-step rehearsals), if set.
static SEEDED_IDS: std::sync::Mutex<Option<rand_chacha::ChaCha8Rng>> = std::sync::Mutex::new(None);

impl MessageId {
    /// A fresh id: random, or from the seeded generator after [`MessageId::seed_all`].
    pub fn random() -> Self {
        let mut b = [0u8; 16];
        let mut seeded = SEEDED_IDS.lock().unwrap_or_else(|e| e.into_inner());
        match seeded.as_mut() {
            Some(rng) => rand::RngCore::fill_bytes(rng, &mut b),
            None => rand::fill(&mut b),
        }
        Self(b)
    }

    /// From now on, ids of this process come from a generator seeded with `seed`
    /// (lock-step rehearsals: reproducible ids). Each process uses its own seed.
    pub fn seed_all(seed: u64) {
        let rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed);
        *SEEDED_IDS.lock().unwrap_or_else(|e| e.into_inner()) = Some(rng);
    }
    /// Lower-case hex, 32 digits.
    pub fn hex(&self) -> String {
        hex::encode(self.0)
    }
    /// First 8 hex digits, for logs.
    pub fn short(&self) -> String {
        hex::encode(&self.0[..4])
    }
    pub fn parse_hex(s: &str) -> Option<Self> {
        let v = hex::decode(s).ok()?;
        Some(Self(v.try_into().ok()?))
    }
}

impl std::fmt::Debug for MessageId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.short())
    }
}

impl std::fmt::Display for MessageId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.hex())
    }
}

/// Who generated a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sender {
    Ground,
    Rover,
    Link,
}

impl Sender {
    pub fn as_str(&self) -> &'static str {
        match self {
            Sender::Ground => "ground",
            Sender::Rover => "rover",
            Sender::Link => "link",
        }
    }
}

/// Transmission priority: lower numbers go first when a contact opens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "u8", into = "u8")]
pub enum Priority {
    /// Commands and command acknowledgements (never dropped for rate).
    Command = 0,
    /// Events (goal reached, safety stop, ...).
    Event = 1,
    /// Routine telemetry.
    Telemetry = 2,
    /// Bulk data: camera frames, risk maps.
    Bulk = 3,
}

impl Priority {
    pub const ALL: [Priority; 4] = [
        Priority::Command,
        Priority::Event,
        Priority::Telemetry,
        Priority::Bulk,
    ];
    pub fn index(self) -> usize {
        self as usize
    }
    pub fn name(self) -> &'static str {
        match self {
            Priority::Command => "command",
            Priority::Event => "event",
            Priority::Telemetry => "telemetry",
            Priority::Bulk => "bulk",
        }
    }
}

impl TryFrom<u8> for Priority {
    type Error = String;
    fn try_from(v: u8) -> Result<Self, String> {
        match v {
            0 => Ok(Priority::Command),
            1 => Ok(Priority::Event),
            2 => Ok(Priority::Telemetry),
            3 => Ok(Priority::Bulk),
            _ => Err(format!("priority must be 0..=3, got {v}")),
        }
    }
}

impl From<Priority> for u8 {
    fn from(p: Priority) -> u8 {
        p as u8
    }
}

/// Why a message was refused. Every variant names what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    #[error("oversized envelope: {size} bytes, the limit is {limit}")]
    Oversized { size: usize, limit: usize },
    #[error("malformed envelope: {0}")]
    Malformed(String),
    #[error("unknown schema version {got}; this build speaks version {SCHEMA_VERSION}")]
    UnknownVersion { got: u16 },
    #[error("bad authentication tag (wrong key, or the message was altered)")]
    BadTag,
    #[error("malformed {kind} payload: {detail}")]
    MalformedPayload { kind: String, detail: String },
    #[error("value out of range: {0}")]
    OutOfRange(String),
}

impl ProtocolError {
    /// Stable machine-readable code, as carried in rejections.
    pub fn code(&self) -> &'static str {
        match self {
            ProtocolError::Oversized { .. } => "oversized",
            ProtocolError::Malformed(_) => "malformed",
            ProtocolError::UnknownVersion { .. } => "unknown_version",
            ProtocolError::BadTag => "bad_tag",
            ProtocolError::MalformedPayload { .. } => "malformed_payload",
            ProtocolError::OutOfRange(_) => "out_of_range",
        }
    }
}

/// The envelope as it is on the wire (CBOR map with these text keys).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Envelope {
    /// Schema version ([`SCHEMA_VERSION`]).
    pub v: u16,
    /// Message id (16 bytes).
    pub id: MessageId,
    /// Per-sender sequence number, strictly increasing from 1 over the sender's lifetime
    /// (persisted across restarts).
    pub seq: u64,
    /// Who generated the message.
    pub sender: Sender,
    /// Generation time on the mission clock, seconds.
    pub t: f64,
    /// Transmission priority (0 = first).
    pub prio: Priority,
    /// Lifetime, mission seconds: the message expires at `t + life` and is then
    /// neither forwarded nor delivered.
    pub life: f64,
    /// Payload kind, names the type of `body`.
    pub kind: PayloadKind,
    /// The payload, CBOR-encoded.
    #[serde(with = "serde_bytes")]
    pub body: Vec<u8>,
    /// HMAC-SHA256 tag over the signing input (32 bytes), with the key of the
    /// association the message belongs to: the command key for bundles between ground
    /// and rover, the hop key for a party's messages with the link.
    #[serde(with = "serde_bytes")]
    pub tag: Vec<u8>,
    /// Hop tag (32 bytes) of a bundle offered to the link: HMAC-SHA256 with the sender's
    /// hop key over [`HOP_DOMAIN`] followed by the signing input. The link takes custody
    /// only of bundles whose hop tag verifies; receivers ignore it. Absent on messages
    /// that do not pass through the link.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hop: Option<serde_bytes::ByteBuf>,
}

/// Decodes exactly one CBOR item from `bytes` into `T`: nothing may follow it, and every
/// map key in it must be text (what the schema's encoders write; a byte-string or integer
/// key that serde would otherwise accept for a field name is refused).
pub fn strict_cbor<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, String> {
    let mut cur = std::io::Cursor::new(bytes);
    let v: ciborium::Value = ciborium::from_reader(&mut cur).map_err(|e| e.to_string())?;
    let used = cur.position() as usize;
    if used != bytes.len() {
        return Err(format!(
            "{} trailing bytes after the CBOR item of {used} bytes",
            bytes.len() - used
        ));
    }
    text_keys(&v)?;
    v.deserialized().map_err(|e| e.to_string())
}

/// Every map key in `v` is text.
fn text_keys(v: &ciborium::Value) -> Result<(), String> {
    use ciborium::Value;
    let mut stack = vec![v];
    while let Some(v) = stack.pop() {
        match v {
            Value::Map(m) => {
                for (k, x) in m {
                    if !k.is_text() {
                        return Err(format!("map keys must be text, found {k:?}"));
                    }
                    stack.push(x);
                }
            }
            Value::Array(a) => stack.extend(a.iter()),
            Value::Tag(_, x) => stack.push(x),
            _ => {}
        }
    }
    Ok(())
}

/// Just the version, decoded first so an unknown version is reported as such.
#[derive(Deserialize)]
struct VersionProbe {
    v: u16,
}

/// The header fields a store-and-forward node needs, read without checking the version
/// or the tag (a link forwards bundles of any version).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RoutingHeader {
    pub id: MessageId,
    pub prio: Priority,
    pub t: f64,
    pub life: f64,
}

impl RoutingHeader {
    /// Reads the routing header of an encoded envelope (of any size: the caller
    /// decides what to do with oversized bundles).
    pub fn read(bytes: &[u8]) -> Result<RoutingHeader, ProtocolError> {
        let h: RoutingHeader = strict_cbor(bytes).map_err(ProtocolError::Malformed)?;
        if !(h.t.is_finite() && h.life.is_finite() && h.life > 0.0) {
            return Err(ProtocolError::Malformed(format!(
                "t and life must be finite, life > 0 (t={}, life={})",
                h.t, h.life
            )));
        }
        Ok(h)
    }

    pub fn expires_at(&self) -> f64 {
        self.t + self.life
    }
}

/// A decoded, authenticated envelope together with its payload.
#[derive(Debug, Clone, PartialEq)]
pub struct Opened {
    pub envelope: Envelope,
    pub payload: Payload,
}

/// Header fields a sender chooses for a new message.
#[derive(Debug, Clone, Copy)]
pub struct Header {
    pub id: MessageId,
    pub seq: u64,
    pub sender: Sender,
    pub t: f64,
    pub prio: Priority,
    pub life: f64,
}

impl Envelope {
    fn signed_fields(&self) -> Vec<u8> {
        signing_input(&SignedFields {
            version: self.v,
            id: &self.id.0,
            seq: self.seq,
            sender: self.sender.as_str(),
            t: self.t,
            priority: self.prio.into(),
            lifetime: self.life,
            kind: self.kind.as_str(),
            body: &self.body,
        })
    }

    /// Builds and signs an envelope around `payload`, returning the encoded bytes.
    pub fn seal(header: Header, payload: &Payload, key: &MissionKey) -> Vec<u8> {
        Self::seal_body(header, payload.kind(), payload.encode_body(), key)
    }

    /// Builds and signs an envelope around an already encoded `body` of `kind` (what a
    /// sender that encodes its own payloads, or a fault injection, signs).
    pub fn seal_body(
        header: Header,
        kind: PayloadKind,
        body: Vec<u8>,
        key: &MissionKey,
    ) -> Vec<u8> {
        let mut env = Self::unsigned(header, kind, body);
        env.set_tag(key);
        env.encode()
    }

    /// The envelope around `body`, without tags.
    fn unsigned(header: Header, kind: PayloadKind, body: Vec<u8>) -> Envelope {
        Envelope {
            v: SCHEMA_VERSION,
            id: header.id,
            seq: header.seq,
            sender: header.sender,
            t: header.t,
            prio: header.prio,
            life: header.life,
            kind,
            body,
            tag: Vec::new(),
            hop: None,
        }
    }

    /// Builds a bundle for the link: tagged end to end with `keys.command` and hop-tagged
    /// with `keys.hop`.
    pub fn seal_for_link(header: Header, payload: &Payload, keys: &Keyring) -> Vec<u8> {
        Self::seal_body_for_link(header, payload.kind(), payload.encode_body(), keys)
    }

    /// As [`Envelope::seal_for_link`], around an encoded `body`.
    pub fn seal_body_for_link(
        header: Header,
        kind: PayloadKind,
        body: Vec<u8>,
        keys: &Keyring,
    ) -> Vec<u8> {
        let mut env = Self::unsigned(header, kind, body);
        env.set_tag(&keys.command);
        env.set_hop_tag(&keys.hop);
        env.encode()
    }

    fn hop_input(&self) -> Vec<u8> {
        let mut input = HOP_DOMAIN.to_vec();
        input.extend(self.signed_fields());
        input
    }

    /// Sets the hop tag with `hop_key` (after any change of the signed fields).
    pub fn set_hop_tag(&mut self, hop_key: &MissionKey) {
        self.hop = Some(serde_bytes::ByteBuf::from(
            hop_key.tag(&self.hop_input()).to_vec(),
        ));
    }

    /// Whether the hop tag is present and verifies with `hop_key` (what the link checks
    /// before it takes custody).
    pub fn hop_verifies(&self, hop_key: &MissionKey) -> bool {
        self.hop
            .as_ref()
            .is_some_and(|h| hop_key.verify(&self.hop_input(), h))
    }

    /// Re-computes the end-to-end tag with `key` (fault injections that change a field).
    pub fn set_tag(&mut self, key: &MissionKey) {
        self.tag = key.tag(&self.signed_fields()).to_vec();
    }

    /// CBOR encoding of the envelope as it stands.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.body.len() + 128);
        // Writing into a Vec cannot fail, and every field is serialisable.
        if ciborium::into_writer(self, &mut out).is_err() {
            out.clear();
        }
        out
    }

    /// Decodes the envelope header without checking the tag or decoding the payload.
    /// The link uses this: bundles are opaque to it except for their header.
    pub fn decode_unverified(bytes: &[u8]) -> Result<Envelope, ProtocolError> {
        if bytes.len() > MAX_ENVELOPE_BYTES {
            return Err(ProtocolError::Oversized {
                size: bytes.len(),
                limit: MAX_ENVELOPE_BYTES,
            });
        }
        let probe: VersionProbe = strict_cbor(bytes)
            .map_err(|e| ProtocolError::Malformed(format!("not a CBOR envelope map: {e}")))?;
        if probe.v != SCHEMA_VERSION {
            return Err(ProtocolError::UnknownVersion { got: probe.v });
        }
        let env: Envelope = strict_cbor(bytes).map_err(ProtocolError::Malformed)?;
        if env.tag.len() != TAG_LEN {
            return Err(ProtocolError::Malformed(format!(
                "tag must be {TAG_LEN} bytes, got {}",
                env.tag.len()
            )));
        }
        if let Some(h) = &env.hop
            && h.len() != TAG_LEN
        {
            return Err(ProtocolError::Malformed(format!(
                "hop tag must be {TAG_LEN} bytes, got {}",
                h.len()
            )));
        }
        if !env.t.is_finite() {
            return Err(ProtocolError::Malformed(format!(
                "generation time t must be finite, got {}",
                env.t
            )));
        }
        if !(env.life.is_finite() && env.life > 0.0) {
            return Err(ProtocolError::Malformed(format!(
                "lifetime must be finite and > 0, got {}",
                env.life
            )));
        }
        Ok(env)
    }

    /// Checks size, version and tag, decodes the payload and validates its values.
    pub fn open(bytes: &[u8], key: &MissionKey) -> Result<Opened, ProtocolError> {
        let envelope = Self::decode_unverified(bytes)?;
        if !key.verify(&envelope.signed_fields(), &envelope.tag) {
            return Err(ProtocolError::BadTag);
        }
        let payload = Payload::decode_body(envelope.kind, &envelope.body)?;
        payload.validate()?;
        Ok(Opened { envelope, payload })
    }

    /// Expiry time on the mission clock.
    pub fn expires_at(&self) -> f64 {
        self.t + self.life
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::protocol::payload::{Command, ModeCommand};

    fn header(seq: u64) -> Header {
        Header {
            id: MessageId::random(),
            seq,
            sender: Sender::Ground,
            t: 12.5,
            prio: Priority::Command,
            life: 600.0,
        }
    }

    #[test]
    fn seal_then_open_round_trips() {
        let key = MissionKey::generate();
        let p = Payload::Command(Command::Mode {
            mode: ModeCommand::Pause,
        });
        let bytes = Envelope::seal(header(7), &p, &key);
        let o = Envelope::open(&bytes, &key).unwrap();
        assert_eq!(o.payload, p);
        assert_eq!(o.envelope.seq, 7);
        assert_eq!(o.envelope.sender, Sender::Ground);
    }

    #[test]
    fn wrong_key_and_altered_bytes_fail_the_tag() {
        let key = MissionKey::generate();
        let p = Payload::Command(Command::Mode {
            mode: ModeCommand::Start,
        });
        let bytes = Envelope::seal(header(1), &p, &key);
        assert_eq!(
            Envelope::open(&bytes, &MissionKey::generate()),
            Err(ProtocolError::BadTag)
        );
        let mut env = Envelope::decode_unverified(&bytes).unwrap();
        env.seq = 2;
        assert_eq!(
            Envelope::open(&env.encode(), &key),
            Err(ProtocolError::BadTag)
        );
    }

    #[test]
    fn unknown_version_is_named() {
        let key = MissionKey::generate();
        let p = Payload::Command(Command::Mode {
            mode: ModeCommand::Start,
        });
        let mut env = Envelope::decode_unverified(&Envelope::seal(header(1), &p, &key)).unwrap();
        env.v = 9;
        let e = Envelope::open(&env.encode(), &key).unwrap_err();
        assert_eq!(e, ProtocolError::UnknownVersion { got: 9 });
        assert!(e.to_string().contains("unknown schema version 9"));
    }

    #[test]
    fn oversized_is_refused_before_decoding() {
        let key = MissionKey::generate();
        let big = vec![0u8; MAX_ENVELOPE_BYTES + 1];
        assert!(matches!(
            Envelope::open(&big, &key),
            Err(ProtocolError::Oversized { .. })
        ));
    }
}
