//! A client of the ground command server (consoles, scripted operations, `ground ops`).

use std::time::{Duration, Instant};

use shared::protocol::Command;
use shared::protocol::keys::SiteKeys;
use zenoh::Wait;

use super::{Reply, Request, RequestView, ServerState};

/// One client session.
pub struct Client {
    session: zenoh::Session,
    keys: SiteKeys,
}

impl Client {
    /// Connects to a server's listening endpoint(s).
    pub fn connect(
        connect: &[String],
        zenoh_config: Option<std::path::PathBuf>,
        keys: &SiteKeys,
    ) -> anyhow::Result<Client> {
        let keys = keys.clone();
        let session = transport::open_session(&transport::Endpoints {
            listen: Vec::new(),
            connect: connect.to_vec(),
            config_file: zenoh_config,
        })?;
        Ok(Client { session, keys })
    }

    /// Asks the server, trying again every second until it answers or `timeout` passes.
    /// Only idempotent requests may be retried this way (every [`Request`] is: a
    /// submission by its token, a decision by who made it).
    pub fn call(&self, req: &Request, timeout: Duration) -> anyhow::Result<Reply> {
        let mut body = Vec::new();
        ciborium::into_writer(req, &mut body)
            .map_err(|e| anyhow::anyhow!("encoding the request: {e}"))?;
        let t0 = Instant::now();
        loop {
            let left = timeout.saturating_sub(t0.elapsed());
            let per = left
                .min(Duration::from_secs(1))
                .max(Duration::from_millis(50));
            let replies = self
                .session
                .get(self.keys.request.clone())
                .payload(body.clone())
                .timeout(per)
                .wait()
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
            if let Ok(r) = replies.recv() {
                match r.result() {
                    Ok(sample) => {
                        let b = sample.payload().to_bytes();
                        return ciborium::from_reader::<Reply, _>(&b[..]).map_err(|e| {
                            anyhow::anyhow!("the server's reply does not decode: {e}")
                        });
                    }
                    Err(e) => {
                        let b = e.payload().to_bytes();
                        anyhow::bail!(
                            "the server answered an error: {}",
                            String::from_utf8_lossy(&b)
                        );
                    }
                }
            }
            if t0.elapsed() >= timeout {
                anyhow::bail!(
                    "no ground server answered on {} within {:.1} s",
                    self.keys.request,
                    timeout.as_secs_f64()
                );
            }
        }
    }

    fn request(&self, req: &Request, timeout: Duration) -> anyhow::Result<RequestView> {
        match self.call(req, timeout)? {
            Reply::Request { request } => Ok(*request),
            Reply::Error { message } => anyhow::bail!("{message}"),
            Reply::State { .. } => anyhow::bail!("the server answered with its state"),
            Reply::Archive { .. } => anyhow::bail!("the server answered with its archive"),
        }
    }

    /// Queues a command as `operator`; a fresh token makes it one request however
    /// often it is retried.
    pub fn submit(
        &self,
        operator: &str,
        command: Command,
        life_s: Option<f64>,
        timeout: Duration,
    ) -> anyhow::Result<RequestView> {
        let token = shared::protocol::MessageId::random().hex();
        self.request(
            &Request::Submit {
                operator: operator.to_string(),
                token,
                command,
                life_s,
            },
            timeout,
        )
    }

    pub fn approve(
        &self,
        operator: &str,
        request: u64,
        timeout: Duration,
    ) -> anyhow::Result<RequestView> {
        self.request(
            &Request::Approve {
                operator: operator.to_string(),
                request,
            },
            timeout,
        )
    }

    pub fn cancel(
        &self,
        operator: &str,
        request: u64,
        timeout: Duration,
    ) -> anyhow::Result<RequestView> {
        self.request(
            &Request::Cancel {
                operator: operator.to_string(),
                request,
            },
            timeout,
        )
    }

    pub fn state(&self, timeout: Duration) -> anyhow::Result<ServerState> {
        self.state_of(&Request::State, timeout)
    }

    /// Takes the uplink authority for the server's site as `operator`
    /// ([`Request::Takeover`]); returns the server's state after it.
    pub fn takeover(&self, operator: &str, timeout: Duration) -> anyhow::Result<ServerState> {
        self.state_of(
            &Request::Takeover {
                operator: operator.to_string(),
            },
            timeout,
        )
    }

    /// Archive records from byte `from_byte` of the server's archive: (records, the byte
    /// to ask from next, the archive's size).
    pub fn archive(
        &self,
        from_byte: u64,
        timeout: Duration,
    ) -> anyhow::Result<(Vec<super::Archived>, u64, u64)> {
        match self.call(&Request::Archive { from_byte }, timeout)? {
            Reply::Archive {
                records,
                next_byte,
                total_bytes,
            } => Ok((records, next_byte, total_bytes)),
            Reply::Error { message } => anyhow::bail!("{message}"),
            _ => anyhow::bail!("the server did not answer with its archive"),
        }
    }

    fn state_of(&self, req: &Request, timeout: Duration) -> anyhow::Result<ServerState> {
        match self.call(req, timeout)? {
            Reply::State { state } => Ok(*state),
            Reply::Error { message } => anyhow::bail!("{message}"),
            Reply::Request { .. } => anyhow::bail!("the server answered with a request"),
            Reply::Archive { .. } => anyhow::bail!("the server answered with its archive"),
        }
    }

    /// The client's Zenoh session (to subscribe to the server's state and feed).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    pub fn close(self) {
        let _ = self.session.close().wait();
    }
}
