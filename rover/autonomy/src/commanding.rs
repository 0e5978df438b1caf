//! Command reception: authentication, replay protection, validation, journaling, and
//! the accepted command state the autonomy runs on.
//!
//! Order of checks for every received bundle (the first failure decides the answer):
//!
//! 1. size, CBOR envelope, schema version, authentication tag, payload decoding and
//!    value ranges ([`Envelope::open`]);
//! 2. the sender is the ground and the payload is a command;
//! 3. a message id already answered gets `duplicate` (nothing is done again);
//! 4. the sequence number against the sender's anti-replay window (as IPsec's, RFC
//!    4303 section 3.4.3): a number already used is a replay, one older than the window
//!    is stale; a number inside the window that was not used yet is accepted, because
//!    the link may reorder and retransmit;
//! 5. the command's lifetime has not run out.
//!
//! An accepted command is journaled (fsync) before it is answered, and takes effect at
//! the next control cycle ([`CommandGate::apply_pending`]), which answers `applied`.

use std::collections::HashMap;
use std::path::Path;

use sha2::{Digest, Sha256};
use shared::protocol::{
    AckStatus, Command, CommandAck, Envelope, Event, EventKind, GoalImage, KeepOutZone, MessageId,
    MissionKey, ModeCommand, Payload, ProtocolError, RiskSettings, RoverMode, Sender,
};

use crate::journal::{AutonomyChange, Journal, JournalError, Record};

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
        if seq == 0 {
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
#[derive(Debug, Clone, PartialEq)]
pub struct CommandState {
    pub mode: RoverMode,
    pub settings: RiskSettings,
    /// Goal route (one goal = a route of one).
    pub route: Vec<GoalImage>,
    /// Index of the current subgoal.
    pub route_index: usize,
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
            }
            Command::Route { goals } => {
                self.route = goals.clone();
                self.route_index = 0;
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
}

/// Receives commands: checks, journals, answers, and holds the accepted state.
pub struct CommandGate {
    key: MissionKey,
    journal: Journal,
    window: ReplayWindow,
    answered: HashMap<MessageId, String>,
    /// State with every applied command.
    pub state: CommandState,
    /// Accepted, not yet applied (in arrival order).
    pending: Vec<(MessageId, Command)>,
    pub accepted: u64,
    pub rejected: u64,
    /// Downlink sequence numbers below this may have been used before a restart.
    pub seq_floor: u64,
}

fn digest(bytes: &[u8]) -> String {
    hex::encode(&Sha256::digest(bytes)[..8])
}

impl CommandGate {
    /// Opens the journal in `state_dir` and rebuilds the accepted state from it.
    pub fn open(state_dir: &Path, key: MissionKey) -> Result<CommandGate, GateError> {
        let (journal, records) = Journal::open(state_dir)?;
        let mut g = CommandGate {
            key,
            journal,
            window: ReplayWindow::default(),
            answered: HashMap::new(),
            state: CommandState::default(),
            pending: Vec::new(),
            accepted: 0,
            rejected: 0,
            seq_floor: 1,
        };
        // Replay in journal order: a command takes effect at its `applied` record, an
        // autonomy change at its own, so the state is the one the rover had.
        let mut accepted: Vec<(MessageId, Command)> = Vec::new();
        for (index, r) in records.iter().enumerate() {
            match r {
                Record::Accepted { envelope, .. } => {
                    let o = Envelope::open(envelope, &g.key).map_err(|e| GateError::Replay {
                        index,
                        detail: e.to_string(),
                    })?;
                    let Payload::Command(c) = o.payload else {
                        return Err(GateError::Replay {
                            index,
                            detail: "not a command".into(),
                        });
                    };
                    g.window.mark(o.envelope.seq);
                    g.answered.insert(o.envelope.id, "accepted".into());
                    g.accepted += 1;
                    accepted.push((o.envelope.id, c));
                }
                Record::Rejected { id, .. } => {
                    g.rejected += 1;
                    if let Some(id) = id {
                        g.answered.insert(*id, "rejected".into());
                    }
                }
                Record::Applied { id, .. } => {
                    if let Some(k) = accepted.iter().position(|(a, _)| a == id) {
                        let (_, c) = accepted.remove(k);
                        g.state.apply(&c);
                    }
                }
                Record::SeqReserve { next_seq } => g.seq_floor = g.seq_floor.max(*next_seq),
                Record::Autonomy { change, .. } => g.state.apply_autonomy(change),
            }
        }
        g.pending = accepted;
        Ok(g)
    }

    pub fn journal_records(&self) -> u64 {
        self.journal.records()
    }

    /// Reserves downlink sequence numbers up to `next_seq` (journaled).
    pub fn reserve_seq(&mut self, next_seq: u64) -> Result<(), JournalError> {
        self.seq_floor = next_seq;
        self.journal.append(&Record::SeqReserve { next_seq })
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
        remember: bool,
    ) -> Result<Vec<Reply>, JournalError> {
        tracing::warn!(
            "rejected command {}: {code}: {reason}",
            id.map(|i| i.short())
                .unwrap_or_else(|| format!("digest {dig}"))
        );
        self.journal.append(&Record::Rejected {
            t: now,
            id,
            seq,
            code: code.into(),
            reason: reason.clone(),
        })?;
        self.rejected += 1;
        if remember && let Some(id) = id {
            self.answered.insert(id, "rejected".into());
        }
        let status = AckStatus::Rejected {
            code: code.into(),
            reason: reason.clone(),
        };
        Ok(vec![
            Reply::Ack(CommandAck {
                command_id: id,
                command_seq: seq,
                digest: dig,
                status,
                t: now,
            }),
            Reply::Event(Event {
                kind: EventKind::CommandRejected,
                detail: format!("{code}: {reason}"),
                command_id: id,
            }),
        ])
    }

    /// Handles one received bundle at mission time `now`. Errors only when the journal
    /// cannot be written (the command is then neither accepted nor answered).
    pub fn handle(&mut self, bytes: &[u8], now: f64) -> Result<Vec<Reply>, JournalError> {
        let dig = digest(bytes);
        let opened = match Envelope::open(bytes, &self.key) {
            Ok(o) => o,
            Err(e) => {
                // The header may still be readable (bad tag, bad values): name the id.
                let (id, seq) = match (&e, Envelope::decode_unverified(bytes)) {
                    (ProtocolError::Oversized { .. }, _) => (None, None),
                    (_, Ok(env)) => (Some(env.id), Some(env.seq)),
                    _ => (None, None),
                };
                // Only authenticated ids are remembered (a forger must not poison them).
                let remember = !matches!(e, ProtocolError::BadTag | ProtocolError::Malformed(_));
                let remember =
                    remember && id.is_some() && !matches!(e, ProtocolError::UnknownVersion { .. });
                return self.reject(now, id, seq, dig, e.code(), e.to_string(), remember);
            }
        };
        let env = &opened.envelope;
        let (id, seq) = (env.id, env.seq);
        if let Some(original) = self.answered.get(&id) {
            tracing::info!(
                "duplicate of command {} ({original}); not processed again",
                id.short()
            );
            let ack = CommandAck {
                command_id: Some(id),
                command_seq: Some(seq),
                digest: dig,
                status: AckStatus::Duplicate {
                    original: original.clone(),
                },
                t: now,
            };
            return Ok(vec![Reply::Ack(ack)]);
        }
        if env.sender != Sender::Ground {
            let reason = format!(
                "commands must come from the ground, this one says sender={}",
                env.sender.as_str()
            );
            return self.reject(now, Some(id), Some(seq), dig, "wrong_sender", reason, true);
        }
        let Payload::Command(command) = opened.payload else {
            let reason = format!("expected a command, got a {} payload", env.kind.as_str());
            return self.reject(now, Some(id), Some(seq), dig, "not_a_command", reason, true);
        };
        match self.window.check(seq) {
            SeqVerdict::Fresh => {}
            SeqVerdict::Replayed => {
                let reason =
                    format!("sequence number {seq} was already used by another command (replay)");
                return self.reject(now, Some(id), Some(seq), dig, "replay", reason, true);
            }
            SeqVerdict::Stale { highest } => {
                let reason = format!(
                    "sequence number {seq} is older than the anti-replay window (highest seen {highest}, window {REPLAY_WINDOW})"
                );
                return self.reject(now, Some(id), Some(seq), dig, "stale", reason, true);
            }
        }
        if env.expires_at() < now {
            let reason = format!(
                "lifetime ended at mission time {:.1} s, received at {now:.1} s",
                env.expires_at()
            );
            return self.reject(now, Some(id), Some(seq), dig, "expired", reason, true);
        }
        if let Some(reason) = self.conflict(&command, now) {
            return self.reject(
                now,
                Some(id),
                Some(seq),
                dig,
                "goal_in_keep_out",
                reason,
                true,
            );
        }
        self.journal.append(&Record::Accepted {
            t: now,
            envelope: bytes.to_vec(),
        })?;
        self.window.mark(seq);
        self.answered.insert(id, "accepted".into());
        self.accepted += 1;
        tracing::info!(
            "accepted command {} seq {seq}: {}",
            id.short(),
            command.describe()
        );
        let detail = command.describe();
        self.pending.push((id, command));
        Ok(vec![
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
        ])
    }

    /// Why `command` cannot be accepted in the state it will meet (the applied state
    /// with the accepted, not yet applied commands): a goal inside a keep-out zone.
    fn conflict(&self, command: &Command, now: f64) -> Option<String> {
        let zones = self
            .pending
            .iter()
            .rev()
            .find_map(|(_, c)| match c {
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
    /// control cycle). Journals each application and returns the `applied` answers.
    pub fn apply_pending(&mut self, now: f64) -> Result<Vec<Reply>, JournalError> {
        let mut out = Vec::new();
        let pending = std::mem::take(&mut self.pending);
        for (id, c) in pending {
            self.journal.append(&Record::Applied { t: now, id })?;
            self.state.apply(&c);
            out.push(Reply::Ack(CommandAck {
                command_id: Some(id),
                command_seq: None,
                digest: String::new(),
                status: AckStatus::Applied,
                t: now,
            }));
            out.push(Reply::Event(Event {
                kind: EventKind::CommandApplied,
                detail: c.describe(),
                command_id: Some(id),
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
        self.journal.append(&Record::Autonomy {
            t: now,
            change: change.clone(),
        })?;
        self.state.apply_autonomy(&change);
        Ok(())
    }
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

    fn status(r: &[Reply]) -> AckStatus {
        match &r[0] {
            Reply::Ack(a) => a.status.clone(),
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
        assert!(
            matches!(status(&g.handle(&forged, 0.0).unwrap()), AckStatus::Rejected { code, .. } if code == "bad_tag")
        );
        assert!(
            matches!(status(&g.handle(b"garbage", 0.0).unwrap()), AckStatus::Rejected { code, .. } if code == "malformed")
        );
        assert_eq!(g.accepted, 1);
        assert_eq!(g.rejected, 3);
        let _ = std::fs::remove_dir_all(&d);
    }
}
