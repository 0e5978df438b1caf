//! The ground command server (`ground serve`): one process per ground site holds the
//! mission's command queue, the uplink sequence (journaled, restart-safe), every
//! command's stages and history, and the telemetry archive. Consoles and scripted
//! operations are its clients over Zenoh ([`client::Client`], `ground ops`), as Yamcs or
//! COSMOS consoles are clients of their server: every client sees the same queue, the
//! same stages and who sent what, and only the server signs and radiates.
//!
//! Requests are Zenoh queries on `rgd/<m>/ground/request` (CBOR [`Request`], the reply a
//! CBOR [`Reply`]); the server publishes its [`ServerState`] on `rgd/<m>/ground/state`
//! at every change (at most 10 a second) and every second.
//!
//! A submission carries a token chosen by the client: a retried submission (its reply
//! lost) with the same operator and token is the same request, so a command is queued
//! once however often the client asks. A command the mission's [`policy::Policy`] marks
//! hazardous waits for the approval of a second, different operator before it is signed.

pub mod client;
pub mod journal;
pub mod policy;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use shared::clock::MissionClock;
use shared::protocol::{Command, Envelope, Keyring, MessageId, Payload, RoverMode};
use zenoh::Wait;

use crate::station::{CommandRecord, Station};
use journal::{Entry, Journal};
use policy::{Context, Policy};

/// Longest request accepted, bytes (one command envelope and its framing).
pub const MAX_REQUEST_BYTES: usize = shared::protocol::MAX_ENVELOPE_BYTES + 4096;
/// Requests awaiting approval at once, at most.
pub const MAX_AWAITING: usize = 64;
/// Requests a server keeps (its journal holds them all), at most.
pub const MAX_REQUESTS: usize = 100_000;
/// Requests in a published state, at most (the newest; every awaiting one besides).
pub const MAX_STATE_REQUESTS: usize = 200;
/// Longest client token, bytes.
pub const MAX_TOKEN_LEN: usize = 64;
/// Longest command lifetime a request may ask for, mission seconds (30 days).
pub const MAX_LIFE_S: f64 = 30.0 * 86_400.0;
/// Archived bundle ids the server remembers to deduplicate (the newest; a bundle the link
/// redelivers after this many newer ones would be archived twice).
pub const MAX_ARCHIVE_IDS: usize = 100_000;
/// Telemetry, events and answers the server keeps in memory (the archive keeps all).
pub const MAX_HEARD: usize = 10_000;
/// How far a takeover moves the uplink sequence beyond every number this site knows of:
/// more than the rover's anti-replay window (1024), so that once the new site has
/// radiated, every number the old site used or will use is older than the window.
pub const TAKEOVER_JUMP: u64 = 1 << 20;
/// Archive bytes in one answer to another site's `archive` request, at most.
pub const ARCHIVE_REPLY_BYTES: usize = 256 * 1024;
/// Other ground sites a server exchanges its archive with, at most.
pub const MAX_PEERS: usize = 8;

/// A client's request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    /// Queue a command; radiated at once unless hazardous.
    Submit {
        operator: String,
        token: String,
        command: Command,
        /// The bundle's lifetime, mission seconds (default one day).
        #[serde(default)]
        life_s: Option<f64>,
    },
    /// Approve a hazardous request (a second operator: not its submitter).
    Approve { operator: String, request: u64 },
    /// Withdraw a request awaiting approval.
    Cancel { operator: String, request: u64 },
    /// The server's state.
    State,
    /// This site takes the uplink authority: its sequence jumps [`TAKEOVER_JUMP`] past
    /// every number it knows of (its own, and every one the rover answered), so that
    /// after its first command the rover refuses the old site's as older than its
    /// anti-replay window. Answered with the state.
    Takeover { operator: String },
    /// Archive records from byte `from_byte` of the archive file on (another site
    /// filling what it missed). Answered with [`Reply::Archive`].
    Archive { from_byte: u64 },
}

/// The server's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reply", rename_all = "snake_case")]
pub enum Reply {
    Request {
        request: Box<RequestView>,
    },
    State {
        state: Box<ServerState>,
    },
    /// Records from `from_byte`, at most [`ARCHIVE_REPLY_BYTES`]; ask again from
    /// `next_byte` while it is below `total_bytes`.
    Archive {
        records: Vec<Archived>,
        next_byte: u64,
        total_bytes: u64,
    },
    Error {
        message: String,
    },
}

/// When and by whom this site took the uplink authority ([`Request::Takeover`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Authority {
    pub operator: String,
    pub t: f64,
    /// The first sequence number after the jump.
    pub next_seq: u64,
}

/// Where a request is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RequestStatus {
    AwaitingApproval,
    Cancelled,
    /// Signed and radiated; `stage` says where the command is.
    Sent,
}

/// An operator's decision on a request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub operator: String,
    pub t: f64,
    pub approved: bool,
}

/// One request as every client sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RequestView {
    pub id: u64,
    pub operator: String,
    pub token: String,
    /// Mission time it was queued.
    pub submitted_t: f64,
    pub description: String,
    /// Why it waits for approval (`None`: not hazardous).
    pub hazard: Option<String>,
    pub decision: Option<Decision>,
    pub status: RequestStatus,
    /// The uplink sequence number it was signed with.
    pub seq: Option<u64>,
    /// The command's stage ("sent", "queued at link", "in flight", "accepted",
    /// "applied", "rejected", ...), once sent.
    pub stage: Option<String>,
    pub record: Option<CommandRecord>,
}

/// The newest telemetry, in brief.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TelemetryBrief {
    pub t: f64,
    pub mode: RoverMode,
    pub x: f64,
    pub y: f64,
    /// The gamma of the rover's accepted risk settings.
    pub gamma: f64,
    pub keep_out: Vec<String>,
}

/// What the server publishes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServerState {
    pub mission: String,
    /// This ground site's name.
    #[serde(default)]
    pub site: String,
    /// The last takeover of the uplink authority by this site, if any.
    #[serde(default)]
    pub authority: Option<Authority>,
    /// Other sites whose archives this one fills its own from, with the bundles it took
    /// from each.
    #[serde(default)]
    pub peers: Vec<(String, u64)>,
    /// The rover this server commands (one server per rover and site).
    #[serde(default)]
    pub rover: String,
    /// The mission clock the server runs on (a console joining it takes this one).
    pub clock: MissionClock,
    /// Mission time the server (last) started, and how many starts its journal holds.
    pub started_t: f64,
    pub starts: u64,
    pub next_seq: u64,
    pub link_heard: bool,
    pub telemetry: Option<TelemetryBrief>,
    /// Distinct downlink bundles in the archive.
    pub archived: u64,
    pub total_requests: u64,
    pub policy: Policy,
    /// The newest [`MAX_STATE_REQUESTS`] requests and every one awaiting approval, oldest
    /// first.
    pub requests: Vec<RequestView>,
}

/// One archived downlink bundle (`archive.bin`, frames as the journal's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Archived {
    /// Ground receive time, mission seconds.
    pub t: f64,
    /// The envelope as received.
    #[serde(with = "serde_bytes")]
    pub bytes: Vec<u8>,
}

/// Decodes one record of the consoles' live feed (`rgd/<m>/ground/tap`, a framed
/// [`Archived`]) into its ground time and the opened bundle. The server verified the
/// bundle before archiving it; a console on the site trusts its server (the site's
/// router lets only the server publish there) and holds no mission key.
pub fn open_tapped(frame: &[u8]) -> Option<(f64, shared::protocol::Opened)> {
    let (rec, _) = shared::framing::frame_at::<Archived>(frame, 0, MAX_REQUEST_BYTES * 2)?;
    open_archived(&rec)
}

/// Decodes one archive record (as [`open_tapped`] does a frame of the feed).
pub fn open_archived(rec: &Archived) -> Option<(f64, shared::protocol::Opened)> {
    let envelope = Envelope::decode_unverified(&rec.bytes).ok()?;
    let payload = Payload::decode_body(envelope.kind, &envelope.body).ok()?;
    payload.validate().ok()?;
    Some((rec.t, shared::protocol::Opened { envelope, payload }))
}

/// Reads a server's telemetry archive (`DIR/archive.bin`): every intact record, oldest
/// first, and the number of damaged stretches skipped.
pub fn read_archive(dir: &Path) -> anyhow::Result<(Vec<Archived>, usize)> {
    let p = dir.join("archive.bin");
    let b = std::fs::read(&p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    let s = shared::framing::scan::<Archived>(&b, MAX_REQUEST_BYTES * 2);
    Ok((s.records, s.skipped))
}

/// The ids of the newest [`MAX_ARCHIVE_IDS`] archived bundles, and how many were archived.
struct RecentIds {
    ids: shared::bounded::BoundedMap<MessageId, ()>,
    count: u64,
}

impl Default for RecentIds {
    fn default() -> Self {
        Self {
            ids: shared::bounded::BoundedMap::new(MAX_ARCHIVE_IDS),
            count: 0,
        }
    }
}

impl RecentIds {
    /// Whether `id` is new (then remembered and counted).
    fn insert(&mut self, id: MessageId) -> bool {
        if self.ids.get(&id).is_some() {
            return false;
        }
        self.ids.insert(id, ());
        self.count += 1;
        true
    }
}

struct Stored {
    view: RequestView,
    /// The command, while it waits (dropped once sent or cancelled).
    command: Option<Command>,
    life_s: f64,
    record_index: Option<usize>,
}

impl Stored {
    /// A request just queued (live, or read back from the journal): awaiting approval
    /// until it is sent.
    fn queued(
        id: u64,
        operator: String,
        token: String,
        t: f64,
        command: Command,
        life_s: f64,
        hazard: Option<String>,
    ) -> Self {
        Stored {
            view: RequestView {
                id,
                operator,
                token,
                submitted_t: t,
                description: command.describe(),
                hazard,
                decision: None,
                status: RequestStatus::AwaitingApproval,
                seq: None,
                stage: None,
                record: None,
            },
            command: Some(command),
            life_s,
            record_index: None,
        }
    }

    /// Records an operator's decision (live, or read back from the journal).
    fn decide(&mut self, operator: String, t: f64, approved: bool) {
        self.view.decision = Some(Decision {
            operator,
            t,
            approved,
        });
        if !approved {
            self.view.status = RequestStatus::Cancelled;
            self.command = None;
        }
    }
}

/// The command server over a [`Station`].
pub struct CommandServer {
    station: Station,
    mission: String,
    policy: Policy,
    journal: Journal,
    archive: std::fs::File,
    archived: RecentIds,
    requests: Vec<Stored>,
    by_token: HashMap<(String, String), u64>,
    /// Requests sent whose command has not settled (their stages still change).
    open: Vec<u64>,
    last_keep_out: Vec<String>,
    starts: u64,
    started_t: f64,
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    state_pub: zenoh::pubsub::Publisher<'static>,
    tap_pub: zenoh::pubsub::Publisher<'static>,
    dirty: bool,
    last_state: Option<Instant>,
    site: String,
    authority: Option<Authority>,
    /// Bytes in `archive.bin` (the file is only appended to).
    archive_bytes: u64,
    peers: Vec<Peer>,
}

type ReplyRx = zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>;

/// Another ground site whose archive this server reads after what it already took.
struct Peer {
    site: String,
    request: String,
    /// Byte of the peer's archive to ask from next (from 0 after a restart: what is
    /// known already is deduplicated).
    cursor: u64,
    pending: Option<(ReplyRx, Instant)>,
    last_ask: Option<Instant>,
    /// The peer said there is more after the last answer.
    more: bool,
    taken: u64,
}

fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

/// What [`CommandServer::open`] found in the journal.
#[derive(Debug, Default, Clone, Serialize)]
pub struct Restored {
    pub requests: usize,
    pub sent: usize,
    pub next_seq: u64,
    pub damaged: usize,
    pub torn_bytes: usize,
}

impl CommandServer {
    /// Opens the journal in `state_dir`, restores the queue and the sequence, and starts
    /// answering on `station`'s session. With an empty journal the sequence starts at
    /// `first_seq` (default: the Unix time in ms, above any station's before it; 1 in
    /// lock-step).
    pub fn open(
        station: Station,
        policy: Policy,
        state_dir: &Path,
        first_seq: Option<u64>,
    ) -> anyhow::Result<(Self, Restored)> {
        Self::open_site(
            station,
            policy,
            state_dir,
            first_seq,
            shared::protocol::keys::DEFAULT_SITE,
            &[],
        )
    }

    /// [`CommandServer::open`] as ground site `site`, filling its archive from the
    /// archives of the sites `peers` (each a site of the same mission and rover).
    pub fn open_site(
        station: Station,
        policy: Policy,
        state_dir: &Path,
        first_seq: Option<u64>,
        site: &str,
        peers: &[String],
    ) -> anyhow::Result<(Self, Restored)> {
        policy.validate()?;
        if peers.len() > MAX_PEERS {
            anyhow::bail!("at most {MAX_PEERS} peer sites, got {}", peers.len());
        }
        let keys = station.keys().clone();
        let sk = keys.site(site)?;
        let mut peer_list = Vec::new();
        for p in peers {
            if p == site {
                anyhow::bail!("site '{site}' cannot be its own peer");
            }
            peer_list.push(Peer {
                site: p.clone(),
                request: keys.site(p)?.request,
                cursor: 0,
                pending: None,
                last_ask: None,
                more: false,
                taken: 0,
            });
        }
        let (journal, opened) = Journal::open(state_dir)?;
        let session = station.session().clone();
        let queryable = session
            .declare_queryable(sk.request.clone())
            .wait()
            .map_err(zerr)?;
        let state_pub = session
            .declare_publisher(sk.state.clone())
            .wait()
            .map_err(zerr)?;
        let tap_pub = session
            .declare_publisher(sk.tap.clone())
            .wait()
            .map_err(zerr)?;
        let apath = state_dir.join("archive.bin");
        let mut archived = RecentIds::default();
        if apath.exists() {
            let (recs, _) = read_archive(state_dir)?;
            for r in recs {
                if let Ok(e) = Envelope::decode_unverified(&r.bytes) {
                    archived.insert(e.id);
                }
            }
        }
        let archive = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&apath)
            .map_err(|e| anyhow::anyhow!("{}: {e}", apath.display()))?;
        let mut s = CommandServer {
            station,
            mission: keys.mission.clone(),
            policy,
            journal,
            archive,
            archived,
            requests: Vec::new(),
            by_token: HashMap::new(),
            open: Vec::new(),
            last_keep_out: Vec::new(),
            starts: 0,
            started_t: 0.0,
            queryable,
            state_pub,
            tap_pub,
            dirty: true,
            last_state: None,
            site: site.to_string(),
            authority: None,
            archive_bytes: std::fs::metadata(&apath).map(|m| m.len()).unwrap_or(0),
            peers: peer_list,
        };
        let mut r = Restored {
            damaged: opened.damaged,
            torn_bytes: opened.torn_bytes,
            ..Restored::default()
        };
        let mut next_seq = 0u64;
        let mut sent: Vec<(u64, u64, Vec<u8>, f64)> = Vec::new();
        let mut stages: HashMap<u64, CommandRecord> = HashMap::new();
        for e in opened.entries {
            match e {
                Entry::Start { .. } => s.starts += 1,
                Entry::Seq { next_seq: n } => next_seq = next_seq.max(n),
                Entry::Takeover {
                    operator,
                    t,
                    next_seq: n,
                } => {
                    next_seq = next_seq.max(n);
                    s.authority = Some(Authority {
                        operator,
                        t,
                        next_seq: n,
                    });
                }
                Entry::Submitted {
                    id,
                    token,
                    operator,
                    t,
                    command,
                    life_s,
                    hazard,
                } => {
                    if id as usize != s.requests.len() + 1 || s.requests.len() >= MAX_REQUESTS {
                        continue;
                    }
                    s.by_token.insert((operator.clone(), token.clone()), id);
                    s.requests.push(Stored::queued(
                        id, operator, token, t, command, life_s, hazard,
                    ));
                }
                Entry::Decided {
                    id,
                    operator,
                    t,
                    approved,
                } => {
                    if let Some(q) = s.get_mut(id) {
                        q.decide(operator, t, approved);
                    }
                }
                Entry::Sent {
                    id,
                    seq,
                    life_s,
                    bytes,
                    ..
                } => {
                    next_seq = next_seq.max(seq + 1);
                    sent.push((id, seq, bytes, life_s));
                }
                Entry::Stage { id, record } => {
                    stages.insert(id, *record);
                }
            }
        }
        for (id, seq, bytes, life) in sent {
            let Some(q) = s.get_mut(id) else { continue };
            let command = q.command.take();
            if let Some(Command::KeepOut { zones }) = &command {
                s.last_keep_out = zones.iter().map(|z| z.name.clone()).collect();
            }
            let Some(q) = s.get_mut(id) else { continue };
            q.view.status = RequestStatus::Sent;
            q.view.seq = Some(seq);
            let record = stages.remove(&id).unwrap_or_else(|| CommandRecord {
                id: Envelope::decode_unverified(&bytes)
                    .map(|e| e.id.hex())
                    .unwrap_or_default(),
                seq,
                description: q.view.description.clone(),
                sent: q.view.submitted_t,
                ..CommandRecord::default()
            });
            let i = s.station.restore(record.clone(), bytes, life);
            if let Some(q) = s.get_mut(id) {
                q.view.stage = Some(record.stage().to_string());
                q.view.record = Some(record);
                if i != usize::MAX {
                    q.record_index = Some(i);
                    s.open.push(id);
                }
            }
            r.sent += 1;
        }
        r.requests = s.requests.len();
        if next_seq == 0 {
            next_seq = first_seq.unwrap_or_else(|| {
                if shared::clock::lockstep::is_on() {
                    1
                } else {
                    shared::clock::unix_ms_now().max(1) as u64
                }
            });
        }
        s.station.set_next_seq(next_seq);
        r.next_seq = next_seq;
        s.started_t = s.station.clock.now();
        s.starts += 1;
        s.journal.append(
            &Entry::Start {
                t: s.started_t,
                wall_ms: shared::clock::unix_ms_now(),
            },
            false,
        )?;
        s.journal.append(&Entry::Seq { next_seq }, true)?;
        s.station.heard.tap = Some(Vec::new());
        // One MCAP recording per start (an MCAP file is finished, not appended to).
        s.station.site = s.site.clone();
        let rec = state_dir.join(format!("recording-{}.mcap", s.starts));
        s.station
            .record_to(&rec)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok((s, r))
    }

    fn get_mut(&mut self, id: u64) -> Option<&mut Stored> {
        let i = usize::try_from(id).ok()?.checked_sub(1)?;
        self.requests.get_mut(i)
    }

    fn get(&self, id: u64) -> Option<&Stored> {
        let i = usize::try_from(id).ok()?.checked_sub(1)?;
        self.requests.get(i)
    }

    /// The station under the server (its heard telemetry, its command records).
    pub fn station(&self) -> &Station {
        &self.station
    }

    fn context(&self) -> Context {
        let newest = self.station.heard.telemetry.last();
        let mut keep: Vec<String> = newest.map(|t| t.keep_out.clone()).unwrap_or_default();
        for n in &self.last_keep_out {
            if !keep.contains(n) {
                keep.push(n.clone());
            }
        }
        Context {
            rover_mode: newest.map(|t| t.mode),
            keep_out_in_force: keep,
        }
    }

    /// Handles one request; every refusal says why.
    pub fn handle(&mut self, req: Request) -> Reply {
        let r = match req {
            Request::State => {
                return Reply::State {
                    state: Box::new(self.state()),
                };
            }
            Request::Submit {
                operator,
                token,
                command,
                life_s,
            } => self.submit(operator, token, command, life_s),
            Request::Approve { operator, request } => self.decide(operator, request, true),
            Request::Cancel { operator, request } => self.decide(operator, request, false),
            Request::Takeover { operator } => {
                return match self.takeover(operator) {
                    Ok(()) => Reply::State {
                        state: Box::new(self.state()),
                    },
                    Err(e) => Reply::Error {
                        message: format!("{e:#}"),
                    },
                };
            }
            Request::Archive { from_byte } => {
                return match self.archive_from(from_byte) {
                    Ok(r) => r,
                    Err(e) => Reply::Error {
                        message: format!("{e:#}"),
                    },
                };
            }
        };
        match r {
            Ok(id) => match self.get(id) {
                Some(q) => Reply::Request {
                    request: Box::new(q.view.clone()),
                },
                None => Reply::Error {
                    message: format!("request {id} vanished"),
                },
            },
            Err(e) => Reply::Error {
                message: format!("{e:#}"),
            },
        }
    }

    /// [`Request::Takeover`].
    fn takeover(&mut self, operator: String) -> anyhow::Result<()> {
        self.policy.check_operator(&operator)?;
        let answered = self
            .station
            .heard
            .acks
            .iter()
            .filter_map(|a| a.command_seq)
            .max()
            .unwrap_or(0);
        let mut base = self.station.next_seq().max(answered.saturating_add(1));
        if !shared::clock::lockstep::is_on() {
            base = base.max(shared::clock::unix_ms_now().max(0) as u64);
        }
        let next_seq = base
            .checked_add(TAKEOVER_JUMP)
            .ok_or_else(|| anyhow::anyhow!("the uplink sequence is exhausted"))?;
        let t = self.station.clock.now();
        self.journal.append(
            &Entry::Takeover {
                operator: operator.clone(),
                t,
                next_seq,
            },
            false,
        )?;
        self.journal.append(&Entry::Seq { next_seq }, true)?;
        self.station.set_next_seq(next_seq);
        self.station.record_operation(
            "takeover",
            &operator,
            None,
            Some(next_seq),
            "took the uplink authority",
            "",
        );
        tracing::warn!(
            "site {}: {operator} took the uplink authority at t = {t:.1} s; next uplink seq {next_seq}",
            self.site
        );
        self.authority = Some(Authority {
            operator,
            t,
            next_seq,
        });
        self.dirty = true;
        Ok(())
    }

    /// [`Request::Archive`]: whole records from byte `from` of `archive.bin`.
    fn archive_from(&self, from: u64) -> anyhow::Result<Reply> {
        use std::io::{Read, Seek, SeekFrom};
        let total = self.archive_bytes;
        if from >= total {
            return Ok(Reply::Archive {
                records: Vec::new(),
                next_byte: total,
                total_bytes: total,
            });
        }
        let path = self.archive_path();
        let mut f =
            std::fs::File::open(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        f.seek(SeekFrom::Start(from))?;
        let want = usize::try_from((total - from).min(ARCHIVE_REPLY_BYTES as u64)).unwrap_or(0);
        let mut buf = vec![0u8; want];
        f.read_exact(&mut buf)?;
        let mut records = Vec::new();
        let mut off = 0usize;
        while let Some((rec, len)) =
            shared::framing::frame_at::<Archived>(&buf, off, MAX_REQUEST_BYTES * 2)
        {
            records.push(rec);
            off += len;
        }
        if off == 0 {
            if want < ARCHIVE_REPLY_BYTES {
                anyhow::bail!("byte {from} of the archive is not the start of a record");
            }
            // One record larger than a reply: send it alone.
            let mut big = vec![0u8; (MAX_REQUEST_BYTES * 2 + 64).min((total - from) as usize)];
            f.seek(SeekFrom::Start(from))?;
            f.read_exact(&mut big)?;
            match shared::framing::frame_at::<Archived>(&big, 0, MAX_REQUEST_BYTES * 2) {
                Some((rec, len)) => {
                    records.push(rec);
                    off = len;
                }
                None => anyhow::bail!("byte {from} of the archive is not the start of a record"),
            }
        }
        Ok(Reply::Archive {
            records,
            next_byte: from + off as u64,
            total_bytes: total,
        })
    }

    fn archive_path(&self) -> std::path::PathBuf {
        self.journal.dir().join("archive.bin")
    }

    /// Asks each peer site for its archive after what was taken from it, and takes in
    /// what arrives: every bundle checked end to end, new ones archived here.
    fn sync_peers(&mut self) {
        for k in 0..self.peers.len() {
            let p = &mut self.peers[k];
            if let Some((rx, asked)) = &p.pending {
                let mut got = None;
                match rx.try_recv() {
                    Ok(Some(r)) => got = Some(r),
                    Ok(None) if asked.elapsed() < Duration::from_secs(5) => continue,
                    _ => {}
                }
                p.pending = None;
                let Some(reply) = got else { continue };
                let sample = match reply.result() {
                    Ok(s) => s,
                    Err(e) => {
                        tracing::warn!(
                            "site {}: site {}'s archive: an error reply: {}",
                            self.site,
                            p.site,
                            String::from_utf8_lossy(&e.payload().to_bytes())
                        );
                        continue;
                    }
                };
                let b = sample.payload().to_bytes();
                let (records, next_byte, total_bytes) =
                    match ciborium::from_reader::<Reply, _>(&b[..]) {
                        Ok(Reply::Archive {
                            records,
                            next_byte,
                            total_bytes,
                        }) => (records, next_byte, total_bytes),
                        Ok(Reply::Error { message }) => {
                            tracing::warn!(
                                "site {}: site {} refused its archive: {message}",
                                self.site,
                                p.site
                            );
                            continue;
                        }
                        other => {
                            tracing::warn!(
                                "site {}: site {}'s archive answer is not one: {other:?}",
                                self.site,
                                p.site
                            );
                            continue;
                        }
                    };
                p.more = next_byte < total_bytes;
                p.cursor = next_byte.max(p.cursor);
                let mut n = 0u64;
                for rec in records {
                    if self.station.import(rec.bytes) {
                        n += 1;
                    }
                }
                let p = &mut self.peers[k];
                p.taken += n;
                if n > 0 {
                    tracing::info!(
                        "site {}: {n} bundle(s) from site {}'s archive",
                        self.site,
                        p.site
                    );
                }
                continue;
            }
            let due = p.more
                || p.last_ask
                    .is_none_or(|t| t.elapsed() >= Duration::from_secs(1));
            if !due {
                continue;
            }
            let mut body = Vec::new();
            if ciborium::into_writer(
                &Request::Archive {
                    from_byte: p.cursor,
                },
                &mut body,
            )
            .is_err()
            {
                continue;
            }
            p.last_ask = Some(Instant::now());
            if let Ok(rx) = self
                .station
                .session()
                .get(p.request.clone())
                .payload(body)
                .timeout(Duration::from_secs(4))
                .wait()
            {
                p.pending = Some((rx, Instant::now()));
            }
        }
    }

    fn submit(
        &mut self,
        operator: String,
        token: String,
        command: Command,
        life_s: Option<f64>,
    ) -> anyhow::Result<u64> {
        self.policy.check_operator(&operator)?;
        if token.is_empty() || token.len() > MAX_TOKEN_LEN {
            anyhow::bail!("token must be 1-{MAX_TOKEN_LEN} bytes, got {}", token.len());
        }
        if let Some(&id) = self.by_token.get(&(operator.clone(), token.clone())) {
            return Ok(id); // a retried submission: the same request
        }
        command
            .validate()
            .map_err(|e| anyhow::anyhow!("command refused: {e}"))?;
        let life = life_s.unwrap_or(shared::scenario::operations::DEFAULT_COMMAND_LIFETIME_S);
        if !(life.is_finite() && life > 0.0 && life <= MAX_LIFE_S) {
            anyhow::bail!("life_s must be in (0, {MAX_LIFE_S}], got {life}");
        }
        if self.requests.len() >= MAX_REQUESTS {
            anyhow::bail!(
                "the server holds {MAX_REQUESTS} requests, its limit; start a new journal"
            );
        }
        let hazard = self.policy.hazard(&command, &self.context());
        if hazard.is_some() {
            let waiting = self
                .requests
                .iter()
                .filter(|q| q.view.status == RequestStatus::AwaitingApproval)
                .count();
            if waiting >= MAX_AWAITING {
                anyhow::bail!(
                    "{waiting} requests already await approval (at most {MAX_AWAITING}); approve or cancel some first"
                );
            }
        }
        let id = self.requests.len() as u64 + 1;
        let t = self.station.clock.now();
        self.journal.append(
            &Entry::Submitted {
                id,
                token: token.clone(),
                operator: operator.clone(),
                t,
                command: command.clone(),
                life_s: life,
                hazard: hazard.clone(),
            },
            true,
        )?;
        tracing::info!(
            "request {id} from {operator}: {}{}",
            command.describe(),
            hazard.as_ref().map_or(String::new(), |h| format!(
                " (hazardous: {h}; awaits approval)"
            ))
        );
        self.by_token.insert((operator.clone(), token.clone()), id);
        self.station.record_operation(
            "submitted",
            &operator,
            Some(id),
            None,
            &command.describe(),
            hazard.as_deref().unwrap_or(""),
        );
        self.requests.push(Stored::queued(
            id,
            operator,
            token,
            t,
            command,
            life,
            hazard.clone(),
        ));
        self.dirty = true;
        if hazard.is_none() {
            self.send(id)?;
        }
        Ok(id)
    }

    fn decide(&mut self, operator: String, id: u64, approved: bool) -> anyhow::Result<u64> {
        self.policy.check_operator(&operator)?;
        let q = self
            .get(id)
            .ok_or_else(|| anyhow::anyhow!("no request {id}"))?;
        if let Some(d) = &q.view.decision
            && d.operator == operator
            && d.approved == approved
        {
            return Ok(id); // a retried decision
        }
        if q.view.status != RequestStatus::AwaitingApproval {
            anyhow::bail!(
                "request {id} does not await approval (it is {})",
                match q.view.status {
                    RequestStatus::Cancelled => "cancelled".to_string(),
                    RequestStatus::Sent => format!("sent as seq {}", q.view.seq.unwrap_or(0)),
                    RequestStatus::AwaitingApproval => "waiting".to_string(),
                }
            );
        }
        if approved && q.view.operator == operator {
            anyhow::bail!(
                "request {id} needs a second operator's approval: {operator} submitted it"
            );
        }
        let t = self.station.clock.now();
        self.journal.append(
            &Entry::Decided {
                id,
                operator: operator.clone(),
                t,
                approved,
            },
            true,
        )?;
        tracing::info!(
            "request {id} {} by {operator}",
            if approved { "approved" } else { "cancelled" }
        );
        let description = self
            .get(id)
            .map(|q| q.view.description.clone())
            .unwrap_or_default();
        self.station.record_operation(
            if approved { "approved" } else { "cancelled" },
            &operator,
            Some(id),
            None,
            &description,
            "",
        );
        if let Some(q) = self.get_mut(id) {
            q.decide(operator, t, approved);
        }
        self.dirty = true;
        if approved {
            self.send(id)?;
        }
        Ok(id)
    }

    /// Signs request `id`'s command, journals the envelope, then radiates it.
    fn send(&mut self, id: u64) -> anyhow::Result<()> {
        let Some(q) = self.get_mut(id) else {
            anyhow::bail!("no request {id}");
        };
        let (Some(command), life) = (q.command.take(), q.life_s) else {
            anyhow::bail!("request {id} has no command left to send");
        };
        let operator = q.view.operator.clone();
        if let Command::KeepOut { zones } = &command {
            self.last_keep_out = zones.iter().map(|z| z.name.clone()).collect();
        }
        self.station.operator = operator;
        let sealed = self.station.seal_command(command, life);
        self.journal.append(
            &Entry::Sent {
                id,
                seq: sealed.seq,
                t: sealed.t,
                life_s: life,
                bytes: sealed.bytes.clone(),
            },
            true,
        )?;
        let seq = sealed.seq;
        let i = self.station.send_sealed(sealed);
        let record = self.station.commands.get(i).cloned();
        if let Some(q) = self.get_mut(id) {
            q.view.status = RequestStatus::Sent;
            q.view.seq = Some(seq);
            q.view.stage = record.as_ref().map(|r| r.stage().to_string());
            q.view.record = record;
            q.record_index = Some(i);
        }
        self.open.push(id);
        self.dirty = true;
        Ok(())
    }

    /// The state every client sees.
    pub fn state(&self) -> ServerState {
        let n = self.requests.len();
        let newest_from = n.saturating_sub(MAX_STATE_REQUESTS);
        let requests = self
            .requests
            .iter()
            .enumerate()
            .filter(|(i, q)| *i >= newest_from || q.view.status == RequestStatus::AwaitingApproval)
            .map(|(_, q)| q.view.clone())
            .collect();
        ServerState {
            mission: self.mission.clone(),
            site: self.site.clone(),
            authority: self.authority.clone(),
            peers: self
                .peers
                .iter()
                .map(|p| (p.site.clone(), p.taken))
                .collect(),
            rover: self.station.keys().rover.clone(),
            clock: self.station.clock,
            started_t: self.started_t,
            starts: self.starts,
            next_seq: self.station.next_seq(),
            link_heard: self.station.link_heard(),
            telemetry: self.station.heard.telemetry.last().map(|t| TelemetryBrief {
                t: self.station.heard.telemetry_gen.last().map_or(0.0, |g| g.0),
                mode: t.mode,
                x: t.pose.x,
                y: t.pose.y,
                gamma: t.settings.gamma,
                keep_out: t.keep_out.clone(),
            }),
            archived: self.archived.count,
            total_requests: n as u64,
            policy: self.policy.clone(),
            requests,
        }
    }

    /// One round: the station's traffic, the clients' requests, the archive, the
    /// stages, the published state. Call it often (every few ms).
    pub fn poll(&mut self) -> anyhow::Result<()> {
        self.station.poll();
        while let Ok(Some(q)) = self.queryable.try_recv() {
            let reply = match q.payload().map(|p| p.to_bytes()) {
                None => Reply::Error {
                    message: "empty request".into(),
                },
                Some(b) if b.len() > MAX_REQUEST_BYTES => Reply::Error {
                    message: format!("request of {} bytes, at most {MAX_REQUEST_BYTES}", b.len()),
                },
                Some(b) => match ciborium::from_reader::<Request, _>(&b[..]) {
                    Ok(r) => self.handle(r),
                    Err(e) => Reply::Error {
                        message: format!("not a request: {e}"),
                    },
                },
            };
            let mut out = Vec::new();
            if ciborium::into_writer(&reply, &mut out).is_ok() {
                let _ = q.reply(q.key_expr().clone(), out).wait();
            }
        }
        self.sync_peers();
        self.archive_heard()?;
        self.track_stages()?;
        self.station.trim_heard(MAX_HEARD);
        let due = self
            .last_state
            .is_none_or(|t| t.elapsed() >= Duration::from_secs(1));
        let soon = self
            .last_state
            .is_none_or(|t| t.elapsed() >= Duration::from_millis(100));
        if due || (self.dirty && soon) {
            let mut out = Vec::new();
            if ciborium::into_writer(&self.state(), &mut out).is_ok() {
                let _ = self.state_pub.put(out).wait();
            }
            self.last_state = Some(Instant::now());
            self.dirty = false;
        }
        Ok(())
    }

    fn archive_heard(&mut self) -> anyhow::Result<()> {
        use std::io::Write;
        let Some(tap) = self.station.heard.tap.as_mut() else {
            return Ok(());
        };
        let got = std::mem::take(tap);
        let mut wrote = false;
        for (t, o) in got {
            let status = matches!(o.payload, Payload::LinkStatus(_));
            if !status && !self.archived.insert(o.envelope.id) {
                continue;
            }
            let rec = Archived {
                t,
                bytes: o.envelope.encode(),
            };
            let f = shared::framing::frame(&rec)?;
            // The consoles' live feed: the record, frame and all; the link's status goes
            // to the consoles' link panel but not into the archive.
            let _ = self.tap_pub.put(f.clone()).wait();
            if status {
                continue;
            }
            self.archive.write_all(&f)?;
            self.archive_bytes += f.len() as u64;
            wrote = true;
        }
        if wrote {
            self.archive.flush()?;
            self.dirty = true;
        }
        Ok(())
    }

    fn track_stages(&mut self) -> anyhow::Result<()> {
        let open = std::mem::take(&mut self.open);
        for id in open {
            let Some(i) = self.get(id).and_then(|q| q.record_index) else {
                continue;
            };
            let Some(rec) = self.station.commands.get(i).cloned() else {
                continue;
            };
            let changed = self
                .get(id)
                .is_some_and(|q| q.view.record.as_ref() != Some(&rec));
            if changed {
                self.journal.append(
                    &Entry::Stage {
                        id,
                        record: Box::new(rec.clone()),
                    },
                    false,
                )?;
                self.dirty = true;
            }
            let settled = rec.settled();
            if let Some(q) = self.get_mut(id) {
                q.view.stage = Some(rec.stage().to_string());
                q.view.record = Some(rec);
            }
            if !settled {
                self.open.push(id);
            }
        }
        Ok(())
    }

    /// Closes the session.
    pub fn close(mut self) {
        match self.station.finish_recording() {
            Ok(n) => tracing::warn!("site {}: recording closed ({n} messages)", self.site),
            Err(e) => tracing::warn!("site {}: {e}", self.site),
        }
        self.station.close();
    }
}

/// `ground serve`'s options.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub mission: String,
    /// The rover this server commands.
    pub rover: String,
    /// This ground site's name (its request, state and feed keys).
    pub site: String,
    /// Other ground sites whose archives fill this one's.
    pub peers: Vec<String>,
    /// The link's ground-side endpoint(s).
    pub connect: Vec<String>,
    /// Where clients connect.
    pub listen: Vec<String>,
    pub zenoh_config: Option<PathBuf>,
    pub key_file: PathBuf,
    pub state_dir: PathBuf,
    pub policy: Policy,
    pub clock: MissionClock,
    pub first_seq: Option<u64>,
}

/// Runs a server until `stop` is set.
pub fn serve(opts: &ServeOptions, stop: &std::sync::atomic::AtomicBool) -> anyhow::Result<()> {
    let key = Keyring::load(&opts.key_file).map_err(|e| anyhow::anyhow!("ground key file: {e}"))?;
    let session = transport::open_session(&transport::Endpoints {
        listen: opts.listen.clone(),
        connect: opts.connect.clone(),
        config_file: opts.zenoh_config.clone(),
    })?;
    let keys = shared::protocol::keys::Keys::for_rover(&opts.mission, &opts.rover)?;
    let station = Station::new(session, &keys, key, opts.clock)?;
    let (mut server, restored) = CommandServer::open_site(
        station,
        opts.policy.clone(),
        &opts.state_dir,
        opts.first_seq,
        &opts.site,
        &opts.peers,
    )?;
    tracing::warn!(
        "ground server for {}, site {}: {} request(s) restored ({} sent), next uplink seq {}{}",
        keys.root,
        opts.site,
        restored.requests,
        restored.sent,
        restored.next_seq,
        if restored.damaged + restored.torn_bytes > 0 {
            format!(
                "; journal damage: {} stretch(es) skipped, {} torn byte(s) cut",
                restored.damaged, restored.torn_bytes
            )
        } else {
            String::new()
        }
    );
    println!(
        "{}",
        serde_json::to_string(&restored).unwrap_or_else(|_| "{}".into())
    );
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        server.poll()?;
        std::thread::sleep(Duration::from_millis(2));
    }
    server.close();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dedup_memory_keeps_the_newest_ids_and_counts_them_all() {
        let mut r = RecentIds::default();
        let ids: Vec<MessageId> = (0..MAX_ARCHIVE_IDS + 10)
            .map(|_| MessageId::random())
            .collect();
        for id in &ids {
            assert!(r.insert(*id));
        }
        assert!(
            !r.insert(ids[MAX_ARCHIVE_IDS + 9]),
            "a recent id is a duplicate"
        );
        assert_eq!(r.ids.len(), MAX_ARCHIVE_IDS);
        assert_eq!(r.count, (MAX_ARCHIVE_IDS + 10) as u64);
        assert!(r.ids.get(&ids[0]).is_none(), "the oldest is forgotten");
    }
}
