//! The console as a client of the site's ground command server (`ground gui --server`):
//! its commands are requests to the server (which signs and radiates them), its queue is
//! the server's (every console sees the same one, and who sent what), its data is the
//! server's live feed of what it archives, and it can approve or cancel what waits for
//! a second operator. It holds no mission key. Joining late, it reads the server's
//! archive from its start (a reply of at most 256 KiB per frame, up to
//! [`MAX_HISTORY_BYTES`]) while the live feed goes on: the telemetry and events from
//! before it joined, each bundle once.

use std::time::Duration;

use shared::clock::MissionClock;
use shared::protocol::Command;
use shared::protocol::keys::SiteKeys;
use zenoh::Wait;

use super::backend::{Backend, COMMAND_LIFETIME_S};
use super::state::{ConsoleState, PendingApproval};
use crate::server::client::Client;
use crate::server::{RequestStatus, ServerState};
use crate::station::CommandRecord;

/// How long the console waits for the server's answer to one click.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(3);
/// Archive bytes a console joining late reads back, at most (the oldest first).
pub const MAX_HISTORY_BYTES: u64 = 64 << 20;
/// Bundle ids the console remembers to take each bundle once from the feed and the
/// archive (the newest).
const MAX_SEEN: usize = 100_000;

type Sub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

pub struct ServerBackend {
    client: Client,
    operator: String,
    clock: MissionClock,
    label: String,
    tap: Sub,
    state: Sub,
    last: Option<ServerState>,
    /// The next archive byte to read back (`None`: the history is read).
    history: Option<u64>,
    seen: shared::bounded::BoundedMap<shared::protocol::MessageId, ()>,
}

impl ServerBackend {
    /// Joins the server at `connect` as `operator`; the mission clock comes from the
    /// server.
    pub fn join(
        connect: &[String],
        zenoh_config: Option<std::path::PathBuf>,
        keys: &SiteKeys,
        operator: &str,
    ) -> anyhow::Result<Self> {
        crate::server::policy::check_name(operator)?;
        let client = Client::connect(connect, zenoh_config, keys)?;
        let zerr = |e: zenoh::Error| anyhow::anyhow!("zenoh: {e}");
        let tap = client
            .session()
            .declare_subscriber(keys.tap.clone())
            .wait()
            .map_err(zerr)?;
        let state = client
            .session()
            .declare_subscriber(keys.state.clone())
            .wait()
            .map_err(zerr)?;
        let first = client.state(Duration::from_secs(15))?;
        Ok(Self {
            clock: first.clock,
            label: format!(
                "server: {} via {} as {operator}",
                keys.request.trim_end_matches("/request"),
                connect.join(", ")
            ),
            client,
            operator: operator.to_string(),
            tap,
            state,
            last: Some(first),
            history: Some(0),
            seen: shared::bounded::BoundedMap::new(MAX_SEEN),
        })
    }

    /// Whether bundle `id` is new to the console (then remembered).
    fn first_time(&mut self, id: shared::protocol::MessageId) -> bool {
        if self.seen.get(&id).is_some() {
            return false;
        }
        self.seen.insert(id, ());
        true
    }

    /// One reply's worth of the archive's past. Telemetry, events and planner states
    /// go in; a camera frame, risk map or link status only while the console has none
    /// (the live feed's are newer).
    fn read_history(&mut self, st: &mut ConsoleState) {
        let Some(from) = self.history else { return };
        let (records, next, total) = match self.client.archive(from, ANSWER_TIMEOUT) {
            Ok(r) => r,
            Err(e) => {
                st.note_error(st.now, format!("the server's archive: {e:#}"));
                self.history = None;
                return;
            }
        };
        for rec in &records {
            let Some((rx, o)) = crate::server::open_archived(rec) else {
                continue;
            };
            if !self.first_time(o.envelope.id) {
                continue;
            }
            use shared::protocol::Payload;
            let take = match &o.payload {
                Payload::CameraFrame(_) => st.camera.is_none(),
                Payload::RiskMap(_) => st.risk.is_none(),
                Payload::LinkStatus(_) => st.link.is_none(),
                _ => true,
            };
            if take {
                st.ingest(rx, &o);
            }
        }
        self.history = if next >= total || records.is_empty() {
            None
        } else if next >= MAX_HISTORY_BYTES {
            st.note(format!(
                "history: the first {} MiB of the server's archive read back, {} MiB not",
                MAX_HISTORY_BYTES >> 20,
                (total - next) >> 20
            ));
            None
        } else {
            Some(next)
        };
    }

    fn show(&self, st: &mut ConsoleState, s: &ServerState) {
        st.operator = Some(self.operator.clone());
        st.commands = s
            .requests
            .iter()
            .filter(|r| r.status == RequestStatus::Sent)
            .map(|r| {
                let mut rec = r.record.clone().unwrap_or_else(|| CommandRecord {
                    seq: r.seq.unwrap_or(0),
                    sent: r.submitted_t,
                    ..CommandRecord::default()
                });
                rec.index = r.id as usize;
                let approved = match &r.decision {
                    Some(d) if d.approved => format!(", approved by {}", d.operator),
                    _ => String::new(),
                };
                rec.description = format!("{}: {}{approved}", r.operator, r.description);
                rec
            })
            .collect();
        st.approvals = s
            .requests
            .iter()
            .filter(|r| r.status == RequestStatus::AwaitingApproval)
            .map(|r| PendingApproval {
                request: r.id,
                operator: r.operator.clone(),
                description: r.description.clone(),
                hazard: r.hazard.clone().unwrap_or_default(),
            })
            .collect();
    }
}

impl Backend for ServerBackend {
    fn describe(&self) -> String {
        self.label.clone()
    }
    fn now(&self) -> f64 {
        self.clock.now()
    }
    fn poll(&mut self, st: &mut ConsoleState) {
        st.now = self.now();
        while let Ok(Some(s)) = self.tap.try_recv() {
            if let Some((rx, o)) = crate::server::open_tapped(&s.payload().to_bytes())
                && (matches!(o.payload, shared::protocol::Payload::LinkStatus(_))
                    || self.first_time(o.envelope.id))
            {
                st.ingest(rx, &o);
            }
        }
        self.read_history(st);
        while let Ok(Some(s)) = self.state.try_recv() {
            if let Ok(state) = ciborium::from_reader::<ServerState, _>(&s.payload().to_bytes()[..])
            {
                self.last = Some(state);
            }
        }
        if let Some(s) = self.last.take() {
            self.show(st, &s);
        }
    }
    fn send(&mut self, c: Command) -> Result<usize, String> {
        c.validate().map_err(|e| e.to_string())?;
        let r = self
            .client
            .submit(&self.operator, c, Some(COMMAND_LIFETIME_S), ANSWER_TIMEOUT)
            .map_err(|e| format!("{e:#}"))?;
        Ok(r.id as usize)
    }
    fn approve(&mut self, request: u64) -> Result<String, String> {
        let r = self
            .client
            .approve(&self.operator, request, ANSWER_TIMEOUT)
            .map_err(|e| format!("{e:#}"))?;
        Ok(format!(
            "request {} approved by {}: sent as seq {}",
            r.id,
            self.operator,
            r.seq.unwrap_or(0)
        ))
    }
    fn cancel(&mut self, request: u64) -> Result<String, String> {
        let r = self
            .client
            .cancel(&self.operator, request, ANSWER_TIMEOUT)
            .map_err(|e| format!("{e:#}"))?;
        Ok(format!("request {} cancelled by {}", r.id, self.operator))
    }
}
