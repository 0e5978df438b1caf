//! The store-and-forward model of both link directions. See the module docs of
//! [`crate::link`].

use std::cmp::Ordering;
use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::contact_plan::{Contact, ContactPlan};
use crate::protocol::{
    BundleEvent, ContactWindowInfo, DirectionStatus, DroppedRange, LinkCounters, LinkReport,
    LinkStatus, MessageId, Priority, QueueDepth,
};

/// Size assumed for a hop acknowledgement, bytes (for its transmission time).
pub const ACK_BYTES: usize = 64;
/// How long after its lifetime the link still remembers how a bundle ended, mission
/// seconds: a sender that offers it again in that time (after a link restart, when the
/// first report may have gone unheard) hears `expired` or `delivered`, not "expired on
/// arrival".
pub const FINISHED_GRACE_S: f64 = 3600.0;
/// Smallest retransmission margin beyond the expected round trip, mission seconds.
pub const MIN_RTO_MARGIN_S: f64 = 2.0;
/// Retransmission margin as a fraction of the expected round trip.
pub const RTO_MARGIN_FRACTION: f64 = 0.1;
/// An offer made (its `created`, the envelope's `t`) more than this many mission
/// seconds after the link's present is refused: its lifetime would be counted from a
/// time that has not come.
pub const MAX_FUTURE_CREATED_S: f64 = 3600.0;
/// Longest lifetime (`expires_at - created`) an offer may ask for, mission seconds
/// (30 days); a longer one is refused.
pub const MAX_LIFETIME_S: f64 = 30.0 * 86_400.0;
/// Most spans of dropped bundles a direction's status lists (neighbouring spans of the
/// same priority are merged beyond this).
pub const MAX_DROPPED_RANGES: usize = 32;

/// A direction of the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// Ground -> rover.
    Uplink = 0,
    /// Rover -> ground.
    Downlink = 1,
}

impl Direction {
    pub fn reverse(self) -> Self {
        match self {
            Direction::Uplink => Direction::Downlink,
            Direction::Downlink => Direction::Uplink,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Direction::Uplink => "uplink",
            Direction::Downlink => "downlink",
        }
    }
}

/// Correlated (burst) loss: a two-state Gilbert-Elliott chain stepped once per
/// transmission (bundles and the hop acknowledgements of the other direction), like
/// netem's `loss gemodel p r 1-h 1-k`. The long-run loss rate is
/// `p/(p+r) * loss_bad + r/(p+r) * loss_good`; a stay in the bad state lasts `1/r`
/// transmissions on average.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GilbertElliott {
    /// Probability of going from the good to the bad state, per transmission.
    pub p: f64,
    /// Probability of going from the bad back to the good state, per transmission.
    pub r: f64,
    /// Loss probability in the good state.
    pub loss_good: f64,
    /// Loss probability in the bad state.
    pub loss_bad: f64,
}

impl GilbertElliott {
    /// Long-run loss probability (the chain's stationary mix).
    pub fn stationary_loss(&self) -> f64 {
        if self.p + self.r <= 0.0 {
            return self.loss_good;
        }
        let bad = self.p / (self.p + self.r);
        bad * self.loss_bad + (1.0 - bad) * self.loss_good
    }
}

/// Configuration of one direction.
#[derive(Debug, Clone, PartialEq)]
pub struct DirectionConfig {
    pub plan: ContactPlan,
    /// Probability that a transmission is lost (independently), when `burst` is `None`.
    pub loss: f64,
    /// Probability that a transmission arrives twice.
    pub duplicate: f64,
    /// Probability that a transmission is delayed by an extra U(0, reorder_max_s).
    pub reorder: f64,
    pub reorder_max_s: f64,
    /// Queue capacity: bundles and bytes.
    pub queue_bundles: usize,
    pub queue_bytes: usize,
    /// Seed of this direction's impairments.
    pub seed: u64,
    /// Burst loss instead of independent `loss`.
    pub burst: Option<GilbertElliott>,
}

/// A bundle offered to the link by a sender.
#[derive(Debug, Clone, PartialEq)]
pub struct Offer {
    pub id: MessageId,
    pub priority: Priority,
    /// Mission time the sender made the bundle: within a priority the queue is in this
    /// order (oldest first), so a bundle whose first offer was lost and came again later
    /// still goes before the ones made after it.
    pub created: f64,
    /// Mission time after which the bundle must not be delivered.
    pub expires_at: f64,
    /// The encoded envelope, forwarded unchanged.
    pub bytes: Vec<u8>,
}

/// Something the link process must do now.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkAction {
    /// Publish `bytes` to the receiving side of `direction`.
    Deliver {
        direction: Direction,
        id: MessageId,
        bytes: Arc<Vec<u8>>,
    },
    /// Send `report` to the sending side of `direction`.
    Report {
        direction: Direction,
        report: LinkReport,
    },
}

/// Mission time as a totally ordered key.
#[derive(Debug, Clone, Copy, PartialEq)]
struct T(f64);
impl Eq for T {}
impl PartialOrd for T {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for T {
    fn cmp(&self, o: &Self) -> Ordering {
        self.0.total_cmp(&o.0)
    }
}

/// A key of a time-ordered map: the time and a tie-breaking sequence number.
type Key = (T, u64);

/// Where a bundle in custody is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Slot {
    /// Waiting for transmission, in `queues`.
    Queued,
    /// Fits no remaining window before its expiry: in `stranded` until it expires.
    Stranded,
    /// Put back by [`LinkModel::readmit`]; queued at the next poll.
    Readmitted,
    /// Radiated, awaiting the acknowledgement (or its retransmission deadline).
    Sent,
}

#[derive(Debug)]
struct Custody {
    offer: Arc<Offer>,
    /// When the bundle was (last) queued: a transmission never starts before it.
    queued_at: f64,
    attempts: u32,
    delivered: bool,
    slot: Slot,
    /// Position in `queues`/`stranded` (by creation time).
    key: Key,
    /// Entry in `expiries`.
    expiry_key: Key,
    /// Entry in `rtos` while awaiting an acknowledgement.
    rto_key: Option<Key>,
}

#[derive(Debug)]
struct Arrival {
    id: MessageId,
    expires_at: f64,
    bytes: Arc<Vec<u8>>,
}

/// A transmission the model may start.
#[derive(Debug, Clone, Copy)]
struct Tx {
    id: MessageId,
    start: f64,
    end: f64,
    window: Contact,
}

/// One radiation, kept for the tests' checks.
#[cfg(test)]
#[derive(Debug, Clone)]
pub(crate) struct TxRecord {
    pub id: MessageId,
    pub priority: Priority,
    pub decided: f64,
    pub start: f64,
    pub end: f64,
    pub light_time: f64,
    pub expires_at: f64,
    pub arrivals: Vec<f64>,
}

/// Queued and stranded bundles of one priority.
#[derive(Debug, Default, Clone, Copy)]
struct Depth {
    bundles: usize,
    bytes: usize,
}

struct DirectionState {
    cfg: DirectionConfig,
    rng: ChaCha8Rng,
    /// Gilbert-Elliott state: in the bad state.
    bad: bool,
    /// Bundles waiting for transmission, per priority, oldest made first.
    queues: [BTreeMap<Key, MessageId>; 4],
    /// Bundles that fit no remaining window before their expiry, per priority.
    stranded: [BTreeMap<Key, MessageId>; 4],
    /// Queued, stranded and readmitted bundles per priority (the queue's occupation).
    depth: [Depth; 4],
    readmitted: Vec<MessageId>,
    tx_free_at: f64,
    custody: HashMap<MessageId, Custody>,
    /// Custody by the end of its lifetime.
    expiries: BTreeMap<Key, MessageId>,
    /// Retransmission deadlines.
    rtos: BTreeMap<Key, MessageId>,
    arrivals: BTreeMap<Key, Arrival>,
    acks: BTreeMap<Key, (MessageId, f64)>,
    /// Ids whose custody ended (acknowledged, expired, evicted), to answer repeated offers,
    /// kept until the bundle's own lifetime ends (the sender stops offering it then, and
    /// a later offer is refused as expired), so the map stays bounded on long missions.
    finished: HashMap<MessageId, BundleEvent>,
    /// `finished` ids by the end of their lifetime.
    finished_expiry: BTreeMap<Key, MessageId>,
    dropped: Vec<DroppedRange>,
    /// Per priority, the creation time of the bundle last confirmed delivered.
    last_delivered_made: [f64; 4],
    counter: u64,
    counters: LinkCounters,
    #[cfg(test)]
    trace: Vec<TxRecord>,
}

impl DirectionState {
    fn new(cfg: DirectionConfig) -> Self {
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        Self {
            cfg,
            rng,
            bad: false,
            queues: Default::default(),
            stranded: Default::default(),
            depth: Default::default(),
            readmitted: Vec::new(),
            tx_free_at: f64::NEG_INFINITY,
            custody: HashMap::new(),
            expiries: BTreeMap::new(),
            rtos: BTreeMap::new(),
            arrivals: BTreeMap::new(),
            acks: BTreeMap::new(),
            finished: HashMap::new(),
            finished_expiry: BTreeMap::new(),
            dropped: Vec::new(),
            last_delivered_made: [f64::NEG_INFINITY; 4],
            counter: 0,
            counters: LinkCounters::default(),
            #[cfg(test)]
            trace: Vec::new(),
        }
    }

    fn next_key(&mut self, t: f64) -> Key {
        self.counter += 1;
        (T(t), self.counter)
    }

    fn occupied(&self) -> (usize, usize) {
        self.depth
            .iter()
            .fold((0, 0), |(n, b), d| (n + d.bundles, b + d.bytes))
    }

    /// Whether this transmission is lost: independent loss, or a step of the
    /// Gilbert-Elliott chain (which draws twice: the transition, then the loss).
    fn draw_loss(&mut self) -> bool {
        match self.cfg.burst {
            None => self.rng.random::<f64>() < self.cfg.loss,
            Some(ge) => {
                let u = self.rng.random::<f64>();
                if self.bad {
                    if u < ge.r {
                        self.bad = false;
                    }
                } else if u < ge.p {
                    self.bad = true;
                }
                let l = if self.bad { ge.loss_bad } else { ge.loss_good };
                self.rng.random::<f64>() < l
            }
        }
    }

    /// Takes a bundle out of the queue (or the stranded set), keeping it in custody.
    fn unqueue(&mut self, id: &MessageId) {
        let Some(c) = self.custody.get_mut(id) else {
            return;
        };
        let p = c.offer.priority.index();
        let len = c.offer.bytes.len();
        let was = c.slot;
        match was {
            Slot::Queued => {
                self.queues[p].remove(&c.key);
            }
            Slot::Stranded => {
                self.stranded[p].remove(&c.key);
            }
            Slot::Readmitted => {
                self.readmitted.retain(|x| x != id);
            }
            Slot::Sent => return,
        }
        c.slot = Slot::Sent;
        self.depth[p].bundles -= 1;
        self.depth[p].bytes -= len;
    }

    /// Queues a bundle in custody for transmission from `at` on.
    fn enqueue(&mut self, id: MessageId, at: f64) {
        self.counter += 1;
        let seq = self.counter;
        let Some(c) = self.custody.get_mut(&id) else {
            return;
        };
        let p = c.offer.priority.index();
        let len = c.offer.bytes.len();
        match c.slot {
            Slot::Queued | Slot::Stranded => return,
            Slot::Readmitted => {}
            Slot::Sent => {
                self.depth[p].bundles += 1;
                self.depth[p].bytes += len;
            }
        }
        c.slot = Slot::Queued;
        c.queued_at = at;
        c.key = (T(c.offer.created), seq);
        self.queues[p].insert(c.key, id);
    }

    fn set_rto(&mut self, id: MessageId, at: Option<f64>) {
        let key = at.map(|t| self.next_key(t));
        let Some(c) = self.custody.get_mut(&id) else {
            return;
        };
        if let Some(k) = c.rto_key.take() {
            self.rtos.remove(&k);
        }
        if let Some(k) = key {
            c.rto_key = Some(k);
            self.rtos.insert(k, id);
        }
    }

    /// Notes a bundle dropped undelivered in the status's spans.
    fn note_dropped(&mut self, priority: Priority, created: f64) {
        let p = priority.index();
        let pr = p as u8;
        // Extend the span just before (same priority) when nothing of that priority made
        // in between is still queued or was delivered last: the drops are contiguous.
        let before = self
            .dropped
            .iter()
            .rposition(|r| r.priority == pr && r.first_t <= created);
        if let Some(i) = before {
            let last = self.dropped[i].last_t;
            let between = |m: &BTreeMap<Key, MessageId>| {
                m.range((T(last), u64::MAX)..(T(created), 0))
                    .next()
                    .is_some()
            };
            let d = self.last_delivered_made[p];
            let contiguous = created <= last
                || !(between(&self.queues[p])
                    || between(&self.stranded[p])
                    || (d > last && d < created));
            if contiguous {
                let r = &mut self.dropped[i];
                r.count += 1;
                r.last_t = r.last_t.max(created);
                return;
            }
        }
        let list = &mut self.dropped;
        let pos = list.partition_point(|r| (r.priority, T(r.first_t)) < (pr, T(created)));
        list.insert(
            pos,
            DroppedRange {
                priority: pr,
                count: 1,
                first_t: created,
                last_t: created,
            },
        );
        if list.len() > MAX_DROPPED_RANGES {
            // Merge the two neighbours of the same priority with the smallest gap.
            let best = (1..list.len())
                .filter(|&i| list[i].priority == list[i - 1].priority)
                .min_by(|&a, &b| {
                    let ga = list[a].first_t - list[a - 1].last_t;
                    let gb = list[b].first_t - list[b - 1].last_t;
                    ga.total_cmp(&gb)
                });
            if let Some(i) = best {
                let r = list.remove(i);
                let l = &mut list[i - 1];
                l.count += r.count;
                l.last_t = l.last_t.max(r.last_t);
            }
        }
    }

    /// Ends custody of `id` with `event`.
    fn finish(&mut self, id: MessageId, event: BundleEvent) {
        self.unqueue(&id);
        let expires = match self.custody.remove(&id) {
            Some(c) => {
                self.expiries.remove(&c.expiry_key);
                if let Some(k) = c.rto_key {
                    self.rtos.remove(&k);
                }
                let undelivered = !c.delivered
                    && matches!(event, BundleEvent::Expired | BundleEvent::Refused { .. });
                if undelivered {
                    self.note_dropped(c.offer.priority, c.offer.created);
                }
                c.offer.expires_at
            }
            None => f64::INFINITY,
        };
        self.remember(id, event, expires);
    }

    fn remember(&mut self, id: MessageId, event: BundleEvent, expires: f64) {
        if self.finished.insert(id, event).is_none() {
            let key = self.next_key(expires);
            self.finished_expiry.insert(key, id);
        }
    }

    /// Forgets finished ids whose lifetime ended [`FINISHED_GRACE_S`] before `now`.
    fn forget_finished(&mut self, now: f64) {
        while let Some(e) = self.finished_expiry.first_entry() {
            if e.key().0.0 + FINISHED_GRACE_S > now {
                break;
            }
            let id = e.remove();
            self.finished.remove(&id);
        }
    }

    /// Whether priority `p` keeps its newest bundles when full (telemetry, bulk) rather
    /// than its oldest (commands, events).
    fn keeps_newest(p: usize) -> bool {
        p >= Priority::Telemetry.index()
    }

    /// The bundle of priority `p` to evict first: a stranded one (it can never be sent),
    /// else the oldest made (telemetry, bulk) or the newest made (commands, events).
    /// Returns the id, its creation time and whether it is a stranded one.
    fn victim(&self, p: usize) -> Option<(MessageId, f64, bool)> {
        let pick = |m: &BTreeMap<Key, MessageId>, stranded: bool| {
            if Self::keeps_newest(p) {
                m.first_key_value()
            } else {
                m.last_key_value()
            }
            .map(|(k, id)| (*id, k.0.0, stranded))
        };
        pick(&self.stranded[p], true).or_else(|| pick(&self.queues[p], false))
    }

    /// The transmission `id` could make: start, end and window, when it fits a window
    /// and starts before its expiry.
    fn fit(&self, id: &MessageId) -> Option<Tx> {
        let c = self.custody.get(id)?;
        let earliest = self.tx_free_at.max(c.queued_at);
        let bits = (c.offer.bytes.len() * 8) as f64;
        let (s, w) = self.cfg.plan.earliest_fit(earliest, bits)?;
        (s < c.offer.expires_at).then_some(Tx {
            id: *id,
            start: s,
            end: s + bits / w.rate_bps,
            window: *w,
        })
    }

    /// The first bundle of priority `p` (oldest made first) that fits a window before
    /// its expiry; the ones before it that fit none are skipped.
    fn candidate(&self, p: usize) -> Option<Tx> {
        self.queues[p].values().find_map(|id| self.fit(id))
    }

    /// Moves the bundles at the front of each priority that fit no window before their
    /// expiry to `stranded` (they never will: windows only pass), so that
    /// [`Self::candidate`] finds the next one at the front.
    fn strand_unfit(&mut self) {
        for p in 0..4 {
            while let Some((&k, &id)) = self.queues[p].first_key_value() {
                if self.fit(&id).is_some() {
                    break;
                }
                self.queues[p].remove(&k);
                self.stranded[p].insert(k, id);
                if let Some(c) = self.custody.get_mut(&id) {
                    c.slot = Slot::Stranded;
                }
            }
        }
    }

    /// The next transmission: the highest priority's candidate, unless a lower
    /// priority's candidate ends before it starts (it fills a gap, delaying nothing).
    fn next_transmission(&self) -> Option<Tx> {
        let mut best: Option<Tx> = None;
        for p in 0..4 {
            if let Some(c) = self.candidate(p) {
                match best {
                    Some(b) if c.end > b.start => {}
                    _ => best = Some(c),
                }
            }
        }
        best
    }

    fn status(&self, name: &str, now: f64) -> DirectionStatus {
        let mut queue = [QueueDepth::default(); 4];
        for (p, d) in self.depth.iter().enumerate() {
            queue[p].bundles = d.bundles as u32;
            queue[p].bytes = d.bytes as u64;
        }
        let cur = self.cfg.plan.current_or_next(now);
        DirectionStatus {
            direction: name.to_string(),
            in_contact: self.cfg.plan.at(now).is_some(),
            light_time_s: cur.map(|c| c.light_time_s).unwrap_or(f64::NAN),
            rate_bps: self.cfg.plan.at(now).map(|c| c.rate_bps).unwrap_or(0.0),
            next_contact: cur.map(|c| [c.start, c.end]),
            contacts: self
                .cfg
                .plan
                .contacts
                .iter()
                .map(|c| ContactWindowInfo {
                    start: c.start,
                    end: c.end,
                    rate_bps: c.rate_bps,
                    light_time_s: c.light_time_s,
                })
                .collect(),
            queue,
            awaiting_ack: self
                .custody
                .values()
                .filter(|c| c.slot == Slot::Sent)
                .count() as u32,
            counters: self.counters,
            dropped: self.dropped.clone(),
        }
    }
}

/// What the next step of a direction is (ties in this order).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Step {
    Ack,
    Arrival,
    Expiry,
    Retransmit,
    Transmit,
}

/// Both directions of the link.
pub struct LinkModel {
    dirs: [DirectionState; 2],
    /// Latest mission time seen (offer, poll, hop ack).
    now: f64,
}

impl LinkModel {
    pub fn new(uplink: DirectionConfig, downlink: DirectionConfig) -> Self {
        Self {
            dirs: [DirectionState::new(uplink), DirectionState::new(downlink)],
            now: f64::NEG_INFINITY,
        }
    }

    fn d(&mut self, dir: Direction) -> &mut DirectionState {
        &mut self.dirs[dir as usize]
    }

    fn see(&mut self, now: f64) {
        if now > self.now {
            self.now = now;
        }
    }

    /// A sender offers a bundle. Returns the reports for the sender (custody accepted,
    /// or refused with the reason; eviction reports for bundles pushed out).
    pub fn offer(&mut self, dir: Direction, offer: Offer, now: f64) -> Vec<LinkAction> {
        self.see(now);
        let mut out = Vec::new();
        let report = |id, event| LinkAction::Report {
            direction: dir,
            report: LinkReport {
                bundle_id: id,
                event,
            },
        };
        let refused = |reason: String| BundleEvent::Refused { reason };
        let d = self.d(dir);
        d.counters.offered += 1;
        let id = offer.id;
        // A repeated offer (the sender did not hear our custody report): answer again.
        if d.custody.contains_key(&id) {
            out.push(report(id, BundleEvent::CustodyAccepted));
            return out;
        }
        if let Some(ev) = d.finished.get(&id) {
            out.push(report(id, ev.clone()));
            return out;
        }
        let reason = if !(offer.created.is_finite() && offer.expires_at.is_finite()) {
            Some(format!(
                "creation time {} and expiry {} must be finite",
                offer.created, offer.expires_at
            ))
        } else if offer.created > now + MAX_FUTURE_CREATED_S {
            Some(format!(
                "created at {:.3}, more than {MAX_FUTURE_CREATED_S} s in the future of the link's time {now:.3}",
                offer.created
            ))
        } else if offer.expires_at - offer.created > MAX_LIFETIME_S {
            Some(format!(
                "lifetime of {:.0} s exceeds the longest allowed, {MAX_LIFETIME_S} s",
                offer.expires_at - offer.created
            ))
        } else if offer.expires_at <= now {
            Some("expired on arrival at the link".into())
        } else if offer.bytes.len() > d.cfg.queue_bytes {
            Some(format!(
                "bundle of {} bytes exceeds the queue capacity of {} bytes",
                offer.bytes.len(),
                d.cfg.queue_bytes
            ))
        } else {
            None
        };
        if let Some(reason) = reason {
            d.counters.refused += 1;
            out.push(report(id, refused(reason)));
            return out;
        }
        let q = offer.priority.index();
        let len = offer.bytes.len();
        let full = |d: &DirectionState, n: usize, b: usize| {
            n + 1 > d.cfg.queue_bundles || b + len > d.cfg.queue_bytes
        };
        let (n, b) = d.occupied();
        if full(d, n, b) {
            // Can evicting make room? Lower priorities always may be evicted, and the
            // bundle's own priority for telemetry and bulk (the queue keeps the newest).
            let (mut fn_, mut fb) = (0, 0);
            for p in q + 1..4 {
                fn_ += d.depth[p].bundles;
                fb += d.depth[p].bytes;
            }
            let own_too = DirectionState::keeps_newest(q);
            if own_too {
                fn_ += d.depth[q].bundles;
                fb += d.depth[q].bytes;
            }
            if full(d, n - fn_, b - fb) {
                d.counters.refused += 1;
                let reason = format!(
                    "queue full ({n} bundles, {b} bytes queued; capacity {} bundles, {} bytes)",
                    d.cfg.queue_bundles, d.cfg.queue_bytes
                );
                out.push(report(id, refused(reason)));
                return out;
            }
        }
        loop {
            let (n, b) = d.occupied();
            if !full(d, n, b) {
                break;
            }
            let lower = (q + 1..4).rev().find_map(|p| d.victim(p));
            let (victim, why) = match lower {
                Some((v, _, _)) => (v, "for higher-priority traffic"),
                None => match d.victim(q) {
                    Some((v, made, stranded)) if DirectionState::keeps_newest(q) => {
                        if offer.created < made && !stranded {
                            // Older than everything of its priority queued: the queue
                            // keeps the newest, so this one goes.
                            d.counters.refused += 1;
                            d.note_dropped(offer.priority, offer.created);
                            let reason = format!(
                                "queue full: it keeps the newest {}, and this bundle is older than all queued",
                                offer.priority.name()
                            );
                            out.push(report(id, refused(reason)));
                            return out;
                        }
                        (v, "for newer bundles of the same priority")
                    }
                    _ => {
                        // Unreachable after the check above; refuse rather than loop.
                        d.counters.refused += 1;
                        out.push(report(id, refused("queue full".into())));
                        return out;
                    }
                },
            };
            let ev = refused(format!("evicted from a full queue {why}"));
            d.finish(victim, ev.clone());
            d.counters.refused += 1;
            d.counters.evicted += 1;
            out.push(report(victim, ev));
        }
        d.counters.accepted += 1;
        self.admit(dir, offer, now, false);
        self.d(dir).enqueue(id, now);
        out.push(report(id, BundleEvent::CustodyAccepted));
        out
    }

    /// Puts `offer` in custody (not queued yet).
    fn admit(&mut self, dir: Direction, offer: Offer, queued_at: f64, delivered: bool) {
        let d = self.d(dir);
        let id = offer.id;
        let expiry_key = d.next_key(offer.expires_at);
        d.expiries.insert(expiry_key, id);
        let key = (T(offer.created), 0);
        d.custody.insert(
            id,
            Custody {
                offer: Arc::new(offer),
                queued_at,
                attempts: 0,
                delivered,
                slot: Slot::Sent,
                key,
                expiry_key,
                rto_key: None,
            },
        );
    }

    /// After a restart: puts back in custody a bundle the link had accepted at
    /// `accepted_at` (from the link process's journal), queued for transmission from the
    /// next [`LinkModel::poll`] on. No capacity check (it was accepted before); attempts
    /// start again at 0; `delivered` says a delivery was seen before the restart (so an
    /// expiry reports `Unconfirmed`). A bundle already in custody is left as it is. One
    /// that expired while the link was down is reported at the next poll as usual.
    pub fn readmit(&mut self, dir: Direction, offer: Offer, accepted_at: f64, delivered: bool) {
        let d = self.d(dir);
        let id = offer.id;
        if d.custody.contains_key(&id) {
            return;
        }
        d.finished.remove(&id);
        let p = offer.priority.index();
        d.depth[p].bundles += 1;
        d.depth[p].bytes += offer.bytes.len();
        self.admit(dir, offer, accepted_at, delivered);
        let d = self.d(dir);
        if let Some(c) = d.custody.get_mut(&id) {
            c.slot = Slot::Readmitted;
        }
        d.readmitted.push(id);
    }

    /// After a restart: remembers how a bundle's custody ended (`Delivered`, `Expired`,
    /// `Unconfirmed`, `Refused`), until `expires_at`, so a repeated offer of it is
    /// answered with that.
    pub fn remember_finished(
        &mut self,
        dir: Direction,
        id: MessageId,
        event: BundleEvent,
        expires_at: f64,
    ) {
        let d = self.d(dir);
        if !d.custody.contains_key(&id) {
            d.remember(id, event, expires_at);
        }
    }

    /// Whether bundle `id` is in the custody of direction `dir`.
    pub fn in_custody(&self, dir: Direction, id: MessageId) -> bool {
        self.dirs[dir as usize].custody.contains_key(&id)
    }

    /// The receiver on the far side of `dir` acknowledged bundle `id` at `now`
    /// (`receiver_t` is its own receive time). The acknowledgement travels back over the
    /// reverse direction and releases custody when it arrives.
    pub fn hop_ack(&mut self, dir: Direction, id: MessageId, receiver_t: f64, now: f64) {
        self.see(now);
        let rev = &mut self.dirs[dir.reverse() as usize];
        let fit = rev
            .cfg
            .plan
            .earliest_fit(now, (ACK_BYTES * 8) as f64)
            .map(|(s, c)| (s, *c));
        let lost = rev.draw_loss();
        if let Some((s, c)) = fit
            && !lost
        {
            let at = s + (ACK_BYTES * 8) as f64 / c.rate_bps + c.light_time_s;
            let d = self.d(dir);
            let key = d.next_key(at);
            d.acks.insert(key, (id, receiver_t));
        }
    }

    /// Advances the model to `now`, returning what must be delivered and reported.
    /// Everything due by `now` is done, in time order (acknowledgements, arrivals,
    /// expiries, retransmission timers, transmission starts), so afterwards
    /// [`LinkModel::next_event`] is later than `now`.
    pub fn poll(&mut self, now: f64) -> Vec<LinkAction> {
        self.see(now);
        let mut out = Vec::new();
        for dir in [Direction::Uplink, Direction::Downlink] {
            self.poll_dir(dir, now, &mut out);
        }
        out
    }

    /// The earliest step of `d` and its time.
    fn next_step(d: &DirectionState) -> Option<(f64, Step, Option<Tx>)> {
        let mut best: Option<(f64, Step, Option<Tx>)> = None;
        let mut consider = |t: f64, s: Step, tx: Option<Tx>| {
            let better = match best {
                None => true,
                Some((bt, bs, _)) => (T(t), s) < (T(bt), bs),
            };
            if better {
                best = Some((t, s, tx));
            }
        };
        if let Some(((t, _), _)) = d.acks.first_key_value() {
            consider(t.0, Step::Ack, None);
        }
        if let Some(((t, _), _)) = d.arrivals.first_key_value() {
            consider(t.0, Step::Arrival, None);
        }
        if let Some(((t, _), _)) = d.expiries.first_key_value() {
            consider(t.0, Step::Expiry, None);
        }
        if let Some(((t, _), _)) = d.rtos.first_key_value() {
            consider(t.0, Step::Retransmit, None);
        }
        if let Some(tx) = d.next_transmission() {
            consider(tx.start, Step::Transmit, Some(tx));
        }
        best
    }

    fn poll_dir(&mut self, dir: Direction, now: f64, out: &mut Vec<LinkAction>) {
        let report = |id, event| LinkAction::Report {
            direction: dir,
            report: LinkReport {
                bundle_id: id,
                event,
            },
        };
        let d = self.d(dir);
        d.forget_finished(now);
        for id in std::mem::take(&mut d.readmitted) {
            d.enqueue(id, now);
        }
        loop {
            let d = self.d(dir);
            d.strand_unfit();
            let Some((t, step, tx)) = Self::next_step(d) else {
                break;
            };
            if t > now {
                break;
            }
            match step {
                Step::Ack => {
                    let Some((_, (id, receiver_t))) = d.acks.pop_first() else {
                        break;
                    };
                    if let Some(c) = d.custody.get(&id) {
                        let p = c.offer.priority.index();
                        d.last_delivered_made[p] = c.offer.created;
                        d.counters.acked += 1;
                        let ev = BundleEvent::Delivered { receiver_t };
                        d.finish(id, ev.clone());
                        out.push(report(id, ev));
                    }
                }
                Step::Arrival => {
                    let Some(((at, _), a)) = d.arrivals.pop_first() else {
                        break;
                    };
                    if at.0 > a.expires_at {
                        continue; // expired in flight: dropped by the receiving node
                    }
                    d.counters.delivered += 1;
                    if let Some(c) = d.custody.get_mut(&a.id) {
                        c.delivered = true;
                    }
                    out.push(LinkAction::Deliver {
                        direction: dir,
                        id: a.id,
                        bytes: a.bytes,
                    });
                }
                Step::Expiry => {
                    let Some((_, id)) = d.expiries.pop_first() else {
                        break;
                    };
                    let delivered = d.custody.get(&id).is_some_and(|c| c.delivered);
                    d.counters.expired += 1;
                    let ev = if delivered {
                        BundleEvent::Unconfirmed
                    } else {
                        BundleEvent::Expired
                    };
                    d.finish(id, ev.clone());
                    out.push(report(id, ev));
                }
                Step::Retransmit => {
                    let Some(((at, _), id)) = d.rtos.pop_first() else {
                        break;
                    };
                    if let Some(c) = d.custody.get_mut(&id) {
                        c.rto_key = None;
                    }
                    d.counters.retransmitted += 1;
                    // Queued when the timer fired (not at the poll: lock-step runs stay
                    // deterministic), so it never starts before that.
                    d.enqueue(id, at.0);
                }
                Step::Transmit => {
                    let Some(tx) = tx else { break };
                    self.radiate(dir, tx, out);
                }
            }
        }
    }

    fn radiate(&mut self, dir: Direction, tx: Tx, out: &mut Vec<LinkAction>) {
        let id = tx.id;
        let eta = tx.end + tx.window.light_time_s;
        // Expected time for the acknowledgement to come back over the reverse direction.
        let rev = &self.dirs[dir.reverse() as usize];
        let ack_back = rev
            .cfg
            .plan
            .earliest_fit(eta, (ACK_BYTES * 8) as f64)
            .map(|(s, w)| s + (ACK_BYTES * 8) as f64 / w.rate_bps + w.light_time_s);
        let d = self.d(dir);
        d.unqueue(&id);
        d.tx_free_at = tx.end;
        let lost = d.draw_loss();
        let dup = d.rng.random::<f64>() < d.cfg.duplicate;
        let reorder = d.rng.random::<f64>() < d.cfg.reorder;
        let extra = if reorder {
            d.rng.random::<f64>() * d.cfg.reorder_max_s
        } else {
            0.0
        };
        let dup_extra = d.rng.random::<f64>() * d.cfg.reorder_max_s.max(0.5);
        let Some(c) = d.custody.get_mut(&id) else {
            return;
        };
        c.attempts += 1;
        let attempt = c.attempts;
        let expires_at = c.offer.expires_at;
        let bytes = Arc::new(c.offer.bytes.clone());
        #[cfg(test)]
        let (priority, decided) = (c.offer.priority, c.queued_at);
        // No acknowledgement can come back (no reverse window): the expiry ends custody.
        let rto = ack_back
            .map(|back| back + ((back - tx.start) * RTO_MARGIN_FRACTION).max(MIN_RTO_MARGIN_S))
            .filter(|&r| r < expires_at);
        d.set_rto(id, rto);
        d.counters.radiated += 1;
        d.counters.bytes_radiated += bytes.len() as u64;
        #[cfg(test)]
        let mut arrivals = Vec::new();
        if lost {
            d.counters.lost += 1;
        } else {
            let k = d.next_key(eta + extra);
            #[cfg(test)]
            arrivals.push(eta + extra);
            d.arrivals.insert(
                k,
                Arrival {
                    id,
                    expires_at,
                    bytes: bytes.clone(),
                },
            );
            if dup {
                d.counters.duplicated += 1;
                let k = d.next_key(eta + extra + dup_extra);
                #[cfg(test)]
                arrivals.push(eta + extra + dup_extra);
                d.arrivals.insert(
                    k,
                    Arrival {
                        id,
                        expires_at,
                        bytes,
                    },
                );
            }
        }
        #[cfg(test)]
        d.trace.push(TxRecord {
            id,
            priority,
            decided,
            start: tx.start,
            end: tx.end,
            light_time: tx.window.light_time_s,
            expires_at,
            arrivals,
        });
        out.push(LinkAction::Report {
            direction: dir,
            report: LinkReport {
                bundle_id: id,
                event: BundleEvent::Radiated {
                    attempt,
                    eta: eta + extra,
                },
            },
        });
    }

    /// Earliest mission time at which [`LinkModel::poll`] has something to do; after
    /// `poll(t)` it is later than `t` (until a new offer, acknowledgement or readmission).
    /// Cost: O(log n) in the bundles in custody, plus the skipping of queued bundles
    /// that no longer fit a window (moved aside at the next poll).
    pub fn next_event(&self) -> Option<f64> {
        let mut best: Option<f64> = None;
        for d in &self.dirs {
            if let Some((t, _, _)) = Self::next_step(d) {
                best = Some(best.map_or(t, |b: f64| b.min(t)));
            }
            if !d.readmitted.is_empty() {
                // Poll now: readmitted bundles are queued at the next poll.
                let t = if self.now.is_finite() {
                    self.now
                } else {
                    d.readmitted
                        .iter()
                        .filter_map(|id| d.custody.get(id))
                        .map(|c| c.queued_at)
                        .fold(f64::NEG_INFINITY, f64::max)
                };
                best = Some(best.map_or(t, |b: f64| b.min(t)));
            }
        }
        best
    }

    /// Snapshot for the console.
    pub fn status(&self, now: f64) -> LinkStatus {
        LinkStatus {
            uplink: self.dirs[0].status("uplink", now),
            downlink: self.dirs[1].status("downlink", now),
            started_at: 0.0,
        }
    }

    /// Light time of `dir` at `now` (of the next window when out of contact).
    pub fn light_time(&self, dir: Direction, now: f64) -> Option<f64> {
        self.dirs[dir as usize]
            .cfg
            .plan
            .current_or_next(now)
            .map(|c| c.light_time_s)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::link::Contact;

    fn plan(windows: &[(f64, f64, f64)]) -> ContactPlan {
        ContactPlan::new(
            windows
                .iter()
                .map(|&(s, e, lt)| Contact {
                    start: s,
                    end: e,
                    rate_bps: 1.0e6,
                    light_time_s: lt,
                })
                .collect(),
        )
        .unwrap()
    }

    fn cfg(p: ContactPlan, loss: f64, dup: f64, seed: u64) -> DirectionConfig {
        DirectionConfig {
            plan: p,
            loss,
            duplicate: dup,
            reorder: 0.0,
            reorder_max_s: 0.0,
            queue_bundles: 100,
            queue_bytes: 1 << 20,
            seed,
            burst: None,
        }
    }

    fn offer(prio: Priority, expires: f64) -> Offer {
        Offer {
            id: MessageId::random(),
            priority: prio,
            created: 0.0,
            expires_at: expires,
            bytes: vec![0u8; 100],
        }
    }

    /// Runs the model with a perfect receiver that hop-acks every delivery at once.
    fn run(m: &mut LinkModel, until: f64, step: f64) -> Vec<(f64, LinkAction)> {
        let mut log = Vec::new();
        let mut t = 0.0;
        while t <= until {
            for a in m.poll(t) {
                if let LinkAction::Deliver { direction, id, .. } = &a {
                    m.hop_ack(*direction, *id, t, t);
                }
                log.push((t, a));
            }
            t += step;
        }
        log
    }

    fn deliveries(log: &[(f64, LinkAction)]) -> Vec<(f64, MessageId)> {
        log.iter()
            .filter_map(|(t, a)| match a {
                LinkAction::Deliver { id, .. } => Some((*t, *id)),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn finished_bundles_are_remembered_for_their_lifetime_only() {
        let down = plan(&[(0.0, 1000.0, 1.0)]);
        let mut m = LinkModel::new(cfg(down.clone(), 0.0, 0.0, 1), cfg(down, 0.0, 0.0, 2));
        let o = offer(Priority::Telemetry, 50.0);
        m.offer(Direction::Downlink, o.clone(), 0.0);
        run(&mut m, 10.0, 0.5);
        assert_eq!(m.dirs[Direction::Downlink as usize].finished.len(), 1);
        // Offered again within its lifetime: answered with how it ended.
        let again = m.offer(Direction::Downlink, o.clone(), 20.0);
        assert!(
            again.iter().any(|a| matches!(
                a,
                LinkAction::Report {
                    report: LinkReport {
                        event: BundleEvent::Delivered { .. },
                        ..
                    },
                    ..
                }
            )),
            "{again:?}"
        );
        // After its lifetime it is forgotten (and an offer of it is refused as expired).
        // Past its lifetime, within the grace: still remembered.
        m.poll(60.0);
        assert_eq!(m.dirs[Direction::Downlink as usize].finished.len(), 1);
        m.poll(60.0 + FINISHED_GRACE_S);
        assert_eq!(m.dirs[Direction::Downlink as usize].finished.len(), 0);
        let late = m.offer(Direction::Downlink, o, 61.0 + FINISHED_GRACE_S);
        assert!(
            late.iter().any(|a| matches!(
                a,
                LinkAction::Report {
                    report: LinkReport {
                        event: BundleEvent::Refused { .. },
                        ..
                    },
                    ..
                }
            )),
            "{late:?}"
        );
    }

    #[test]
    fn within_a_priority_the_oldest_made_goes_first() {
        let down = plan(&[(100.0, 200.0, 1.0)]);
        let mut m = LinkModel::new(cfg(down.clone(), 0.0, 0.0, 1), cfg(down, 0.0, 0.0, 2));
        // Offered during the outage out of the order they were made in (a first offer
        // was lost and the sender offered it again later).
        let mut ids = Vec::new();
        for created in [5.0, 7.0, 3.0, 9.0, 1.0] {
            let o = Offer {
                created,
                ..offer(Priority::Telemetry, 1e6)
            };
            ids.push((created, o.id));
            m.offer(Direction::Downlink, o, 10.0);
        }
        let d: Vec<MessageId> = deliveries(&run(&mut m, 300.0, 0.5))
            .into_iter()
            .map(|(_, id)| id)
            .collect();
        ids.sort_by(|a, b| a.0.total_cmp(&b.0));
        assert_eq!(d, ids.iter().map(|x| x.1).collect::<Vec<_>>());
    }

    #[test]
    fn delivery_takes_the_light_time() {
        let mut m = LinkModel::new(
            cfg(plan(&[(0.0, 1000.0, 60.0)]), 0.0, 0.0, 1),
            cfg(plan(&[(0.0, 1000.0, 60.0)]), 0.0, 0.0, 2),
        );
        let o = offer(Priority::Command, 500.0);
        let id = o.id;
        m.offer(Direction::Uplink, o, 0.0);
        let log = run(&mut m, 200.0, 0.5);
        let d = deliveries(&log);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].1, id);
        assert!((d[0].0 - 60.0).abs() <= 0.5, "{:?}", d);
        // Custody released after the round trip.
        assert!(log.iter().any(|(t, a)| matches!(
            a,
            LinkAction::Report {
                report: LinkReport {
                    event: BundleEvent::Delivered { .. },
                    ..
                },
                ..
            }
        ) && (*t - 120.0).abs() <= 1.0));
    }

    #[test]
    fn outage_holds_bundles_and_commands_go_first() {
        let up = plan(&[(0.0, 10.0, 5.0), (100.0, 200.0, 5.0)]);
        let mut m = LinkModel::new(cfg(up.clone(), 0.0, 0.0, 1), cfg(up, 0.0, 0.0, 2));
        // Offered during the outage: bulk first, then a command.
        let bulk = offer(Priority::Bulk, 1000.0);
        let cmd = offer(Priority::Command, 1000.0);
        let (b, c) = (bulk.id, cmd.id);
        m.poll(20.0);
        m.offer(Direction::Uplink, bulk, 20.0);
        m.offer(Direction::Uplink, cmd, 21.0);
        let mut log = Vec::new();
        let mut t = 21.0;
        while t < 150.0 {
            for a in m.poll(t) {
                if let LinkAction::Deliver { direction, id, .. } = &a {
                    m.hop_ack(*direction, *id, t, t);
                }
                log.push((t, a));
            }
            t += 0.25;
        }
        let d = deliveries(&log);
        assert_eq!(d.iter().map(|x| x.1).collect::<Vec<_>>(), vec![c, b]);
        assert!(d[0].0 >= 105.0 && d[0].0 <= 106.0, "{d:?}");
    }

    #[test]
    fn expired_bundles_are_reported_and_never_delivered() {
        let up = plan(&[(100.0, 200.0, 5.0)]);
        let mut m = LinkModel::new(cfg(up.clone(), 0.0, 0.0, 1), cfg(up, 0.0, 0.0, 2));
        let o = offer(Priority::Command, 50.0);
        let id = o.id;
        m.offer(Direction::Uplink, o, 0.0);
        let log = run(&mut m, 300.0, 1.0);
        assert!(deliveries(&log).is_empty());
        assert!(log.iter().any(|(_, a)| matches!(a, LinkAction::Report { report: LinkReport { bundle_id, event: BundleEvent::Expired }, .. } if *bundle_id == id)));
    }

    #[test]
    fn loss_is_repaired_by_retransmission() {
        let p = plan(&[(0.0, 100_000.0, 10.0)]);
        let mut m = LinkModel::new(cfg(p.clone(), 0.3, 0.3, 11), cfg(p, 0.3, 0.0, 12));
        let mut ids = Vec::new();
        for _ in 0..50 {
            let o = offer(Priority::Command, 50_000.0);
            ids.push(o.id);
            m.offer(Direction::Uplink, o, 0.0);
        }
        let log = run(&mut m, 5000.0, 1.0);
        let d = deliveries(&log);
        for id in &ids {
            assert!(d.iter().any(|(_, x)| x == id), "{id:?} never delivered");
        }
        // Duplicates happen on the wire (receivers deduplicate).
        assert!(d.len() > ids.len());
        let st = m.status(5000.0);
        assert!(st.uplink.counters.retransmitted > 0 && st.uplink.counters.lost > 0);
        assert_eq!(st.uplink.counters.acked, 50);
    }

    #[test]
    fn full_queue_evicts_bulk_for_commands_and_refuses_otherwise() {
        let p = plan(&[(1000.0, 2000.0, 1.0)]);
        let mut c = cfg(p.clone(), 0.0, 0.0, 1);
        c.queue_bundles = 2;
        let mut m = LinkModel::new(c, cfg(p, 0.0, 0.0, 2));
        m.offer(Direction::Uplink, offer(Priority::Bulk, 5000.0), 0.0);
        m.offer(Direction::Uplink, offer(Priority::Command, 5000.0), 0.0);
        let r = m.offer(Direction::Uplink, offer(Priority::Command, 5000.0), 0.0);
        assert!(r.iter().any(|a| matches!(a, LinkAction::Report { report: LinkReport { event: BundleEvent::Refused { reason }, .. }, .. } if reason.contains("evicted"))));
        let r = m.offer(Direction::Uplink, offer(Priority::Command, 5000.0), 0.0);
        assert!(r.iter().any(|a| matches!(a, LinkAction::Report { report: LinkReport { event: BundleEvent::Refused { reason }, .. }, .. } if reason.contains("queue full"))));
    }

    #[test]
    fn rate_limits_transmission() {
        // 100-byte bundles at 800 bit/s take 1 s each: the 10th leaves about 9 s after the first.
        let p = ContactPlan::new(vec![Contact {
            start: 0.0,
            end: 1000.0,
            rate_bps: 800.0,
            light_time_s: 0.0,
        }])
        .unwrap();
        let mut m = LinkModel::new(cfg(p.clone(), 0.0, 0.0, 1), cfg(p, 0.0, 0.0, 2));
        for _ in 0..10 {
            m.offer(Direction::Uplink, offer(Priority::Telemetry, 900.0), 0.0);
        }
        let log = run(&mut m, 20.0, 0.1);
        let d = deliveries(&log);
        assert_eq!(d.len(), 10);
        assert!((d[9].0 - 10.0).abs() < 0.25, "{:?}", d[9]);
    }

    fn is_radiated(a: &LinkAction) -> Option<f64> {
        match a {
            LinkAction::Report {
                report:
                    LinkReport {
                        event: BundleEvent::Radiated { eta, .. },
                        ..
                    },
                ..
            } => Some(*eta),
            _ => None,
        }
    }

    fn refused_reason(actions: &[LinkAction], id: MessageId) -> Option<String> {
        actions.iter().find_map(|a| match a {
            LinkAction::Report {
                report:
                    LinkReport {
                        bundle_id,
                        event: BundleEvent::Refused { reason },
                    },
                ..
            } if *bundle_id == id => Some(reason.clone()),
            _ => None,
        })
    }

    /// A late (here: lost) acknowledgement makes a retransmission, queued when its timer
    /// fires: it starts then or later inside a window, never in the past.
    #[test]
    fn retransmission_is_not_sent_into_the_past() {
        for windows in [
            vec![(0.0, 1000.0, 60.0)],
            vec![(0.0, 100.0, 60.0), (500.0, 600.0, 60.0)],
        ] {
            let p = plan(&windows);
            // Every acknowledgement is lost on the downlink.
            let mut m = LinkModel::new(cfg(p.clone(), 0.0, 0.0, 1), cfg(p.clone(), 1.0, 0.0, 2));
            let o = offer(Priority::Command, 1000.0);
            m.offer(Direction::Uplink, o, 0.0);
            let mut radiated = Vec::new();
            let mut delivered = Vec::new();
            let mut t = 0.0;
            while t <= 1200.0 {
                for a in m.poll(t) {
                    if let Some(eta) = is_radiated(&a) {
                        radiated.push((t, eta));
                    }
                    if let LinkAction::Deliver { direction, id, .. } = &a {
                        delivered.push(t);
                        m.hop_ack(*direction, *id, t, t);
                    }
                }
                t += 0.5;
            }
            // Round trip about 120 s + margin: a handful of attempts in a 1000 s lifetime.
            assert!(
                !radiated.is_empty() && radiated.len() <= 1 + (1000.0 / 120.0) as usize,
                "{} radiations: {:?}",
                radiated.len(),
                &radiated[..radiated.len().min(10)]
            );
            let tx = 100.0 * 8.0 / 1.0e6;
            let mut prev_poll = f64::NEG_INFINITY;
            for &(polled, eta) in &radiated {
                let start = eta - 60.0 - tx;
                assert!(
                    start > prev_poll - 0.5 - 1e-9,
                    "start {start} polled {polled}"
                );
                assert!(
                    p.at(start + 1e-6).is_some(),
                    "start {start} outside every window"
                );
                prev_poll = polled;
            }
            for r in &m.dirs[0].trace {
                assert!(r.start >= r.decided && p.at(r.start).is_some(), "{r:?}");
            }
            // Each delivery one light time after a radiation started inside a window.
            for &d in &delivered {
                assert!(
                    radiated
                        .iter()
                        .any(|&(_, eta)| (d - eta).abs() <= 0.5 + 1e-9),
                    "delivery at {d} matches no radiation {radiated:?}"
                );
            }
        }
    }

    /// After a long outage a small queue holds the newest telemetry, not the oldest.
    #[test]
    fn full_queue_keeps_the_newest_telemetry() {
        let p = plan(&[(14_400.0, 20_000.0, 1.0)]);
        let mut c = cfg(p.clone(), 0.0, 0.0, 1);
        c.queue_bundles = 100;
        let mut m = LinkModel::new(cfg(p.clone(), 0.0, 0.0, 2), c);
        let mut made = Vec::new();
        for k in 0..1440 {
            let t = k as f64 * 10.0;
            let o = Offer {
                created: t,
                ..offer(Priority::Telemetry, 1.0e6)
            };
            made.push((t, o.id));
            m.poll(t);
            m.offer(Direction::Downlink, o, t);
        }
        let d: Vec<MessageId> = deliveries(&run(&mut m, 16_000.0, 1.0))
            .into_iter()
            .map(|(_, id)| id)
            .collect();
        let newest: Vec<MessageId> = made[1340..].iter().map(|x| x.1).collect();
        assert_eq!(d, newest);
        // The ground is told what it will never get: the oldest 1340, made 0 .. 13 390 s.
        let st = m.status(16_000.0).downlink;
        assert_eq!(st.counters.evicted, 1340);
        assert_eq!(
            st.dropped,
            vec![DroppedRange {
                priority: 2,
                count: 1340,
                first_t: 0.0,
                last_t: 13_390.0
            }]
        );
    }

    /// A bundle too big for every remaining window does not hold back the ones behind it.
    #[test]
    fn a_bundle_that_fits_no_window_does_not_block_its_priority() {
        let windows = [(0.0, 10.0), (20.0, 30.0)];
        let p = ContactPlan::new(
            windows
                .iter()
                .map(|&(s, e)| Contact {
                    start: s,
                    end: e,
                    rate_bps: 8000.0,
                    light_time_s: 1.0,
                })
                .collect(),
        )
        .unwrap();
        let mut m = LinkModel::new(cfg(p.clone(), 0.0, 0.0, 1), cfg(p, 0.0, 0.0, 2));
        // 20 kB take 20 s at 8 kbit/s: no 10 s window holds it.
        let big = Offer {
            bytes: vec![0; 20_000],
            ..offer(Priority::Telemetry, 100.0)
        };
        let big_id = big.id;
        m.offer(Direction::Downlink, big, 0.0);
        let mut small = Vec::new();
        for k in 1..=5 {
            let o = Offer {
                created: k as f64,
                ..offer(Priority::Telemetry, 100.0)
            };
            small.push(o.id);
            m.offer(Direction::Downlink, o, 0.0);
        }
        let log = run(&mut m, 200.0, 0.5);
        let d: Vec<MessageId> = deliveries(&log).into_iter().map(|x| x.1).collect();
        assert_eq!(d, small);
        assert!(log.iter().any(|(t, a)| matches!(a, LinkAction::Report { report: LinkReport { bundle_id, event: BundleEvent::Expired }, .. } if *bundle_id == big_id && (*t - 100.0).abs() <= 0.5)));
    }

    #[test]
    fn offers_from_the_far_future_or_with_endless_lives_are_refused() {
        let p = plan(&[(0.0, 1.0e9, 1.0)]);
        let mut m = LinkModel::new(cfg(p.clone(), 0.0, 0.0, 1), cfg(p, 0.0, 0.0, 2));
        let now = 1000.0;
        let cases = [
            (now + 2.0 * 3600.0, now + 3.0 * 3600.0, "future"),
            (f64::NAN, now + 10.0, "finite"),
            (now, f64::INFINITY, "finite"),
            (now, now + 40.0 * 86_400.0, "lifetime"),
        ];
        for (created, expires_at, word) in cases {
            let o = Offer {
                created,
                expires_at,
                ..offer(Priority::Command, 0.0)
            };
            let id = o.id;
            let r = m.offer(Direction::Uplink, o, now);
            let reason = refused_reason(&r, id).unwrap_or_default();
            assert!(reason.contains(word), "{created} {expires_at}: {r:?}");
        }
        // Just inside the limits: accepted.
        let o = Offer {
            created: now + 3000.0,
            expires_at: now + 3000.0 + 29.0 * 86_400.0,
            ..offer(Priority::Command, 0.0)
        };
        let id = o.id;
        let r = m.offer(Direction::Uplink, o, now);
        assert_eq!(refused_reason(&r, id), None, "{r:?}");
    }

    /// Driven by `next_event` (as the link process is): after `poll(t)`, the next event
    /// is strictly later than `t`, so a process sleeping until it never spins.
    #[test]
    fn next_event_is_always_after_the_poll() {
        let p = plan(&[
            (0.0, 300.0, 60.0),
            (400.0, 700.0, 60.0),
            (900.0, 2000.0, 30.0),
        ]);
        let mut m = LinkModel::new(cfg(p.clone(), 0.3, 0.1, 5), cfg(p, 0.5, 0.1, 6));
        for k in 0..40 {
            let prio = Priority::ALL[k % 4];
            let o = Offer {
                created: k as f64,
                ..offer(prio, 500.0 + 40.0 * k as f64)
            };
            let dir = if k % 2 == 0 {
                Direction::Uplink
            } else {
                Direction::Downlink
            };
            m.offer(dir, o, 0.0);
        }
        let mut t = 0.0;
        let mut polls = 0;
        loop {
            let actions = m.poll(t);
            polls += 1;
            assert!(polls < 10_000, "spinning at {t}");
            if let Some(n) = m.next_event() {
                assert!(n > t, "next_event {n} not after poll {t}");
            }
            for a in actions {
                if let LinkAction::Deliver { direction, id, .. } = a {
                    m.hop_ack(direction, id, t, t);
                }
            }
            match m.next_event() {
                Some(n) => t = n.max(t),
                None => break,
            }
        }
    }

    fn burst_cfg(ge: GilbertElliott, seed: u64) -> DirectionConfig {
        DirectionConfig {
            burst: Some(ge),
            ..cfg(plan(&[(0.0, 1.0, 0.0)]), 0.0, 0.0, seed)
        }
    }

    /// Loss rate and mean length of runs of losses over `n` draws.
    fn loss_runs(d: &mut DirectionState, n: usize) -> (f64, f64) {
        let (mut lost, mut runs, mut prev) = (0usize, 0usize, false);
        for _ in 0..n {
            let l = d.draw_loss();
            lost += l as usize;
            runs += (l && !prev) as usize;
            prev = l;
        }
        (lost as f64 / n as f64, lost as f64 / runs.max(1) as f64)
    }

    #[test]
    fn burst_loss_has_the_stationary_rate_and_clusters() {
        let ge = GilbertElliott {
            p: 0.02,
            r: 0.25,
            loss_good: 0.01,
            loss_bad: 0.9,
        };
        let want = 0.02 / 0.27 * 0.9 + 0.25 / 0.27 * 0.01;
        assert!((ge.stationary_loss() - want).abs() < 1e-12);
        let mut d = DirectionState::new(burst_cfg(ge, 3));
        let (rate, _) = loss_runs(&mut d, 400_000);
        assert!((rate - want).abs() < 0.005, "rate {rate} want {want}");
        // All-or-nothing states: a run of losses is a stay in the bad state, 1/r long.
        let ge = GilbertElliott {
            p: 0.02,
            r: 0.25,
            loss_good: 0.0,
            loss_bad: 1.0,
        };
        let mut d = DirectionState::new(burst_cfg(ge, 4));
        let (rate, run) = loss_runs(&mut d, 400_000);
        assert!((rate - ge.stationary_loss()).abs() < 0.005, "{rate}");
        assert!((run - 4.0).abs() < 0.2, "mean burst {run}");
        // Independent loss at the same rate: runs of about 1 / (1 - rate).
        let mut d = DirectionState::new(cfg(plan(&[(0.0, 1.0, 0.0)]), rate, 0.0, 5));
        let (r2, run2) = loss_runs(&mut d, 400_000);
        assert!((r2 - rate).abs() < 0.005 && run2 < 1.2, "{r2} {run2}");
    }

    #[test]
    fn without_burst_the_seeded_draws_are_unchanged() {
        // One uniform draw per transmission against `loss`, as before bursts existed.
        let mut d = DirectionState::new(cfg(plan(&[(0.0, 1.0, 0.0)]), 0.3, 0.0, 9));
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..1000 {
            assert_eq!(d.draw_loss(), rng.random::<f64>() < 0.3);
        }
    }

    #[test]
    fn burst_loss_also_hits_the_acknowledgements() {
        let p = plan(&[(0.0, 100_000.0, 1.0)]);
        let ge = GilbertElliott {
            p: 1.0,
            r: 0.0,
            loss_good: 0.0,
            loss_bad: 1.0,
        };
        // The downlink always loses: uplink bundles arrive, their acks never come back.
        let down = DirectionConfig {
            burst: Some(ge),
            ..cfg(p.clone(), 0.0, 0.0, 2)
        };
        let mut m = LinkModel::new(cfg(p, 0.0, 0.0, 1), down);
        let o = offer(Priority::Command, 100.0);
        m.offer(Direction::Uplink, o, 0.0);
        let log = run(&mut m, 200.0, 0.5);
        assert!(!deliveries(&log).is_empty());
        let st = m.status(200.0).uplink;
        assert_eq!(st.counters.acked, 0);
        assert!(log.iter().any(|(_, a)| matches!(
            a,
            LinkAction::Report {
                report: LinkReport {
                    event: BundleEvent::Unconfirmed,
                    ..
                },
                ..
            }
        )));
    }

    #[test]
    fn readmitted_bundles_are_delivered_and_expired_ones_reported() {
        let p = plan(&[(0.0, 10_000.0, 5.0)]);
        let mut m = LinkModel::new(cfg(p.clone(), 0.0, 0.0, 1), cfg(p, 0.0, 0.0, 2));
        let live = Offer {
            created: 100.0,
            ..offer(Priority::Command, 1000.0)
        };
        let dead = Offer {
            created: 50.0,
            ..offer(Priority::Telemetry, 400.0)
        };
        let (live_id, dead_id) = (live.id, dead.id);
        m.readmit(Direction::Uplink, live, 100.0, false);
        m.readmit(Direction::Uplink, dead, 60.0, true);
        assert!(m.in_custody(Direction::Uplink, live_id));
        // A bundle that ended before the crash is answered as it ended.
        let gone = offer(Priority::Command, 5000.0);
        m.remember_finished(
            Direction::Uplink,
            gone.id,
            BundleEvent::Delivered { receiver_t: 90.0 },
            5000.0,
        );
        // The link comes back at t = 500.
        let log: Vec<(f64, LinkAction)> = {
            let mut log = Vec::new();
            let mut t = 500.0;
            while t <= 600.0 {
                for a in m.poll(t) {
                    if let LinkAction::Deliver { direction, id, .. } = &a {
                        m.hop_ack(*direction, *id, t, t);
                    }
                    log.push((t, a));
                }
                t += 0.5;
            }
            log
        };
        // The expired one is reported at the first poll (it had been delivered once).
        assert!(log.iter().any(|(t, a)| *t == 500.0 && matches!(a, LinkAction::Report { report: LinkReport { bundle_id, event: BundleEvent::Unconfirmed }, .. } if *bundle_id == dead_id)));
        let d = deliveries(&log);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].1, live_id);
        assert!(d[0].0 >= 505.0, "sent from the restart on: {d:?}");
        assert!(!m.in_custody(Direction::Uplink, live_id));
        let r = m.offer(Direction::Uplink, gone, 600.0);
        assert!(matches!(
            r.as_slice(),
            [LinkAction::Report {
                report: LinkReport {
                    event: BundleEvent::Delivered { .. },
                    ..
                },
                ..
            }]
        ));
    }

    /// Seeded fault campaign: random contact plans, impairments and traffic on both
    /// directions, driven as the link process drives the model (a poll at each offer and
    /// at each `next_event`), with a receiver that deduplicates and hop-acks every
    /// delivery. The model's invariants are checked on every plan.
    #[test]
    fn fault_campaign() {
        const PLANS: usize = 1000;
        let mut rng = ChaCha8Rng::seed_from_u64(0x5eed_2024);
        let mut next_id: u64 = 0;
        let (mut bundles, mut radiations, mut expected, mut polls) = (0u64, 0u64, 0.0f64, 0u64);
        let (mut delivered_total, mut cmd_checked, mut evicted_total) = (0u64, 0u64, 0u64);
        for plan_no in 0..PLANS {
            let horizon: f64 = rng.random_range(2_000.0..20_000.0);
            let mk_plan = |rng: &mut ChaCha8Rng| {
                let mut t: f64 = rng.random_range(0.0..1_000.0);
                let mut windows = Vec::new();
                for _ in 0..rng.random_range(1..6) {
                    let d: f64 = rng.random_range(60.0..3_000.0);
                    windows.push(Contact {
                        start: t,
                        end: t + d,
                        rate_bps: 10f64.powf(rng.random_range(4.2..7.0)),
                        light_time_s: rng.random_range(0.0..1_200.0),
                    });
                    t += d + rng.random_range(0.0..3_000.0);
                }
                ContactPlan::new(windows).unwrap()
            };
            let mk_cfg = |rng: &mut ChaCha8Rng| {
                let loss: f64 = if rng.random_bool(0.3) {
                    0.0
                } else {
                    rng.random_range(0.0..0.4)
                };
                let burst = (loss > 0.0 && rng.random_bool(0.5)).then(|| GilbertElliott {
                    p: rng.random_range(0.005..0.1),
                    r: rng.random_range(0.2..0.8),
                    loss_good: loss / 4.0,
                    loss_bad: rng.random_range(0.5..1.0),
                });
                let reorder = if rng.random_bool(0.5) {
                    rng.random_range(0.0..0.3)
                } else {
                    0.0
                };
                DirectionConfig {
                    plan: mk_plan(rng),
                    loss,
                    duplicate: rng.random_range(0.0..0.2),
                    reorder,
                    reorder_max_s: rng.random_range(0.0..30.0),
                    queue_bundles: rng.random_range(5..200),
                    queue_bytes: rng.random_range(20_000..2_000_000),
                    seed: rng.random(),
                    burst,
                }
            };
            let cfgs = [mk_cfg(&mut rng), mk_cfg(&mut rng)];
            let mut m = LinkModel::new(cfgs[0].clone(), cfgs[1].clone());
            // Offers: (time, direction, offer).
            let mut offers = Vec::new();
            for dir in [Direction::Uplink, Direction::Downlink] {
                for _ in 0..rng.random_range(20..200) {
                    let t: f64 = rng.random_range(0.0..horizon);
                    let k: f64 = rng.random();
                    let (priority, size, life) = if k < 0.2 {
                        (
                            Priority::Command,
                            rng.random_range(50..500),
                            rng.random_range(30.0..20_000.0),
                        )
                    } else if k < 0.3 {
                        (
                            Priority::Event,
                            rng.random_range(50..500),
                            rng.random_range(600.0..20_000.0),
                        )
                    } else if k < 0.8 {
                        (
                            Priority::Telemetry,
                            rng.random_range(100..2_000),
                            rng.random_range(600.0..20_000.0),
                        )
                    } else {
                        (
                            Priority::Bulk,
                            rng.random_range(1_000..20_000),
                            rng.random_range(600.0..20_000.0),
                        )
                    };
                    next_id += 1;
                    let mut b = [0u8; 16];
                    b[..8].copy_from_slice(&next_id.to_le_bytes());
                    offers.push((
                        t,
                        dir,
                        Offer {
                            id: MessageId(b),
                            priority,
                            created: t,
                            expires_at: t + life,
                            bytes: vec![0; size],
                        },
                    ));
                }
            }
            offers.sort_by(|a, b| a.0.total_cmp(&b.0));
            let info: HashMap<MessageId, (Direction, Offer)> = offers
                .iter()
                .map(|(_, d, o)| (o.id, (*d, o.clone())))
                .collect();
            let mut accepted: HashMap<MessageId, u32> = HashMap::new(); // terminal reports
            let mut received: std::collections::HashSet<MessageId> = Default::default();
            let mut first_delivery: HashMap<MessageId, f64> = HashMap::new();
            let mut k = 0;
            let mut t = f64::NEG_INFINITY;
            let mut plan_polls = 0u64;
            loop {
                let next_offer = offers.get(k).map(|o| o.0);
                let next = match (m.next_event(), next_offer) {
                    (Some(a), Some(b)) => a.min(b),
                    (a, b) => match a.or(b) {
                        Some(x) => x,
                        None => break,
                    },
                };
                assert!(next > t, "plan {plan_no}: next event {next} not after {t}");
                t = next;
                let mut actions = Vec::new();
                while k < offers.len() && offers[k].0 <= t {
                    let (_, dir, o) = offers[k].clone();
                    actions.extend(m.offer(dir, o, t));
                    k += 1;
                }
                actions.extend(m.poll(t));
                plan_polls += 1;
                assert!(plan_polls < 1_000_000, "plan {plan_no} spins at {t}");
                if let Some(n) = m.next_event() {
                    assert!(n > t, "plan {plan_no}: after poll({t}) next_event {n}");
                }
                for a in actions {
                    match a {
                        LinkAction::Deliver { direction, id, .. } => {
                            let (_, o) = &info[&id];
                            assert!(t <= o.expires_at, "plan {plan_no}: delivered after expiry");
                            if received.insert(id) {
                                first_delivery.insert(id, t);
                            }
                            m.hop_ack(direction, id, t, t);
                        }
                        LinkAction::Report { report, .. } => {
                            let id = report.bundle_id;
                            match report.event {
                                BundleEvent::CustodyAccepted => {
                                    assert!(accepted.insert(id, 0).is_none());
                                }
                                BundleEvent::Radiated { .. } => {}
                                BundleEvent::Refused { reason } => {
                                    if let Some(n) = accepted.get_mut(&id) {
                                        assert!(reason.contains("evicted"), "{reason}");
                                        assert_ne!(
                                            info[&id].1.priority,
                                            Priority::Command,
                                            "plan {plan_no}: a command was evicted"
                                        );
                                        evicted_total += 1;
                                        *n += 1;
                                    }
                                }
                                BundleEvent::Delivered { .. }
                                | BundleEvent::Expired
                                | BundleEvent::Unconfirmed => {
                                    *accepted.get_mut(&id).unwrap() += 1;
                                }
                            }
                        }
                    }
                }
            }
            polls += plan_polls;
            for (id, n) in &accepted {
                let (dir, _) = &info[id];
                assert!(
                    *n == 1 || (*n == 0 && m.in_custody(*dir, *id)),
                    "plan {plan_no}: {n} terminal reports"
                );
            }
            for (i, dir) in [Direction::Uplink, Direction::Downlink]
                .into_iter()
                .enumerate()
            {
                let c = &cfgs[i];
                let rev = &cfgs[1 - i];
                let d = &m.dirs[i];
                let mut starts: HashMap<MessageId, Vec<f64>> = HashMap::new();
                for r in &d.trace {
                    let o = &info[&r.id].1;
                    assert!(
                        r.start >= r.decided,
                        "plan {plan_no}: sent before decided {r:?}"
                    );
                    assert!(
                        r.start < r.expires_at,
                        "plan {plan_no}: sent after expiry {r:?}"
                    );
                    let w = c
                        .plan
                        .at(r.start)
                        .unwrap_or_else(|| panic!("plan {plan_no}: {r:?} outside windows"));
                    let tx = (o.bytes.len() * 8) as f64 / w.rate_bps;
                    assert!((r.end - r.start - tx).abs() <= 1e-9 * r.end.abs().max(1.0));
                    assert!(r.end <= w.end, "plan {plan_no}: ends after its window");
                    assert_eq!(r.light_time, w.light_time_s);
                    for &a in &r.arrivals {
                        assert!(
                            a >= r.start + tx + w.light_time_s - 1e-9,
                            "plan {plan_no}: early arrival"
                        );
                    }
                    starts.entry(r.id).or_default().push(r.start);
                }
                let mut p0_tx = 0.0;
                for r in d.trace.iter().filter(|r| r.priority == Priority::Command) {
                    p0_tx += r.end - r.start;
                }
                for (id, st) in &starts {
                    let o = &info[id].1;
                    let life = o.expires_at - o.created;
                    assert!(st.len() as f64 <= 1.0 + life / MIN_RTO_MARGIN_S);
                    for w in st.windows(2) {
                        assert!(
                            w[1] - w[0] >= MIN_RTO_MARGIN_S - 1e-9,
                            "plan {plan_no}: {st:?}"
                        );
                    }
                }
                let stationary =
                    |c: &DirectionConfig| c.burst.map_or(c.loss, |g| g.stationary_loss());
                let per_bundle = 1.0 / ((1.0 - stationary(c)) * (1.0 - stationary(rev)));
                let n_acc = accepted.keys().filter(|id| info[*id].0 == dir).count() as f64;
                let rad = d.trace.len() as f64;
                assert!(
                    rad <= 3.0 * n_acc * per_bundle + 5.0,
                    "plan {plan_no} {}: {rad} radiations for {n_acc} bundles",
                    dir.name()
                );
                bundles += n_acc as u64;
                radiations += d.trace.len() as u64;
                expected += n_acc * per_bundle;
                // Commands whose lifetime allowed a transmission inside a window (behind
                // every command radiation of the run and one bundle in progress) arrive,
                // on a direction without loss.
                if c.loss == 0.0 && c.burst.is_none() {
                    let max_bytes = info
                        .values()
                        .filter(|x| x.0 == dir)
                        .map(|x| x.1.bytes.len())
                        .max()
                        .unwrap_or(0);
                    for (id, (dd, o)) in &info {
                        if *dd != dir
                            || o.priority != Priority::Command
                            || !accepted.contains_key(id)
                        {
                            continue;
                        }
                        let possible = c.plan.contacts.iter().any(|w| {
                            let s = o.created.max(w.start);
                            let b = (max_bytes * 8) as f64 / w.rate_bps + p0_tx;
                            let own = (o.bytes.len() * 8) as f64 / w.rate_bps;
                            s + b + own <= w.end
                                && s + b + own + w.light_time_s + c.reorder_max_s <= o.expires_at
                        });
                        if possible {
                            cmd_checked += 1;
                            assert!(
                                received.contains(id),
                                "plan {plan_no}: command {id:?} could have arrived and did not"
                            );
                        }
                    }
                }
            }
            delivered_total += first_delivery.len() as u64;
        }
        eprintln!(
            "link fault campaign: {PLANS} plans, {bundles} bundles accepted, {delivered_total} delivered, {evicted_total} evicted, {radiations} radiations ({:.2} per bundle; {:.2} expected from loss), {cmd_checked} commands checked for delivery, {polls} polls",
            radiations as f64 / bundles as f64,
            expected / bundles as f64
        );
        assert!(radiations as f64 <= 2.0 * expected);
    }
}
