//! The wire protocol: versioned, self-describing, authenticated envelopes.
//!
//! Every message on every Zenoh key expression is one [`Envelope`] encoded as CBOR
//! (RFC 8949) map with text keys. The envelope's `body` is the CBOR encoding of the
//! payload named by `kind`. The `tag` is HMAC-SHA256 with the association's key over the
//! [`signing_input`](auth::signing_input) of the header and body, and a bundle offered to
//! the link also carries a hop tag with the sender's hop key ([`auth::KeyFile`]). `docs/protocol.md`
//! specifies all of it for clients in other languages.
//!
//! One encode/decode pair ([`Envelope::seal`] / [`Envelope::open`]) so the codec can
//! change in one place.

pub mod auth;
pub mod envelope;
pub mod keys;
pub mod payload;
pub mod validate;

pub use auth::{KeyFile, KeyPaths, Keyring, MissionKey, MissionKeys, TAG_LEN};
pub use envelope::{
    Envelope, Header, MessageId, Opened, Priority, ProtocolError, RoutingHeader, SEED_GROUND,
    SEED_LINK, SEED_ROVER, Sender, mix_seed,
};
pub use payload::*;
pub use validate::{
    DIFFUSION_STEPS, MAX_ETA, MAX_KEEP_OUT_ZONES, MAX_PROJECTION_ITERS, MAX_REJECTIONS, Thresholds,
    check_eta, check_projection, validate_zones,
};

/// Schema version of the envelope and payloads. A receiver refuses other versions.
pub const SCHEMA_VERSION: u16 = 1;

/// Largest encoded envelope accepted, bytes. A goal route of several PNG goal images
/// fits; anything larger is refused as oversized before decoding.
pub const MAX_ENVELOPE_BYTES: usize = 4 * 1024 * 1024;
