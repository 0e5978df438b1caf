//! MCAP recording of everything the ground sends and receives.
//!
//! Channels (log time = wall-clock Unix time in ns; every message also carries its
//! mission time):
//!
//! | topic              | encoding | schema                   | content                                   |
//! |--------------------|----------|--------------------------|-------------------------------------------|
//! | `/wire/uplink`     | cbor     | (none)                   | every envelope the ground sends, as sent  |
//! | `/wire/downlink`   | cbor     | (none)                   | every distinct envelope received          |
//! | `/wire/link_report`| cbor     | (none)                   | every link report received                |
//! | `/rover/pose`      | json     | `foxglove.PoseInFrame`   | rover pose from telemetry                 |
//! | `/rover/camera`    | json     | `foxglove.CompressedImage` | downlinked camera frames (PNG)          |
//! | `/rover/risk_map`  | json     | `foxglove.Grid`          | downlinked CVaR maps                      |
//! | `/events`          | json     | `foxglove.Log`           | rover events                              |
//! | `/link/status`     | json     | `rgd.LinkStatus`         | the link's state                          |
//! | `/ground/operations` | json   | `rgd.Operation`          | who did what: each command sent (by whom), and on a ground server each request, decision and takeover |
//!
//! The `foxglove.*` schemas are Foxglove's well-known message schemas (JSON Schema
//! encoding, bytes as base64), so Foxglove shows the pose, images, grid and log directly.
//!
//! A recording survives a crash: the open chunk is closed and written out at most
//! [`FLUSH_EVERY`] after its first message (on the next message or the station's next
//! poll), so a ground process killed without a clean stop leaves a file that a linear
//! (non-seeking) MCAP reader reads up to the last second or so before the kill (it has
//! no summary, which [`Recorder::finish`] writes, so a seeking reader refuses it).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::time::{Duration, Instant};

use base64::Engine;
use mcap::records::MessageHeader;
use serde_json::json;
use shared::protocol::{Opened, Payload};

/// What someone on the ground did, for the recording's `/ground/operations` channel.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Operation {
    pub mission_t: f64,
    /// `sent`, `submitted`, `approved`, `cancelled`, `takeover`.
    pub op: String,
    pub operator: String,
    pub site: String,
    pub request: Option<u64>,
    pub seq: Option<u64>,
    pub description: String,
    pub detail: String,
}

/// Errors of the recorder.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("recording {path}: {detail}")]
    Io { path: String, detail: String },
}

struct Channels {
    uplink: u16,
    downlink: u16,
    link_report: u16,
    pose: u16,
    camera: u16,
    grid: u16,
    log: u16,
    link_status: u16,
    operations: u16,
}

/// An open MCAP recording.
pub struct Recorder {
    path: String,
    writer: mcap::Writer<BufWriter<File>>,
    ch: Channels,
    seq: u32,
    pub messages: u64,
    /// When the open chunk got its first message (`None`: no chunk open).
    open_since: Option<Instant>,
}

/// Longest time a written message stays in an open chunk (not yet readable after a
/// crash).
pub const FLUSH_EVERY: Duration = Duration::from_secs(1);

const POSE_SCHEMA: &str = r#"{"title":"foxglove.PoseInFrame","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"pose":{"type":"object","properties":{"position":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},"orientation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}}}}"#;
const IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;
const GRID_SCHEMA: &str = r#"{"title":"foxglove.Grid","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"pose":{"type":"object"},"column_count":{"type":"integer"},"cell_size":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"}}},"row_stride":{"type":"integer"},"cell_stride":{"type":"integer"},"fields":{"type":"array","items":{"type":"object","properties":{"name":{"type":"string"},"offset":{"type":"integer"},"type":{"type":"integer"}}}},"data":{"type":"string","contentEncoding":"base64"}}}"#;
const LOG_SCHEMA: &str = r#"{"title":"foxglove.Log","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"level":{"type":"integer"},"message":{"type":"string"},"name":{"type":"string"},"file":{"type":"string"},"line":{"type":"integer"}}}"#;
const OPERATION_SCHEMA: &str = r#"{"title":"rgd.Operation","type":"object","description":"Who did what on the ground (docs/deployment.md)","properties":{"mission_t":{"type":"number"},"op":{"type":"string","description":"sent, submitted, approved, cancelled, takeover"},"operator":{"type":"string"},"site":{"type":"string"},"request":{"type":["integer","null"]},"seq":{"type":["integer","null"]},"description":{"type":"string"},"detail":{"type":"string"}}}"#;
const LINK_STATUS_SCHEMA: &str = r#"{"title":"rgd.LinkStatus","type":"object","description":"The link's state, see docs/protocol.md (link_status)","properties":{"mission_t":{"type":"number"},"uplink":{"type":"object"},"downlink":{"type":"object"}}}"#;

fn stamp(unix_ns: u64) -> serde_json::Value {
    json!({ "sec": unix_ns / 1_000_000_000, "nsec": unix_ns % 1_000_000_000 })
}

impl Recorder {
    /// Creates `path` and declares every channel.
    pub fn create(path: &Path) -> Result<Recorder, RecordingError> {
        let p = path.display().to_string();
        let err = |e: &dyn std::fmt::Display| RecordingError::Io {
            path: p.clone(),
            detail: e.to_string(),
        };
        let f = File::create(path).map_err(|e| err(&e))?;
        let mut w = mcap::WriteOptions::new()
            .compression(None)
            .profile("rgd")
            .create(BufWriter::new(f))
            .map_err(|e| err(&e))?;
        let meta = BTreeMap::new();
        let mut schema = |name: &str, text: &str| w.add_schema(name, "jsonschema", text.as_bytes());
        let pose_s = schema("foxglove.PoseInFrame", POSE_SCHEMA).map_err(|e| err(&e))?;
        let image_s = schema("foxglove.CompressedImage", IMAGE_SCHEMA).map_err(|e| err(&e))?;
        let grid_s = schema("foxglove.Grid", GRID_SCHEMA).map_err(|e| err(&e))?;
        let log_s = schema("foxglove.Log", LOG_SCHEMA).map_err(|e| err(&e))?;
        let link_s = schema("rgd.LinkStatus", LINK_STATUS_SCHEMA).map_err(|e| err(&e))?;
        let op_s = schema("rgd.Operation", OPERATION_SCHEMA).map_err(|e| err(&e))?;
        let mut chan =
            |schema: u16, topic: &str, enc: &str| w.add_channel(schema, topic, enc, &meta);
        let ch = Channels {
            uplink: chan(0, "/wire/uplink", "cbor").map_err(|e| err(&e))?,
            downlink: chan(0, "/wire/downlink", "cbor").map_err(|e| err(&e))?,
            link_report: chan(0, "/wire/link_report", "cbor").map_err(|e| err(&e))?,
            pose: chan(pose_s, "/rover/pose", "json").map_err(|e| err(&e))?,
            camera: chan(image_s, "/rover/camera", "json").map_err(|e| err(&e))?,
            grid: chan(grid_s, "/rover/risk_map", "json").map_err(|e| err(&e))?,
            log: chan(log_s, "/events", "json").map_err(|e| err(&e))?,
            link_status: chan(link_s, "/link/status", "json").map_err(|e| err(&e))?,
            operations: chan(op_s, "/ground/operations", "json").map_err(|e| err(&e))?,
        };
        Ok(Recorder {
            path: p,
            writer: w,
            ch,
            seq: 0,
            messages: 0,
            open_since: None,
        })
    }

    fn write(&mut self, channel: u16, unix_ns: u64, data: &[u8]) {
        self.seq += 1;
        let h = MessageHeader {
            channel_id: channel,
            sequence: self.seq,
            log_time: unix_ns,
            publish_time: unix_ns,
        };
        match self.writer.write_to_known_channel(&h, data) {
            Ok(()) => {
                self.messages += 1;
                self.open_since.get_or_insert_with(Instant::now);
            }
            Err(e) => tracing::warn!("recording {}: {e}", self.path),
        }
        self.flush_if_due();
    }

    /// Closes the open chunk and writes it out if its first message is [`FLUSH_EVERY`]
    /// old (called on every message and by the station's poll).
    pub fn flush_if_due(&mut self) {
        if self.open_since.is_some_and(|t| t.elapsed() >= FLUSH_EVERY) {
            if let Err(e) = self.writer.flush() {
                tracing::warn!("recording {}: {e}", self.path);
            }
            self.open_since = None;
        }
    }

    fn json(&mut self, channel: u16, unix_ns: u64, v: serde_json::Value) {
        let bytes = v.to_string().into_bytes();
        self.write(channel, unix_ns, &bytes);
    }

    /// Writes the mission clock as metadata `rgd.clock` (epoch_unix_ms, mission_start_s,
    /// time_scale), so a replay maps log times to mission time exactly.
    pub fn write_clock(&mut self, clock: &shared::clock::MissionClock) {
        let mut m = BTreeMap::new();
        m.insert("epoch_unix_ms".to_string(), clock.epoch_unix_ms.to_string());
        m.insert(
            "mission_start_s".to_string(),
            format!("{}", clock.mission_start_s),
        );
        m.insert("time_scale".to_string(), format!("{}", clock.time_scale));
        let md = mcap::records::Metadata {
            name: "rgd.clock".into(),
            metadata: m,
        };
        if let Err(e) = self.writer.write_metadata(&md) {
            tracing::warn!("recording {}: {e}", self.path);
        }
    }

    /// Records an envelope sent on the uplink.
    pub fn sent(&mut self, bytes: &[u8]) {
        let ns = now_ns();
        self.write(self.ch.uplink, ns, bytes);
    }

    /// Records a link report as received.
    pub fn link_report(&mut self, bytes: &[u8]) {
        let ns = now_ns();
        self.write(self.ch.link_report, ns, bytes);
    }

    /// Records the link's status.
    pub fn link_status(&mut self, mission_t: f64, st: &shared::protocol::LinkStatus) {
        let ns = now_ns();
        let v = json!({ "mission_t": mission_t, "uplink": st.uplink, "downlink": st.downlink });
        self.json(self.ch.link_status, ns, v);
    }

    /// Records what an operator did.
    pub fn operation(&mut self, op: &Operation) {
        let ns = now_ns();
        match serde_json::to_value(op) {
            Ok(v) => self.json(self.ch.operations, ns, v),
            Err(e) => tracing::warn!("recording {}: {e}", self.path),
        }
    }

    /// Records a distinct downlink envelope and what it carries.
    pub fn received(&mut self, bytes: &[u8], o: &Opened) {
        let ns = now_ns();
        self.write(self.ch.downlink, ns, bytes);
        let b64 = |b: &[u8]| base64::engine::general_purpose::STANDARD.encode(b);
        match &o.payload {
            Payload::Telemetry(t) => {
                let (s, c) = (t.pose.yaw / 2.0).sin_cos();
                let v = json!({
                    "timestamp": stamp(ns), "frame_id": "world",
                    "pose": { "position": { "x": t.pose.x, "y": t.pose.y, "z": t.pose.z },
                              "orientation": { "x": 0.0, "y": 0.0, "z": s, "w": c } }
                });
                self.json(self.ch.pose, ns, v);
            }
            Payload::Event(e) => {
                let v = json!({ "timestamp": stamp(ns), "level": 2, "message": format!("t={:.1} s {:?}: {}", o.envelope.t, e.kind, e.detail), "name": "rover", "file": "", "line": 0 });
                self.json(self.ch.log, ns, v);
            }
            Payload::Ack(a) => {
                let v = json!({ "timestamp": stamp(ns), "level": 2, "message": format!("t={:.1} s answer {:?} to {}", a.t, a.status, a.command_id.map(|i| i.hex()).unwrap_or_else(|| format!("digest {}", a.digest))), "name": "rover", "file": "", "line": 0 });
                self.json(self.ch.log, ns, v);
            }
            Payload::CameraFrame(f) => {
                let v = json!({ "timestamp": stamp(ns), "frame_id": "camera", "data": b64(&f.png), "format": "png" });
                self.json(self.ch.camera, ns, v);
            }
            Payload::RiskMap(m) => {
                // One float32 field "cvar" per cell; unknown cells are NaN.
                let mut data = Vec::with_capacity(m.cvar_q.len() * 4);
                for &q in &m.cvar_q {
                    let v = if q == 255 {
                        f32::NAN
                    } else {
                        q as f32 / 254.0 * m.cvar_max
                    };
                    data.extend_from_slice(&v.to_le_bytes());
                }
                let half = m.resolution / 2.0;
                let v = json!({
                    "timestamp": stamp(ns), "frame_id": "world",
                    "pose": { "position": { "x": m.origin[0] - half, "y": m.origin[1] - half, "z": 0.0 },
                              "orientation": { "x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0 } },
                    "column_count": m.width, "cell_size": { "x": m.resolution, "y": m.resolution },
                    "row_stride": m.width * 4, "cell_stride": 4,
                    "fields": [ { "name": "cvar", "offset": 0, "type": 7 } ],
                    "data": b64(&data)
                });
                self.json(self.ch.grid, ns, v);
            }
            _ => {}
        }
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<u64, RecordingError> {
        self.writer.finish().map_err(|e| RecordingError::Io {
            path: self.path.clone(),
            detail: e.to_string(),
        })?;
        Ok(self.messages)
    }
}

fn now_ns() -> u64 {
    (shared::clock::unix_ms_now_f64() * 1.0e6) as u64
}
