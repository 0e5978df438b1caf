//! Where the console's data comes from and where its commands go: a live ground
//! [`Station`] on the ground network, or a recording being replayed.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, bail};
use shared::clock::MissionClock;
use shared::protocol::{Command, Envelope, MessageId, Opened, Payload, PayloadKind};

use super::state::ConsoleState;
use crate::station::{CommandRecord, Station};

/// Lifetime of commands sent from the console, mission seconds (two days: long enough to
/// wait out an outage and a light time).
pub const COMMAND_LIFETIME_S: f64 = 2.0 * 86_400.0;

/// A replay's time line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timeline {
    pub start: f64,
    pub end: f64,
    pub at: f64,
    pub playing: bool,
    /// Mission seconds per wall second while playing.
    pub speed: f64,
}

/// What the console talks to.
pub trait Backend {
    /// One line for the title bar ("live: mission ...", "replay: FILE").
    fn describe(&self) -> String;
    /// Mission time now (live) or at the replay cursor.
    fn now(&self) -> f64;
    /// Brings `st` up to date with everything heard.
    fn poll(&mut self, st: &mut ConsoleState);
    /// Signs and sends a command; returns its index in the queue, or why it was not sent.
    fn send(&mut self, c: Command) -> Result<usize, String>;
    /// A replay's time line (None when live).
    fn timeline(&self) -> Option<Timeline> {
        None
    }
    /// Moves a replay's cursor; starts or stops playing.
    fn seek(&mut self, _t: f64, _playing: bool, _speed: f64) {}
    /// Approves a request waiting for a second operator (a console on a ground server);
    /// what happened, or why not.
    fn approve(&mut self, _request: u64) -> Result<String, String> {
        Err("approvals are made on a ground server's console (ground gui --server)".into())
    }
    /// Cancels a request waiting for approval.
    fn cancel(&mut self, _request: u64) -> Result<String, String> {
        Err("approvals are made on a ground server's console (ground gui --server)".into())
    }
}

/// What to do with the station when the console closes (finish recordings, write the
/// report, stop a rehearsal's processes).
pub type OnClose = Box<dyn FnOnce(&mut Station)>;

/// The live console: a [`Station`] connected to the link's ground side.
pub struct LiveBackend {
    pub station: Station,
    label: String,
    on_close: Option<OnClose>,
}

impl LiveBackend {
    pub fn new(mut station: Station, label: String) -> Self {
        station.heard.tap = Some(Vec::new());
        // What is sent from here is the console operator's.
        station.operator = "console".into();
        Self {
            station,
            label,
            on_close: None,
        }
    }

    /// Runs `f` on the station when the console closes.
    pub fn on_close(mut self, f: OnClose) -> Self {
        self.on_close = Some(f);
        self
    }
}

impl Drop for LiveBackend {
    fn drop(&mut self) {
        if let Some(f) = self.on_close.take() {
            f(&mut self.station);
        }
    }
}

impl Backend for LiveBackend {
    fn describe(&self) -> String {
        self.label.clone()
    }
    fn now(&self) -> f64 {
        self.station.clock.now()
    }
    fn poll(&mut self, st: &mut ConsoleState) {
        self.station.poll();
        st.now = self.now();
        if let Some(tap) = &mut self.station.heard.tap {
            for (rx, o) in tap.drain(..) {
                st.ingest(rx, &o);
            }
        }
        if st.commands.len() != self.station.commands.len()
            || st
                .commands
                .iter()
                .zip(&self.station.commands)
                .any(|(a, b)| a.stage() != b.stage() || a.eta != b.eta)
        {
            st.commands = self.station.commands.clone();
        }
    }
    fn send(&mut self, c: Command) -> Result<usize, String> {
        c.validate().map_err(|e| e.to_string())?;
        if !self.station.link_heard() {
            return Err(
                "the link has not been heard from yet: is it running (see the link panel)?".into(),
            );
        }
        Ok(self.station.send_command(c, COMMAND_LIFETIME_S))
    }
}

enum ItemKind {
    Down(Box<Opened>),
    Up(Box<CommandRecord>),
    Report(shared::protocol::LinkReport),
}

struct Item {
    /// Mission time the ground sent or received it.
    t: f64,
    kind: ItemKind,
}

/// A recording opened for replay.
pub struct ReplayBackend {
    path: String,
    items: Vec<Item>,
    /// Items applied so far.
    cursor: usize,
    commands: Vec<CommandRecord>,
    by_id: HashMap<String, usize>,
    tl: Timeline,
    wall_at_play: Option<(std::time::Instant, f64)>,
    /// Reset the state on the next poll (the cursor went backwards).
    rewind: bool,
    /// How mission times were derived ("clock metadata", "fitted to link status").
    pub clock_source: String,
}

fn topic_is(m: &mcap::Message<'_>, t: &str) -> bool {
    m.channel.topic == t
}

impl ReplayBackend {
    /// Opens an MCAP recording written by the ground (`logs/<run>/recording.mcap`).
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        let buf =
            std::fs::read(path).with_context(|| format!("opening recording {}", path.display()))?;
        Self::from_bytes(&buf, &path.display().to_string())
    }

    pub fn from_bytes(buf: &[u8], name: &str) -> anyhow::Result<Self> {
        // The mission clock: metadata written by the ground, else fitted to link status.
        let mut clock: Option<MissionClock> = None;
        // A recording cut short (the ground was killed) has no summary and no end magic:
        // read what is there and say so.
        let opts = mcap::read::Options::IgnoreEndMagic.into();
        let reader = mcap::read::LinearReader::new_with_options(buf, opts)
            .map_err(|e| anyhow::anyhow!("{name} is not an MCAP file: {e}"))?;
        let mut truncated = None;
        for rec in reader {
            let rec = match rec {
                Ok(r) => r,
                Err(e) => {
                    truncated = Some(e.to_string());
                    break;
                }
            };
            if let mcap::records::Record::Metadata(m) = rec
                && m.name == "rgd.clock"
            {
                let get = |k: &str| -> anyhow::Result<f64> {
                    m.metadata
                        .get(k)
                        .and_then(|v| v.parse::<f64>().ok())
                        .ok_or_else(|| anyhow::anyhow!("{name}: rgd.clock metadata lacks {k}"))
                };
                clock = Some(
                    MissionClock::new(
                        get("epoch_unix_ms")? as i64,
                        get("mission_start_s")?,
                        get("time_scale")?,
                    )
                    .map_err(|e| anyhow::anyhow!("{name}: rgd.clock metadata: {e}"))?,
                );
            }
        }
        let stream = mcap::MessageStream::new_with_options(buf, opts)
            .map_err(|e| anyhow::anyhow!("{name} is not an MCAP file: {e}"))?;
        let mut raw: Vec<(u64, &'static str, Vec<u8>)> = Vec::new();
        let mut fit: Vec<(f64, f64)> = Vec::new();
        for m in stream {
            let m = match m {
                Ok(m) => m,
                Err(e) if !raw.is_empty() => {
                    truncated.get_or_insert(e.to_string());
                    break;
                }
                Err(e) => bail!("{name} is not an MCAP file (or is damaged from the start): {e}"),
            };
            let kind = if topic_is(&m, "/wire/uplink") {
                "up"
            } else if topic_is(&m, "/wire/downlink") {
                "down"
            } else if topic_is(&m, "/wire/link_report") {
                "report"
            } else if topic_is(&m, "/link/status") {
                if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&m.data)
                    && let Some(t) = v["mission_t"].as_f64()
                {
                    fit.push((m.log_time as f64 / 1.0e6, t));
                }
                "status"
            } else {
                continue;
            };
            raw.push((m.log_time, kind, m.data.into_owned()));
        }
        let mut clock_source;
        let to_mission: Box<dyn Fn(u64) -> f64> = match clock {
            Some(c) => {
                clock_source = "mission clock from the recording's metadata".to_string();
                Box::new(move |ns| c.mission_at_unix_ms(ns as f64 / 1.0e6))
            }
            None if fit.len() >= 2 => {
                // Least squares of mission time over wall time (ms).
                let n = fit.len() as f64;
                let (mx, my) = fit
                    .iter()
                    .fold((0.0, 0.0), |a, p| (a.0 + p.0 / n, a.1 + p.1 / n));
                let sxx: f64 = fit.iter().map(|p| (p.0 - mx).powi(2)).sum();
                let sxy: f64 = fit.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
                let k = if sxx > 0.0 { sxy / sxx } else { 0.001 };
                clock_source = "mission clock fitted to the link's status messages".to_string();
                Box::new(move |ns| my + (ns as f64 / 1.0e6 - mx) * k)
            }
            None => {
                bail!(
                    "{name}: no mission clock (no rgd.clock metadata and fewer than two link status messages): not a ground recording?"
                )
            }
        };
        if let Some(e) = &truncated {
            tracing::warn!("{name} ends early ({e}); replaying what it holds");
            clock_source += "; the recording ends early (damaged or cut short)";
        }
        let mut items = Vec::new();
        let mut bad = 0usize;
        for (ns, kind, data) in raw {
            let t = to_mission(ns);
            if kind == "status" {
                if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&data)
                    && let (Ok(up), Ok(down)) = (
                        serde_json::from_value(v["uplink"].clone()),
                        serde_json::from_value(v["downlink"].clone()),
                    )
                {
                    let envelope = status_envelope(v["mission_t"].as_f64().unwrap_or(t));
                    items.push(Item {
                        t,
                        kind: ItemKind::Down(Box::new(Opened {
                            envelope,
                            payload: Payload::LinkStatus(Box::new(shared::protocol::LinkStatus {
                                uplink: up,
                                downlink: down,
                                started_at: 0.0,
                            })),
                        })),
                    });
                } else {
                    bad += 1;
                }
                continue;
            }
            let Ok(env) = Envelope::decode_unverified(&data) else {
                bad += 1;
                continue;
            };
            let payload = Payload::decode_body(env.kind, &env.body);
            match kind {
                "up" => {
                    let description = match &payload {
                        Ok(Payload::Command(c)) => c.describe(),
                        _ => "undecodable command (a rehearsed fault)".into(),
                    };
                    items.push(Item {
                        t,
                        kind: ItemKind::Up(Box::new(CommandRecord {
                            id: env.id.hex(),
                            seq: env.seq,
                            description,
                            sent: env.t,
                            ..Default::default()
                        })),
                    });
                }
                "report" => match payload {
                    Ok(Payload::LinkReport(r)) => items.push(Item {
                        t,
                        kind: ItemKind::Report(r),
                    }),
                    _ => bad += 1,
                },
                _ => match payload {
                    Ok(p) => items.push(Item {
                        t,
                        kind: ItemKind::Down(Box::new(Opened {
                            envelope: env,
                            payload: p,
                        })),
                    }),
                    Err(_) => bad += 1,
                },
            }
        }
        if items.is_empty() {
            bail!("{name}: the recording holds no ground messages ({bad} undecodable)");
        }
        items.sort_by(|a, b| a.t.total_cmp(&b.t));
        let start = items.first().map(|i| i.t).unwrap_or(0.0);
        let end = items.last().map(|i| i.t).unwrap_or(0.0);
        if bad > 0 {
            tracing::warn!("{name}: {bad} messages did not decode and are skipped");
        }
        Ok(Self {
            path: name.to_string(),
            items,
            cursor: 0,
            commands: Vec::new(),
            by_id: HashMap::new(),
            tl: Timeline {
                start,
                end,
                at: end,
                playing: false,
                speed: 10.0,
            },
            wall_at_play: None,
            rewind: true,
            clock_source,
        })
    }

    /// Number of messages in the recording.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    fn apply_until(&mut self, st: &mut ConsoleState, t: f64) {
        // Telemetry in bulk: reduce all but the last to samples (no clone of trajectories).
        let end = self.cursor + self.items[self.cursor..].partition_point(|i| i.t <= t);
        let last_tel = self.items[self.cursor..end]
            .iter()
            .rposition(|i| matches!(&i.kind, ItemKind::Down(o) if o.envelope.kind == PayloadKind::Telemetry))
            .map(|k| k + self.cursor);
        for k in self.cursor..end {
            let it = &self.items[k];
            match &it.kind {
                ItemKind::Down(o) => {
                    if let Payload::Telemetry(tel) = &o.payload
                        && Some(k) != last_tel
                    {
                        st.push_sample(super::state::TelemetrySample::of(o.envelope.t, it.t, tel));
                        continue;
                    }
                    if let Payload::Ack(a) = &o.payload
                        && let Some(i) = a.command_id.and_then(|id| self.by_id.get(&id.hex()))
                    {
                        self.commands[*i].on_answer(it.t, a);
                    }
                    st.ingest(it.t, o);
                }
                ItemKind::Up(c) => {
                    let mut c = (**c).clone();
                    c.index = self.commands.len();
                    self.by_id.insert(c.id.clone(), c.index);
                    self.commands.push(c);
                }
                ItemKind::Report(r) => {
                    if let Some(i) = self.by_id.get(&r.bundle_id.hex()) {
                        self.commands[*i].on_link_event(it.t, &r.event);
                    }
                }
            }
        }
        self.cursor = end;
    }
}

fn status_envelope(t: f64) -> Envelope {
    Envelope {
        v: shared::protocol::SCHEMA_VERSION,
        id: MessageId([0; 16]),
        seq: 0,
        sender: shared::protocol::Sender::Link,
        t,
        prio: shared::protocol::Priority::Event,
        life: 0.0,
        kind: PayloadKind::LinkStatus,
        body: Vec::new(),
        tag: Vec::new(),
        hop: None,
    }
}

impl Backend for ReplayBackend {
    fn describe(&self) -> String {
        format!(
            "replay: {} ({} messages; {})",
            self.path,
            self.items.len(),
            self.clock_source
        )
    }
    fn now(&self) -> f64 {
        self.tl.at
    }
    fn poll(&mut self, st: &mut ConsoleState) {
        if let Some((w0, t0)) = self.wall_at_play {
            let t = t0 + w0.elapsed().as_secs_f64() * self.tl.speed;
            self.tl.at = t.min(self.tl.end);
            if self.tl.at >= self.tl.end {
                self.tl.playing = false;
                self.wall_at_play = None;
            }
        }
        if self.rewind {
            st.telemetry.clear();
            st.latest = None;
            st.risk = None;
            st.camera = None;
            st.link = None;
            st.log.clear();
            self.cursor = 0;
            self.commands.clear();
            self.by_id.clear();
            self.rewind = false;
        }
        self.apply_until(st, self.tl.at);
        st.now = self.tl.at;
        st.commands.clone_from(&self.commands);
    }
    fn send(&mut self, _c: Command) -> Result<usize, String> {
        Err("this is a replay of a recording: commands cannot be sent".into())
    }
    fn timeline(&self) -> Option<Timeline> {
        Some(self.tl)
    }
    fn seek(&mut self, t: f64, playing: bool, speed: f64) {
        let t = t.clamp(self.tl.start, self.tl.end);
        if t < self.tl.at {
            self.rewind = true;
        }
        self.tl.at = t;
        self.tl.speed = speed;
        self.tl.playing = playing;
        self.wall_at_play = playing.then(|| (std::time::Instant::now(), t));
    }
}

/// No connection: the console shows what was loaded and explains how to connect.
pub struct OfflineBackend {
    pub why: String,
    t0: std::time::Instant,
}

impl OfflineBackend {
    pub fn new(why: impl Into<String>) -> Self {
        Self {
            why: why.into(),
            t0: std::time::Instant::now(),
        }
    }
}

impl Backend for OfflineBackend {
    fn describe(&self) -> String {
        format!("offline: {}", self.why)
    }
    fn now(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }
    fn poll(&mut self, st: &mut ConsoleState) {
        st.now = self.now();
    }
    fn send(&mut self, _c: Command) -> Result<usize, String> {
        Err(format!("not connected ({})", self.why))
    }
}
