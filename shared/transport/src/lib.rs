//! Zenoh session setup and reliable offering, shared by the rover, link and ground
//! binaries.
//!
//! Sessions are Zenoh peers with multicast scouting off; endpoints are explicit
//! (`--listen` / `--connect`). A Zenoh configuration file (JSON5, Zenoh's own format)
//! can be given for distributed use (routers, TLS, ...); explicit endpoints are added
//! to it.

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use shared::protocol::{BundleEvent, LinkReport, MessageId};
use zenoh::Wait;

pub mod logging;

/// Errors opening a session.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("zenoh configuration {path}: {detail}")]
    Config { path: String, detail: String },
    #[error("bad endpoint '{endpoint}': {detail}")]
    Endpoint { endpoint: String, detail: String },
    #[error("cannot open zenoh session: {0}")]
    Open(String),
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// Where a session listens and what it connects to.
#[derive(Debug, Clone, Default)]
pub struct Endpoints {
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// Optional Zenoh configuration file (JSON5).
    pub config_file: Option<std::path::PathBuf>,
}

fn json_list(v: &[String]) -> String {
    let items: Vec<String> = v
        .iter()
        .map(|e| format!("\"{}\"", e.replace('"', "")))
        .collect();
    format!("[{}]", items.join(","))
}

/// Opens a peer session with multicast scouting off and the given endpoints.
pub fn open_session(ep: &Endpoints) -> Result<zenoh::Session, NetError> {
    let mut config = match &ep.config_file {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| NetError::Config {
            path: p.display().to_string(),
            detail: e.to_string(),
        })?,
        None => zenoh::Config::default(),
    };
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v).map_err(|e| NetError::Config {
            path: k.to_string(),
            detail: e.to_string(),
        })
    };
    if ep.config_file.is_none() {
        set(&mut config, "mode", "\"peer\"")?;
        set(&mut config, "scouting/multicast/enabled", "false")?;
    }
    for e in ep.listen.iter().chain(ep.connect.iter()) {
        if !e.contains('/') {
            return Err(NetError::Endpoint {
                endpoint: e.clone(),
                detail: "expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447".into(),
            });
        }
    }
    if !ep.listen.is_empty() {
        set(&mut config, "listen/endpoints", &json_list(&ep.listen))?;
    }
    if !ep.connect.is_empty() {
        set(&mut config, "connect/endpoints", &json_list(&ep.connect))?;
        // Keep retrying the connection: the other side may start later.
        set(&mut config, "connect/timeout_ms", "-1")?;
        set(&mut config, "connect/exit_on_failure", "false")?;
    }
    zenoh::open(config)
        .wait()
        .map_err(|e| NetError::Open(e.to_string()))
}

/// Loads a config file only to check it, for early clear errors.
pub fn check_config_file(p: &Path) -> Result<(), NetError> {
    zenoh::Config::from_file(p)
        .map(|_| ())
        .map_err(|e| NetError::Config {
            path: p.display().to_string(),
            detail: e.to_string(),
        })
}

/// A free TCP port on 127.0.0.1 (bound and released; callers retry if it is taken
/// again before they listen).
///
/// Ports come from 20000-31999, below Linux's ephemeral range (32768-60999): a port the
/// system hands out for `:0` is one that outgoing connections (every Zenoh client's) also
/// take their source ports from, so between this call and the listener's bind another
/// process could take it (seen as "Address already in use" in parallel tests). Each call
/// of a process tries the next port of its own pseudo-random walk through that range.
pub fn free_local_port() -> std::io::Result<u16> {
    use std::sync::atomic::{AtomicU32, Ordering};
    static NEXT: AtomicU32 = AtomicU32::new(0);
    const LO: u32 = 20_000;
    const SPAN: u32 = 12_000;
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let seed = std::process::id().wrapping_mul(2_654_435_761) ^ nanos;
    for _ in 0..64 {
        let k = NEXT.fetch_add(1, Ordering::Relaxed);
        let port = LO + seed.wrapping_add(k.wrapping_mul(7_919)) % SPAN;
        let port = u16::try_from(port).unwrap_or(20_000);
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return Ok(port);
        }
    }
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(l.local_addr()?.port())
}

/// Offers waiting for the link's custody report, re-published until it comes.
///
/// A sender publishes a bundle on its network; the link answers `custody_accepted`
/// (or `refused`). Until then the sender re-publishes it every `retry` (wall time),
/// until its lifetime ends. The link deduplicates repeated offers by id.
pub struct PendingOffers {
    retry: Duration,
    pending: HashMap<MessageId, Pending>,
    next_order: u64,
}

struct Pending {
    /// Order of the first offer: retries go out in it, so that what waited for the link
    /// (before it was up, or while it refused) reaches it in the order it was made.
    order: u64,
    bytes: Vec<u8>,
    last_sent: Instant,
    expires_wall: Instant,
}

impl PendingOffers {
    pub fn new(retry: Duration) -> Self {
        Self {
            retry,
            pending: HashMap::new(),
            next_order: 0,
        }
    }

    /// Remembers a just-published offer. `lifetime_wall` bounds the retries.
    pub fn sent(&mut self, id: MessageId, bytes: Vec<u8>, lifetime_wall: Duration) {
        let now = Instant::now();
        self.next_order += 1;
        self.pending.insert(
            id,
            Pending {
                order: self.next_order,
                bytes,
                last_sent: now,
                expires_wall: now + lifetime_wall,
            },
        );
    }

    /// Applies a link report; returns true if it ended an offer's wait.
    pub fn on_report(&mut self, r: &LinkReport) -> bool {
        match r.event {
            BundleEvent::Radiated { .. } => false,
            _ => self.pending.remove(&r.bundle_id).is_some(),
        }
    }

    /// Offers to publish again now.
    pub fn due(&mut self) -> Vec<(MessageId, Vec<u8>)> {
        let now = Instant::now();
        self.pending.retain(|_, p| p.expires_wall > now);
        let mut out = Vec::new();
        for (id, p) in self.pending.iter_mut() {
            if now.duration_since(p.last_sent) >= self.retry {
                p.last_sent = now;
                out.push((p.order, *id, p.bytes.clone()));
            }
        }
        out.sort_unstable_by_key(|o| o.0);
        out.into_iter().map(|(_, id, b)| (id, b)).collect()
    }

    pub fn len(&self) -> usize {
        self.pending.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retries_go_out_in_the_order_of_the_first_offers() {
        let mut o = PendingOffers::new(Duration::ZERO);
        let ids: Vec<MessageId> = (0..50).map(|_| MessageId::random()).collect();
        for (k, id) in ids.iter().enumerate() {
            o.sent(*id, vec![k as u8], Duration::from_secs(60));
        }
        let due: Vec<MessageId> = o.due().into_iter().map(|(id, _)| id).collect();
        assert_eq!(due, ids);
    }
}
