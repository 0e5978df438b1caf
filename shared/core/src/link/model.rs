//! The store-and-forward model of both link directions. See the module docs of
//! [`crate::link`].

use std::cmp::Ordering;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::contact_plan::ContactPlan;
use crate::protocol::{
    BundleEvent, ContactWindowInfo, DirectionStatus, LinkCounters, LinkReport, LinkStatus,
    MessageId, Priority, QueueDepth,
};

/// Size assumed for a hop acknowledgement, bytes (for its transmission time).
pub const ACK_BYTES: usize = 64;
/// Smallest retransmission margin beyond the expected round trip, mission seconds.
pub const MIN_RTO_MARGIN_S: f64 = 2.0;
/// Retransmission margin as a fraction of the expected round trip.
pub const RTO_MARGIN_FRACTION: f64 = 0.1;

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

/// Configuration of one direction.
#[derive(Debug, Clone, PartialEq)]
pub struct DirectionConfig {
    pub plan: ContactPlan,
    /// Probability that a transmission is lost.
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

#[derive(Debug)]
struct Custody {
    offer: Arc<Offer>,
    queued_at: f64,
    attempts: u32,
    delivered: bool,
    /// Retransmission deadline while awaiting an acknowledgement.
    rto_at: Option<f64>,
    queued: bool,
}

#[derive(Debug)]
struct Arrival {
    id: MessageId,
    expires_at: f64,
    bytes: Arc<Vec<u8>>,
}

struct DirectionState {
    cfg: DirectionConfig,
    rng: ChaCha8Rng,
    queues: [VecDeque<MessageId>; 4],
    queued_bytes: usize,
    queued_count: usize,
    tx_free_at: f64,
    custody: HashMap<MessageId, Custody>,
    arrivals: BTreeMap<(T, u64), Arrival>,
    acks: BTreeMap<(T, u64), (MessageId, f64)>,
    /// Ids whose custody ended (acknowledged, expired, evicted), to answer repeated offers,
    /// kept until the bundle's own lifetime ends (the sender stops offering it then, and
    /// a later offer is refused as expired), so the map stays bounded on long missions.
    finished: HashMap<MessageId, BundleEvent>,
    /// `finished` ids by the end of their lifetime.
    finished_expiry: BTreeMap<(T, u64), MessageId>,
    counter: u64,
    counters: LinkCounters,
}

impl DirectionState {
    fn new(cfg: DirectionConfig) -> Self {
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        Self {
            cfg,
            rng,
            queues: Default::default(),
            queued_bytes: 0,
            queued_count: 0,
            tx_free_at: f64::NEG_INFINITY,
            custody: HashMap::new(),
            arrivals: BTreeMap::new(),
            acks: BTreeMap::new(),
            finished: HashMap::new(),
            finished_expiry: BTreeMap::new(),
            counter: 0,
            counters: LinkCounters::default(),
        }
    }

    fn next_key(&mut self, t: f64) -> (T, u64) {
        self.counter += 1;
        (T(t), self.counter)
    }

    fn dequeue(&mut self, id: &MessageId) {
        if let Some(c) = self.custody.get_mut(id)
            && c.queued
        {
            c.queued = false;
            let p = c.offer.priority.index();
            self.queued_bytes -= c.offer.bytes.len();
            self.queued_count -= 1;
            if let Some(pos) = self.queues[p].iter().position(|x| x == id) {
                self.queues[p].remove(pos);
            }
        }
    }

    fn enqueue(&mut self, id: MessageId, front: bool) {
        let Some(c) = self.custody.get_mut(&id) else {
            return;
        };
        if c.queued {
            return;
        }
        c.queued = true;
        let p = c.offer.priority.index();
        let created = c.offer.created;
        self.queued_bytes += c.offer.bytes.len();
        self.queued_count += 1;
        if front {
            self.queues[p].push_front(id);
            return;
        }
        // Oldest first by creation: a new bundle is usually the newest, so scan from the
        // back.
        let custody = &self.custody;
        let made = |x: &MessageId| {
            custody
                .get(x)
                .map_or(f64::NEG_INFINITY, |c| c.offer.created)
        };
        let q = &self.queues[p];
        let mut pos = q.len();
        while pos > 0 && made(&q[pos - 1]) > created {
            pos -= 1;
        }
        self.queues[p].insert(pos, id);
    }

    fn finish(&mut self, id: MessageId, event: BundleEvent) {
        self.dequeue(&id);
        let expires = self
            .custody
            .remove(&id)
            .map_or(f64::INFINITY, |c| c.offer.expires_at);
        if self.finished.insert(id, event).is_none() {
            let key = self.next_key(expires);
            self.finished_expiry.insert(key, id);
        }
    }

    /// Forgets finished ids whose lifetime ended by `now`.
    fn forget_finished(&mut self, now: f64) {
        while let Some(e) = self.finished_expiry.first_entry() {
            if e.key().0.0 > now {
                break;
            }
            let id = e.remove();
            self.finished.remove(&id);
        }
    }

    /// Evicts the newest bundle of the lowest priority strictly below `prio`.
    fn evict_below(&mut self, prio: Priority) -> Option<MessageId> {
        for p in (prio.index() + 1..4).rev() {
            if let Some(&id) = self.queues[p].back() {
                return Some(id);
            }
        }
        None
    }

    fn status(&self, name: &str, now: f64) -> DirectionStatus {
        let mut queue = [QueueDepth::default(); 4];
        for (p, q) in self.queues.iter().enumerate() {
            queue[p].bundles = q.len() as u32;
            queue[p].bytes = q
                .iter()
                .filter_map(|id| self.custody.get(id))
                .map(|c| c.offer.bytes.len() as u64)
                .sum();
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
            awaiting_ack: self.custody.values().filter(|c| !c.queued).count() as u32,
            counters: self.counters,
        }
    }
}

/// Both directions of the link.
pub struct LinkModel {
    dirs: [DirectionState; 2],
}

impl LinkModel {
    pub fn new(uplink: DirectionConfig, downlink: DirectionConfig) -> Self {
        Self {
            dirs: [DirectionState::new(uplink), DirectionState::new(downlink)],
        }
    }

    fn d(&mut self, dir: Direction) -> &mut DirectionState {
        &mut self.dirs[dir as usize]
    }

    /// A sender offers a bundle. Returns the reports for the sender (custody accepted,
    /// or refused with the reason; eviction reports for bundles pushed out).
    pub fn offer(&mut self, dir: Direction, offer: Offer, now: f64) -> Vec<LinkAction> {
        let mut out = Vec::new();
        let report = |id, event| LinkAction::Report {
            direction: dir,
            report: LinkReport {
                bundle_id: id,
                event,
            },
        };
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
        if offer.expires_at <= now {
            d.counters.refused += 1;
            out.push(report(
                id,
                BundleEvent::Refused {
                    reason: "expired on arrival at the link".into(),
                },
            ));
            return out;
        }
        if offer.bytes.len() > d.cfg.queue_bytes {
            d.counters.refused += 1;
            out.push(report(
                id,
                BundleEvent::Refused {
                    reason: format!(
                        "bundle of {} bytes exceeds the queue capacity of {} bytes",
                        offer.bytes.len(),
                        d.cfg.queue_bytes
                    ),
                },
            ));
            return out;
        }
        // Make room by evicting lower-priority bundles, newest first.
        while d.queued_count + 1 > d.cfg.queue_bundles
            || d.queued_bytes + offer.bytes.len() > d.cfg.queue_bytes
        {
            match d.evict_below(offer.priority) {
                Some(victim) => {
                    let ev = BundleEvent::Refused {
                        reason: "evicted from a full queue for higher-priority traffic".into(),
                    };
                    d.finish(victim, ev.clone());
                    d.counters.refused += 1;
                    out.push(report(victim, ev));
                }
                None => {
                    d.counters.refused += 1;
                    out.push(report(
                        id,
                        BundleEvent::Refused {
                            reason: format!(
                                "queue full ({} bundles, {} bytes queued; capacity {} bundles, {} bytes)",
                                d.queued_count, d.queued_bytes, d.cfg.queue_bundles, d.cfg.queue_bytes
                            ),
                        },
                    ));
                    return out;
                }
            }
        }
        d.counters.accepted += 1;
        d.custody.insert(
            id,
            Custody {
                offer: Arc::new(offer),
                queued_at: now,
                attempts: 0,
                delivered: false,
                rto_at: None,
                queued: false,
            },
        );
        d.enqueue(id, false);
        out.push(report(id, BundleEvent::CustodyAccepted));
        out
    }

    /// The receiver on the far side of `dir` acknowledged bundle `id` at `now`
    /// (`receiver_t` is its own receive time). The acknowledgement travels back over the
    /// reverse direction and releases custody when it arrives.
    pub fn hop_ack(&mut self, dir: Direction, id: MessageId, receiver_t: f64, now: f64) {
        let rev = &mut self.dirs[dir.reverse() as usize];
        let fit = rev
            .cfg
            .plan
            .earliest_fit(now, (ACK_BYTES * 8) as f64)
            .map(|(s, c)| (s, *c));
        let lost = rev.rng.random::<f64>() < rev.cfg.loss;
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
    pub fn poll(&mut self, now: f64) -> Vec<LinkAction> {
        let mut out = Vec::new();
        for dir in [Direction::Uplink, Direction::Downlink] {
            self.poll_dir(dir, now, &mut out);
        }
        out
    }

    fn poll_dir(&mut self, dir: Direction, now: f64, out: &mut Vec<LinkAction>) {
        let report = |id, event| LinkAction::Report {
            direction: dir,
            report: LinkReport {
                bundle_id: id,
                event,
            },
        };
        self.d(dir).forget_finished(now);
        // 1. Acknowledgements arriving back at the sending side.
        loop {
            let d = self.d(dir);
            let Some(entry) = d.acks.first_entry() else {
                break;
            };
            if entry.key().0.0 > now {
                break;
            }
            let (id, receiver_t) = entry.remove();
            if d.custody.contains_key(&id) {
                d.counters.acked += 1;
                let ev = BundleEvent::Delivered { receiver_t };
                d.finish(id, ev.clone());
                out.push(report(id, ev));
            }
        }
        // 2. Bundles arriving at the receiving side.
        loop {
            let d = self.d(dir);
            let Some(entry) = d.arrivals.first_entry() else {
                break;
            };
            let at = entry.key().0.0;
            if at > now {
                break;
            }
            let a = entry.remove();
            if at > a.expires_at {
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
        // 3. Expiry and retransmission deadlines.
        let d = self.d(dir);
        let mut expired = Vec::new();
        let mut retransmit = Vec::new();
        for (id, c) in &d.custody {
            if c.offer.expires_at <= now {
                expired.push((*id, c.delivered));
            } else if let Some(rto) = c.rto_at
                && rto <= now
            {
                retransmit.push(*id);
            }
        }
        expired.sort_by_key(|(id, _)| *id);
        retransmit.sort();
        for (id, delivered) in expired {
            d.counters.expired += 1;
            let ev = if delivered {
                BundleEvent::Unconfirmed
            } else {
                BundleEvent::Expired
            };
            d.finish(id, ev.clone());
            out.push(report(id, ev));
        }
        for id in retransmit {
            if let Some(c) = d.custody.get_mut(&id) {
                c.rto_at = None;
            }
            d.counters.retransmitted += 1;
            d.enqueue(id, true);
        }
        // 4. Transmissions that can start by now, highest priority first.
        while let Some((id, start, rate, light_time)) = self.next_transmission(dir) {
            if start > now {
                break;
            }
            self.radiate(dir, id, start, rate, light_time, out);
        }
    }

    /// The next bundle to transmit and when it can start: highest priority, oldest first.
    fn next_transmission(&self, dir: Direction) -> Option<(MessageId, f64, f64, f64)> {
        let d = &self.dirs[dir as usize];
        for q in &d.queues {
            if let Some(id) = q.front() {
                let c = d.custody.get(id)?;
                let earliest = d.tx_free_at.max(c.queued_at);
                let bits = (c.offer.bytes.len() * 8) as f64;
                // A bundle that fits no window waits (it will expire); try lower priorities.
                if let Some((s, w)) = d.cfg.plan.earliest_fit(earliest, bits) {
                    return Some((*id, s, w.rate_bps, w.light_time_s));
                }
            }
        }
        None
    }

    fn radiate(
        &mut self,
        dir: Direction,
        id: MessageId,
        start: f64,
        rate: f64,
        light_time: f64,
        out: &mut Vec<LinkAction>,
    ) {
        // Expected time for the acknowledgement to come back over the reverse direction.
        let d = &self.dirs[dir as usize];
        let Some(c) = d.custody.get(&id) else { return };
        let bits = (c.offer.bytes.len() * 8) as f64;
        let end = start + bits / rate;
        let eta = end + light_time;
        let rev = &self.dirs[dir.reverse() as usize];
        let ack_back = rev
            .cfg
            .plan
            .earliest_fit(eta, (ACK_BYTES * 8) as f64)
            .map(|(s, w)| s + (ACK_BYTES * 8) as f64 / w.rate_bps + w.light_time_s);
        let d = self.d(dir);
        d.dequeue(&id);
        d.tx_free_at = end;
        let lost = d.rng.random::<f64>() < d.cfg.loss;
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
        c.rto_at = Some(match ack_back {
            Some(back) => {
                let rtt = back - start;
                back + (rtt * RTO_MARGIN_FRACTION).max(MIN_RTO_MARGIN_S)
            }
            None => expires_at,
        });
        d.counters.radiated += 1;
        d.counters.bytes_radiated += bytes.len() as u64;
        if lost {
            d.counters.lost += 1;
        } else {
            let k = d.next_key(eta + extra);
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

    /// Earliest mission time at which [`LinkModel::poll`] has something to do.
    pub fn next_event(&self) -> Option<f64> {
        let mut best: Option<f64> = None;
        let mut consider = |t: f64| best = Some(best.map_or(t, |b: f64| b.min(t)));
        for (i, d) in self.dirs.iter().enumerate() {
            if let Some(((t, _), _)) = d.arrivals.first_key_value() {
                consider(t.0);
            }
            if let Some(((t, _), _)) = d.acks.first_key_value() {
                consider(t.0);
            }
            for c in d.custody.values() {
                consider(c.offer.expires_at);
                if let Some(r) = c.rto_at {
                    consider(r);
                }
            }
            let dir = if i == 0 {
                Direction::Uplink
            } else {
                Direction::Downlink
            };
            if let Some((_, s, _, _)) = self.next_transmission(dir) {
                consider(s);
            }
        }
        best
    }

    /// Snapshot for the console.
    pub fn status(&self, now: f64) -> LinkStatus {
        LinkStatus {
            uplink: self.dirs[0].status("uplink", now),
            downlink: self.dirs[1].status("downlink", now),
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
        m.poll(60.0);
        assert_eq!(m.dirs[Direction::Downlink as usize].finished.len(), 0);
        let late = m.offer(Direction::Downlink, o, 61.0);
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
}
