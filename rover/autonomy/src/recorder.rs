//! The flight recorder: per cycle, the inputs the autonomy used and its decision, in an
//! MCAP file (`rover-flight.mcap` in the rover's state directory); and its replay.
//!
//! # What is recorded
//! - Metadata `rgd.flight` (JSON): the executive's configuration, the rover capability,
//!   the start pose, the model directory and the SHA-256 of its files, the decimation.
//! - Channel `/flight/cycle` (CBOR, one message per recorded cycle, log time = mission
//!   time in ns): [`CycleRecord`] = the cycle number, the executive's state before the
//!   cycle ([`ExecutiveState`]: map, camera context, generator state, counters,
//!   settings), the cycle's [`CycleInputs`] (pose estimate, camera frame, range scan,
//!   goal, settings in force) and its [`Decision`] (every candidate trajectory with its
//!   `c_risk` and verdict, the chosen one, the executed trajectory, arrival, safe stop,
//!   escape).
//!
//! Because each record carries the state it started from, every recorded cycle can be
//! re-run on its own: [`verify`] restores the state, runs [`Executive::cycle`] on the
//! recorded inputs and compares the decision (the copper-rs idea: the log is the test).
//!
//! # Size
//! A record is dominated by the range scan (16 bytes a return, about 13,000 returns) and
//! the camera frames; chunks are zstd-compressed. The size is bounded two ways:
//! `decimation` (record every k-th cycle; 1 records every cycle) and `max_bytes` (the
//! recorder stops, with a warning, before the file would pass it). Measured sizes are in
//! `docs/architecture.md`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::executive::{
    Candidate, CycleInputs, CycleReport, Executive, ExecutiveConfig, ExecutiveState,
};
use risk::RoverCapability;
use vehicle::Pose2;

/// File name of the flight recording in the rover's state directory.
pub const FLIGHT_FILE: &str = "rover-flight.mcap";
/// Default decimation of the rover process: every 40th cycle (one record each 10 s of
/// driving; lock-step rehearsals record every cycle). See `docs/architecture.md` for the
/// measured sizes.
pub const DEFAULT_DECIMATION: u32 = 40;
/// Default size bound of a flight recording, bytes (2 GiB).
pub const DEFAULT_MAX_BYTES: u64 = 2 << 30;
const CYCLE_TOPIC: &str = "/flight/cycle";
const HEADER_NAME: &str = "rgd.flight";

/// Errors of the flight recorder and its replay.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error("{path}: {detail}")]
    Io { path: String, detail: String },
    #[error("{path}: not a flight recording: {detail}")]
    Format { path: String, detail: String },
    #[error("replay: {0}")]
    Replay(String),
}

/// What the recording says about the autonomy that made it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightHeader {
    pub config: ExecutiveConfig,
    pub capability: RoverCapability,
    pub start: Pose2,
    /// Model directory as the rover loaded it.
    pub model: PathBuf,
    /// SHA-256 over the model's files (`model.json` and the ONNX files, in name order).
    pub model_digest: String,
    pub decimation: u32,
}

/// The decision of a cycle, as recorded and as compared by the replay. Wall-clock stage
/// times are not part of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub candidates: Vec<Candidate>,
    pub chosen: Option<usize>,
    pub executed: Vec<[f32; 2]>,
    pub gamma_in_force: f32,
    pub executed_risk: Option<f32>,
    pub distance: Option<f32>,
    pub arrived: bool,
    pub exploring: bool,
    pub escape: bool,
    pub safe_stop: Option<String>,
    pub latch: Option<String>,
    pub settings_error: Option<String>,
}

impl Decision {
    pub fn of(r: &CycleReport) -> Self {
        Self {
            candidates: r.candidates.clone(),
            chosen: r.chosen,
            executed: r.executed.clone(),
            gamma_in_force: r.gamma_in_force,
            executed_risk: r.executed_risk,
            distance: r.distance,
            arrived: r.arrived,
            exploring: r.exploring,
            escape: r.escape,
            safe_stop: r.safe_stop.clone(),
            latch: r.latch.clone(),
            settings_error: r.settings_error.clone(),
        }
    }

    /// The first field in which `self` and `other` differ (bitwise for numbers), if any.
    pub fn first_difference(&self, other: &Decision) -> Option<&'static str> {
        let bits = |v: &[[f32; 2]]| {
            v.iter()
                .flat_map(|p| [p[0].to_bits(), p[1].to_bits()])
                .collect::<Vec<_>>()
        };
        let cand = |c: &[Candidate]| {
            c.iter()
                .map(|c| (bits(&c.waypoints), c.c_risk.to_bits(), c.safe, c.stationary))
                .collect::<Vec<_>>()
        };
        if cand(&self.candidates) != cand(&other.candidates) {
            return Some("candidate trajectories or their risk");
        }
        if self.chosen != other.chosen {
            return Some("chosen candidate");
        }
        if bits(&self.executed) != bits(&other.executed) {
            return Some("executed trajectory");
        }
        if self.gamma_in_force.to_bits() != other.gamma_in_force.to_bits() {
            return Some("gamma in force");
        }
        if self.executed_risk.map(f32::to_bits) != other.executed_risk.map(f32::to_bits) {
            return Some("executed risk");
        }
        if self.distance.map(f32::to_bits) != other.distance.map(f32::to_bits) {
            return Some("distance estimate");
        }
        if self.arrived != other.arrived {
            return Some("arrival");
        }
        if self.exploring != other.exploring {
            return Some("exploration");
        }
        if self.escape != other.escape {
            return Some("escape");
        }
        if self.safe_stop != other.safe_stop {
            return Some("safe stop");
        }
        if self.latch != other.latch {
            return Some("latched safe stop");
        }
        if self.settings_error != other.settings_error {
            return Some("settings");
        }
        None
    }
}

/// One recorded cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CycleRecord {
    /// Cycle number of the executive (1 = its first cycle).
    pub cycle: u64,
    pub state: ExecutiveState,
    pub inputs: CycleInputs,
    pub decision: Decision,
}

/// SHA-256 over a model directory's `model.json` and `*.onnx` files, in name order.
pub fn model_digest(dir: &Path) -> String {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.extension().is_some_and(|x| x == "onnx")
                        || p.file_name().is_some_and(|n| n == "model.json")
                })
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    let mut h = Sha256::new();
    for p in names {
        if let Ok(bytes) = std::fs::read(&p) {
            h.update(
                p.file_name()
                    .map(|n| n.as_encoded_bytes())
                    .unwrap_or_default(),
            );
            h.update(&bytes);
        }
    }
    hex::encode(h.finalize())
}

/// Writes a flight recording.
pub struct FlightRecorder {
    path: String,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channel: u16,
    decimation: u32,
    max_bytes: u64,
    /// Cycles seen, records written, bytes of message data written.
    cycles: u64,
    pub records: u64,
    pub bytes: u64,
    full: bool,
}

impl FlightRecorder {
    /// Creates `path` (replacing it) and writes the header.
    pub fn create(
        path: &Path,
        header: &FlightHeader,
        max_bytes: u64,
    ) -> Result<Self, RecorderError> {
        let p = path.display().to_string();
        let err = |e: &dyn std::fmt::Display| RecorderError::Io {
            path: p.clone(),
            detail: e.to_string(),
        };
        if header.decimation == 0 {
            return Err(RecorderError::Io {
                path: p,
                detail: "decimation must be at least 1".into(),
            });
        }
        let f = File::create(path).map_err(|e| err(&e))?;
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("rgd-flight")
            .create(BufWriter::new(f))
            .map_err(|e| err(&e))?;
        let json = serde_json::to_string(header).map_err(|e| err(&e))?;
        let mut m = BTreeMap::new();
        m.insert("header".to_string(), json);
        w.write_metadata(&mcap::records::Metadata {
            name: HEADER_NAME.into(),
            metadata: m,
        })
        .map_err(|e| err(&e))?;
        let channel = w
            .add_channel(0, CYCLE_TOPIC, "cbor", &BTreeMap::new())
            .map_err(|e| err(&e))?;
        Ok(Self {
            path: p,
            writer: Some(w),
            channel,
            decimation: header.decimation,
            max_bytes,
            cycles: 0,
            records: 0,
            bytes: 0,
            full: false,
        })
    }

    /// Whether the next cycle is recorded (the caller then takes the executive's state).
    pub fn due(&self) -> bool {
        !self.full && self.cycles.is_multiple_of(u64::from(self.decimation))
    }

    /// Counts a cycle and, when `before` (the state before it) is given, records it.
    pub fn cycle(
        &mut self,
        before: Option<ExecutiveState>,
        inputs: &CycleInputs,
        report: &CycleReport,
    ) -> Result<(), RecorderError> {
        self.cycles += 1;
        let Some(state) = before else {
            return Ok(());
        };
        let rec = CycleRecord {
            cycle: self.cycles,
            state,
            inputs: inputs.clone(),
            decision: Decision::of(report),
        };
        self.write(&rec)
    }

    /// Writes one record (also used to build altered recordings in tests).
    pub fn write(&mut self, rec: &CycleRecord) -> Result<(), RecorderError> {
        let mut buf = Vec::new();
        ciborium::into_writer(rec, &mut buf).map_err(|e| RecorderError::Io {
            path: self.path.clone(),
            detail: e.to_string(),
        })?;
        if self.bytes + buf.len() as u64 > self.max_bytes {
            if !self.full {
                tracing::warn!(
                    "flight recorder {}: stopping at {} records, the next would pass its bound of {} bytes",
                    self.path,
                    self.records,
                    self.max_bytes
                );
            }
            self.full = true;
            return Ok(());
        }
        let Some(w) = self.writer.as_mut() else {
            return Ok(());
        };
        let ns = (rec.inputs.t.max(0.0) * 1e9) as u64;
        let h = MessageHeader {
            channel_id: self.channel,
            sequence: self.records as u32,
            log_time: ns,
            publish_time: ns,
        };
        w.write_to_known_channel(&h, &buf)
            .map_err(|e| RecorderError::Io {
                path: self.path.clone(),
                detail: e.to_string(),
            })?;
        self.records += 1;
        self.bytes += buf.len() as u64;
        Ok(())
    }

    /// Flushes and closes the file (also done on drop).
    pub fn finish(&mut self) -> Result<(), RecorderError> {
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(|e| RecorderError::Io {
                path: self.path.clone(),
                detail: e.to_string(),
            })?;
        }
        Ok(())
    }
}

impl Drop for FlightRecorder {
    fn drop(&mut self) {
        if let Err(e) = self.finish() {
            tracing::warn!("{e}");
        }
    }
}

/// A flight recording read back.
pub struct FlightLog {
    pub header: FlightHeader,
    pub records: Vec<CycleRecord>,
    /// Why reading stopped early (a recording cut short by a crash), if it did.
    pub truncated: Option<String>,
}

impl FlightLog {
    /// Reads `path` (a recording cut short is read up to where it ends, and says so).
    pub fn read(path: &Path) -> Result<Self, RecorderError> {
        let p = path.display().to_string();
        let fmt = |detail: String| RecorderError::Format {
            path: p.clone(),
            detail,
        };
        let buf = std::fs::read(path).map_err(|e| RecorderError::Io {
            path: p.clone(),
            detail: e.to_string(),
        })?;
        let opts = mcap::read::Options::IgnoreEndMagic.into();
        let mut header = None;
        let reader = mcap::read::LinearReader::new_with_options(&buf, opts)
            .map_err(|e| fmt(e.to_string()))?;
        for rec in reader {
            let Ok(rec) = rec else { break };
            if let mcap::records::Record::Metadata(m) = rec
                && m.name == HEADER_NAME
            {
                let json = m
                    .metadata
                    .get("header")
                    .ok_or_else(|| fmt("rgd.flight metadata has no header".into()))?;
                header = Some(
                    serde_json::from_str::<FlightHeader>(json)
                        .map_err(|e| fmt(format!("rgd.flight header: {e}")))?,
                );
            }
        }
        let header = header.ok_or_else(|| fmt("no rgd.flight header".into()))?;
        let mut records = Vec::new();
        let mut truncated = None;
        let stream =
            mcap::MessageStream::new_with_options(&buf, opts).map_err(|e| fmt(e.to_string()))?;
        for m in stream {
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    truncated = Some(e.to_string());
                    break;
                }
            };
            if m.channel.topic != CYCLE_TOPIC {
                continue;
            }
            let rec: CycleRecord = ciborium::from_reader(&m.data[..]).map_err(|e| {
                fmt(format!(
                    "record {} of {CYCLE_TOPIC} does not decode: {e}",
                    records.len() + 1
                ))
            })?;
            records.push(rec);
        }
        Ok(Self {
            header,
            records,
            truncated,
        })
    }
}

/// Outcome of a replay.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplaySummary {
    pub records: usize,
    /// The first recorded cycle whose decision differs, and in what.
    pub first_difference: Option<(u64, &'static str)>,
}

/// Re-runs every recorded cycle on `exec` (built with the recording's configuration and
/// model) and compares the decisions.
pub fn verify(exec: &mut Executive, log: &FlightLog) -> Result<ReplaySummary, RecorderError> {
    for rec in &log.records {
        exec.restore(rec.state.clone())
            .map_err(|e| RecorderError::Replay(format!("cycle {}: {e}", rec.cycle)))?;
        let report = exec
            .cycle(&rec.inputs)
            .map_err(|e| RecorderError::Replay(format!("cycle {}: {e}", rec.cycle)))?;
        if let Some(what) = rec.decision.first_difference(&Decision::of(&report)) {
            return Ok(ReplaySummary {
                records: log.records.len(),
                first_difference: Some((rec.cycle, what)),
            });
        }
    }
    Ok(ReplaySummary {
        records: log.records.len(),
        first_difference: None,
    })
}
