//! The deep-space link model: pure logic, driven by mission time, no I/O.
//!
//! Each direction (uplink ground -> rover, downlink rover -> ground) is a
//! store-and-forward node in the manner of DTN (ION, HDTN):
//!
//! - **custody**: a bundle offered by a sender is accepted (or refused, see the queue
//!   policy) and stays in the link's custody until the receiver's hop acknowledgement
//!   comes back, it expires, or it is evicted;
//! - **offers refused outright**: a non-finite creation time (`created`, the envelope's
//!   `t`) or expiry; a creation more than [`model::MAX_FUTURE_CREATED_S`] (1 h) after the
//!   link's time (its lifetime would count from a time that has not come); a lifetime
//!   (`expires_at - created`) over [`model::MAX_LIFETIME_S`] (30 days); already expired;
//!   bigger than the whole queue;
//! - **queue policy** (finite queue, bundles and bytes, queued bundles only): a new
//!   bundle first evicts lower-priority bundles (lowest priority first). Commands (0) and
//!   events (1) are never evicted by their own priority: when nothing lower is left the
//!   new one is refused (the queue keeps the oldest; events may still be evicted by
//!   commands, newest first). Telemetry (2) and bulk (3) keep the *newest*: after the
//!   lower priorities, a new one evicts the oldest made of its own priority (a bundle
//!   older than all of them is refused instead); bulk is also evicted by telemetry,
//!   oldest first. A refusal that evicting could not avoid evicts nothing. Every evicted
//!   bundle's sender gets `refused` ("evicted ..."), and the receiving side learns what
//!   it will never get from the status: `dropped` spans (priority, count, first and last
//!   creation time) of bundles evicted, refused by the keep-newest rule or expired
//!   undelivered, at most [`model::MAX_DROPPED_RANGES`] (neighbours of a priority merged
//!   beyond that), and the `evicted` counter;
//! - **contacts**: transmission only inside contact windows, at the window's data rate
//!   (a bundle of `b` bytes occupies the transmitter for `8 b / rate` seconds and must
//!   start and end in one window), never before the bundle was queued, highest priority
//!   first (commands before events before telemetry before bulk), oldest first within a
//!   priority by the sender's creation time, so a bundle offered again after its first
//!   offer was lost keeps its place. A bundle that fits no remaining window before its
//!   expiry is set aside (it still occupies the queue, is evicted first, and is reported
//!   at its expiry) and the next one of its priority goes. A lower-priority bundle may
//!   use the transmitter ahead of a higher one only when it ends before that one could
//!   start (it fills a gap and delays nothing);
//! - **light time**: a radiated bundle arrives one light time (of the window it was sent
//!   in) after its transmission ends;
//! - **impairments**, seeded: loss, duplication and reordering (extra delay) per
//!   transmission. Loss is independent (`loss`) or, with `burst`, a Gilbert-Elliott
//!   chain per direction (netem's `gemodel`: `p` good -> bad, `r` bad -> good per
//!   transmission, `loss_good`, `loss_bad`; long-run rate
//!   `p/(p+r) loss_bad + r/(p+r) loss_good`, bursts of `1/r` on average). Without
//!   `burst` the random draws are those of independent loss alone;
//! - **retransmission**: when no acknowledgement has come back by the expected
//!   round-trip time plus a margin (`max(10 % of it, 2 s)`), the bundle is queued again,
//!   in its place by creation time, *as of the deadline* (not of the poll that noticed
//!   it, so lock-step runs are deterministic): its next transmission starts no earlier
//!   than the deadline, in a window, and arrives no earlier than start + size / rate +
//!   light time. Attempts of a bundle are thus at least a round trip plus 2 s apart.
//!   Receivers deduplicate by message id, so delivery is at-least-once on the wire and
//!   exactly-once in effect;
//! - **lifetime**: a bundle whose lifetime ends is dropped wherever it is (queue, in
//!   flight, awaiting acknowledgement) and the sender gets an `expired` report (never
//!   delivered) or `unconfirmed` (delivered at least once, acknowledgement missing).
//!
//! Acknowledgements travel the reverse direction: they need that direction's contact,
//! take its light time and suffer its loss (independent or burst, stepping its chain),
//! but are small and are not counted against its data rate (they ride along, as LTP
//! report segments do).
//!
//! **Driving the model.** [`LinkModel::poll`]`(now)` does everything due by `now` in time
//! order (acknowledgements, arrivals, expiries, retransmission deadlines, transmission
//! starts, ties in that order); afterwards [`LinkModel::next_event`] is `None` or later
//! than `now` (until the next offer, hop acknowledgement or readmission), so a process
//! may sleep until it. Its cost is O(log n) in the bundles in custody (deadlines are kept
//! in ordered maps), plus the skipping of queued bundles that stopped fitting since the
//! last poll.
//!
//! **Restarts.** A link process that journals custody restores it into a fresh model with
//! [`LinkModel::readmit`] (queued from the next poll on, no capacity check, attempts
//! from 0; one that expired while the link was down is reported at that poll) and
//! [`LinkModel::remember_finished`] (how a bundle ended, so a repeated offer is answered
//! with it); [`LinkModel::in_custody`] tells whether a bundle is still held.

pub mod contact_plan;
pub mod model;
pub mod stages;

pub use contact_plan::{Contact, ContactPlan, ContactPlanError};
pub use model::{
    Direction, DirectionConfig, FINISHED_GRACE_S, GilbertElliott, LinkAction, LinkModel,
    MAX_DROPPED_RANGES, MAX_FUTURE_CREATED_S, MAX_LIFETIME_S, Offer,
};
