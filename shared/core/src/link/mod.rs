//! The deep-space link model: pure logic, driven by mission time, no I/O.
//!
//! Each direction (uplink ground -> rover, downlink rover -> ground) is a
//! store-and-forward node in the manner of DTN (ION, HDTN):
//!
//! - **custody**: a bundle offered by a sender is accepted (or refused when the
//!   finite queue is full, after evicting lower-priority bulk bundles) and stays in the
//!   link's custody until the receiver's hop acknowledgement comes back, it expires,
//!   or it is evicted;
//! - **contacts**: transmission only inside contact windows, at the window's data rate
//!   (a bundle of `b` bytes occupies the transmitter for `8 b / rate` seconds), highest
//!   priority first (commands before events before telemetry before bulk), oldest first
//!   within a priority by the sender's creation time (the envelope's `t`), so a bundle
//!   offered again after its first offer was lost keeps its place;
//! - **light time**: a radiated bundle arrives one light time (of the window it was sent
//!   in) after its transmission ends;
//! - **impairments**, seeded: loss, duplication and reordering (extra delay) per
//!   transmission;
//! - **retransmission**: when no acknowledgement has come back by the expected
//!   round-trip time plus a margin, the bundle is queued again (at the front of its
//!   priority). Receivers deduplicate by message id, so delivery is at-least-once on
//!   the wire and exactly-once in effect;
//! - **lifetime**: a bundle whose lifetime ends is dropped wherever it is (queue, in
//!   flight, awaiting acknowledgement) and the sender gets an `expired` report (never
//!   delivered) or `unconfirmed` (delivered at least once, acknowledgement missing).
//!
//! Acknowledgements travel the reverse direction: they need that direction's contact,
//! take its light time and suffer its loss, but are small and are not counted against
//! its data rate (they ride along, as LTP report segments do).

pub mod contact_plan;
pub mod model;
pub mod stages;

pub use contact_plan::{Contact, ContactPlan, ContactPlanError};
pub use model::{
    Direction, DirectionConfig, GilbertElliott, LinkAction, LinkModel, MAX_FUTURE_CREATED_S,
    MAX_LIFETIME_S, Offer,
};
