//! The rover process: Zenoh I/O around the [`CommandGate`], the control-cycle clock,
//! and (with a scenario) the [`Autonomy`]: the simulated rover driven by the executive.
//!
//! Downlink rates (mission time): telemetry every `telemetry_period_s` while driving
//! and every `heartbeat_s` otherwise, a camera frame and a risk map every
//! `bulk_period_s` while driving; events and command answers as they happen. Every
//! message goes to the link, which takes custody, stores it through outages and sends
//! it by priority (answers, events, telemetry, bulk) within the contact's data rate,
//! evicting bulk data first when its queue is full.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use shared::clock::MissionClock;
use shared::protocol::envelope::Header;
use shared::protocol::keys::Keys;
use shared::protocol::{
    ComputeTimes, Envelope, Event, EventKind, GoalProgress, Health, HopAck, MessageId, MissionKey,
    Payload, Pose, Priority, Sender, Telemetry,
};
use zenoh::Wait;

use crate::autonomy::{Autonomy, AutonomyConfig};
use crate::commanding::{CommandGate, Reply};
use crate::net::{Endpoints, PendingOffers, open_session};

/// Lifetime of downlinked command answers and events, mission seconds (a week).
pub const EVENT_LIFETIME_S: f64 = 7.0 * 86_400.0;
/// Lifetime of routine telemetry, mission seconds (a day).
pub const TELEMETRY_LIFETIME_S: f64 = 86_400.0;
/// Sequence numbers reserved per journal write.
const SEQ_BLOCK: u64 = 1000;

/// Settings of the rover process.
#[derive(Debug, Clone)]
pub struct RoverConfig {
    pub endpoints: Endpoints,
    pub key_file: PathBuf,
    pub state_dir: PathBuf,
    pub mission: String,
    pub clock: MissionClock,
    /// Control cycle rate, Hz of mission time.
    pub cycle_hz: f64,
    /// Heartbeat telemetry period, mission seconds.
    pub heartbeat_s: f64,
    /// Start pose reported when there is no autonomy (x, y, yaw).
    pub start_pose: [f64; 3],
    /// The simulated rover and its autonomy; `None`: commands and heartbeats only.
    pub autonomy: Option<AutonomyConfig>,
    /// Telemetry period while driving, mission seconds.
    pub telemetry_period_s: f64,
    /// Camera frame and risk map period while driving, mission seconds.
    pub bulk_period_s: f64,
}

/// Publishes envelopes on the downlink and re-offers them until the link takes custody.
pub struct Downlink {
    publisher: zenoh::pubsub::Publisher<'static>,
    key: MissionKey,
    next_seq: u64,
    offers: PendingOffers,
    clock: MissionClock,
}

impl Downlink {
    fn send(
        &mut self,
        gate: &mut CommandGate,
        payload: &Payload,
        prio: Priority,
        life: f64,
    ) -> anyhow::Result<()> {
        if self.next_seq >= gate.seq_floor {
            gate.reserve_seq(self.next_seq + SEQ_BLOCK)
                .context("reserving downlink sequence numbers")?;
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
        let bytes = Envelope::seal(header, payload, &self.key);
        if let Err(e) = self.publisher.put(bytes.clone()).wait() {
            tracing::warn!("downlink publish failed (will retry): {e}");
        }
        self.offers.sent(id, bytes, self.clock.wall_span(life));
        Ok(())
    }

    fn retry(&mut self) {
        for (_, bytes) in self.offers.due() {
            let _ = self.publisher.put(bytes).wait();
        }
    }
}

/// Runs the rover until `stop` is set.
pub fn run(cfg: RoverConfig, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    let key = MissionKey::load(&cfg.key_file)?;
    let keys = Keys::for_mission(&cfg.mission)?;
    let mut gate = CommandGate::open(&cfg.state_dir, key.clone())
        .with_context(|| format!("opening the journal in {}", cfg.state_dir.display()))?;
    tracing::info!(
        "journal {} records: {} accepted, {} rejected, {} pending",
        gate.journal_records(),
        gate.accepted,
        gate.rejected,
        gate.pending()
    );
    let mut autonomy = match &cfg.autonomy {
        Some(a) => {
            let t0 = Instant::now();
            let mut a = a.clone();
            a.world_state = Some(cfg.state_dir.join("sim-pose.json"));
            let au = Autonomy::new(a.clone())?;
            let p = au.pose();
            tracing::info!(
                "autonomy ready in {:.1} s: world {}, model {}, start ({:.2}, {:.2}, {:.2})",
                t0.elapsed().as_secs_f64(),
                a.scenario.display(),
                a.model.display(),
                p.x,
                p.y,
                p.yaw
            );
            Some(au)
        }
        None => None,
    };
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
    let mut down = Downlink {
        publisher,
        key: key.clone(),
        next_seq: gate.seq_floor,
        offers: PendingOffers::new(Duration::from_millis(500)),
        clock: cfg.clock,
    };
    let started = Instant::now();
    let detail = if gate.journal_records() > 0 {
        format!(
            "rover restarted; journal holds {} accepted commands",
            gate.accepted
        )
    } else {
        "rover started with an empty journal".into()
    };
    down.send(
        &mut gate,
        &Payload::Event(Event {
            kind: EventKind::Started,
            detail,
            command_id: None,
        }),
        Priority::Event,
        EVENT_LIFETIME_S,
    )?;
    let period = 1.0 / cfg.cycle_hz;
    let mut next_cycle = cfg.clock.now();
    let mut next_heartbeat = cfg.clock.now();
    let mut next_telemetry = cfg.clock.now();
    let mut next_bulk = cfg.clock.now();
    let mut cycle: u64 = 0;
    let mut overruns: u64 = 0;
    while !stop.load(Ordering::Relaxed) {
        // Wait for the next cycle, handling bundles as they come.
        let wait = cfg
            .clock
            .wall_until(next_cycle)
            .min(Duration::from_millis(50));
        if let Ok(Some(sample)) = uplink.recv_timeout(wait) {
            let bytes = sample.payload().to_bytes().to_vec();
            handle_bundle(
                &bytes,
                &key,
                &hop_ack,
                &mut gate,
                &mut down,
                cfg.clock.now(),
            )?;
        }
        while let Ok(Some(sample)) = uplink.try_recv() {
            let bytes = sample.payload().to_bytes().to_vec();
            handle_bundle(
                &bytes,
                &key,
                &hop_ack,
                &mut gate,
                &mut down,
                cfg.clock.now(),
            )?;
        }
        while let Ok(Some(sample)) = reports.try_recv() {
            let bytes = sample.payload().to_bytes();
            if let Ok(o) = Envelope::open(&bytes, &key)
                && let Payload::LinkReport(r) = o.payload
            {
                down.offers.on_report(&r);
            }
        }
        down.retry();
        let now = cfg.clock.now();
        if now < next_cycle {
            continue;
        }
        // One control cycle: accepted commands take effect now.
        cycle += 1;
        if now - next_cycle > period {
            overruns += 1;
            next_cycle = now;
        }
        next_cycle += period;
        for r in gate.apply_pending(now)? {
            send_reply(&mut down, &mut gate, r)?;
        }
        let mut planned = false;
        if let Some(au) = autonomy.as_mut() {
            let out = au.cycle(&gate.state);
            planned = out.planned;
            for c in out.changes {
                gate.record_autonomy(c, now)
                    .context("journaling an autonomy state change")?;
            }
            for e in out.events {
                tracing::info!("{:?}: {}", e.kind, e.detail);
                down.send(
                    &mut gate,
                    &Payload::Event(e),
                    Priority::Event,
                    EVENT_LIFETIME_S,
                )?;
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
                uptime_s: started.elapsed().as_secs_f64(),
                journal_records: gate.journal_records(),
                accepted: gate.accepted,
                rejected: gate.rejected,
                overruns,
                downlink_backlog: down.offers.len() as u32,
            };
            let st = &gate.state;
            let tel = match &autonomy {
                Some(au) => Telemetry {
                    health,
                    ..au.telemetry(st, cycle)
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
                },
            };
            down.send(
                &mut gate,
                &Payload::Telemetry(Box::new(tel)),
                Priority::Telemetry,
                TELEMETRY_LIFETIME_S,
            )?;
        }
        if planned
            && now >= next_bulk
            && let Some(au) = &autonomy
        {
            next_bulk = now + cfg.bulk_period_s;
            if let Some(img) = au.risk_image(cycle) {
                down.send(
                    &mut gate,
                    &Payload::RiskMap(img),
                    Priority::Bulk,
                    TELEMETRY_LIFETIME_S,
                )?;
            }
            if let Some(frame) = au.camera_frame(cycle) {
                down.send(
                    &mut gate,
                    &Payload::CameraFrame(frame),
                    Priority::Bulk,
                    TELEMETRY_LIFETIME_S,
                )?;
            }
        }
    }
    tracing::info!("rover stopping");
    let _ = session.close().wait();
    Ok(())
}

fn send_reply(down: &mut Downlink, gate: &mut CommandGate, r: Reply) -> anyhow::Result<()> {
    match r {
        Reply::Ack(a) => down.send(gate, &Payload::Ack(a), Priority::Command, EVENT_LIFETIME_S),
        Reply::Event(e) => down.send(gate, &Payload::Event(e), Priority::Event, EVENT_LIFETIME_S),
    }
}

fn handle_bundle(
    bytes: &[u8],
    key: &MissionKey,
    hop_ack: &zenoh::pubsub::Publisher<'static>,
    gate: &mut CommandGate,
    down: &mut Downlink,
    now: f64,
) -> anyhow::Result<()> {
    // Hop acknowledgement first: the bundle reached us, whatever we make of it.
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
    for r in gate.handle(bytes, now)? {
        send_reply(down, gate, r)?;
    }
    Ok(())
}
