//! The ground station's side of the protocol: signs and sends commands, re-offers them
//! until the link takes custody, acknowledges downlink bundles, deduplicates them, and
//! tracks every command through its stages.

use std::collections::HashMap;
use std::time::Duration;

use serde::Serialize;
use shared::clock::MissionClock;
use shared::link::stages::{self, StagePrediction};
use shared::protocol::keys::Keys;
use shared::protocol::{
    AckStatus, BundleEvent, Command, Envelope, Event, Header, HopAck, Keyring, LinkStatus,
    MessageId, MissionKey, Payload, Priority, Sender, Telemetry,
};
use transport::PendingOffers;
use zenoh::Wait;

/// Stages of a command on the mission clock.
#[derive(Debug, Clone, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct CommandRecord {
    pub index: usize,
    pub id: String,
    pub seq: u64,
    pub description: String,
    /// Who sent it (the station's operator when it was sent: `timeline` for a
    /// rehearsal's script, `console`, or a ground server's request's operator).
    #[serde(default)]
    pub operator: Option<String>,
    /// Expected rejection code for injected faults.
    pub expect_rejection: Option<String>,
    pub sent: f64,
    /// The link took custody ("queued" at the link): when its custody report was heard,
    /// or, when that report was lost, when the first report of a later stage was heard
    /// (the link radiates, delivers and expires only what it has in custody, and answers a
    /// repeated offer of a finished bundle with how it ended, not with its custody).
    pub custody: Option<f64>,
    /// First transmission ("radiated") and its expected arrival: heard, or implied (as
    /// custody is) by a later report of delivery or of no acknowledgement.
    pub radiated: Option<f64>,
    pub eta: Option<f64>,
    pub attempts: u32,
    /// The rover's receive time, from its answer.
    pub received: Option<f64>,
    /// One-way delay: rover receive time minus send time, mission seconds.
    pub one_way_delay_s: Option<f64>,
    /// accepted | rejected | duplicate
    pub status: Option<String>,
    pub rejection_code: Option<String>,
    pub reason: Option<String>,
    /// When the answer reached the ground.
    pub answered: Option<f64>,
    pub applied: Option<f64>,
    /// The link's last word when it was not a delivery: expired | refused | unconfirmed.
    pub link_outcome: Option<String>,
    pub link_detail: Option<String>,
    /// The stage times predicted when it was sent, from the contact plans and light
    /// times the link last reported (`shared::link::stages`).
    pub predicted: Option<StagePrediction>,
    /// The command itself (for the report's prediction of what it does; not reported).
    #[serde(skip, default)]
    pub command: Option<Command>,
}

impl CommandRecord {
    /// Applies a link report about this command's bundle, heard at mission time `now`.
    pub fn on_link_event(&mut self, now: f64, event: &BundleEvent) {
        match event {
            BundleEvent::CustodyAccepted => {
                self.custody.get_or_insert(now);
            }
            BundleEvent::Radiated { attempt, eta } => {
                self.custody.get_or_insert(now);
                self.radiated.get_or_insert(now);
                self.eta = Some(*eta);
                self.attempts = *attempt;
            }
            BundleEvent::Delivered { .. } => {
                self.custody.get_or_insert(now);
                self.radiated.get_or_insert(now);
                self.attempts = self.attempts.max(1);
            }
            BundleEvent::Refused { reason } => {
                self.link_outcome = Some("refused".into());
                self.link_detail = Some(reason.clone());
            }
            BundleEvent::Expired => {
                self.custody.get_or_insert(now);
                self.link_outcome = Some("expired".into());
            }
            BundleEvent::Unconfirmed => {
                self.custody.get_or_insert(now);
                self.radiated.get_or_insert(now);
                self.attempts = self.attempts.max(1);
                self.link_outcome = Some("unconfirmed".into());
            }
        }
    }

    /// Applies the rover's answer to this command, heard at mission time `now`.
    pub fn on_answer(&mut self, now: f64, a: &shared::protocol::CommandAck) {
        match &a.status {
            AckStatus::Accepted => {
                self.status = Some("accepted".into());
                self.received = Some(a.t);
                self.answered = Some(now);
            }
            AckStatus::Rejected { code, reason } => {
                self.status = Some("rejected".into());
                self.rejection_code = Some(code.clone());
                self.reason = Some(reason.clone());
                self.received = Some(a.t);
                self.answered = Some(now);
            }
            AckStatus::Duplicate { original } => {
                if self.status.is_none() {
                    self.status = Some(original.clone());
                }
            }
            AckStatus::Applied => {
                // Only an accepted command is applied: the "accepted" answer may still be
                // on its way (lost and retransmitted, or reordered behind this one).
                if self.status.is_none() {
                    self.status = Some("accepted".into());
                }
                self.applied = Some(a.t);
            }
        }
        if let Some(r) = self.received {
            self.one_way_delay_s = Some(r - self.sent);
        }
    }

    /// The rover's `command_applied` event for this command, made at rover time `t`
    /// (the event's own time: its `applied` answer, when it comes, has the cycle's).
    pub fn on_applied_event(&mut self, t: f64) {
        if self.status.is_none() {
            self.status = Some("accepted".into());
        }
        if self.applied.is_none() {
            self.applied = Some(t);
        }
    }

    /// No further stage is expected.
    pub fn settled(&self) -> bool {
        match self.status.as_deref() {
            Some("accepted") => self.applied.is_some(),
            Some(_) => true,
            None => matches!(self.link_outcome.as_deref(), Some("expired" | "refused")),
        }
    }

    /// The stage now, as the console shows it.
    pub fn stage(&self) -> &'static str {
        if self.applied.is_some() {
            "applied"
        } else if let Some(s) = self.status.as_deref() {
            match s {
                "accepted" => "accepted",
                "rejected" => "rejected",
                _ => "duplicate",
            }
        } else if let Some(o) = self.link_outcome.as_deref() {
            match o {
                "expired" => "expired",
                "refused" => "refused",
                _ => "unconfirmed",
            }
        } else if self.radiated.is_some() {
            "in flight"
        } else if self.custody.is_some() {
            "queued at link"
        } else {
            "sent"
        }
    }
}

/// A signed command not yet sent ([`Station::seal_command`]).
#[derive(Debug, Clone)]
pub struct Sealed {
    pub id: MessageId,
    pub seq: u64,
    /// Mission time it was signed at (its envelope's `t`).
    pub t: f64,
    pub life: f64,
    /// The envelope, sealed for the link.
    pub bytes: Vec<u8>,
    pub command: Command,
}

/// Everything the ground has heard.
#[derive(Debug, Default)]
pub struct Heard {
    /// Telemetry in the order it was generated (the envelope's `t`, then `seq`), not in
    /// the order it arrived (the link reorders and retransmits): `last()` is the newest.
    pub telemetry: Vec<Telemetry>,
    /// Generation time and sequence number of each of `telemetry`.
    pub telemetry_gen: Vec<(f64, u64)>,
    /// Telemetry that arrived after a newer one.
    pub telemetry_out_of_order: u64,
    pub events: Vec<(f64, Event)>,
    pub link_status: Option<LinkStatus>,
    /// Every command answer, in arrival order (also those to unknown commands).
    pub acks: Vec<shared::protocol::CommandAck>,
    /// Every distinct downlink bundle: (ground receive time, kind, generation time, priority).
    pub arrivals: Vec<(f64, shared::protocol::PayloadKind, f64, Priority)>,
    pub downlink_bundles: u64,
    pub downlink_duplicates: u64,
    pub rejected_downlink: u64,
    /// When `Some`, every distinct downlink envelope is also kept here with its ground
    /// receive time (the console drains it each frame; camera frames and risk maps are
    /// only kept here).
    pub tap: Option<Vec<(f64, shared::protocol::Opened)>>,
    /// The newest planner states (ground receive time, state), at most
    /// [`MAX_PLANNER_STATES`].
    pub planner_states: Vec<(f64, shared::protocol::PredictionState)>,
}

/// Planner states the station keeps (about 90 KB each).
pub const MAX_PLANNER_STATES: usize = 64;
/// Downlink bundle ids a station remembers to take each bundle once (the newest; the
/// link redelivers a bundle only while it awaits its acknowledgement).
pub const MAX_SEEN_DOWNLINK: usize = 200_000;

/// The ground station.
pub struct Station {
    session: zenoh::Session,
    keys: Keys,
    /// The command key (end to end with the rover) and the hop key shared with the link.
    key: Keyring,
    pub clock: MissionClock,
    uplink: zenoh::pubsub::Publisher<'static>,
    hop_ack: zenoh::pubsub::Publisher<'static>,
    downlink: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    reports: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    status: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    next_seq: u64,
    offers: PendingOffers,
    pub commands: Vec<CommandRecord>,
    by_id: HashMap<MessageId, usize>,
    /// Downlink bundle ids heard (the newest [`MAX_SEEN_DOWNLINK`]), to take each once.
    seen_downlink: shared::bounded::BoundedMap<MessageId, ()>,
    pub heard: Heard,
    /// MCAP recording of everything sent and received, when enabled.
    recorder: Option<crate::recording::Recorder>,
    /// rerun recording (.rrd) of map, track, trajectories, risk map and camera.
    rrd: Option<crate::rrd::RrdRecorder>,
    last_sent: Option<(u64, Vec<u8>)>,
    /// Commands the link has not finished with (no delivery, expiry or refusal report
    /// yet): offered again when the link restarts, so that a report it made while this
    /// station could not hear it (just after its restart) is made again.
    unsettled: HashMap<MessageId, (Vec<u8>, f64)>,
    /// Highest sequence number heard from the link and the start time in its status: the
    /// link numbers its messages from 1 at each start, so a lower number, or another
    /// start time, means it restarted.
    link_seq: u64,
    link_started: Option<f64>,
    /// Who sends the commands now (recorded with each): `ground` unless set.
    pub operator: String,
    /// The ground site's name in the recording's operations (`main` unless set).
    pub site: String,
}

fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

impl Station {
    pub fn new(
        session: zenoh::Session,
        keys: &Keys,
        key: Keyring,
        clock: MissionClock,
    ) -> anyhow::Result<Self> {
        let keys = keys.clone();
        let uplink = session
            .declare_publisher(keys.uplink.clone())
            .wait()
            .map_err(zerr)?;
        let hop_ack = session
            .declare_publisher(keys.hop_ack_downlink.clone())
            .wait()
            .map_err(zerr)?;
        let downlink = session
            .declare_subscriber(keys.downlink.clone())
            .wait()
            .map_err(zerr)?;
        let reports = session
            .declare_subscriber(keys.link_report.clone())
            .wait()
            .map_err(zerr)?;
        let status = session
            .declare_subscriber(keys.link_status.clone())
            .wait()
            .map_err(zerr)?;
        Ok(Self {
            session,
            keys,
            key,
            clock,
            uplink,
            hop_ack,
            downlink,
            reports,
            status,
            // Sequence numbers start at the Unix time in ms, so that a restarted ground
            // continues above the numbers it used before without keeping state.
            // In lock-step they start at 1 (a rehearsal's journal starts empty) and the
            // link answers every offer within its tick (no re-offers).
            next_seq: if shared::clock::lockstep::is_on() {
                1
            } else {
                shared::clock::unix_ms_now().max(1) as u64
            },
            offers: PendingOffers::new(if shared::clock::lockstep::is_on() {
                Duration::from_secs(86_400 * 365)
            } else {
                Duration::from_millis(500)
            }),
            commands: Vec::new(),
            by_id: HashMap::new(),
            seen_downlink: shared::bounded::BoundedMap::new(MAX_SEEN_DOWNLINK),
            heard: Heard::default(),
            recorder: None,
            rrd: None,
            last_sent: None,
            unsettled: HashMap::new(),
            link_seq: 0,
            link_started: None,
            operator: "ground".into(),
            site: shared::protocol::keys::DEFAULT_SITE.into(),
        })
    }

    /// Notes the sequence number of a message from the link; when it went down, the
    /// link restarted: offer every unsettled command again (the link answers from its
    /// custody journal: custody, or how the bundle ended).
    fn heard_link(&mut self, seq: u64, started: Option<f64>) {
        let new_start = match (started, self.link_started) {
            (Some(s), Some(before)) => s != before,
            _ => false,
        };
        if let Some(s) = started {
            self.link_started = Some(s);
        }
        if seq < self.link_seq || new_start {
            tracing::info!(
                "the link restarted: offering its {} unsettled commands again",
                self.unsettled.len()
            );
            for (id, (bytes, life)) in &self.unsettled {
                let _ = self.uplink.put(bytes.clone()).wait();
                self.offers
                    .sent(*id, bytes.clone(), self.clock.wall_span(*life));
            }
        }
        self.link_seq = seq;
    }

    /// Records everything sent and received from now on into an MCAP file.
    pub fn record_to(
        &mut self,
        path: &std::path::Path,
    ) -> Result<(), crate::recording::RecordingError> {
        let mut r = crate::recording::Recorder::create(path)?;
        r.write_clock(&self.clock);
        self.recorder = Some(r);
        Ok(())
    }

    /// Also records map, track, trajectories, risk map and camera into a rerun `.rrd`.
    pub fn record_rrd_to(&mut self, rrd: crate::rrd::RrdRecorder) {
        self.rrd = Some(rrd);
    }

    /// Closes the rerun recording; returns the number of entities logged.
    pub fn finish_rrd(&mut self) -> anyhow::Result<u64> {
        match self.rrd.take() {
            Some(r) => r.finish(),
            None => Ok(0),
        }
    }

    /// Closes the recording (writes its summary); returns the number of messages.
    pub fn finish_recording(&mut self) -> Result<u64, crate::recording::RecordingError> {
        match self.recorder.take() {
            Some(r) => r.finish(),
            None => Ok(0),
        }
    }

    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// The station's Zenoh session (on the link's ground side).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Whether the link's ground side has been heard from (status received).
    pub fn link_heard(&self) -> bool {
        self.heard.link_status.is_some()
    }

    fn publish(
        &mut self,
        id: MessageId,
        bytes: Vec<u8>,
        life: f64,
        description: String,
        expect: Option<String>,
        seq: u64,
    ) -> usize {
        let now = self.clock.now();
        if let Err(e) = self.uplink.put(bytes.clone()).wait() {
            tracing::warn!("uplink publish failed (will retry): {e}");
        }
        if let Some(r) = &mut self.recorder {
            r.sent(&bytes);
        }
        self.unsettled.insert(id, (bytes.clone(), life));
        self.offers.sent(id, bytes, self.clock.wall_span(life));
        let index = self.commands.len();
        self.commands.push(CommandRecord {
            index,
            id: id.hex(),
            seq,
            description,
            expect_rejection: expect,
            operator: Some(self.operator.clone()),
            sent: now,
            predicted: self
                .heard
                .link_status
                .as_ref()
                .map(|l| stages::predict(&l.uplink.contacts, &l.downlink.contacts, now)),
            ..Default::default()
        });
        self.by_id.insert(id, index);
        let (operator, description) = (
            self.operator.clone(),
            self.commands[index].description.clone(),
        );
        self.record_operation("sent", &operator, None, Some(seq), &description, "");
        index
    }

    /// The sequence number the next command gets.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Numbers the next command `seq` (a ground command server continuing its journaled
    /// sequence).
    pub fn set_next_seq(&mut self, seq: u64) {
        self.next_seq = seq;
    }

    /// Takes back a command sent before a restart (from the ground server's journal):
    /// its stages are tracked again, and while it is not settled it is offered again (the
    /// link answers from its custody journal, the rover from its own: nothing is applied
    /// twice). Returns its record index.
    pub fn restore(&mut self, mut record: CommandRecord, bytes: Vec<u8>, life: f64) -> usize {
        let Some(id) = MessageId::parse_hex(&record.id) else {
            return usize::MAX;
        };
        let index = self.commands.len();
        record.index = index;
        if !record.settled() {
            let _ = self.uplink.put(bytes.clone()).wait();
            self.unsettled.insert(id, (bytes.clone(), life));
            self.offers.sent(id, bytes, self.clock.wall_span(life));
        }
        self.commands.push(record);
        self.by_id.insert(id, index);
        index
    }

    /// Signs and sends a command; returns its record index.
    pub fn send_command(&mut self, c: Command, life: f64) -> usize {
        let sealed = self.seal_command(c, life);
        self.send_sealed(sealed)
    }

    /// Signs a command with the next sequence number, without sending it (a ground
    /// command server journals the bytes first: what it radiates survives its restart).
    pub fn seal_command(&mut self, c: Command, life: f64) -> Sealed {
        let id = MessageId::random();
        let seq = self.next_seq;
        self.next_seq += 1;
        let h = Header {
            id,
            seq,
            sender: Sender::Ground,
            t: self.clock.now(),
            prio: Priority::Command,
            life,
        };
        let bytes = Envelope::seal_for_link(h, &Payload::Command(c.clone()), &self.key);
        Sealed {
            id,
            seq,
            t: h.t,
            life,
            bytes,
            command: c,
        }
    }

    /// Sends a command signed by [`Station::seal_command`]; returns its record index.
    pub fn send_sealed(&mut self, s: Sealed) -> usize {
        let description = s.command.describe();
        if let (Some(r), Command::KeepOut { zones }) = (self.rrd.as_mut(), &s.command) {
            r.keep_out(s.t, zones);
        }
        self.last_sent = Some((s.seq, s.bytes.clone()));
        let i = self.publish(s.id, s.bytes, s.life, description, None, s.seq);
        self.commands[i].command = Some(s.command);
        i
    }

    /// Records what an operator did into the MCAP recording, if there is one.
    pub fn record_operation(
        &mut self,
        op: &str,
        operator: &str,
        request: Option<u64>,
        seq: Option<u64>,
        description: &str,
        detail: &str,
    ) {
        let o = crate::recording::Operation {
            mission_t: self.clock.now(),
            op: op.into(),
            operator: operator.into(),
            site: self.site.clone(),
            request,
            seq,
            description: description.into(),
            detail: detail.into(),
        };
        if let Some(r) = &mut self.recorder {
            r.operation(&o);
        }
    }

    /// Sends a deliberately faulty command (rehearsing the rover's refusals).
    pub fn send_injection(
        &mut self,
        inj: shared::scenario::operations::Injection,
        life: f64,
    ) -> usize {
        use shared::scenario::operations::Injection as I;
        let id = MessageId::random();
        let now = self.clock.now();
        let mode = Payload::Command(Command::Mode {
            mode: shared::protocol::ModeCommand::Pause,
        });
        let seq = self.next_seq;
        let header = |seq| Header {
            id,
            seq,
            sender: Sender::Ground,
            t: now,
            prio: Priority::Command,
            life,
        };
        let (bytes, desc, code, seq) = match inj {
            I::BadTag => {
                // A forger on the ground network, without the mission's keys: the link
                // refuses it (the hop tag does not verify) before it costs the rover
                // anything.
                self.next_seq += 1;
                let forged = Keyring {
                    command: MissionKey::generate(),
                    hop: MissionKey::generate(),
                };
                (
                    Envelope::seal_for_link(header(seq), &mode, &forged),
                    "fault: forged (keys that are not the mission's)",
                    "bad_tag",
                    seq,
                )
            }
            I::Replay => {
                let old = self.last_sent.as_ref().map(|(s, _)| *s).unwrap_or(1);
                (
                    Envelope::seal_for_link(header(old), &mode, &self.key),
                    "fault: reused sequence number",
                    "replay",
                    old,
                )
            }
            I::Malformed => {
                self.next_seq += 1;
                let mut env = Envelope {
                    v: shared::protocol::SCHEMA_VERSION,
                    id,
                    seq,
                    sender: Sender::Ground,
                    t: now,
                    prio: Priority::Command,
                    life,
                    kind: shared::protocol::PayloadKind::Command,
                    body: b"\xa1\x64type\x65bogus".to_vec(),
                    tag: Vec::new(),
                    hop: None,
                };
                env.set_tag(&self.key.command);
                env.set_hop_tag(&self.key.hop);
                (
                    env.encode(),
                    "fault: malformed payload",
                    "malformed_payload",
                    seq,
                )
            }
            I::UnknownVersion => {
                self.next_seq += 1;
                let mut env = match Envelope::decode_unverified(&Envelope::seal_for_link(
                    header(seq),
                    &mode,
                    &self.key,
                )) {
                    Ok(e) => e,
                    Err(_) => return usize::MAX,
                };
                env.v = 99;
                env.set_tag(&self.key.command);
                env.set_hop_tag(&self.key.hop);
                (
                    env.encode(),
                    "fault: unknown schema version 99",
                    "unknown_version",
                    seq,
                )
            }
            I::Oversized => {
                self.next_seq += 1;
                let big = Payload::Command(Command::Goal {
                    goal: shared::protocol::GoalImage {
                        label: "oversized".into(),
                        png: vec![0u8; shared::protocol::MAX_ENVELOPE_BYTES + 16],
                        at: None,
                    },
                });
                (
                    Envelope::seal_for_link(header(seq), &big, &self.key),
                    "fault: oversized envelope",
                    "oversized",
                    seq,
                )
            }
            I::OutOfRange => {
                self.next_seq += 1;
                let mut s = shared::protocol::RiskSettings::default();
                s.gamma = f64::NAN;
                let p = Payload::Command(Command::RiskSettings { settings: s });
                (
                    Envelope::seal_for_link(header(seq), &p, &self.key),
                    "fault: gamma = NaN",
                    "out_of_range",
                    seq,
                )
            }
        };
        self.publish(
            id,
            bytes,
            life,
            desc.to_string(),
            Some(code.to_string()),
            seq,
        )
    }

    /// Handles everything received so far; re-offers what the link has not taken.
    pub fn poll(&mut self) {
        if let Some(r) = &mut self.recorder {
            r.flush_if_due();
        }
        for (_, bytes) in self.offers.due() {
            let _ = self.uplink.put(bytes).wait();
        }
        while let Ok(Some(s)) = self.reports.try_recv() {
            let bytes = s.payload().to_bytes().to_vec();
            let now = self.clock.now();
            if let Some(r) = &mut self.recorder {
                r.link_report(&bytes);
            }
            let Ok(o) = Envelope::open(&bytes, &self.key.hop) else {
                continue;
            };
            self.heard_link(o.envelope.seq, None);
            let Payload::LinkReport(r) = o.payload else {
                continue;
            };
            self.offers.on_report(&r);
            if !matches!(
                r.event,
                BundleEvent::CustodyAccepted | BundleEvent::Radiated { .. }
            ) {
                self.unsettled.remove(&r.bundle_id);
            }
            let Some(&i) = self.by_id.get(&r.bundle_id) else {
                continue;
            };
            self.commands[i].on_link_event(now, &r.event);
        }
        while let Ok(Some(s)) = self.status.try_recv() {
            let bytes = s.payload().to_bytes();
            if let Ok(o) = Envelope::open(&bytes, &self.key.hop)
                && let Payload::LinkStatus(st) = o.payload
            {
                self.heard_link(o.envelope.seq, Some(st.started_at));
                if let Some(r) = &mut self.recorder {
                    r.link_status(o.envelope.t, &st);
                }
                if let Some(tap) = &mut self.heard.tap {
                    tap.push((
                        self.clock.now(),
                        shared::protocol::Opened {
                            envelope: o.envelope.clone(),
                            payload: Payload::LinkStatus(st.clone()),
                        },
                    ));
                }
                self.heard.link_status = Some(*st);
            }
        }
        while let Ok(Some(s)) = self.downlink.try_recv() {
            let bytes = s.payload().to_bytes().to_vec();
            self.on_downlink(bytes);
        }
    }

    /// Takes a downlink bundle that another ground site heard (its archive): checked
    /// end to end with the mission key like one from the link, then heard as if it had
    /// come from the link (no hop acknowledgement: the link is not waiting for one).
    /// Returns whether it was new here.
    pub fn import(&mut self, bytes: Vec<u8>) -> bool {
        let before = self.heard.downlink_bundles;
        self.receive(bytes, false);
        self.heard.downlink_bundles > before
    }

    fn on_downlink(&mut self, bytes: Vec<u8>) {
        self.receive(bytes, true);
    }

    fn receive(&mut self, bytes: Vec<u8>, from_link: bool) {
        let now = self.clock.now();
        let o = match Envelope::open(&bytes, &self.key.command) {
            Ok(o) => o,
            Err(e) => {
                self.heard.rejected_downlink += 1;
                tracing::warn!("ignored a downlink bundle: {e}");
                return;
            }
        };
        if !from_link {
            if !self.first_heard(o.envelope.id) {
                return;
            }
            return self.heard_bundle(now, &bytes, o);
        }
        // Hop acknowledgement to the link, also for duplicates (our earlier ack may be lost).
        let h = Header {
            id: MessageId::random(),
            seq: 0,
            sender: Sender::Ground,
            t: now,
            prio: Priority::Command,
            life: 3600.0,
        };
        let ack = Envelope::seal(
            h,
            &Payload::HopAck(HopAck {
                ids: vec![o.envelope.id],
            }),
            &self.key.hop,
        );
        let _ = self.hop_ack.put(ack).wait();
        if !self.first_heard(o.envelope.id) {
            self.heard.downlink_duplicates += 1;
            return;
        }
        self.heard_bundle(now, &bytes, o);
    }

    /// Whether downlink bundle `id` is heard for the first time (then remembered).
    fn first_heard(&mut self, id: MessageId) -> bool {
        if self.seen_downlink.get(&id).is_some() {
            return false;
        }
        self.seen_downlink.insert(id, ());
        true
    }

    /// A new, authenticated downlink bundle, heard at `now`.
    fn heard_bundle(&mut self, now: f64, bytes: &[u8], o: shared::protocol::Opened) {
        self.heard.downlink_bundles += 1;
        self.heard
            .arrivals
            .push((now, o.envelope.kind, o.envelope.t, o.envelope.prio));
        if let Some(r) = &mut self.recorder {
            r.received(bytes, &o);
        }
        if let Some(r) = &mut self.rrd {
            r.received(now, &o);
        }
        if let Some(tap) = &mut self.heard.tap {
            tap.push((now, o.clone()));
        }
        match o.payload {
            Payload::Ack(a) => {
                self.heard.acks.push(a.clone());
                let Some(i) = a.command_id.and_then(|id| self.by_id.get(&id).copied()) else {
                    tracing::info!("answer to an unknown command: {:?}", a.status);
                    return;
                };
                self.commands[i].on_answer(now, &a);
            }
            Payload::Telemetry(t) => {
                let key = (o.envelope.t, o.envelope.seq);
                let h = &mut self.heard;
                let k = h
                    .telemetry_gen
                    .partition_point(|x| x.0 < key.0 || (x.0 == key.0 && x.1 <= key.1));
                if k < h.telemetry_gen.len() {
                    h.telemetry_out_of_order += 1;
                }
                h.telemetry_gen.insert(k, key);
                h.telemetry.insert(k, *t);
            }
            Payload::Event(e) => {
                // The rover's `command_applied` event says what its `applied` answer says.
                // They are separate bundles: when the answer's transmission is lost late
                // in a pass, its retransmission waits for the next pass, and the event
                // may have come through.
                if e.kind == shared::protocol::EventKind::CommandApplied
                    && let Some(i) = e.command_id.and_then(|id| self.by_id.get(&id).copied())
                {
                    self.commands[i].on_applied_event(o.envelope.t);
                }
                self.heard.events.push((o.envelope.t, e))
            }
            Payload::PredictionState(p) => {
                if self.heard.planner_states.len() >= MAX_PLANNER_STATES {
                    self.heard.planner_states.remove(0);
                }
                self.heard.planner_states.push((now, p));
            }
            _ => {}
        }
    }

    /// Keeps at most the newest `max` telemetry messages, events and answers in memory (a
    /// long-running server archives them on disk).
    pub fn trim_heard(&mut self, max: usize) {
        let h = &mut self.heard;
        if h.telemetry.len() > max {
            let n = h.telemetry.len() - max;
            h.telemetry.drain(..n);
            h.telemetry_gen.drain(..n);
        }
        if h.events.len() > max {
            h.events.drain(..h.events.len() - max);
        }
        if h.acks.len() > max {
            h.acks.drain(..h.acks.len() - max);
        }
        if h.arrivals.len() > max {
            h.arrivals.drain(..h.arrivals.len() - max);
        }
    }

    /// Publishes raw bytes on the uplink (tests of the rover's refusals), tracked as a
    /// command under `id` if given.
    pub fn publish_raw(&mut self, bytes: Vec<u8>) {
        let _ = self.uplink.put(bytes).wait();
    }

    pub fn close(self) {
        let _ = self.session.close().wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// After a partition the link's custody report can be lost (dropped while its side of
    /// the connection was congested) and the bundle delivered before the next offer; the
    /// link then answers that offer with the delivery. The record still shows every stage
    /// the bundle went through, never "sent" for a bundle the rover has.
    #[test]
    fn a_later_stage_implies_the_custody_whose_report_was_lost() {
        let mut r = CommandRecord::default();
        r.on_link_event(12.0, &BundleEvent::Delivered { receiver_t: 11.5 });
        assert_eq!(
            (r.custody, r.radiated, r.attempts),
            (Some(12.0), Some(12.0), 1)
        );
        assert_eq!(r.stage(), "in flight");

        // A report heard in order keeps its own time: later reports do not move it.
        let mut r = CommandRecord::default();
        r.on_link_event(3.0, &BundleEvent::CustodyAccepted);
        r.on_link_event(
            4.0,
            &BundleEvent::Radiated {
                attempt: 2,
                eta: 9.0,
            },
        );
        r.on_link_event(9.0, &BundleEvent::Delivered { receiver_t: 8.9 });
        assert_eq!(
            (r.custody, r.radiated, r.attempts),
            (Some(3.0), Some(4.0), 2)
        );

        let mut r = CommandRecord::default();
        r.on_link_event(5.0, &BundleEvent::Expired);
        assert_eq!((r.custody, r.radiated), (Some(5.0), None));
        assert_eq!(r.stage(), "expired");

        let mut r = CommandRecord::default();
        r.on_link_event(6.0, &BundleEvent::Unconfirmed);
        assert_eq!((r.custody, r.radiated), (Some(6.0), Some(6.0)));

        // A refusal may come before custody (queue full) or after (evicted): no custody
        // is invented.
        let mut r = CommandRecord::default();
        r.on_link_event(
            7.0,
            &BundleEvent::Refused {
                reason: "queue full".into(),
            },
        );
        assert_eq!((r.custody, r.stage()), (None, "refused"));
    }
}
