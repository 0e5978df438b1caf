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
    /// The rovers this link serves (at least one), each with its own keys, queues and
    /// custody journal. They share the relay by [`LinkProfile::configs_shared`]'s rule:
    /// every window, each of `n` rovers gets `1/n` of its rate and of the queues.
    pub rovers: Vec<RoverLink>,
    pub clock: MissionClock,
    /// How often the link publishes its status, wall time.
    pub status_period: Duration,
    /// Where to write the final status as JSON on exit (one rover: its status; several:
    /// an object of statuses by rover name).
    pub status_out: Option<PathBuf>,
    /// Lock-step: mission time comes from the rehearsal's ticks (see [`run`]).
    pub lockstep: bool,
    /// Where custody is journaled (one rover: here; several: one directory per rover
    /// under it); `None` keeps it in memory only (lost on a crash).
    pub state_dir: Option<PathBuf>,
}

/// One rover of the link: its name and the hop keys it and its ground share with the
/// link (`ground_hop`, `rover_hop` of its `link.keys`).
#[derive(Debug, Clone)]
pub struct RoverLink {
    pub name: String,
    pub ground_key: MissionKey,
    pub rover_key: MissionKey,
}

enum Inbound {
    Offer(usize, Direction, Vec<u8>),
    HopAck(usize, Direction, Vec<u8>),
}

/// One rover's publishers and subscribers on one network (the sessions are shared).
struct Side {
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

/// Where a side delivers, takes offers and takes hop acknowledgements, and which
/// directions those are.
struct SideKeys<'a> {
    deliver: &'a str,
    offer: &'a str,
    hop_ack: &'a str,
    offer_dir: Direction,
    ack_dir: Direction,
}

fn side(
    session: &zenoh::Session,
    route: usize,
    k: SideKeys<'_>,
    keys: &Keys,
    key: MissionKey,
    tx: &SyncSender<Inbound>,
    dropped: &Arc<AtomicU64>,
) -> anyhow::Result<Side> {
    let deliver = session
        .declare_publisher(k.deliver.to_string())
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
    let push = |tx: SyncSender<Inbound>, dropped: Arc<AtomicU64>, offer: bool, dir: Direction| {
        move |s: zenoh::sample::Sample| {
            let bytes = s.payload().to_bytes().to_vec();
            let item = if offer {
                Inbound::Offer(route, dir, bytes)
            } else {
                Inbound::HopAck(route, dir, bytes)
            };
            // Never block Zenoh's thread: a full channel drops (the sender offers again).
            if let Err(TrySendError::Full(_)) = tx.try_send(item) {
                dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    };
    let offers = session
        .declare_subscriber(k.offer.to_string())
        .callback(push(tx.clone(), dropped.clone(), true, k.offer_dir))
        .wait()
        .map_err(zerr)?;
    let hop_acks = session
        .declare_subscriber(k.hop_ack.to_string())
        .callback(push(tx.clone(), dropped.clone(), false, k.ack_dir))
        .wait()
        .map_err(zerr)?;
    Ok(Side {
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

/// One rover's share of the link: its model (queues, windows at its share of the rate,
/// impairments), its two sides and its custody journal.
struct Route {
    name: String,
    keys: Keys,
    model: LinkModel,
    ground: Side,
    rover: Side,
    journal: Option<CustodyJournal>,
}

/// Everything the loop works on.
struct Link {
    ground_session: zenoh::Session,
    rover_session: zenoh::Session,
    routes: Vec<Route>,
    inbound: Receiver<Inbound>,
    dropped_inbound: Arc<AtomicU64>,
    log: Throttle,
    /// Mission time this process started (in the status: senders see a restart).
    started_at: f64,
}

/// The most rovers one link serves.
pub const MAX_ROVERS: usize = 16;

/// Runs the link until `stop` is set. Returns the final status of each rover's share,
/// in the order of `cfg.rovers`.
pub fn run(cfg: LinkConfig, stop: Arc<AtomicBool>) -> anyhow::Result<Vec<LinkStatus>> {
    let n = cfg.rovers.len();
    if n == 0 || n > MAX_ROVERS {
        anyhow::bail!("a link serves 1 to {MAX_ROVERS} rovers, got {n}");
    }
    for (i, r) in cfg.rovers.iter().enumerate() {
        if cfg.rovers[..i].iter().any(|o| o.name == r.name) {
            anyhow::bail!("rover '{}' is named twice", r.name);
        }
    }
    let (tx, inbound) = std::sync::mpsc::sync_channel(INBOUND_CAPACITY);
    let dropped_inbound = Arc::new(AtomicU64::new(0));
    let ground_session = open_session(&cfg.ground)?;
    let rover_session = open_session(&cfg.rover)?;
    let mut routes = Vec::with_capacity(n);
    for (i, r) in cfg.rovers.iter().enumerate() {
        let keys = Keys::for_rover(&cfg.mission, &r.name)?;
        let (up, down) = cfg
            .profile
            .configs_shared(i, n)
            .map_err(|e| anyhow::anyhow!("link profile {}: {e}", cfg.profile.name))?;
        let mut model = LinkModel::new(up, down);
        let dir = cfg
            .state_dir
            .as_ref()
            .map(|d| if n == 1 { d.clone() } else { d.join(&r.name) });
        let journal = match &dir {
            Some(dir) => {
                let (j, rep) = CustodyJournal::open(dir, &mut model)?;
                tracing::info!(
                    "rover '{}': custody journal {}: {} bundles back in custody ({} delivered before, unacknowledged), {} finished remembered{}",
                    r.name,
                    dir.display(),
                    rep.bundles,
                    rep.delivered,
                    rep.finished,
                    if rep.damaged > 0 || rep.torn_bytes > 0 {
                        format!(
                            "; {} damaged stretches skipped, a torn tail of {} bytes cut",
                            rep.damaged, rep.torn_bytes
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
        // Ground side: the ground offers on `uplink`, we deliver downlink bundles on
        // `downlink`.
        let ground = side(
            &ground_session,
            i,
            SideKeys {
                deliver: &keys.downlink,
                offer: &keys.uplink,
                hop_ack: &keys.hop_ack_downlink,
                offer_dir: Direction::Uplink,
                ack_dir: Direction::Downlink,
            },
            &keys,
            r.ground_key.clone(),
            &tx,
            &dropped_inbound,
        )?;
        // Rover side: the rover offers on `downlink`, we deliver uplink bundles on
        // `uplink`.
        let rover = side(
            &rover_session,
            i,
            SideKeys {
                deliver: &keys.uplink,
                offer: &keys.downlink,
                hop_ack: &keys.hop_ack_uplink,
                offer_dir: Direction::Downlink,
                ack_dir: Direction::Uplink,
            },
            &keys,
            r.rover_key.clone(),
            &tx,
            &dropped_inbound,
        )?;
        routes.push(Route {
            name: r.name.clone(),
            keys,
            model,
            ground,
            rover,
            journal,
        });
    }
    drop(tx);
    tracing::info!(
        "link up: profile '{}', mission '{}', rovers {}{}",
        cfg.profile.name,
        cfg.mission,
        cfg.rovers
            .iter()
            .map(|r| r.name.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        if n > 1 {
            format!(" (each 1/{n} of every window's rate and of the queues)")
        } else {
            String::new()
        }
    );
    let mut link = Link {
        ground_session,
        rover_session,
        routes,
        inbound,
        dropped_inbound,
        log: Throttle::default(),
        started_at: cfg.clock.now(),
    };
    if cfg.lockstep {
        run_lockstep(&mut link, &stop)?;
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
                .routes
                .iter()
                .filter_map(|r| r.model.next_event())
                .min_by(f64::total_cmp)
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
    let now = cfg.clock.now();
    let statuses: Vec<LinkStatus> = (0..link.routes.len())
        .map(|i| link.status(i, now))
        .collect();
    if let Some(p) = &cfg.status_out {
        let json = if statuses.len() == 1 {
            serde_json::to_string_pretty(&statuses[0])?
        } else {
            let by_name: serde_json::Map<String, serde_json::Value> = link
                .routes
                .iter()
                .zip(&statuses)
                .map(|(r, s)| Ok((r.name.clone(), serde_json::to_value(s)?)))
                .collect::<Result<_, serde_json::Error>>()?;
            serde_json::to_string_pretty(&by_name)?
        };
        std::fs::write(p, json).map_err(|e| anyhow::anyhow!("writing {}: {e}", p.display()))?;
    }
    let _ = link.ground_session.close().wait();
    let _ = link.rover_session.close().wait();
    Ok(statuses)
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

impl Route {
    fn side(&mut self, to_sender_of: Direction) -> &mut Side {
        match to_sender_of {
            Direction::Uplink => &mut self.ground,
            Direction::Downlink => &mut self.rover,
        }
    }
}

impl Link {
    fn status(&self, route: usize, now: f64) -> LinkStatus {
        let r = &self.routes[route];
        let mut st = r.model.status(now);
        st.started_at = self.started_at;
        st.uplink.counters.unanswered = r.ground.unanswered;
        st.downlink.counters.unanswered = r.rover.unanswered;
        st.uplink.counters.refused += r.ground.refused;
        st.downlink.counters.refused += r.rover.refused;
        st.uplink.counters.offered += r.ground.refused + r.ground.unanswered;
        st.downlink.counters.offered += r.rover.refused + r.rover.unanswered;
        // One inbound channel for every rover: each status shows the link's total.
        st.uplink.counters.inbound_dropped = self.dropped_inbound.load(Ordering::Relaxed);
        st
    }

    fn publish_status(&mut self, now: f64) {
        for i in 0..self.routes.len() {
            let st = Payload::LinkStatus(Box::new(self.status(i, now)));
            let r = &mut self.routes[i];
            let g = r.ground.seal.seal(&st, now);
            let _ = r.ground.status.put(g).wait();
            let b = r.rover.seal.seal(&st, now);
            let _ = r.rover.status.put(b).wait();
        }
    }

    /// One offer of rover `i`'s traffic, screened, then to its model.
    fn offer(
        &mut self,
        i: usize,
        dir: Direction,
        bytes: Vec<u8>,
        now: f64,
        actions: &mut Vec<(usize, LinkAction)>,
        accepted: &mut Vec<(usize, Direction, Offer)>,
    ) {
        let r = &mut self.routes[i];
        let side = r.side(dir);
        match screen(&bytes, &side.key) {
            Screen::Pass(env) => {
                let offer = Offer {
                    id: env.id,
                    priority: env.prio,
                    created: env.t,
                    expires_at: env.expires_at(),
                    bytes,
                };
                let new = !r.model.in_custody(dir, env.id);
                let kept = new.then(|| offer.clone());
                let acts = r.model.offer(dir, offer, now);
                if let Some(o) = kept
                    && r.model.in_custody(dir, o.id)
                {
                    // Custody reports wait until the journal has the bundle.
                    accepted.push((i, dir, o));
                }
                actions.extend(acts.into_iter().map(|a| (i, a)));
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
                        r.side(dir).refused += 1;
                        if let Some(held) = self.log.allow() {
                            tracing::warn!(
                                "rover '{}', {}: refused an offer {}: {reason} ({held} such lines held back)",
                                r.name,
                                dir.name(),
                                id.short()
                            );
                        }
                        actions.push((
                            i,
                            LinkAction::Report {
                                direction: dir,
                                report: LinkReport {
                                    bundle_id: id,
                                    event: BundleEvent::Refused { reason },
                                },
                            },
                        ));
                    }
                    None => {
                        r.side(dir).unanswered += 1;
                    }
                }
            }
        }
    }

    fn hop_ack(&mut self, i: usize, dir: Direction, bytes: &[u8], now: f64) {
        let r = &mut self.routes[i];
        // Acks of `dir` come from its receiving side, with that side's key.
        let key = match dir {
            Direction::Uplink => &r.rover.key,
            Direction::Downlink => &r.ground.key,
        };
        match Envelope::open(bytes, key) {
            Ok(o) => {
                if let Payload::HopAck(h) = o.payload {
                    for id in h.ids {
                        r.model.hop_ack(dir, id, o.envelope.t, now);
                    }
                }
            }
            Err(e) => {
                if let Some(held) = self.log.allow() {
                    tracing::warn!(
                        "rover '{}', {}: ignored a hop acknowledgement: {e} ({held} such lines held back)",
                        r.name,
                        dir.name()
                    );
                }
            }
        }
    }

    /// Takes `first` and every offer and hop acknowledgement waiting, at mission time
    /// `now`, polls every rover's model and carries out what they say (deliveries,
    /// reports).
    fn exchange(&mut self, now: f64, first: Option<Inbound>) -> anyhow::Result<()> {
        let mut actions: Vec<(usize, LinkAction)> = Vec::new();
        let mut accepted: Vec<(usize, Direction, Offer)> = Vec::new();
        let mut items: Vec<Inbound> = first.into_iter().collect();
        while let Ok(i) = self.inbound.try_recv() {
            items.push(i);
        }
        // Rover by rover (each rover's own order kept): how two rovers' messages
        // interleaved on the wire changes nothing, so lock-step runs reproduce.
        items.sort_by_key(|i| match i {
            Inbound::Offer(r, ..) | Inbound::HopAck(r, ..) => *r,
        });
        for item in items {
            match item {
                Inbound::Offer(i, dir, bytes) => {
                    self.offer(i, dir, bytes, now, &mut actions, &mut accepted)
                }
                Inbound::HopAck(i, dir, bytes) => self.hop_ack(i, dir, &bytes, now),
            }
        }
        for (i, r) in self.routes.iter_mut().enumerate() {
            actions.extend(r.model.poll(now).into_iter().map(|a| (i, a)));
        }
        // Journal what was accepted before anyone hears of it.
        for (i, r) in self.routes.iter_mut().enumerate() {
            if let Some(j) = &mut r.journal {
                for dir in [Direction::Uplink, Direction::Downlink] {
                    let batch: Vec<(f64, &Offer)> = accepted
                        .iter()
                        .filter(|(k, d, o)| *k == i && *d == dir && r.model.in_custody(dir, o.id))
                        .map(|(_, _, o)| (now, o))
                        .collect();
                    j.accepted(dir, &batch)?;
                }
            }
        }
        for (i, a) in actions {
            let r = &mut self.routes[i];
            match a {
                LinkAction::Deliver {
                    direction,
                    id,
                    bytes,
                } => {
                    if let Some(j) = &mut r.journal {
                        j.delivered(direction, id)?;
                    }
                    let to = if direction == Direction::Uplink {
                        &r.rover
                    } else {
                        &r.ground
                    };
                    if let Err(e) = to.deliver.put(bytes.as_ref().clone()).wait() {
                        tracing::warn!("delivery publish failed: {e}");
                    }
                }
                LinkAction::Report { direction, report } => {
                    if let Some(j) = &mut r.journal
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
                    let side = r.side(direction);
                    let bytes = side.seal.seal(&Payload::LinkReport(report), now);
                    let _ = side.report.put(bytes).wait();
                }
            }
        }
        for r in &mut self.routes {
            if let Some(j) = &mut r.journal {
                j.forget(now);
            }
        }
        Ok(())
    }
}

/// Mission seconds between link status messages in lock-step.
const LOCKSTEP_STATUS_S: f64 = 1.0;
/// Wall time after which an unanswered tick is published again (a process that was not
/// subscribed yet, at start-up).
const TICK_RESEND: Duration = Duration::from_millis(200);

/// The lock-step loop: per tick of the rehearsal (ground side, on the first rover's
/// tick key), take what the ground sent, deliver what is due, pass the tick to every
/// rover, wait for all their answers, take what the rovers sent, deliver what is due,
/// answer the ground. Each side's messages arrive on the same session before its tick
/// or answer (the callbacks queue them in order), so every message of a tick is handled
/// at that tick, whatever the wall-clock timing.
fn run_lockstep(link: &mut Link, stop: &AtomicBool) -> anyhow::Result<()> {
    use shared::clock::lockstep;
    let first = link.routes[0].keys.clone();
    let ground_ticks = link
        .ground_session
        .declare_subscriber(first.lockstep_tick.clone())
        .wait()
        .map_err(zerr)?;
    let ground_tock = link
        .ground_session
        .declare_publisher(first.lockstep_tock.clone())
        .wait()
        .map_err(zerr)?;
    let mut rover_ticks = Vec::new();
    let mut rover_tocks = Vec::new();
    for r in &link.routes {
        rover_ticks.push(
            link.rover_session
                .declare_publisher(r.keys.lockstep_tick.clone())
                .wait()
                .map_err(zerr)?,
        );
        rover_tocks.push(
            link.rover_session
                .declare_subscriber(r.keys.lockstep_tock.clone())
                .wait()
                .map_err(zerr)?,
        );
    }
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
        // The rovers' part of the tick.
        let mut answered = vec![false; rover_ticks.len()];
        while !answered.iter().all(|a| *a) && !stop.load(Ordering::Relaxed) {
            for (i, tick) in rover_ticks.iter().enumerate() {
                if !answered[i] {
                    let _ = tick.put(lockstep::encode(k, t).to_vec()).wait();
                }
            }
            let until = Instant::now() + TICK_RESEND;
            // Blocking on one rover while another answers loses nothing: each
            // subscriber queues its own answers.
            for (i, tocks) in rover_tocks.iter().enumerate() {
                while !answered[i] && Instant::now() < until {
                    if let Ok(Some(s)) = tocks.recv_timeout(Duration::from_millis(20))
                        && lockstep::decode(&s.payload().to_bytes()).is_some_and(|(kk, _)| kk == k)
                    {
                        answered[i] = true;
                    }
                }
            }
        }
        link.exchange(t, None)?;
        done = Some(k);
        let _ = ground_tock.put(lockstep::encode(k, t).to_vec()).wait();
    }
    Ok(())
}
