//! Command reception: authentication, replay protection, ordering, validation,
//! journaling, and the accepted command state the autonomy runs on.
//!
//! Order of checks for every received bundle (the first failure decides the answer):
//!
//! 1. size, CBOR envelope, schema version and authentication tag: a bundle that fails
//!    one of these is not the ground's, and is dropped **without a journal write or an
//!    answer** (counted in [`CommandGate::unauthenticated`], logged at a bounded rate),
//!    and the process does not acknowledge it to the link either;
//! 2. payload decoding and value ranges ([`Envelope::open`]);
//! 3. a message id already answered gets `duplicate` (nothing is done again; the process
//!    offers its first answer again, see [`Reply::Duplicate`]);
//! 4. the sender is the ground and the payload is a command;
//! 5. the sequence number against the sender's anti-replay window (as IPsec's, RFC
//!    4303 section 3.4.3): a number already used is a replay, one older than the window
//!    is stale; a number inside the window that was not used yet is accepted, because
//!    the link may reorder and retransmit;
//! 6. the command's lifetime has not run out;
//! 7. ordering: a command older than one of its class already accepted
//!    ([`command_class`]) is refused as `superseded`: the newest command of a kind is
//!    the one in force, whatever order the link delivered them in;
//! 8. a goal inside a keep-out zone in force is refused.
//!
//! An accepted command is journaled (fsync) before it is answered and before the bundle
//! is acknowledged to the link, and takes effect at the next control cycle
//! ([`CommandGate::apply_pending`]), which answers `applied`, or `expired` when its
//! lifetime ran out first (a rover that was down).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use shared::bounded::BoundedMap;
use shared::throttle::Throttle;

use sha2::{Digest, Sha256};
use shared::protocol::{
    AckStatus, Command, CommandAck, Envelope, Event, EventKind, GoalImage, KeepOutZone, MessageId,
    MissionKey, ModeCommand, Payload, ProtocolError, RiskSettings, RoverMode, Sender,
};

use crate::journal::{AutonomyChange, Damage, Journal, JournalError, Record};

/// Width of the anti-replay window, sequence numbers.
pub const REPLAY_WINDOW: u64 = 1024;

/// Why the rover could not start from its journal.
#[derive(Debug, thiserror::Error)]
pub enum GateError {
    #[error(transparent)]
    Journal(#[from] JournalError),
    #[error(
        "journal record {index}: an accepted command no longer verifies ({detail}); was the mission key changed?"
    )]
    Replay { index: usize, detail: String },
}

/// Anti-replay window of one sender.
#[derive(Debug, Clone, Default)]
pub struct ReplayWindow {
    highest: u64,
    seen: std::collections::BTreeSet<u64>,
    /// Every number up to here counts as used (after a damaged journal was salvaged).
    floor: u64,
}

/// Verdict of the window on a sequence number.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SeqVerdict {
    Fresh,
    Replayed,
    Stale { highest: u64 },
}

impl ReplayWindow {
    pub fn check(&self, seq: u64) -> SeqVerdict {
        if seq == 0 || seq <= self.floor {
            return SeqVerdict::Stale {
                highest: self.highest,
            };
        }
        if seq + REPLAY_WINDOW <= self.highest {
            return SeqVerdict::Stale {
                highest: self.highest,
            };
        }
        if self.seen.contains(&seq) {
            SeqVerdict::Replayed
        } else {
            SeqVerdict::Fresh
        }
    }

    pub fn mark(&mut self, seq: u64) {
        self.seen.insert(seq);
        self.highest = self.highest.max(seq);
        let floor = self.highest.saturating_sub(REPLAY_WINDOW);
        while let Some(&first) = self.seen.first() {
            if first > floor {
                break;
            }
            self.seen.remove(&first);
        }
    }

    pub fn highest(&self) -> u64 {
        self.highest
    }
}

/// The accepted command state the autonomy runs on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommandState {
    pub mode: RoverMode,
    pub settings: RiskSettings,
    /// Goal route (one goal = a route of one).
    pub route: Vec<GoalImage>,
    /// Index of the current subgoal.
    pub route_index: usize,
    /// Goal and route commands applied so far: the autonomy's route id
    /// ([`crate::executive::Goal::route`]).
    #[serde(default)]
    pub route_epoch: u64,
    /// The commanded keep-out zones (each applies until its expiry).
    pub keep_out: Vec<KeepOutZone>,
    /// Planner-state downlinks asked for (each `prediction_state` command adds one; the
    /// autonomy sends one at the next planning cycle after the count grows).
    pub prediction_requests: u64,
    /// The commanded period of the planner-state downlink, mission seconds (`None`: on
    /// request only).
    pub prediction_period_s: Option<f64>,
}

impl Default for CommandState {
    fn default() -> Self {
        Self {
            mode: RoverMode::Idle,
            settings: RiskSettings::default(),
            route: Vec::new(),
            route_index: 0,
            route_epoch: 0,
            keep_out: Vec::new(),
            prediction_requests: 0,
            prediction_period_s: None,
        }
    }
}

impl CommandState {
    /// Applies one accepted command.
    pub fn apply(&mut self, c: &Command) {
        match c {
            Command::Goal { goal } => {
                self.route = vec![goal.clone()];
                self.route_index = 0;
                self.route_epoch += 1;
            }
            Command::Route { goals } => {
                self.route = goals.clone();
                self.route_index = 0;
                self.route_epoch += 1;
            }
            Command::RiskSettings { settings } => self.settings = settings.clone(),
            Command::KeepOut { zones } => self.keep_out = zones.clone(),
            Command::PredictionState { period_s } => {
                self.prediction_requests += 1;
                self.prediction_period_s = *period_s;
            }
            Command::Mode { mode } => {
                self.mode = match (mode, self.mode) {
                    (ModeCommand::Start, RoverMode::SafeStopped) => RoverMode::SafeStopped,
                    (ModeCommand::Start, _) => RoverMode::Driving,
                    (ModeCommand::Pause, RoverMode::SafeStopped) => RoverMode::SafeStopped,
                    (ModeCommand::Pause, _) => RoverMode::Paused,
                    (ModeCommand::SafeStop, _) => RoverMode::SafeStopped,
                    (ModeCommand::Resume, _) => RoverMode::Driving,
                }
            }
        }
    }

    /// Applies a change the autonomy made by itself.
    pub fn apply_autonomy(&mut self, change: &AutonomyChange) {
        match change {
            AutonomyChange::SubgoalReached { route_index } => {
                if *route_index == self.route_index && self.route_index < self.route.len() {
                    self.route_index += 1;
                    if self.route_index >= self.route.len() {
                        self.mode = RoverMode::Idle;
                    }
                }
            }
            AutonomyChange::SafeStopped { .. } => self.mode = RoverMode::SafeStopped,
        }
    }

    /// The current subgoal, if any.
    pub fn current_goal(&self) -> Option<&GoalImage> {
        self.route.get(self.route_index)
    }

    /// Names of the keep-out zones active at mission time `t`.
    pub fn keep_out_names(&self, t: f64) -> Vec<String> {
        self.keep_out
            .iter()
            .filter(|z| z.active(t))
            .map(|z| z.name.clone())
            .collect()
    }
}

/// The first goal of `goals` whose known position lies inside one of `zones` active at
/// `t`: the reason a command with it is refused.
pub fn goal_in_keep_out(goals: &[GoalImage], zones: &[KeepOutZone], t: f64) -> Option<String> {
    for g in goals {
        let Some(at) = g.at else { continue };
        if let Some(z) = zones
            .iter()
            .find(|z| z.active(t) && risk::keep_out::contains(&z.polygon, at))
        {
            return Some(format!(
                "goal '{}' at ({:.2}, {:.2}) lies inside keep-out zone '{}'",
                g.label, at[0], at[1], z.name
            ));
        }
    }
    None
}

/// Something the rover must send after handling a bundle.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    Ack(CommandAck),
    Event(Event),
    /// A copy of a command answered before: the process offers the answer it sent then
    /// again (same bundle id, so the link does not carry it twice) and sends this
    /// `duplicate` answer only when it no longer holds that one.
    Duplicate(CommandAck),
}

/// What the gate made of a received bundle.
#[derive(Debug, Clone, PartialEq)]
pub enum Handled {
    /// Not authenticated (not an envelope, unknown version, oversized, bad tag): nothing
    /// was journaled, nothing is answered, and the bundle must not be acknowledged to
    /// the link (its id may be a real command's).
    Unauthenticated { code: &'static str },
    /// Authenticated: acknowledge it to the link, then send these answers.
    Answered(Vec<Reply>),
}

impl Handled {
    /// The answers (none for an unauthenticated bundle).
    pub fn replies(self) -> Vec<Reply> {
        match self {
            Handled::Unauthenticated { .. } => Vec::new(),
            Handled::Answered(r) => r,
        }
    }
}

/// Commands of one class supersede each other: a command older (by sequence number)
/// than one of its class already accepted is refused as `superseded`, so a copy that
/// was delayed by loss can never undo a newer command.
pub fn command_class(c: &Command) -> &'static str {
    match c {
        Command::Goal { .. } | Command::Route { .. } => "goal",
        Command::RiskSettings { .. } => "risk_settings",
        Command::Mode { .. } => "mode",
        Command::KeepOut { .. } => "keep_out",
        Command::PredictionState { .. } => "prediction_state",
    }
}

/// Message ids remembered to answer duplicates (oldest forgotten first).
pub const MAX_ANSWERED: usize = 65_536;
/// Journal records after which the gate compacts its journal into a snapshot.
pub const COMPACT_AFTER_RECORDS: u64 = 4096;

/// An accepted command waiting for the next control cycle.
#[derive(Debug, Clone)]
struct Pending {
    id: MessageId,
    command: Command,
    expires_at: f64,
    envelope: Vec<u8>,
}

/// The gate's whole state, as a journal snapshot (compaction).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    pub state: CommandState,
    pub window_highest: u64,
    pub window_seen: Vec<u64>,
    pub window_floor: u64,
    pub answered: Vec<(MessageId, String)>,
    pub latest: Vec<(String, u64)>,
    /// Accepted, not yet applied commands, as their envelopes.
    pub pending: Vec<serde_bytes::ByteBuf>,
    pub seq_floor: u64,
    pub accepted: u64,
    pub rejected: u64,
}

/// Receives commands: checks, journals, answers, and holds the accepted state.
pub struct CommandGate {
    key: MissionKey,
    journal: Journal,
    window: ReplayWindow,
    /// How each command id was answered (bounded, [`MAX_ANSWERED`]).
    answered: BoundedMap<MessageId, String>,
    /// Highest accepted sequence number per [`command_class`].
    latest: BTreeMap<String, u64>,
    /// State with every applied command.
    pub state: CommandState,
    /// Accepted, not yet applied (in arrival order).
    pending: Vec<Pending>,
    pub accepted: u64,
    pub rejected: u64,
    /// Bundles refused before authentication (not journaled, not answered) since start.
    pub unauthenticated: u64,
    /// Downlink sequence numbers below this may have been used before a restart.
    pub seq_floor: u64,
    /// What was wrong with the journal at start-up (for the ground).
    pub damage: Option<Damage>,
    log: Throttle,
}

fn digest(bytes: &[u8]) -> String {
    hex::encode(&Sha256::digest(bytes)[..8])
}

impl CommandGate {
    /// Opens the journal in `state_dir` and rebuilds the accepted state from it. A
    /// damaged journal is salvaged (see [`crate::journal`]); the rover then comes up
    /// safe-stopped and every sequence number the journal's head names stays used.
    pub fn open(state_dir: &Path, key: MissionKey) -> Result<CommandGate, GateError> {
        let (journal, records, damage) = Journal::open(state_dir)?;
        let mut g = CommandGate {
            key,
            journal,
            window: ReplayWindow::default(),
            answered: BoundedMap::new(MAX_ANSWERED),
            latest: BTreeMap::new(),
            state: CommandState::default(),
            pending: Vec::new(),
            accepted: 0,
            rejected: 0,
            unauthenticated: 0,
            seq_floor: 1,
            damage: None,
            log: Throttle::default(),
        };
        // Replay in journal order: a command takes effect at its `applied` record, an
        // autonomy change at its own, so the state is the one the rover had.
        let mut accepted: Vec<Pending> = Vec::new();
        for (index, r) in records.iter().enumerate() {
            match r {
                Record::Accepted { envelope, .. } => {
                    let p = g.reopen(envelope, index)?;
                    g.answered.insert(p.id, "accepted".into());
                    g.accepted += 1;
                    accepted.push(p);
                }
                Record::Rejected { id, .. } => {
                    g.rejected += 1;
                    if let Some(id) = id {
                        g.answered.insert(*id, "rejected".into());
                        // Accepted, then refused at application (its lifetime ended).
                        accepted.retain(|p| p.id != *id);
                    }
                }
                Record::Applied { id, .. } => {
                    if let Some(k) = accepted.iter().position(|p| p.id == *id) {
                        let p = accepted.remove(k);
                        g.state.apply(&p.command);
                    }
                }
                Record::SeqReserve { next_seq } => g.seq_floor = g.seq_floor.max(*next_seq),
                Record::Autonomy { change, .. } => g.state.apply_autonomy(change),
                Record::Snapshot { state, .. } => {
                    let s: Snapshot =
                        ciborium::from_reader(state.as_slice()).map_err(|e| GateError::Replay {
                            index,
                            detail: format!("snapshot does not decode: {e}"),
                        })?;
                    g.state = s.state.clone();
                    g.window = ReplayWindow {
                        highest: s.window_highest,
                        seen: s.window_seen.iter().copied().collect(),
                        floor: s.window_floor,
                    };
                    g.answered = BoundedMap::new(MAX_ANSWERED);
                    for (id, how) in &s.answered {
                        g.answered.insert(*id, how.clone());
                    }
                    g.latest = s.latest.iter().cloned().collect();
                    accepted.clear();
                    for e in &s.pending {
                        accepted.push(g.reopen(e, index)?);
                    }
                    g.seq_floor = g.seq_floor.max(s.seq_floor);
                    g.accepted = s.accepted;
                    g.rejected = s.rejected;
                }
                Record::Recovered { .. } => {}
            }
        }
        g.pending = accepted;
        if let Some(d) = &damage
            && !d.torn
        {
            // Records were lost: keep every number the head names as used, and stop
            // until the ground has looked.
            let head = g.journal.head();
            g.seq_floor = g.seq_floor.max(head.seq_floor);
            g.window.floor = g.window.floor.max(head.command_seq);
            g.record_autonomy(
                AutonomyChange::SafeStopped {
                    reason: "the command journal was damaged and salvaged at start-up".into(),
                },
                f64::NAN,
            )?;
        }
        g.damage = damage;
        if g.journal.records() > COMPACT_AFTER_RECORDS {
            g.compact()?;
        }
        Ok(g)
    }

    /// Re-opens a journaled command envelope (and marks its number used).
    fn reopen(&mut self, envelope: &[u8], index: usize) -> Result<Pending, GateError> {
        let o = Envelope::open(envelope, &self.key).map_err(|e| GateError::Replay {
            index,
            detail: e.to_string(),
        })?;
        let Payload::Command(c) = o.payload else {
            return Err(GateError::Replay {
                index,
                detail: "not a command".into(),
            });
        };
        self.window.mark(o.envelope.seq);
        let class = command_class(&c).to_string();
        let e = self.latest.entry(class).or_insert(0);
        *e = (*e).max(o.envelope.seq);
        Ok(Pending {
            id: o.envelope.id,
            command: c,
            expires_at: o.envelope.expires_at(),
            envelope: envelope.to_vec(),
        })
    }

    pub fn journal_records(&self) -> u64 {
        self.journal.records()
    }

    pub fn journal_bytes(&self) -> u64 {
        self.journal.bytes()
    }

    /// Replaces the journal by one snapshot of the gate's state.
    pub fn compact(&mut self) -> Result<(), JournalError> {
        let snap = Snapshot {
            state: self.state.clone(),
            window_highest: self.window.highest,
            window_seen: self.window.seen.iter().copied().collect(),
            window_floor: self.window.floor,
            answered: self
                .answered
                .iter()
                .map(|(id, how)| (*id, how.clone()))
                .collect(),
            latest: self.latest.iter().map(|(k, v)| (k.clone(), *v)).collect(),
            pending: self
                .pending
                .iter()
                .map(|p| serde_bytes::ByteBuf::from(p.envelope.clone()))
                .collect(),
            seq_floor: self.seq_floor,
            accepted: self.accepted,
            rejected: self.rejected,
        };
        let before = self.journal.records();
        let mut state = Vec::new();
        ciborium::into_writer(&snap, &mut state).map_err(|e| JournalError::Io {
            path: self.journal.path().display().to_string(),
            source: std::io::Error::other(format!("encoding a snapshot: {e}")),
        })?;
        self.journal.rewrite(&[Record::Snapshot {
            seq_floor: snap.seq_floor,
            command_seq: snap.window_highest,
            state,
        }])?;
        tracing::info!("journal compacted: {before} records into one snapshot");
        Ok(())
    }

    fn append(&mut self, rec: &Record) -> Result<(), JournalError> {
        self.journal.append(rec)?;
        if self.journal.records() > COMPACT_AFTER_RECORDS {
            self.compact()?;
        }
        Ok(())
    }

    /// Reserves downlink sequence numbers up to `next_seq` (journaled).
    pub fn reserve_seq(&mut self, next_seq: u64) -> Result<(), JournalError> {
        self.append(&Record::SeqReserve { next_seq })?;
        self.seq_floor = next_seq;
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn reject(
        &mut self,
        now: f64,
        id: Option<MessageId>,
        seq: Option<u64>,
        dig: String,
        code: &str,
        reason: String,
    ) -> Result<Handled, JournalError> {
        tracing::warn!(
            "rejected command {}: {code}: {reason}",
            id.map(|i| i.short())
                .unwrap_or_else(|| format!("digest {dig}"))
        );
        self.append(&Record::Rejected {
            t: now,
            id,
            seq,
            code: code.into(),
            reason: reason.clone(),
        })?;
        self.rejected += 1;
        if let Some(id) = id {
            self.answered.insert(id, "rejected".into());
        }
        Ok(Handled::Answered(rejection(
            id, seq, dig, code, reason, now,
        )))
    }

    /// Handles one received bundle at mission time `now`. Errors only when the journal
    /// cannot be written: the command is then neither accepted nor answered, and must
    /// not be acknowledged to the link, which sends it again.
    pub fn handle(&mut self, bytes: &[u8], now: f64) -> Result<Handled, JournalError> {
        let dig = digest(bytes);
        let opened = match Envelope::open(bytes, &self.key) {
            Ok(o) => o,
            Err(e) => {
                if matches!(
                    e,
                    ProtocolError::Oversized { .. }
                        | ProtocolError::Malformed(_)
                        | ProtocolError::UnknownVersion { .. }
                        | ProtocolError::BadTag
                ) {
                    // Nothing the ground made: no journal write, no answer.
                    self.unauthenticated += 1;
                    if let Some(held) = self.log.allow() {
                        tracing::warn!(
                            "dropped an unauthenticated bundle (digest {dig}): {}: {e} ({held} more held back since the last such line)",
                            e.code()
                        );
                    }
                    return Ok(Handled::Unauthenticated { code: e.code() });
                }
                // Authenticated, but the payload or its values are wrong.
                let (id, seq) = match Envelope::decode_unverified(bytes) {
                    Ok(env) => (Some(env.id), Some(env.seq)),
                    Err(_) => (None, None),
                };
                if let Some(id) = id
                    && let Some(original) = self.answered.get(&id)
                {
                    return Ok(Handled::Answered(vec![duplicate(
                        id, seq, dig, original, now,
                    )]));
                }
                return self.reject(now, id, seq, dig, e.code(), e.to_string());
            }
        };
        let env = &opened.envelope;
        let (id, seq) = (env.id, env.seq);
        if let Some(original) = self.answered.get(&id) {
            tracing::info!(
                "duplicate of command {} ({original}); not processed again",
                id.short()
            );
            return Ok(Handled::Answered(vec![duplicate(
                id,
                Some(seq),
                dig,
                original,
                now,
            )]));
        }
        if env.sender != Sender::Ground {
            let reason = format!(
                "commands must come from the ground, this one says sender={}",
                env.sender.as_str()
            );
            return self.reject(now, Some(id), Some(seq), dig, "wrong_sender", reason);
        }
        let Payload::Command(command) = opened.payload else {
            let reason = format!("expected a command, got a {} payload", env.kind.as_str());
            return self.reject(now, Some(id), Some(seq), dig, "not_a_command", reason);
        };
        match self.window.check(seq) {
            SeqVerdict::Fresh => {}
            SeqVerdict::Replayed => {
                let reason =
                    format!("sequence number {seq} was already used by another command (replay)");
                return self.reject(now, Some(id), Some(seq), dig, "replay", reason);
            }
            SeqVerdict::Stale { highest } => {
                let reason = format!(
                    "sequence number {seq} is older than the anti-replay window (highest seen {highest}, window {REPLAY_WINDOW})"
                );
                return self.reject(now, Some(id), Some(seq), dig, "stale", reason);
            }
        }
        if env.expires_at() < now {
            let reason = format!(
                "lifetime ended at mission time {:.1} s, received at {now:.1} s",
                env.expires_at()
            );
            return self.reject(now, Some(id), Some(seq), dig, "expired", reason);
        }
        let class = command_class(&command);
        if let Some(&newer) = self.latest.get(class)
            && newer > seq
        {
            let reason = format!(
                "a newer {class} command (sequence number {newer}) was accepted before this one (sequence number {seq}) arrived; the older one is not applied"
            );
            return self.reject(now, Some(id), Some(seq), dig, "superseded", reason);
        }
        if let Some(reason) = self.conflict(&command, now) {
            return self.reject(now, Some(id), Some(seq), dig, "goal_in_keep_out", reason);
        }
        self.append(&Record::Accepted {
            t: now,
            envelope: bytes.to_vec(),
        })?;
        self.window.mark(seq);
        self.latest.insert(class.to_string(), seq);
        self.answered.insert(id, "accepted".into());
        self.accepted += 1;
        tracing::info!(
            "accepted command {} seq {seq}: {}",
            id.short(),
            command.describe()
        );
        let detail = command.describe();
        self.pending.push(Pending {
            id,
            command,
            expires_at: env.expires_at(),
            envelope: bytes.to_vec(),
        });
        Ok(Handled::Answered(vec![
            Reply::Ack(CommandAck {
                command_id: Some(id),
                command_seq: Some(seq),
                digest: dig,
                status: AckStatus::Accepted,
                t: now,
            }),
            Reply::Event(Event {
                kind: EventKind::CommandAccepted,
                detail,
                command_id: Some(id),
            }),
        ]))
    }

    /// Why `command` cannot be accepted in the state it will meet (the applied state
    /// with the accepted, not yet applied commands): a goal inside a keep-out zone.
    fn conflict(&self, command: &Command, now: f64) -> Option<String> {
        let zones = self
            .pending
            .iter()
            .rev()
            .find_map(|p| match &p.command {
                Command::KeepOut { zones } => Some(zones.as_slice()),
                _ => None,
            })
            .unwrap_or(&self.state.keep_out);
        match command {
            Command::Goal { goal } => goal_in_keep_out(std::slice::from_ref(goal), zones, now),
            Command::Route { goals } => goal_in_keep_out(goals, zones, now),
            _ => None,
        }
    }

    /// Applies every accepted command not yet applied (called at the start of a
    /// control cycle). Journals each application and returns the `applied` answers. A
    /// command whose lifetime ended before it could take effect (the rover was down) is
    /// refused as `expired` instead.
    pub fn apply_pending(&mut self, now: f64) -> Result<Vec<Reply>, JournalError> {
        let mut out = Vec::new();
        while !self.pending.is_empty() {
            let p = self.pending[0].clone();
            if p.expires_at < now {
                let reason = format!(
                    "accepted, but its lifetime ended at mission time {:.1} s before it could take effect at {now:.1} s",
                    p.expires_at
                );
                self.append(&Record::Rejected {
                    t: now,
                    id: Some(p.id),
                    seq: None,
                    code: "expired".into(),
                    reason: reason.clone(),
                })?;
                self.pending.remove(0);
                self.rejected += 1;
                self.answered.insert(p.id, "rejected".into());
                out.extend(rejection(
                    Some(p.id),
                    None,
                    String::new(),
                    "expired",
                    reason,
                    now,
                ));
                continue;
            }
            self.append(&Record::Applied { t: now, id: p.id })?;
            self.pending.remove(0);
            self.state.apply(&p.command);
            out.push(Reply::Ack(CommandAck {
                command_id: Some(p.id),
                command_seq: None,
                digest: String::new(),
                status: AckStatus::Applied,
                t: now,
            }));
            out.push(Reply::Event(Event {
                kind: EventKind::CommandApplied,
                detail: p.command.describe(),
                command_id: Some(p.id),
            }));
        }
        Ok(out)
    }

    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Journals and applies a change the autonomy made (subgoal reached, safe stop).
    pub fn record_autonomy(
        &mut self,
        change: AutonomyChange,
        now: f64,
    ) -> Result<(), JournalError> {
        self.append(&Record::Autonomy {
            t: now,
            change: change.clone(),
        })?;
        self.state.apply_autonomy(&change);
        Ok(())
    }
}

fn rejection(
    id: Option<MessageId>,
    seq: Option<u64>,
    dig: String,
    code: &str,
    reason: String,
    now: f64,
) -> Vec<Reply> {
    vec![
        Reply::Ack(CommandAck {
            command_id: id,
            command_seq: seq,
            digest: dig,
            status: AckStatus::Rejected {
                code: code.into(),
                reason: reason.clone(),
            },
            t: now,
        }),
        Reply::Event(Event {
            kind: EventKind::CommandRejected,
            detail: format!("{code}: {reason}"),
            command_id: id,
        }),
    ]
}

fn duplicate(id: MessageId, seq: Option<u64>, dig: String, original: &str, now: f64) -> Reply {
    Reply::Duplicate(CommandAck {
        command_id: Some(id),
        command_seq: seq,
        digest: dig,
        status: AckStatus::Duplicate {
            original: original.to_string(),
        },
        t: now,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use shared::protocol::Priority;
    use shared::protocol::envelope::Header;

    fn tmpdir(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("rgd-gate-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn cmd(key: &MissionKey, seq: u64, c: Command) -> Vec<u8> {
        let h = Header {
            id: MessageId::random(),
            seq,
            sender: Sender::Ground,
            t: 0.0,
            prio: Priority::Command,
            life: 1e6,
        };
        Envelope::seal(h, &Payload::Command(c), key)
    }

    fn status(h: &Handled) -> AckStatus {
        let Handled::Answered(r) = h else {
            panic!("not answered: {h:?}")
        };
        match &r[0] {
            Reply::Ack(a) | Reply::Duplicate(a) => a.status.clone(),
            Reply::Event(_) => panic!("event first"),
        }
    }

    #[test]
    fn window_accepts_reordering_and_refuses_replays() {
        let mut w = ReplayWindow::default();
        w.mark(5);
        assert_eq!(w.check(3), SeqVerdict::Fresh);
        assert_eq!(w.check(5), SeqVerdict::Replayed);
        w.mark(5 + REPLAY_WINDOW + 10);
        assert!(matches!(w.check(3), SeqVerdict::Stale { .. }));
    }

    #[test]
    fn accepted_state_survives_reopen() {
        let d = tmpdir("reopen");
        let key = MissionKey::generate();
        let mut s = RiskSettings::default();
        s.gamma = 0.123;
        {
            let mut g = CommandGate::open(&d, key.clone()).unwrap();
            let r = g
                .handle(
                    &cmd(
                        &key,
                        1,
                        Command::RiskSettings {
                            settings: s.clone(),
                        },
                    ),
                    1.0,
                )
                .unwrap();
            assert_eq!(status(&r), AckStatus::Accepted);
            g.apply_pending(2.0).unwrap();
            let r = g
                .handle(
                    &cmd(
                        &key,
                        2,
                        Command::Mode {
                            mode: ModeCommand::Start,
                        },
                    ),
                    3.0,
                )
                .unwrap();
            assert_eq!(status(&r), AckStatus::Accepted);
            // Not applied before the "crash".
        }
        let g = CommandGate::open(&d, key.clone()).unwrap();
        assert_eq!(g.state.settings.gamma, 0.123);
        assert_eq!(
            g.pending(),
            1,
            "accepted but unapplied command is still pending"
        );
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn duplicates_replays_and_forgeries_are_refused() {
        let d = tmpdir("refuse");
        let key = MissionKey::generate();
        let mut g = CommandGate::open(&d, key.clone()).unwrap();
        let b = cmd(
            &key,
            1,
            Command::Mode {
                mode: ModeCommand::Start,
            },
        );
        assert_eq!(status(&g.handle(&b, 0.0).unwrap()), AckStatus::Accepted);
        assert_eq!(
            status(&g.handle(&b, 0.0).unwrap()),
            AckStatus::Duplicate {
                original: "accepted".into()
            }
        );
        let replay = cmd(
            &key,
            1,
            Command::Mode {
                mode: ModeCommand::Pause,
            },
        );
        assert!(
            matches!(status(&g.handle(&replay, 0.0).unwrap()), AckStatus::Rejected { code, .. } if code == "replay")
        );
        let forged = cmd(
            &MissionKey::generate(),
            9,
            Command::Mode {
                mode: ModeCommand::Pause,
            },
        );
        // Forgeries and garbage cost no journal write and no answer.
        let records = g.journal_records();
        assert_eq!(
            g.handle(&forged, 0.0).unwrap(),
            Handled::Unauthenticated { code: "bad_tag" }
        );
        assert_eq!(
            g.handle(b"garbage", 0.0).unwrap(),
            Handled::Unauthenticated { code: "malformed" }
        );
        assert_eq!(g.journal_records(), records);
        assert_eq!(g.accepted, 1);
        assert_eq!(g.rejected, 1);
        assert_eq!(g.unauthenticated, 2);
        let _ = std::fs::remove_dir_all(&d);
    }

    fn gamma(key: &MissionKey, seq: u64, gamma: f64) -> Vec<u8> {
        let mut settings = RiskSettings::default();
        settings.gamma = gamma;
        cmd(key, seq, Command::RiskSettings { settings })
    }

    /// A risk setting whose first copy was lost arrived after a newer one and was
    /// applied last: the rover drove on with the older gamma. Now it is refused.
    #[test]
    fn an_older_command_never_overrides_a_newer_one() {
        let d = tmpdir("order");
        let key = MissionKey::generate();
        let mut g = CommandGate::open(&d, key.clone()).unwrap();
        assert_eq!(
            status(&g.handle(&gamma(&key, 20, 0.18), 1.0).unwrap()),
            AckStatus::Accepted
        );
        g.apply_pending(1.5).unwrap();
        let late = g.handle(&gamma(&key, 10, 0.12), 2.0).unwrap();
        assert!(
            matches!(status(&late), AckStatus::Rejected { code, .. } if code == "superseded"),
            "{late:?}"
        );
        // Another class is not affected.
        let start = cmd(
            &key,
            11,
            Command::Mode {
                mode: ModeCommand::Start,
            },
        );
        assert_eq!(status(&g.handle(&start, 2.0).unwrap()), AckStatus::Accepted);
        g.apply_pending(2.5).unwrap();
        assert_eq!(g.state.settings.gamma, 0.18);
        // The order survives a restart.
        drop(g);
        let mut g = CommandGate::open(&d, key.clone()).unwrap();
        let late = g.handle(&gamma(&key, 15, 0.12), 3.0).unwrap();
        assert!(matches!(status(&late), AckStatus::Rejected { code, .. } if code == "superseded"));
        let _ = std::fs::remove_dir_all(&d);
    }

    /// A command accepted before a crash whose lifetime ended while the rover was down
    /// used to be applied at restart.
    #[test]
    fn expiry_is_checked_when_a_command_takes_effect() {
        let d = tmpdir("expiry");
        let key = MissionKey::generate();
        let h = Header {
            id: MessageId::random(),
            seq: 3,
            sender: Sender::Ground,
            t: 0.0,
            prio: Priority::Command,
            life: 100.0,
        };
        let b = Envelope::seal(
            h,
            &Payload::Command(Command::Mode {
                mode: ModeCommand::Start,
            }),
            &key,
        );
        {
            let mut g = CommandGate::open(&d, key.clone()).unwrap();
            assert_eq!(status(&g.handle(&b, 50.0).unwrap()), AckStatus::Accepted);
        }
        let mut g = CommandGate::open(&d, key.clone()).unwrap();
        assert_eq!(g.pending(), 1);
        let r = g.apply_pending(500.0).unwrap();
        assert!(
            matches!(&r[0], Reply::Ack(a) if matches!(&a.status, AckStatus::Rejected { code, .. } if code == "expired")),
            "{r:?}"
        );
        assert_eq!(g.state.mode, RoverMode::Idle);
        drop(g);
        let g = CommandGate::open(&d, key).unwrap();
        assert_eq!(g.pending(), 0, "the refusal is journaled");
        let _ = std::fs::remove_dir_all(&d);
    }

    /// The journal is compacted into a snapshot and the state survives it.
    #[test]
    fn compaction_keeps_the_state_and_bounds_the_journal() {
        let d = tmpdir("compact");
        let key = MissionKey::generate();
        let mut g = CommandGate::open(&d, key.clone()).unwrap();
        let mut seq = 1;
        let mut first = Vec::new();
        for i in 0..(COMPACT_AFTER_RECORDS / 2 + 10) {
            let b = gamma(&key, seq, 0.001 * (i % 500) as f64);
            if i == 0 {
                first = b.clone();
            }
            seq += 1;
            g.handle(&b, i as f64).unwrap();
            g.apply_pending(i as f64).unwrap();
        }
        let last_gamma = g.state.settings.gamma;
        assert!(
            g.journal_records() < COMPACT_AFTER_RECORDS / 2,
            "{}",
            g.journal_records()
        );
        // One accepted, not applied, across the compaction and a restart.
        g.handle(
            &cmd(
                &key,
                seq,
                Command::Mode {
                    mode: ModeCommand::Start,
                },
            ),
            1e4,
        )
        .unwrap();
        g.compact().unwrap();
        drop(g);
        let mut g = CommandGate::open(&d, key.clone()).unwrap();
        assert_eq!(g.state.settings.gamma, last_gamma);
        assert_eq!(g.pending(), 1);
        assert!(matches!(
            status(&g.handle(&first, 2e4).unwrap()),
            AckStatus::Duplicate { .. }
        ));
        g.apply_pending(2e4).unwrap();
        assert_eq!(g.state.mode, RoverMode::Driving);
        let _ = std::fs::remove_dir_all(&d);
    }

    /// A damaged journal is salvaged: the rover comes up safe-stopped, reuses no
    /// downlink sequence number and applies no lost command a second time.
    #[test]
    fn a_damaged_journal_comes_up_safe_stopped_and_reuses_no_number() {
        let d = tmpdir("damaged");
        let key = MissionKey::generate();
        let mut sent = Vec::new();
        {
            let mut g = CommandGate::open(&d, key.clone()).unwrap();
            for s in 1..=30u64 {
                let b = gamma(&key, s, 0.01 * s as f64);
                g.handle(&b, s as f64).unwrap();
                g.apply_pending(s as f64).unwrap();
                sent.push(b);
            }
            g.reserve_seq(7000).unwrap();
        }
        let p = d.join("journal.bin");
        let len = std::fs::metadata(&p).unwrap().len();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&p)
            .unwrap()
            .set_len(len / 3)
            .unwrap();
        let mut g = CommandGate::open(&d, key.clone()).unwrap();
        assert!(g.damage.as_ref().is_some_and(|d| !d.torn));
        assert_eq!(g.state.mode, RoverMode::SafeStopped);
        assert!(g.seq_floor >= 7000);
        // A lost command delivered again (the link had it as unconfirmed) is not applied.
        let again = g.handle(&sent[25], 100.0).unwrap();
        assert!(!matches!(status(&again), AckStatus::Accepted), "{again:?}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
