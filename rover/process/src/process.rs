//! The rover process: Zenoh I/O around the [`CommandGate`], the control-cycle clock,
//! and (with a vehicle) the [`Autonomy`] driving a [`HostVehicle`]: the simulated rover
//! in a rehearsal (feature `sim`), a hardware port in flight.
//!
//! Downlink rates (mission time): telemetry every `telemetry_period_s` while driving
//! and every `heartbeat_s` otherwise, a camera frame and a risk map every
//! `bulk_period_s` while driving, the planner state for the ground's prediction on
//! request or every `prediction_period_s`; events and command answers as they happen. Every
//! message goes to the link, which takes custody, stores it through outages and sends
//! it by priority (answers, events, telemetry, bulk) within the contact's data rate,
//! evicting bulk data first when its queue is full.
//!
//! The rover also fits what it generates to what the link can carry, so that a backlog
//! (and with it the staleness of what the ground sees) cannot grow without bound through
//! outages: with a downlink budget (bits per mission second, by default half the mean
//! rate of the scenario's downlink contact plan), two token buckets (each starting
//! empty and holding up to an hour of its share) are charged for every message:
//! [`BULK_SHARE`] of the budget for bulk data, the rest for telemetry, events and
//! answers. Events and command answers are always sent (and charged). A camera frame or
//! risk map is sent only when the bulk bucket holds it, else skipped (bulk goes first);
//! telemetry that does not fit is thinned (its sampled trajectories left out) and, if
//! even that does not fit, skipped until the heartbeat period has passed, when a
//! thinned one is sent regardless. Each thinning or skip is counted in
//! `health.thinned`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use shared::clock::MissionClock;
use shared::protocol::envelope::Header;
use shared::protocol::keys::Keys;
use shared::protocol::{
    ComputeTimes, Envelope, Event, EventKind, GoalProgress, Health, HopAck, Keyring, MessageId,
    MissionKey, Payload, Pose, Priority, Sender, Telemetry,
};
use zenoh::Wait;

use autonomy::Autonomy;
use autonomy::commanding::{CommandGate, Handled, Reply};
use shared::bounded::BoundedMap;
use shared::throttle::Throttle;
use transport::{Endpoints, PendingOffers, open_session};

/// The vehicle the rover process drives: the autonomy's sensors and actuators, plus what
/// the host needs around them.
pub trait HostVehicle: autonomy::Vehicle {
    /// A fault the autonomy must stop for, reported once (the simulator's ground-truth
    /// safety failure in a rehearsal): the event kind and its text.
    fn take_fault(&mut self) -> Option<(EventKind, String)> {
        None
    }
    /// Called after every cycle (the simulated vehicle keeps its pose across restarts).
    fn after_cycle(&mut self) {}
}

/// The mission clock as the autonomy's clock.
struct MissionTime(MissionClock);
impl vehicle::Clock for MissionTime {
    fn now_s(&self) -> f64 {
        self.0.now()
    }
}

/// Lifetime of downlinked command answers and events, mission seconds (a week).
pub const EVENT_LIFETIME_S: f64 = 7.0 * 86_400.0;
/// Lifetime of routine telemetry, mission seconds (a day).
pub const TELEMETRY_LIFETIME_S: f64 = 86_400.0;
/// Sequence numbers reserved per journal write.
const SEQ_BLOCK: u64 = 1000;
/// Default downlink budget: this fraction of the contact plan's mean downlink rate (the
/// rest covers losses, re-sends and the link's own traffic).
pub const DEFAULT_BUDGET_FRACTION: f64 = 0.5;
/// Share of the budget kept for bulk data (camera frames, risk maps); the rest is for
/// telemetry, events and command answers.
pub const BULK_SHARE: f64 = 0.3;
/// Each bucket holds this many mission seconds of its budget (bursts up to it).
pub const BUDGET_BUCKET_S: f64 = 3600.0;
/// Bytes of envelope around a payload's body (header, tag, CBOR framing), for budgeting.
const ENVELOPE_OVERHEAD_BYTES: usize = 128;

/// A token bucket in bytes and mission seconds, starting empty (no credit is assumed
/// for a link whose backlog the rover cannot see).
#[derive(Debug, Clone)]
pub struct Bucket {
    rate_bytes_per_s: f64,
    capacity: f64,
    tokens: f64,
    last_t: f64,
}

impl Bucket {
    /// A bucket for `bps` bits per mission second from mission time `t`.
    pub fn new(bps: f64, t: f64) -> Self {
        let rate = bps / 8.0;
        Self {
            rate_bytes_per_s: rate,
            capacity: rate * BUDGET_BUCKET_S,
            tokens: 0.0,
            last_t: t,
        }
    }

    /// Adds the budget earned since the last call.
    pub fn refill(&mut self, t: f64) {
        let dt = (t - self.last_t).max(0.0);
        self.tokens = (self.tokens + dt * self.rate_bytes_per_s).min(self.capacity);
        self.last_t = self.last_t.max(t);
    }

    /// Whether `bytes` fit now.
    pub fn fits(&self, bytes: usize) -> bool {
        self.tokens >= bytes as f64
    }

    /// Charges a message (the bucket may go negative: events and answers always go).
    pub fn charge(&mut self, bytes: usize) {
        self.tokens -= bytes as f64;
    }
}

/// The downlink budget: a bucket for telemetry, events and answers, one for bulk.
#[derive(Debug, Clone)]
pub struct DownlinkBudget {
    pub telemetry: Bucket,
    pub bulk: Bucket,
    /// Telemetry thinned or skipped and bulk skipped.
    pub thinned: u64,
}

impl DownlinkBudget {
    /// `bps` bits per mission second from mission time `t`, [`BULK_SHARE`] of it for bulk.
    pub fn new(bps: f64, t: f64) -> Self {
        Self {
            telemetry: Bucket::new(bps * (1.0 - BULK_SHARE), t),
            bulk: Bucket::new(bps * BULK_SHARE, t),
            thinned: 0,
        }
    }

    fn bucket(&mut self, prio: Priority) -> &mut Bucket {
        match prio {
            Priority::Bulk => &mut self.bulk,
            _ => &mut self.telemetry,
        }
    }
}

/// Size of a payload on the downlink, bytes (for the budget).
pub fn downlink_bytes(payload: &Payload) -> usize {
    payload.encode_body().len() + ENVELOPE_OVERHEAD_BYTES
}

/// Settings of the rover process.
#[derive(Debug, Clone)]
pub struct RoverConfig {
    pub endpoints: Endpoints,
    pub key_file: PathBuf,
    pub state_dir: PathBuf,
    pub mission: String,
    /// This rover's name (its key expressions are `rgd/<mission>/<rover>/...`).
    pub rover: String,
    pub clock: MissionClock,
    /// Control cycle rate, Hz of mission time.
    pub cycle_hz: f64,
    /// Heartbeat telemetry period, mission seconds.
    pub heartbeat_s: f64,
    /// Start pose reported when there is no autonomy (x, y, yaw).
    pub start_pose: [f64; 3],

    /// Telemetry period while driving, mission seconds.
    pub telemetry_period_s: f64,
    /// Camera frame and risk map period while driving, mission seconds.
    pub bulk_period_s: f64,
    /// Downlink budget, bits per mission second (see the module documentation); `None`:
    /// send at the configured periods whatever the link carries.
    pub downlink_budget_bps: Option<f64>,
    /// Lock-step: mission time advances only with the rehearsal's ticks, which the link
    /// passes on; each tick is answered once its cycle's messages are published.
    pub lockstep: bool,
}

/// Publishes envelopes on the downlink and re-offers them until the link takes custody.
pub struct Downlink {
    publisher: zenoh::pubsub::Publisher<'static>,
    key: Keyring,
    next_seq: u64,
    offers: PendingOffers,
    clock: MissionClock,
    budget: Option<DownlinkBudget>,
    /// The last answer (bundle id, bytes) sent for each command, to offer again for a
    /// duplicate (bounded, [`MAX_CACHED_ANSWERS`]).
    answers: BoundedMap<MessageId, (MessageId, Vec<u8>)>,
    /// Messages not sent because no sequence number could be reserved.
    unsent: u64,
    log: Throttle,
}

/// Commands whose last answer is kept to offer again.
const MAX_CACHED_ANSWERS: usize = 4096;

impl Downlink {
    /// Whether `payload` with priority `prio` fits its share of the budget now (always,
    /// without a budget; then its size is not computed).
    fn fits(&mut self, payload: &Payload, prio: Priority) -> bool {
        let now = self.clock.now();
        match &mut self.budget {
            Some(b) => {
                let k = b.bucket(prio);
                k.refill(now);
                k.fits(downlink_bytes(payload))
            }
            None => true,
        }
    }

    /// Counts a thinned or skipped message.
    fn thinned(&mut self) {
        if let Some(b) = &mut self.budget {
            b.thinned += 1;
        }
    }

    fn thinned_count(&self) -> u64 {
        self.budget.as_ref().map_or(0, |b| b.thinned)
    }

    /// Seals and offers `payload`. Returns the bundle's id and bytes, or `None` when
    /// no sequence number could be reserved (the journal cannot be written: a full
    /// disk); then nothing is sent, since a number might be used twice after a restart.
    fn send(
        &mut self,
        gate: &mut CommandGate,
        payload: &Payload,
        prio: Priority,
        life: f64,
    ) -> Option<(MessageId, Vec<u8>)> {
        if self.next_seq >= gate.seq_floor
            && let Err(e) = gate.reserve_seq(self.next_seq + SEQ_BLOCK)
        {
            self.unsent += 1;
            if let Some(held) = self.log.allow() {
                tracing::error!(
                    "not sent: cannot reserve downlink sequence numbers: {e} ({} messages unsent so far, {held} such lines held back)",
                    self.unsent
                );
            }
            return None;
        }
        let id = MessageId::random();
        let header = Header {
            id,
            seq: self.next_seq,
            sender: Sender::Rover,
            t: self.clock.now(),
            prio,
            life,
        };
        self.next_seq += 1;
        let bytes = Envelope::seal_for_link(header, payload, &self.key);
        let now = self.clock.now();
        if let Some(b) = &mut self.budget {
            let k = b.bucket(prio);
            k.refill(now);
            k.charge(bytes.len());
        }
        if let Err(e) = self.publisher.put(bytes.clone()).wait() {
            tracing::warn!("downlink publish failed (will retry): {e}");
        }
        self.offers
            .sent(id, bytes.clone(), self.clock.wall_span(life));
        Some((id, bytes))
    }

    /// Offers an answer sent before once more, with its own id: the link answers with
    /// how it ended (delivered) or takes custody again if it has forgotten it, and never
    /// carries it twice while it holds it.
    fn offer_again(&mut self, id: MessageId, bytes: Vec<u8>, life: f64) {
        if let Err(e) = self.publisher.put(bytes.clone()).wait() {
            tracing::warn!("downlink publish failed (will retry): {e}");
        }
        self.offers.sent(id, bytes, self.clock.wall_span(life));
    }

    fn retry(&mut self) {
        for (_, bytes) in self.offers.due() {
            let _ = self.publisher.put(bytes).wait();
        }
    }
}

/// The autonomy and the vehicle it drives.
pub struct Onboard {
    pub autonomy: Autonomy,
    pub vehicle: Box<dyn HostVehicle>,
}

/// Runs the rover until `stop` is set; without `onboard` it handles commands and sends
/// heartbeats only.
pub fn run(
    cfg: RoverConfig,
    onboard: Option<Onboard>,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<()> {
    let key = Keyring::load(&cfg.key_file)?;
    let keys = Keys::for_rover(&cfg.mission, &cfg.rover)?;
    let mut gate = CommandGate::open(&cfg.state_dir, key.command.clone())
        .with_context(|| format!("opening the journal in {}", cfg.state_dir.display()))?;
    tracing::info!(
        "journal {} records: {} accepted, {} rejected, {} pending",
        gate.journal_records(),
        gate.accepted,
        gate.rejected,
        gate.pending()
    );
    let mut autonomy = onboard;
    let mission_time = MissionTime(cfg.clock);
    let session = open_session(&cfg.endpoints)?;
    let uplink = session
        .declare_subscriber(keys.uplink.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let reports = session
        .declare_subscriber(keys.link_report.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let hop_ack = session
        .declare_publisher(keys.hop_ack_uplink.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let publisher = session
        .declare_publisher(keys.downlink.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let lockstep = if cfg.lockstep {
        let ticks = session
            .declare_subscriber(keys.lockstep_tick.clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let tock = session
            .declare_publisher(keys.lockstep_tock.clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        tracing::info!("lock-step: mission time comes from the rehearsal's ticks");
        Some((ticks, tock))
    } else {
        None
    };
    let mut done_tick: Option<u64> = None;
    let mut down = Downlink {
        publisher,
        key: key.clone(),
        next_seq: gate.seq_floor,
        // In lock-step the link answers every offer within the tick: no re-offers.
        offers: PendingOffers::new(if cfg.lockstep {
            Duration::from_secs(86_400 * 365)
        } else {
            Duration::from_millis(500)
        }),
        clock: cfg.clock,
        budget: cfg
            .downlink_budget_bps
            .map(|bps| DownlinkBudget::new(bps, cfg.clock.now())),
        answers: BoundedMap::new(MAX_CACHED_ANSWERS),
        unsent: 0,
        log: Throttle::default(),
    };
    if let Some(bps) = cfg.downlink_budget_bps {
        tracing::info!(
            "downlink budget {bps:.0} bit/s of mission time: bulk first, then telemetry is thinned"
        );
    }
    let mut last_telemetry_sent = f64::NEG_INFINITY;
    let started = Instant::now();
    let mut detail = if gate.journal_records() > 0 {
        format!(
            "rover restarted; journal holds {} accepted commands",
            gate.accepted
        )
    } else {
        "rover started with an empty journal".into()
    };
    // Damage to the journal is told to the ground in the started event (one message,
    // the first the ground hears from this process).
    if let Some(d) = &gate.damage {
        detail = format!(
            "{detail}; {}{}",
            d.detail,
            if d.torn {
                String::new()
            } else {
                "; the rover is safe-stopped until the ground resumes it".into()
            }
        );
    }
    let started_event = Payload::Event(Event {
        kind: EventKind::Started,
        detail,
        command_id: None,
    });
    // In lock-step it goes at the first tick, when the link is surely listening.
    let mut started_event = if cfg.lockstep {
        Some(started_event)
    } else {
        down.send(&mut gate, &started_event, Priority::Event, EVENT_LIFETIME_S);
        None
    };
    let period = 1.0 / cfg.cycle_hz;
    let mut next_cycle = cfg.clock.now();
    let mut next_heartbeat = cfg.clock.now();
    let mut next_telemetry = cfg.clock.now();
    let mut next_bulk = cfg.clock.now();
    let mut cycle: u64 = 0;
    let mut overruns: u64 = 0;
    let started_mission = cfg.clock.now();
    while !stop.load(Ordering::Relaxed) {
        let mut tick = None;
        let wait = match &lockstep {
            Some((ticks, tock)) => {
                // Lock-step: wait for the next tick; what the link sent before it is
                // already in the subscribers' queues.
                let Ok(Some(sample)) = ticks.recv_timeout(Duration::from_millis(100)) else {
                    continue;
                };
                let Some((k, t)) = shared::clock::lockstep::decode(&sample.payload().to_bytes())
                else {
                    tracing::warn!("lock-step: ignored a malformed tick");
                    continue;
                };
                if done_tick.is_some_and(|d| k <= d) {
                    let _ = tock
                        .put(shared::clock::lockstep::encode(k, t).to_vec())
                        .wait();
                    continue;
                }
                shared::clock::lockstep::set(t);
                tick = Some((k, t));
                Duration::ZERO
            }
            // Wait for the next cycle, handling bundles as they come.
            None => cfg
                .clock
                .wall_until(next_cycle)
                .min(Duration::from_millis(50)),
        };
        if let Ok(Some(sample)) = uplink.recv_timeout(wait) {
            let bytes = sample.payload().to_bytes().to_vec();
            handle_bundle(
                &bytes,
                &key.hop,
                &hop_ack,
                &mut gate,
                &mut down,
                cfg.clock.now(),
            );
        }
        while let Ok(Some(sample)) = uplink.try_recv() {
            let bytes = sample.payload().to_bytes().to_vec();
            handle_bundle(
                &bytes,
                &key.hop,
                &hop_ack,
                &mut gate,
                &mut down,
                cfg.clock.now(),
            );
        }
        while let Ok(Some(sample)) = reports.try_recv() {
            let bytes = sample.payload().to_bytes();
            if let Ok(o) = Envelope::open(&bytes, &key.hop)
                && let Payload::LinkReport(r) = o.payload
            {
                down.offers.on_report(&r);
            }
        }
        down.retry();
        if tick.is_some()
            && let Some(p) = started_event.take()
        {
            down.send(&mut gate, &p, Priority::Event, EVENT_LIFETIME_S);
        }
        let now = cfg.clock.now();
        // Answers the tick (lock-step) once this iteration's messages are published.
        let answer = |done: &mut Option<u64>| {
            if let (Some((_, tock)), Some((k, t))) = (&lockstep, tick) {
                let _ = tock
                    .put(shared::clock::lockstep::encode(k, t).to_vec())
                    .wait();
                *done = Some(k);
            }
        };
        if now < next_cycle {
            answer(&mut done_tick);
            continue;
        }
        // One control cycle: accepted commands take effect now.
        cycle += 1;
        if now - next_cycle > period {
            overruns += 1;
            next_cycle = now;
        }
        next_cycle += period;
        // A journal that cannot be written (a full disk) leaves the commands pending:
        // they take effect at the first cycle that can journal them.
        match gate.apply_pending(now) {
            Ok(replies) => {
                for r in replies {
                    send_reply(&mut down, &mut gate, r);
                }
            }
            Err(e) => {
                if let Some(held) = down.log.allow() {
                    tracing::error!(
                        "accepted commands wait: their application cannot be journaled: {e} ({held} such lines held back)"
                    );
                }
            }
        }
        let mut planned = false;
        if let Some(ob) = autonomy.as_mut() {
            let mut out = ob
                .autonomy
                .cycle(&gate.state, ob.vehicle.as_mut(), &mission_time);
            if let Some((kind, reason)) = ob.vehicle.take_fault() {
                ob.autonomy.halt();
                out.events.push(Event {
                    kind,
                    detail: reason.clone(),
                    command_id: None,
                });
                out.changes
                    .push(autonomy::journal::AutonomyChange::SafeStopped { reason });
            }
            ob.vehicle.after_cycle();
            planned = out.planned;
            for c in out.changes {
                if let Err(e) = gate.record_autonomy(c, now)
                    && let Some(held) = down.log.allow()
                {
                    tracing::error!(
                        "an autonomy state change could not be journaled: {e} ({held} such lines held back)"
                    );
                }
            }
            for e in out.events {
                tracing::info!("{:?}: {}", e.kind, e.detail);
                down.send(
                    &mut gate,
                    &Payload::Event(e),
                    Priority::Event,
                    EVENT_LIFETIME_S,
                );
            }
        }
        let due_tel = if planned {
            now >= next_telemetry
        } else {
            now >= next_heartbeat
        };
        if due_tel {
            next_heartbeat = now + cfg.heartbeat_s;
            next_telemetry = now + cfg.telemetry_period_s;
            let health = Health {
                // Lock-step runs report mission time since start (reproducible).
                uptime_s: if cfg.lockstep {
                    now - started_mission
                } else {
                    started.elapsed().as_secs_f64()
                },
                journal_records: gate.journal_records(),
                accepted: gate.accepted,
                rejected: gate.rejected,
                unauthenticated: gate.unauthenticated,
                unsent: down.unsent,
                overruns,
                downlink_backlog: down.offers.len() as u32,
                thinned: down.thinned_count(),
                escape_cycles: autonomy.as_ref().map_or(0, |o| o.autonomy.escape_cycles()),
                deadline_misses: autonomy
                    .as_ref()
                    .map_or(0, |o| o.autonomy.deadline_misses()),
                // Wall times stay on board in lock-step (see the compute times below).
                cycle_ms: match &autonomy {
                    Some(o) if !cfg.lockstep => o.autonomy.cycle_times(),
                    _ => Default::default(),
                },
            };
            let st = &gate.state;
            let tel = match &autonomy {
                Some(ob) => Telemetry {
                    health,
                    ..ob.autonomy.telemetry(st, cycle, now)
                },
                None => Telemetry {
                    cycle,
                    mode: st.mode,
                    pose: Pose {
                        x: cfg.start_pose[0],
                        y: cfg.start_pose[1],
                        yaw: cfg.start_pose[2],
                        ..Pose::default()
                    },
                    velocity: [0.0, 0.0],
                    executed: Vec::new(),
                    samples: Vec::new(),
                    guidance: None,
                    risk: None,
                    compute: ComputeTimes::default(),
                    health,
                    goal: st.current_goal().map(|g| GoalProgress {
                        index: st.route_index as u32,
                        count: st.route.len() as u32,
                        label: g.label.clone(),
                        predicted_distance: None,
                    }),
                    settings: st.settings.clone(),
                    gamma_in_force: st.settings.gamma as f32,
                    executed_risk: None,
                    escape: false,
                    keep_out: st.keep_out_names(now),
                },
            };
            // In lock-step the compute times (wall clock) stay on board: they would make
            // the telemetry's size, and with it the link's timing, differ between runs.
            let tel = if cfg.lockstep {
                Telemetry {
                    compute: ComputeTimes::default(),
                    ..tel
                }
            } else {
                tel
            };
            // Fit the budget: full, else without the sampled trajectories, else skip
            // (but never longer than a heartbeat period).
            let mut payload = Payload::Telemetry(Box::new(tel));
            let mut send = down.fits(&payload, Priority::Telemetry);
            if !send {
                if let Payload::Telemetry(t) = &mut payload {
                    t.samples.clear();
                }
                down.thinned();
                send = down.fits(&payload, Priority::Telemetry)
                    || now - last_telemetry_sent >= cfg.heartbeat_s;
            }
            if send {
                last_telemetry_sent = now;
                down.send(
                    &mut gate,
                    &payload,
                    Priority::Telemetry,
                    TELEMETRY_LIFETIME_S,
                );
            }
        }
        // A planner state waiting for the budget goes before routine bulk data.
        let state_waiting = autonomy
            .as_ref()
            .is_some_and(|ob| ob.autonomy.prediction_waiting());
        if planned
            && now >= next_bulk
            && !state_waiting
            && let Some(ob) = &autonomy
        {
            next_bulk = now + cfg.bulk_period_s;
            let bulk = [
                ob.autonomy.risk_image(cycle).map(Payload::RiskMap),
                ob.autonomy.camera_frame(cycle).map(Payload::CameraFrame),
            ];
            for payload in bulk.into_iter().flatten() {
                if down.fits(&payload, Priority::Bulk) {
                    down.send(&mut gate, &payload, Priority::Bulk, TELEMETRY_LIFETIME_S);
                } else {
                    down.thinned();
                }
            }
        }
        // The planner state, when the autonomy captured one (on request or at its period).
        if let Some(ob) = autonomy.as_mut()
            && let Some(p) = ob.autonomy.take_prediction()
        {
            let payload = Payload::PredictionState(p);
            let sent = down.fits(&payload, Priority::Bulk);
            let bytes = downlink_bytes(&payload);
            if sent {
                tracing::info!("planner state of cycle {cycle} sent: {bytes} bytes");
                down.send(&mut gate, &payload, Priority::Bulk, TELEMETRY_LIFETIME_S);
            } else {
                tracing::debug!(
                    "planner state of cycle {cycle} ({bytes} bytes) does not fit the bulk budget now; trying again in {} s",
                    autonomy::mission::PREDICTION_RETRY_S
                );
                down.thinned();
            }
            ob.autonomy.prediction_sent(&gate.state, sent, now);
        }
        answer(&mut done_tick);
    }
    tracing::info!("rover stopping");
    if let Some(r) = autonomy.as_mut().and_then(|ob| ob.autonomy.recorder_mut()) {
        match r.finish() {
            Ok(()) => tracing::info!(
                "flight recorder: {} cycles recorded, {} bytes",
                r.records,
                r.bytes
            ),
            Err(e) => tracing::warn!("flight recorder: {e}"),
        }
    }
    let _ = session.close().wait();
    Ok(())
}

fn send_reply(down: &mut Downlink, gate: &mut CommandGate, r: Reply) {
    match r {
        Reply::Ack(a) => {
            let command = a.command_id;
            let sent = down.send(gate, &Payload::Ack(a), Priority::Command, EVENT_LIFETIME_S);
            if let (Some(c), Some(answer)) = (command, sent) {
                down.answers.insert(c, answer);
            }
        }
        Reply::Event(e) => {
            down.send(gate, &Payload::Event(e), Priority::Event, EVENT_LIFETIME_S);
        }
        Reply::Duplicate(a) => {
            // The ground did not hear from the link that our answer arrived, or the link
            // sent the command twice: offer the answer we sent, not a new one.
            if let Some(c) = a.command_id
                && let Some((id, bytes)) = down.answers.get(&c).cloned()
            {
                down.offer_again(id, bytes, EVENT_LIFETIME_S);
            } else {
                send_reply(down, gate, Reply::Ack(a));
            }
        }
    }
}

/// Handles one bundle from the uplink. It is acknowledged to the link only once the
/// gate has journaled what it decided, and only when it is authenticated (a forged
/// bundle may carry a real command's id). When the journal cannot be written the
/// bundle is neither answered nor acknowledged: the link keeps custody and sends it
/// again, so nothing the ground sent is lost.
fn handle_bundle(
    bytes: &[u8],
    key: &MissionKey,
    hop_ack: &zenoh::pubsub::Publisher<'static>,
    gate: &mut CommandGate,
    down: &mut Downlink,
    now: f64,
) {
    let replies = match gate.handle(bytes, now) {
        Ok(Handled::Answered(r)) => r,
        Ok(Handled::Unauthenticated { .. }) => return,
        Err(e) => {
            if let Some(held) = down.log.allow() {
                tracing::error!(
                    "a command could not be journaled and is not acknowledged (the link sends it again): {e} ({held} such lines held back)"
                );
            }
            return;
        }
    };
    if let Ok(env) = Envelope::decode_unverified(bytes) {
        let h = Header {
            id: MessageId::random(),
            seq: 0,
            sender: Sender::Rover,
            t: now,
            prio: Priority::Command,
            life: 3600.0,
        };
        let ack = Envelope::seal(h, &Payload::HopAck(HopAck { ids: vec![env.id] }), key);
        let _ = hop_ack.put(ack).wait();
    }
    for r in replies {
        send_reply(down, gate, r);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_earn_their_share_start_empty_and_cap_at_an_hour() {
        let mut b = DownlinkBudget::new(8000.0, 100.0);
        assert!(!b.telemetry.fits(1));
        b.telemetry.refill(101.0);
        // 70 % of 1000 bytes per second.
        assert!(b.telemetry.fits(700) && !b.telemetry.fits(701));
        b.bulk.refill(110.0);
        assert!(b.bulk.fits(3000) && !b.bulk.fits(3001));
        // Events and answers always go: the bucket may go negative, and then waits.
        b.telemetry.charge(1400);
        b.telemetry.refill(101.5);
        assert!(!b.telemetry.fits(1));
        b.telemetry.refill(1.0e6);
        assert!(b.telemetry.fits(700 * 3600) && !b.telemetry.fits(700 * 3600 + 1));
        // Time going backwards earns nothing.
        let before = b.bulk.tokens;
        b.bulk.refill(50.0);
        assert_eq!(b.bulk.tokens, before);
    }
}
