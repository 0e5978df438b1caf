//! The link process: one Zenoh session on the ground network, one on the rover network,
//! and the [`LinkModel`] between them. Ground and rover never share a network; all
//! traffic between them is stored and forwarded here.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use shared::clock::MissionClock;
use shared::link::{Direction, LinkAction, LinkModel, Offer};
use shared::protocol::envelope::Header;
use shared::protocol::keys::Keys;
use shared::protocol::{
    BundleEvent, Envelope, LinkReport, LinkStatus, MAX_ENVELOPE_BYTES, MessageId, MissionKey,
    Payload, Priority, RoutingHeader, Sender,
};
use shared::scenario::LinkProfile;
use transport::{Endpoints, open_session};
use zenoh::Wait;

/// Settings of the link process.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    pub ground: Endpoints,
    pub rover: Endpoints,
    pub profile: LinkProfile,
    pub mission: String,
    pub key: MissionKey,
    pub clock: MissionClock,
    /// How often the link publishes its status, wall time.
    pub status_period: Duration,
    /// Where to write the final status as JSON on exit.
    pub status_out: Option<std::path::PathBuf>,
    /// Lock-step: mission time comes from the rehearsal's ticks (see [`run`]).
    pub lockstep: bool,
}

struct Side {
    session: zenoh::Session,
    deliver: zenoh::pubsub::Publisher<'static>,
    report: zenoh::pubsub::Publisher<'static>,
    status: zenoh::pubsub::Publisher<'static>,
    offers: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    hop_acks: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
}

fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

fn side(
    ep: &Endpoints,
    deliver_key: &str,
    offer_key: &str,
    hop_ack_key: &str,
    keys: &Keys,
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
    let offers = session
        .declare_subscriber(offer_key.to_string())
        .wait()
        .map_err(zerr)?;
    let hop_acks = session
        .declare_subscriber(hop_ack_key.to_string())
        .wait()
        .map_err(zerr)?;
    Ok(Side {
        session,
        deliver,
        report,
        status,
        offers,
        hop_acks,
    })
}

/// Runs the link until `stop` is set. Returns the final status.
pub fn run(cfg: LinkConfig, stop: Arc<AtomicBool>) -> anyhow::Result<LinkStatus> {
    let keys = Keys::for_mission(&cfg.mission)?;
    let (up, down) = cfg
        .profile
        .configs()
        .map_err(|e| anyhow::anyhow!("link profile {}: {e}", cfg.profile.name))?;
    let mut model = LinkModel::new(up, down);
    // Ground side: ground offers on `uplink`, we deliver downlink bundles on `downlink`.
    let ground = side(
        &cfg.ground,
        &keys.downlink,
        &keys.uplink,
        &keys.hop_ack_downlink,
        &keys,
    )?;
    // Rover side: rover offers on `downlink`, we deliver uplink bundles on `uplink`.
    let rover = side(
        &cfg.rover,
        &keys.uplink,
        &keys.downlink,
        &keys.hop_ack_uplink,
        &keys,
    )?;
    tracing::info!(
        "link up: profile '{}', mission '{}'",
        cfg.profile.name,
        cfg.mission
    );
    let mut seal = Sealer {
        seq: 1,
        key: cfg.key.clone(),
    };
    if cfg.lockstep {
        run_lockstep(&cfg, &keys, &mut model, &ground, &rover, &mut seal, &stop)?;
    } else {
        let mut last_status = Instant::now() - cfg.status_period;
        while !stop.load(Ordering::Relaxed) {
            let now = cfg.clock.now();
            exchange(&mut model, &ground, &rover, &mut seal, &cfg.key, now);
            if last_status.elapsed() >= cfg.status_period {
                last_status = Instant::now();
                publish_status(&model, &ground, &rover, &mut seal, now);
            }
            // Sleep until the next event or for at most 2 ms of wall time.
            let wait = model
                .next_event()
                .map(|t| cfg.clock.wall_until(t))
                .unwrap_or(Duration::from_millis(2));
            std::thread::sleep(wait.min(Duration::from_millis(2)));
        }
    }
    let status = model.status(cfg.clock.now());
    if let Some(p) = &cfg.status_out {
        let json = serde_json::to_string_pretty(&status)?;
        std::fs::write(p, json).map_err(|e| anyhow::anyhow!("writing {}: {e}", p.display()))?;
    }
    let _ = ground.session.close().wait();
    let _ = rover.session.close().wait();
    Ok(status)
}

/// Seals the link's own messages (reports, status) with increasing sequence numbers.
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

fn publish_status(model: &LinkModel, ground: &Side, rover: &Side, seal: &mut Sealer, now: f64) {
    let st = Payload::LinkStatus(Box::new(model.status(now)));
    let bytes = seal.seal(&st, now);
    let _ = ground.status.put(bytes.clone()).wait();
    let _ = rover.status.put(bytes).wait();
}

/// Takes every offer and hop acknowledgement waiting on both sides at mission time
/// `now`, polls the model and carries out what it says (deliveries, reports).
fn exchange(
    model: &mut LinkModel,
    ground: &Side,
    rover: &Side,
    seal: &mut Sealer,
    key: &MissionKey,
    now: f64,
) {
    let mut actions = Vec::new();
    for (dir, s) in [(Direction::Uplink, &ground), (Direction::Downlink, &rover)] {
        while let Ok(Some(sample)) = s.offers.try_recv() {
            let bytes = sample.payload().to_bytes().to_vec();
            match RoutingHeader::read(&bytes) {
                Ok(env) if bytes.len() > MAX_ENVELOPE_BYTES => {
                    let reason = format!(
                        "oversized: {} bytes, the limit is {MAX_ENVELOPE_BYTES}",
                        bytes.len()
                    );
                    tracing::warn!(
                        "{}: refused bundle {}: {reason}",
                        dir.name(),
                        env.id.short()
                    );
                    let report = LinkReport {
                        bundle_id: env.id,
                        event: BundleEvent::Refused { reason },
                    };
                    actions.push(LinkAction::Report {
                        direction: dir,
                        report,
                    });
                }
                Ok(env) => {
                    let offer = Offer {
                        id: env.id,
                        priority: env.prio,
                        created: env.t,
                        expires_at: env.expires_at(),
                        bytes,
                    };
                    actions.extend(model.offer(dir, offer, now));
                }
                Err(e) => tracing::warn!(
                    "{}: refused an offer that is not an envelope: {e}",
                    dir.name()
                ),
            }
        }
    }
    // Hop acks come from the receiving side of each direction.
    for (dir, s) in [(Direction::Uplink, &rover), (Direction::Downlink, &ground)] {
        while let Ok(Some(sample)) = s.hop_acks.try_recv() {
            let bytes = sample.payload().to_bytes();
            match Envelope::open(&bytes, key) {
                Ok(o) => {
                    if let Payload::HopAck(h) = o.payload {
                        for id in h.ids {
                            model.hop_ack(dir, id, o.envelope.t, now);
                        }
                    }
                }
                Err(e) => tracing::warn!("{}: ignored a hop acknowledgement: {e}", dir.name()),
            }
        }
    }
    actions.extend(model.poll(now));
    for a in actions {
        match a {
            LinkAction::Deliver {
                direction, bytes, ..
            } => {
                let to = if direction == Direction::Uplink {
                    &rover
                } else {
                    &ground
                };
                if let Err(e) = to.deliver.put(bytes.as_ref().clone()).wait() {
                    tracing::warn!("delivery publish failed: {e}");
                }
            }
            LinkAction::Report { direction, report } => {
                let to = if direction == Direction::Uplink {
                    &ground
                } else {
                    &rover
                };
                let _ = to
                    .report
                    .put(seal.seal(&Payload::LinkReport(report), now))
                    .wait();
            }
        }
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
/// the same session before its tick or answer, so every message of a tick is handled
/// at that tick, whatever the wall-clock timing.
fn run_lockstep(
    cfg: &LinkConfig,
    keys: &Keys,
    model: &mut LinkModel,
    ground: &Side,
    rover: &Side,
    seal: &mut Sealer,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    use shared::clock::lockstep;
    let ground_ticks = ground
        .session
        .declare_subscriber(keys.lockstep_tick.clone())
        .wait()
        .map_err(zerr)?;
    let ground_tock = ground
        .session
        .declare_publisher(keys.lockstep_tock.clone())
        .wait()
        .map_err(zerr)?;
    let rover_tick = rover
        .session
        .declare_publisher(keys.lockstep_tick.clone())
        .wait()
        .map_err(zerr)?;
    let rover_tocks = rover
        .session
        .declare_subscriber(keys.lockstep_tock.clone())
        .wait()
        .map_err(zerr)?;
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
        exchange(model, ground, rover, seal, &cfg.key, t);
        if t >= next_status {
            next_status = t + LOCKSTEP_STATUS_S;
            publish_status(model, ground, rover, seal, t);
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
        exchange(model, ground, rover, seal, &cfg.key, t);
        done = Some(k);
        let _ = ground_tock.put(lockstep::encode(k, t).to_vec()).wait();
    }
    Ok(())
}
