//! Everything that crosses a process boundary, and the pure logic all processes share.
//!
//! - [`protocol`]: the versioned envelope, payloads, key expressions, encode/decode and
//!   authentication (HMAC-SHA256, keys per association). No Zenoh dependency.
//! - [`clock`]: the mission clock (mission epoch + scaled wall time).
//! - [`link`]: the deep-space link model (contact plans, store-and-forward queues,
//!   loss, duplication, reordering, lifetimes, custody and retransmission) as pure logic
//!   driven by mission time; the link process wraps it.
//! - [`scenario`]: scenario files (terrain, hazards, rover, trials, link profile,
//!   operations timeline).
//! - [`bounded`]: a map with a bound on its entries (oldest forgotten first).
//! - [`framing`]: length- and CRC-framed CBOR records (the journals' on-disk format).
//! - [`throttle`]: rate limiting of what outside input can make a process log or report.

pub mod bounded;
pub mod clock;
pub mod framing;
pub mod link;
pub mod protocol;
pub mod scenario;
pub mod throttle;
