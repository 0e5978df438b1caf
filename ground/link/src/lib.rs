//! The link process: one Zenoh session on the ground network, one on the rover network,
//! and the [`LinkModel`] between them. Ground and rover never share a network; all
//! traffic between them is stored and forwarded here.
//!
//! What the link screens (docs/protocol.md, "Who checks what"): every offer must be one
//! strict envelope of this schema version, of at most [`MAX_ENVELOPE_BYTES`], whose hop
//! tag verifies with the key the link shares with that side. What fails is refused with
//! a `refused` report naming why, at a bounded rate for offers that fail authentication
//! ([`REFUSAL_REPORTS_PER_S`] per side; the rest are counted in the status as
//! `unanswered`), and an offer whose id cannot be read at all cannot be answered and is
//! counted the same way. Only what passes reaches the model, and its custody is
//! journaled ([`custody`]) before the sender hears `custody_accepted`.
//!
//! The process sleeps until the next thing to do: an offer or an acknowledgement
//! arriving (Zenoh callbacks wake it through one bounded channel) or the model's next
//! event (a delivery, a retransmission timer, an expiry, a transmission start).

pub mod custody;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::time::{Duration, Instant};

use shared::clock::MissionClock;
use shared::link::{Direction, LinkAction, LinkModel, Offer};
use shared::protocol::envelope::Header;
use shared::protocol::keys::Keys;
use shared::protocol::{
    BundleEvent, Envelope, LinkReport, LinkStatus, MAX_ENVELOPE_BYTES, MessageId, MissionKey,
    Payload, Priority, ProtocolError, Sender,
};
use shared::scenario::LinkProfile;
use shared::throttle::Throttle;
use transport::{Endpoints, open_session};
use zenoh::Wait;

use crate::custody::CustodyJournal;

/// Refusal reports per second and side for offers that fail authentication.
pub const REFUSAL_REPORTS_PER_S: u32 = 20;
/// Capacity of the inbound channel (offers and acknowledgements waiting for the loop).
pub const INBOUND_CAPACITY: usize = 8192;

/// Settings of the link process.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    pub ground: Endpoints,
    pub rover: Endpoints,
    pub profile: LinkProfile,
    pub mission: String,
    /// The key shared with the ground (`ground_hop`) and with the rover (`rover_hop`).
    pub ground_key: MissionKey,
    pub rover_key: MissionKey,
    pub clock: MissionClock,
    /// How often the link publishes its status, wall time.
    pub status_period: Duration,
    /// Where to write the final status as JSON on exit.
    pub status_out: Option<PathBuf>,
    /// Lock-step: mission time comes from the rehearsal's ticks (see [`run`]).
    pub lockstep: bool,
    /// Where custody is journaled; `None` keeps it in memory only (lost on a crash).
    pub state_dir: Option<PathBuf>,
}

enum Inbound {
    Offer(Direction, Vec<u8>),
    HopAck(Direction, Vec<u8>),
}

struct Side {
    session: zenoh::Session,
    deliver: zenoh::pubsub::Publisher<'static>,
    report: zenoh::pubsub::Publisher<'static>,
    status: zenoh::pubsub::Publisher<'static>,
    _offers: zenoh::pubsub::Subscriber<()>,
    _hop_acks: zenoh::pubsub::Subscriber<()>,
    key: MissionKey,
    seal: Sealer,
    refusals: Throttle,
    /// Offers not answered: no readable id, or refusal reports over the rate.
    unanswered: u64,
    /// Offers refused (with a report) before they reached the model.
    refused: u64,
}

fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

#[allow(clippy::too_many_arguments)]
fn side(
    ep: &Endpoints,
    deliver_key: &str,
    offer_key: &str,
    hop_ack_key: &str,
    keys: &Keys,
    key: MissionKey,
    offer_dir: Direction,
    ack_dir: Direction,
    tx: &SyncSender<Inbound>,
    dropped: &Arc<AtomicU64>,
) -> anyhow::Result<Side> {
    let session = open_session(ep)?;
    let deliver = session
        .declare_publisher(deliver_key.to_string())
        .wait()
        .map_err(zerr)?;
    let report = session
        .declare_publisher(keys.link_report.clone())
        .wait()
        .map_err(zerr)?;
    let status = session
        .declare_publisher(keys.link_status.clone())
        .wait()
        .map_err(zerr)?;
    let push = |tx: SyncSender<Inbound>, dropped: Arc<AtomicU64>, f: fn(Vec<u8>) -> Inbound| {
        move |s: zenoh::sample::Sample| {
            // Never block Zenoh's thread: a full channel drops (the sender offers again).
            if let Err(TrySendError::Full(_)) = tx.try_send(f(s.payload().to_bytes().to_vec())) {
                dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    };
    let offer_cb: fn(Vec<u8>) -> Inbound = match offer_dir {
        Direction::Uplink => |b| Inbound::Offer(Direction::Uplink, b),
        Direction::Downlink => |b| Inbound::Offer(Direction::Downlink, b),
    };
    let ack_cb: fn(Vec<u8>) -> Inbound = match ack_dir {
        Direction::Uplink => |b| Inbound::HopAck(Direction::Uplink, b),
        Direction::Downlink => |b| Inbound::HopAck(Direction::Downlink, b),
    };
    let offers = session
        .declare_subscriber(offer_key.to_string())
        .callback(push(tx.clone(), dropped.clone(), offer_cb))
        .wait()
        .map_err(zerr)?;
    let hop_acks = session
        .declare_subscriber(hop_ack_key.to_string())
        .callback(push(tx.clone(), dropped.clone(), ack_cb))
        .wait()
        .map_err(zerr)?;
    Ok(Side {
        session,
        deliver,
        report,
        status,
        _offers: offers,
        _hop_acks: hop_acks,
        seal: Sealer {
            seq: 1,
            key: key.clone(),
        },
        key,
        refusals: Throttle::new(REFUSAL_REPORTS_PER_S, Duration::from_secs(1)),
        unanswered: 0,
        refused: 0,
    })
}

/// Everything the loop works on.
struct Link {
    model: LinkModel,
    ground: Side,
    rover: Side,
    journal: Option<CustodyJournal>,
    inbound: Receiver<Inbound>,
    dropped_inbound: Arc<AtomicU64>,
    log: Throttle,
    /// Mission time this process started (in the status: senders see a restart).
    started_at: f64,
}

/// Runs the link until `stop` is set. Returns the final status.
pub fn run(cfg: LinkConfig, stop: Arc<AtomicBool>) -> anyhow::Result<LinkStatus> {
    let keys = Keys::for_mission(&cfg.mission)?;
    let (up, down) = cfg
        .profile
        .configs()
        .map_err(|e| anyhow::anyhow!("link profile {}: {e}", cfg.profile.name))?;
    let mut model = LinkModel::new(up, down);
    let journal = match &cfg.state_dir {
        Some(dir) => {
            let (j, r) = CustodyJournal::open(dir, &mut model)?;
            tracing::info!(
                "custody journal {}: {} bundles back in custody ({} delivered before, unacknowledged), {} finished remembered{}",
                dir.display(),
                r.bundles,
                r.delivered,
                r.finished,
                if r.damaged > 0 || r.torn_bytes > 0 {
                    format!(
                        "; {} damaged stretches skipped, a torn tail of {} bytes cut",
                        r.damaged, r.torn_bytes
                    )
                } else {
                    String::new()
                }
            );
            Some(j)
        }
        None => {
            tracing::warn!(
                "no --state-dir: custody is kept in memory only and lost if the link stops"
            );
            None
        }
    };
    let (tx, inbound) = std::sync::mpsc::sync_channel(INBOUND_CAPACITY);
    let dropped_inbound = Arc::new(AtomicU64::new(0));
    // Ground side: ground offers on `uplink`, we deliver downlink bundles on `downlink`.
    let ground = side(
        &cfg.ground,
        &keys.downlink,
        &keys.uplink,
        &keys.hop_ack_downlink,
        &keys,
        cfg.ground_key.clone(),
        Direction::Uplink,
        Direction::Downlink,
        &tx,
        &dropped_inbound,
    )?;
    // Rover side: rover offers on `downlink`, we deliver uplink bundles on `uplink`.
    let rover = side(
        &cfg.rover,
        &keys.uplink,
        &keys.downlink,
        &keys.hop_ack_uplink,
        &keys,
        cfg.rover_key.clone(),
        Direction::Downlink,
        Direction::Uplink,
        &tx,
        &dropped_inbound,
    )?;
    drop(tx);
    tracing::info!(
        "link up: profile '{}', mission '{}'",
        cfg.profile.name,
        cfg.mission
    );
    let mut link = Link {
        model,
        ground,
        rover,
        journal,
        inbound,
        dropped_inbound,
        log: Throttle::default(),
        started_at: cfg.clock.now(),
    };
    if cfg.lockstep {
        run_lockstep(&cfg, &keys, &mut link, &stop)?;
    } else {
        let mut last_status = Instant::now() - cfg.status_period;
        while !stop.load(Ordering::Relaxed) {
            let now = cfg.clock.now();
            link.exchange(now, None)?;
            if last_status.elapsed() >= cfg.status_period {
                last_status = Instant::now();
                link.publish_status(now);
            }
            // Sleep until the next event, the next status, or an arrival.
            let until_status = cfg.status_period.saturating_sub(last_status.elapsed());
            let wait = link
                .model
                .next_event()
                .map(|t| cfg.clock.wall_until(t))
                .unwrap_or(until_status)
                .min(until_status)
                .min(Duration::from_millis(100));
            match link.inbound.recv_timeout(wait) {
                Ok(first) => {
                    let now = cfg.clock.now();
                    link.exchange(now, Some(first))?;
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
            }
        }
    }
    let status = link.status(cfg.clock.now());
    if let Some(p) = &cfg.status_out {
        let json = serde_json::to_string_pretty(&status)?;
        std::fs::write(p, json).map_err(|e| anyhow::anyhow!("writing {}: {e}", p.display()))?;
    }
    let _ = link.ground.session.close().wait();
    let _ = link.rover.session.close().wait();
    Ok(status)
}

/// Seals the link's own messages (reports, status) with increasing sequence numbers,
/// with the key of the side they go to.
struct Sealer {
    seq: u64,
    key: MissionKey,
}

impl Sealer {
    fn seal(&mut self, payload: &Payload, now: f64) -> Vec<u8> {
        let h = Header {
            id: MessageId::random(),
            seq: self.seq,
            sender: Sender::Link,
            t: now,
            prio: Priority::Command,
            life: 3600.0,
        };
        self.seq += 1;
        Envelope::seal(h, payload, &self.key)
    }
}

/// The id of something that is not a valid envelope, when one can be read (to address
/// a refusal to its sender).
fn lenient_id(bytes: &[u8]) -> Option<MessageId> {
    let v: ciborium::Value = ciborium::from_reader(bytes).ok()?;
    let map = v.as_map()?;
    let id = map
        .iter()
        .find(|(k, _)| k.as_text() == Some("id"))?
        .1
        .as_bytes()?;
    Some(MessageId(id.as_slice().try_into().ok()?))
}

/// Why an offer is refused before the model sees it.
enum Screen {
    Pass(Envelope),
    Refuse(Option<MessageId>, String, bool),
}

fn screen(bytes: &[u8], key: &MissionKey) -> Screen {
    if bytes.len() > MAX_ENVELOPE_BYTES {
        // Its id is read (a parse of the whole bundle) only if a report may go out.
        return Screen::Refuse(
            None,
            format!(
                "oversized: {} bytes, the limit is {MAX_ENVELOPE_BYTES}",
                bytes.len()
            ),
            true,
        );
    }
    match Envelope::decode_unverified(bytes) {
        Ok(env) if env.hop_verifies(key) => Screen::Pass(env),
        Ok(env) => Screen::Refuse(
            Some(env.id),
            if env.hop.is_none() {
                "not authenticated for this hop: no hop tag".into()
            } else {
                "not authenticated for this hop: the hop tag does not verify (wrong key, or the bundle was altered)".into()
            },
            true,
        ),
        Err(e) => {
            let unauth = !matches!(e, ProtocolError::UnknownVersion { .. });
            Screen::Refuse(lenient_id(bytes), format!("{}: {e}", e.code()), unauth)
        }
    }
}

impl Link {
    fn side(&mut self, to_sender_of: Direction) -> &mut Side {
        match to_sender_of {
            Direction::Uplink => &mut self.ground,
            Direction::Downlink => &mut self.rover,
        }
    }

    fn status(&self, now: f64) -> LinkStatus {
        let mut st = self.model.status(now);
        st.started_at = self.started_at;
        st.uplink.counters.unanswered = self.ground.unanswered;
        st.downlink.counters.unanswered = self.rover.unanswered;
        st.uplink.counters.refused += self.ground.refused;
        st.downlink.counters.refused += self.rover.refused;
        st.uplink.counters.offered += self.ground.refused + self.ground.unanswered;
        st.downlink.counters.offered += self.rover.refused + self.rover.unanswered;
        st.uplink.counters.inbound_dropped = self.dropped_inbound.load(Ordering::Relaxed);
        st
    }

    fn publish_status(&mut self, now: f64) {
        let st = Payload::LinkStatus(Box::new(self.status(now)));
        let g = self.ground.seal.seal(&st, now);
        let _ = self.ground.status.put(g).wait();
        let r = self.rover.seal.seal(&st, now);
        let _ = self.rover.status.put(r).wait();
    }

    /// One offer, screened, then to the model.
    fn offer(
        &mut self,
        dir: Direction,
        bytes: Vec<u8>,
        now: f64,
        actions: &mut Vec<LinkAction>,
        accepted: &mut Vec<(Direction, Offer)>,
    ) {
        let side = self.side(dir);
        match screen(&bytes, &side.key) {
            Screen::Pass(env) => {
                let offer = Offer {
                    id: env.id,
                    priority: env.prio,
                    created: env.t,
                    expires_at: env.expires_at(),
                    bytes,
                };
                let new = !self.model.in_custody(dir, env.id);
                let kept = new.then(|| offer.clone());
                let acts = self.model.offer(dir, offer, now);
                if let Some(o) = kept
                    && self.model.in_custody(dir, o.id)
                {
                    // Custody reports wait until the journal has the bundle.
                    accepted.push((dir, o));
                }
                actions.extend(acts);
            }
            Screen::Refuse(id, reason, unauthenticated) => {
                let oversized = id.is_none() && bytes.len() > MAX_ENVELOPE_BYTES;
                let allowed = (id.is_some() || oversized)
                    && (!unauthenticated || side.refusals.allow().is_some());
                let report = match id {
                    None if oversized && allowed => lenient_id(&bytes),
                    id => id.filter(|_| allowed),
                };
                match report {
                    Some(id) => {
                        self.side(dir).refused += 1;
                        if let Some(held) = self.log.allow() {
                            tracing::warn!(
                                "{}: refused an offer {}: {reason} ({held} such lines held back)",
                                dir.name(),
                                id.short()
                            );
                        }
                        actions.push(LinkAction::Report {
                            direction: dir,
                            report: LinkReport {
                                bundle_id: id,
                                event: BundleEvent::Refused { reason },
                            },
                        });
                    }
                    None => {
                        let side = self.side(dir);
                        side.unanswered += 1;
                    }
                }
            }
        }
    }

    fn hop_ack(&mut self, dir: Direction, bytes: &[u8], now: f64) {
        // Acks of `dir` come from its receiving side, with that side's key.
        let key = match dir {
            Direction::Uplink => &self.rover.key,
            Direction::Downlink => &self.ground.key,
        };
        match Envelope::open(bytes, key) {
            Ok(o) => {
                if let Payload::HopAck(h) = o.payload {
                    for id in h.ids {
                        self.model.hop_ack(dir, id, o.envelope.t, now);
                    }
                }
            }
            Err(e) => {
                if let Some(held) = self.log.allow() {
                    tracing::warn!(
                        "{}: ignored a hop acknowledgement: {e} ({held} such lines held back)",
                        dir.name()
                    );
                }
            }
        }
    }

    /// Takes `first` and every offer and hop acknowledgement waiting, at mission time
    /// `now`, polls the model and carries out what it says (deliveries, reports).
    fn exchange(&mut self, now: f64, first: Option<Inbound>) -> anyhow::Result<()> {
        let mut actions = Vec::new();
        let mut accepted: Vec<(Direction, Offer)> = Vec::new();
        let mut next = first;
        loop {
            let item = match next.take() {
                Some(i) => i,
                None => match self.inbound.try_recv() {
                    Ok(i) => i,
                    Err(_) => break,
                },
            };
            match item {
                Inbound::Offer(dir, bytes) => {
                    self.offer(dir, bytes, now, &mut actions, &mut accepted)
                }
                Inbound::HopAck(dir, bytes) => self.hop_ack(dir, &bytes, now),
            }
        }
        actions.extend(self.model.poll(now));
        // Journal what was accepted before anyone hears of it.
        if let Some(j) = &mut self.journal {
            for dir in [Direction::Uplink, Direction::Downlink] {
                let batch: Vec<(f64, &Offer)> = accepted
                    .iter()
                    .filter(|(d, o)| *d == dir && self.model.in_custody(dir, o.id))
                    .map(|(_, o)| (now, o))
                    .collect();
                j.accepted(dir, &batch)?;
            }
        }
        for a in actions {
            match a {
                LinkAction::Deliver {
                    direction,
                    id,
                    bytes,
                } => {
                    if let Some(j) = &mut self.journal {
                        j.delivered(direction, id)?;
                    }
                    let to = if direction == Direction::Uplink {
                        &self.rover
                    } else {
                        &self.ground
                    };
                    if let Err(e) = to.deliver.put(bytes.as_ref().clone()).wait() {
                        tracing::warn!("delivery publish failed: {e}");
                    }
                }
                LinkAction::Report { direction, report } => {
                    if let Some(j) = &mut self.journal
                        && matches!(
                            report.event,
                            BundleEvent::Delivered { .. }
                                | BundleEvent::Expired
                                | BundleEvent::Unconfirmed
                                | BundleEvent::Refused { .. }
                        )
                    {
                        j.finished(direction, report.bundle_id, &report.event)?;
                    }
                    let side = self.side(direction);
                    let bytes = side.seal.seal(&Payload::LinkReport(report), now);
                    let _ = side.report.put(bytes).wait();
                }
            }
        }
        if let Some(j) = &mut self.journal {
            j.forget(now);
        }
        Ok(())
    }
}

/// Mission seconds between link status messages in lock-step.
const LOCKSTEP_STATUS_S: f64 = 1.0;
/// Wall time after which an unanswered tick is published again (a process that was not
/// subscribed yet, at start-up).
const TICK_RESEND: Duration = Duration::from_millis(200);

/// The lock-step loop: per tick of the rehearsal (ground side), take what the ground
/// sent, deliver what is due, pass the tick to the rover, wait for its answer, take what
/// the rover sent, deliver what is due, answer the ground. Each side's messages arrive on
/// the same session before its tick or answer (the callbacks queue them in order), so
/// every message of a tick is handled at that tick, whatever the wall-clock timing.
fn run_lockstep(
    cfg: &LinkConfig,
    keys: &Keys,
    link: &mut Link,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    use shared::clock::lockstep;
    let ground_ticks = link
        .ground
        .session
        .declare_subscriber(keys.lockstep_tick.clone())
        .wait()
        .map_err(zerr)?;
    let ground_tock = link
        .ground
        .session
        .declare_publisher(keys.lockstep_tock.clone())
        .wait()
        .map_err(zerr)?;
    let rover_tick = link
        .rover
        .session
        .declare_publisher(keys.lockstep_tick.clone())
        .wait()
        .map_err(zerr)?;
    let rover_tocks = link
        .rover
        .session
        .declare_subscriber(keys.lockstep_tock.clone())
        .wait()
        .map_err(zerr)?;
    let _ = cfg;
    let mut done: Option<u64> = None;
    let mut next_status = f64::NEG_INFINITY;
    while !stop.load(Ordering::Relaxed) {
        let Ok(Some(sample)) = ground_ticks.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let Some((k, t)) = lockstep::decode(&sample.payload().to_bytes()) else {
            tracing::warn!("lock-step: ignored a malformed tick");
            continue;
        };
        if done.is_some_and(|d| k <= d) {
            // A tick we answered already (the rehearsal did not hear the answer yet).
            let _ = ground_tock.put(lockstep::encode(k, t).to_vec()).wait();
            continue;
        }
        lockstep::set(t);
        link.exchange(t, None)?;
        if t >= next_status {
            next_status = t + LOCKSTEP_STATUS_S;
            link.publish_status(t);
        }
        // The rover's part of the tick.
        let mut answered = false;
        while !answered && !stop.load(Ordering::Relaxed) {
            let _ = rover_tick.put(lockstep::encode(k, t).to_vec()).wait();
            let until = Instant::now() + TICK_RESEND;
            while Instant::now() < until {
                match rover_tocks.recv_timeout(Duration::from_millis(20)) {
                    Ok(Some(s)) => {
                        if lockstep::decode(&s.payload().to_bytes()).is_some_and(|(kk, _)| kk == k)
                        {
                            answered = true;
                            break;
                        }
                    }
                    _ => continue,
                }
            }
        }
        link.exchange(t, None)?;
        done = Some(k);
        let _ = ground_tock.put(lockstep::encode(k, t).to_vec()).wait();
    }
    Ok(())
}
