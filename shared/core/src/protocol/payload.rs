//! Payload types. Each is the CBOR `body` of an envelope whose `kind` names it.
//!
//! Units: metres, radians, seconds of mission time, milliseconds of compute time.
//! Trajectories in telemetry are in the world frame (x east, y north), so a console can
//! draw them without knowing the rover's frame at planning time.

use serde::{Deserialize, Serialize};

use super::envelope::{MessageId, ProtocolError};

/// The `kind` of an envelope: which payload type its body holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PayloadKind {
    Command,
    Ack,
    Telemetry,
    Event,
    CameraFrame,
    RiskMap,
    LinkStatus,
    LinkReport,
    HopAck,
    PredictionState,
}

impl PayloadKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            PayloadKind::Command => "command",
            PayloadKind::Ack => "ack",
            PayloadKind::Telemetry => "telemetry",
            PayloadKind::Event => "event",
            PayloadKind::CameraFrame => "camera_frame",
            PayloadKind::RiskMap => "risk_map",
            PayloadKind::LinkStatus => "link_status",
            PayloadKind::LinkReport => "link_report",
            PayloadKind::HopAck => "hop_ack",
            PayloadKind::PredictionState => "prediction_state",
        }
    }
}

/// Every payload.
#[derive(Debug, Clone, PartialEq)]
pub enum Payload {
    Command(Command),
    Ack(CommandAck),
    Telemetry(Box<Telemetry>),
    Event(Event),
    CameraFrame(CameraFrame),
    RiskMap(RiskMapImage),
    LinkStatus(Box<LinkStatus>),
    LinkReport(LinkReport),
    HopAck(HopAck),
    PredictionState(PredictionState),
}

fn encode<T: Serialize>(v: &T) -> Vec<u8> {
    let mut out = Vec::new();
    if ciborium::into_writer(v, &mut out).is_err() {
        out.clear();
    }
    out
}

fn decode<T: for<'de> Deserialize<'de>>(
    kind: PayloadKind,
    body: &[u8],
) -> Result<T, ProtocolError> {
    super::envelope::strict_cbor(body).map_err(|detail| ProtocolError::MalformedPayload {
        kind: kind.as_str().to_string(),
        detail,
    })
}

impl Payload {
    pub fn kind(&self) -> PayloadKind {
        match self {
            Payload::Command(_) => PayloadKind::Command,
            Payload::Ack(_) => PayloadKind::Ack,
            Payload::Telemetry(_) => PayloadKind::Telemetry,
            Payload::Event(_) => PayloadKind::Event,
            Payload::CameraFrame(_) => PayloadKind::CameraFrame,
            Payload::RiskMap(_) => PayloadKind::RiskMap,
            Payload::LinkStatus(_) => PayloadKind::LinkStatus,
            Payload::LinkReport(_) => PayloadKind::LinkReport,
            Payload::HopAck(_) => PayloadKind::HopAck,
            Payload::PredictionState(_) => PayloadKind::PredictionState,
        }
    }

    pub fn encode_body(&self) -> Vec<u8> {
        match self {
            Payload::Command(v) => encode(v),
            Payload::Ack(v) => encode(v),
            Payload::Telemetry(v) => encode(v),
            Payload::Event(v) => encode(v),
            Payload::CameraFrame(v) => encode(v),
            Payload::RiskMap(v) => encode(v),
            Payload::LinkStatus(v) => encode(v),
            Payload::LinkReport(v) => encode(v),
            Payload::HopAck(v) => encode(v),
            Payload::PredictionState(v) => encode(v),
        }
    }

    pub fn decode_body(kind: PayloadKind, body: &[u8]) -> Result<Payload, ProtocolError> {
        Ok(match kind {
            PayloadKind::Command => Payload::Command(decode(kind, body)?),
            PayloadKind::Ack => Payload::Ack(decode(kind, body)?),
            PayloadKind::Telemetry => Payload::Telemetry(Box::new(decode(kind, body)?)),
            PayloadKind::Event => Payload::Event(decode(kind, body)?),
            PayloadKind::CameraFrame => Payload::CameraFrame(decode(kind, body)?),
            PayloadKind::RiskMap => Payload::RiskMap(decode(kind, body)?),
            PayloadKind::LinkStatus => Payload::LinkStatus(Box::new(decode(kind, body)?)),
            PayloadKind::LinkReport => Payload::LinkReport(decode(kind, body)?),
            PayloadKind::HopAck => Payload::HopAck(decode(kind, body)?),
            PayloadKind::PredictionState => Payload::PredictionState(decode(kind, body)?),
        })
    }

    /// Range checks on the values (see [`crate::protocol::validate`]).
    pub fn validate(&self) -> Result<(), ProtocolError> {
        match self {
            Payload::Command(c) => c.validate(),
            Payload::PredictionState(p) => p.validate(),
            _ => Ok(()),
        }
    }
}

// ---------------------------------------------------------------------------------
// Commands (ground -> rover)

/// A goal image: what the rover should see when it has arrived.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalImage {
    /// Operator's name for the goal (at most 64 bytes).
    pub label: String,
    /// PNG file bytes (8-bit RGB or RGBA, at most 1024 x 1024).
    #[serde(with = "serde_bytes")]
    pub png: Vec<u8>,
    /// Where the goal is in the world frame, when the ground knows it (from orbital
    /// imagery or a rendered goal): the rover refuses a goal inside a keep-out zone.
    #[serde(default)]
    pub at: Option<[f64; 2]>,
}

/// A keep-out zone: a named polygon in the world frame (from orbital imagery) that the
/// rover's footprint may not enter, until `expires_at` (mission time) if given.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeepOutZone {
    /// Unique within the set, 1..=64 bytes.
    pub name: String,
    /// Vertices in order (3..=64, world frame, metres), a simple polygon; the last
    /// vertex joins the first.
    pub polygon: Vec<[f64; 2]>,
    /// Mission time at which the zone stops applying; `None`: never.
    #[serde(default)]
    pub expires_at: Option<f64>,
}

impl KeepOutZone {
    /// Whether the zone applies at mission time `t`.
    pub fn active(&self, t: f64) -> bool {
        self.expires_at.is_none_or(|e| t < e)
    }
}

/// How System 1 and System 2 are combined (the guidance method and its parameters).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case", deny_unknown_fields)]
pub enum GuidanceSettings {
    /// Plain DDPM sampling ("vanilla").
    None,
    /// Classifier guidance, eps = eps_theta + eta * grad c_risk.
    Classifier { eta: f64 },
    /// Sample unguided, truncate each trajectory before its first unsafe waypoint.
    Filter,
    /// Algorithm 1: rejection (t > t2), previous projection (t1 < t <= t2),
    /// small-action projection (t <= t1), every loop bounded.
    Projection {
        t1: u32,
        t2: u32,
        a: f64,
        max_rejections: u32,
        max_projection_iters: u32,
    },
}

impl GuidanceSettings {
    pub fn name(&self) -> &'static str {
        match self {
            GuidanceSettings::None => "none",
            GuidanceSettings::Classifier { .. } => "classifier",
            GuidanceSettings::Filter => "filter",
            GuidanceSettings::Projection { .. } => "projection",
        }
    }
}

/// Risk settings commanded by the operator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskSettings {
    /// Risk tolerance: a trajectory is safe iff CVaR_alpha of its cost <= gamma.
    pub gamma: f64,
    /// CVaR level in (0, 1].
    pub alpha: f64,
    /// Guidance method and its parameters.
    pub guidance: GuidanceSettings,
    /// Number of trajectories sampled per cycle (N), 1..=256.
    pub samples: u32,
    /// Escape policy. When the map puts the rover's own footprint above gamma (standing
    /// still is then not in the safe set), the rover may move only where it is no riskier
    /// than where it stands, and only while that risk is at most `escape_gamma` (at least
    /// gamma); the risk where it stands is then the gamma in force. `None`: it never
    /// escapes; it stands still and tells the ground.
    #[serde(default = "default_escape_gamma")]
    pub escape_gamma: Option<f64>,
    /// Seconds the rover keeps trying without a safe trajectory (standing, turning on the
    /// spot, exploring, re-planning as the map fills in) before it latches a safe stop
    /// that only the ground lifts. `None`: it never latches and keeps trying.
    #[serde(default = "default_stop_after_s")]
    pub stop_after_s: Option<f64>,
}

/// Default escape ceiling (chosen on the validation worlds: `docs/risk.md`, section 11).
pub const DEFAULT_ESCAPE_GAMMA: f64 = 0.9;
/// Default patience before a latched safe stop, seconds (`docs/risk.md`, section 11).
pub const DEFAULT_STOP_AFTER_S: f64 = 10.0;

fn default_escape_gamma() -> Option<f64> {
    Some(DEFAULT_ESCAPE_GAMMA)
}

fn default_stop_after_s() -> Option<f64> {
    Some(DEFAULT_STOP_AFTER_S)
}

impl Default for RiskSettings {
    fn default() -> Self {
        Self {
            gamma: 0.5,
            alpha: 0.9,
            guidance: GuidanceSettings::Projection {
                t1: 3,
                t2: 6,
                a: 0.3,
                max_rejections: 20,
                max_projection_iters: 30,
            },
            samples: 50,
            escape_gamma: default_escape_gamma(),
            stop_after_s: default_stop_after_s(),
        }
    }
}

/// Mode commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModeCommand {
    /// Start driving toward the current goal (or explore if none).
    Start,
    /// Hold position; keep goals and settings.
    Pause,
    /// Stop now and stay stopped until `resume`.
    SafeStop,
    /// Leave pause or safe stop.
    Resume,
}

/// A command. Internally tagged by `type`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Command {
    /// Replace the goal with one goal image.
    Goal { goal: GoalImage },
    /// Replace the goal with a route of goal images, followed in order.
    Route { goals: Vec<GoalImage> },
    /// Set gamma, alpha, the method and its parameters.
    RiskSettings { settings: RiskSettings },
    /// Change mode.
    Mode { mode: ModeCommand },
    /// Replace the set of keep-out zones (an empty set clears them all).
    KeepOut { zones: Vec<KeepOutZone> },
    /// Downlink the planner's state ([`PredictionState`]) at the next planning cycle,
    /// and from then on every `period_s` mission seconds while driving (`None`: this
    /// one only; it also ends an earlier period). Bulk data: sent only within the
    /// downlink budget's bulk share.
    PredictionState {
        #[serde(default)]
        period_s: Option<f64>,
    },
}

impl Command {
    pub fn name(&self) -> &'static str {
        match self {
            Command::Goal { .. } => "goal",
            Command::Route { .. } => "route",
            Command::RiskSettings { .. } => "risk_settings",
            Command::Mode { .. } => "mode",
            Command::KeepOut { .. } => "keep_out",
            Command::PredictionState { .. } => "prediction_state",
        }
    }
    /// A one-line human description for logs and reports.
    pub fn describe(&self) -> String {
        match self {
            Command::Goal { goal } => format!("goal '{}'", goal.label),
            Command::Route { goals } => {
                format!(
                    "route of {} goals [{}]",
                    goals.len(),
                    goals
                        .iter()
                        .map(|g| g.label.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            }
            Command::RiskSettings { settings } => format!(
                "risk settings gamma={} alpha={} method={} N={} escape={} stop_after={}",
                settings.gamma,
                settings.alpha,
                settings.guidance.name(),
                settings.samples,
                settings
                    .escape_gamma
                    .map_or_else(|| "never".to_string(), |g| format!("up to {g}")),
                settings
                    .stop_after_s
                    .map_or_else(|| "never".to_string(), |s| format!("{s} s")),
            ),
            Command::Mode { mode } => format!("mode {mode:?}").to_lowercase(),
            Command::PredictionState { period_s: None } => "downlink the planner state once".into(),
            Command::PredictionState { period_s: Some(p) } => {
                format!("downlink the planner state every {p} s")
            }
            Command::KeepOut { zones } if zones.is_empty() => "keep-out zones cleared".into(),
            Command::KeepOut { zones } => format!(
                "keep-out zones [{}]",
                zones
                    .iter()
                    .map(|z| match z.expires_at {
                        Some(e) => format!("{} (until t = {e} s)", z.name),
                        None => z.name.clone(),
                    })
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }
}

// ---------------------------------------------------------------------------------
// Acknowledgements (rover -> ground)

/// What became of a command.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case", deny_unknown_fields)]
pub enum AckStatus {
    /// Valid; journaled; takes effect at the next cycle.
    Accepted,
    /// Refused; `code` is machine-readable (see docs/protocol.md), `reason` for people.
    Rejected { code: String, reason: String },
    /// The same message id was already processed; nothing was done again. `original`
    /// repeats the first answer's status ("accepted" or "rejected").
    Duplicate { original: String },
    /// Took effect in the rover's control cycle.
    Applied,
}

/// Answer to one received command bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandAck {
    /// Id of the command answered; `None` when the bundle could not be decoded at all.
    pub command_id: Option<MessageId>,
    /// Its sequence number, when known.
    pub command_seq: Option<u64>,
    /// First 8 bytes of SHA-256 of the received bytes, hex: lets a sender match an
    /// answer to an undecodable bundle.
    pub digest: String,
    pub status: AckStatus,
    /// Mission time the rover received (or applied, for `applied`) it.
    pub t: f64,
}

// ---------------------------------------------------------------------------------
// Telemetry (rover -> ground)

/// Rover mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoverMode {
    /// Nothing to do (no start command yet, or route complete).
    Idle,
    Driving,
    Paused,
    /// Stopped by command or by the autonomy (no safe trajectory); see events.
    SafeStopped,
}

/// 3-D pose in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
}

/// Statistics of one guided sampling call.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GuidanceStats {
    pub method: String,
    pub rejections: u32,
    pub projections: u32,
    pub fallbacks: u32,
    /// Fraction of the N returned samples that are in the safe set.
    pub safe_fraction: f32,
}

/// Summary of the rover's current risk map.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskSummary {
    pub alpha: f32,
    pub gamma: f32,
    /// Fraction of map cells observed.
    pub known_fraction: f32,
    /// Fraction of map cells in the safe set (CVaR <= gamma).
    pub safe_fraction: f32,
    pub max_cvar: f32,
}

/// Compute time per stage of the last cycle, milliseconds of wall time.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComputeTimes {
    pub sense_ms: f32,
    pub map_ms: f32,
    pub risk_ms: f32,
    pub encode_ms: f32,
    pub sample_ms: f32,
    pub total_ms: f32,
}

/// Health of the rover process.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Health {
    /// Wall seconds since the process started.
    pub uptime_s: f64,
    /// Records in the command journal.
    pub journal_records: u64,
    /// Commands accepted and rejected since the journal began.
    pub accepted: u64,
    pub rejected: u64,
    /// Bundles dropped unanswered since the process started because they were not
    /// authenticated (not an envelope, unknown version, oversized, bad tag).
    #[serde(default)]
    pub unauthenticated: u64,
    /// Downlink messages not sent since the process started because the journal could
    /// not reserve sequence numbers (a full disk).
    #[serde(default)]
    pub unsent: u64,
    /// Control cycles that overran their period.
    pub overruns: u64,
    /// Downlink messages waiting on the rover for rate or contact.
    pub downlink_backlog: u32,
    /// Telemetry messages thinned (sampled trajectories left out) or skipped, and bulk
    /// messages (camera frames, risk maps) skipped, to fit the downlink budget since the
    /// process started. Events and command answers are never thinned.
    #[serde(default)]
    pub thinned: u64,
    /// Control cycles that escaped (see [`RiskSettings::escape_gamma`]) since the process
    /// started.
    #[serde(default)]
    pub escape_cycles: u64,
    /// Planning cycles that missed their deadline and executed nothing new (see
    /// `docs/risk.md`, "A bounded cycle") since the process started.
    #[serde(default)]
    pub deadline_misses: u64,
    /// Wall time of the planning cycles over the last [`CYCLE_TIME_WINDOW`] cycles,
    /// milliseconds: median, 99th percentile, maximum (`0` before the first cycle).
    #[serde(default)]
    pub cycle_ms: CycleTimes,
}

/// How many recent cycles [`Health::cycle_ms`] summarises.
pub const CYCLE_TIME_WINDOW: usize = 1024;

/// Median, 99th percentile and maximum of recent cycle times, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CycleTimes {
    pub p50: f32,
    pub p99: f32,
    pub max: f32,
}

/// Progress along the current goal route.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalProgress {
    /// Index of the current subgoal in the route.
    pub index: u32,
    pub count: u32,
    pub label: String,
    /// The policy's temporal-distance estimate to the current subgoal, steps.
    pub predicted_distance: Option<f32>,
}

/// Routine telemetry, one per control cycle or heartbeat.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Telemetry {
    pub cycle: u64,
    pub mode: RoverMode,
    pub pose: Pose,
    /// Commanded linear (m/s) and angular (rad/s) velocity.
    pub velocity: [f32; 2],
    /// The trajectory being executed, world frame, metres.
    pub executed: Vec<[f32; 2]>,
    /// All N sampled trajectories of the last cycle, world frame (may be thinned).
    pub samples: Vec<Vec<[f32; 2]>>,
    pub guidance: Option<GuidanceStats>,
    pub risk: Option<RiskSummary>,
    pub compute: ComputeTimes,
    pub health: Health,
    pub goal: Option<GoalProgress>,
    /// The commanded risk settings in force.
    pub settings: RiskSettings,
    /// The tolerance the last planning cycle held its executed trajectory to: the
    /// commanded gamma, or during an escape the (higher) risk where the rover stood.
    pub gamma_in_force: f32,
    /// Absolute risk of the trajectory executed in the last planning cycle: the largest
    /// footprint-dilated CVaR along it on the rover's map (not relative to any gamma).
    /// `None` when the rover stood still (or did not plan).
    pub executed_risk: Option<f32>,
    /// The last planning cycle escaped (its gamma in force is above the commanded gamma).
    pub escape: bool,
    /// Names of the keep-out zones in force (commanded and not expired).
    #[serde(default)]
    pub keep_out: Vec<String>,
}

/// Event kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    Started,
    CommandAccepted,
    CommandRejected,
    CommandApplied,
    ModeChanged,
    GoalReached,
    RouteComplete,
    /// The autonomy stopped: no safe trajectory.
    SafetyStop,
    /// The first cycle of an escape: the map put the rover's own footprint above gamma
    /// and the escape policy let it move at the risk where it stood.
    Escape,
    /// Ground truth of the simulator (rehearsal only): a safety failure happened.
    SimSafetyFailure,
    Overrun,
    Warning,
}

/// Something that happened, never dropped for rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Event {
    pub kind: EventKind,
    pub detail: String,
    /// Related command, when there is one.
    pub command_id: Option<MessageId>,
}

/// A camera frame (bulk).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraFrame {
    pub cycle: u64,
    #[serde(with = "serde_bytes")]
    pub png: Vec<u8>,
}

/// A compressed risk map (bulk): CVaR per cell quantised to a byte.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskMapImage {
    pub cycle: u64,
    /// World coordinates of the centre of cell (0, 0), metres.
    pub origin: [f64; 2],
    pub resolution: f64,
    pub width: u32,
    pub height: u32,
    pub alpha: f32,
    /// CVaR of cell (i, j) = q / 254 * cvar_max; q = 255 marks an unknown cell.
    /// Row-major, row j = 0 at the lowest y.
    #[serde(with = "serde_bytes")]
    pub cvar_q: Vec<u8>,
    pub cvar_max: f32,
    /// The footprint-dilated CVaR per cell, lossless: the values the rover's decisions
    /// compare with gamma (a cell is in the safe set iff its value is finite and at most
    /// gamma; `+inf` where the rover may not stand). Little-endian `f32`, row-major as
    /// `cvar_q`, raw-deflate compressed; see [`RiskMapImage::encode_dilated`].
    #[serde(with = "serde_bytes", default)]
    pub dilated_deflate: Vec<u8>,
}

/// The planner's state of one cycle (bulk, on request or at a period): what the ground
/// needs to re-run the cycle's planning exactly and to predict the next minutes of
/// driving. `state` is the autonomy's `PredictionSnapshot` (format `format`) as CBOR,
/// raw-deflate compressed; the ground decodes it with the autonomy's own types
/// (`autonomy::prediction`), bounded by [`MAX_PREDICTION_STATE_BYTES`] inflated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictionState {
    /// The rover's cycle number.
    pub cycle: u64,
    /// Mission time of the cycle, seconds.
    pub t: f64,
    /// Format of `state` (e.g. `rgd-prediction-v1`).
    pub format: String,
    /// SHA-256 of the rover's System 1 model files: the ground must plan with the same.
    pub model_digest: String,
    #[serde(with = "serde_bytes")]
    pub state: Vec<u8>,
}

/// Most bytes a prediction state may inflate to (16 MiB).
pub const MAX_PREDICTION_STATE_BYTES: usize = 16 << 20;
/// Shortest period of the planner-state downlink, mission seconds.
pub const MIN_PREDICTION_PERIOD_S: f64 = 10.0;

impl PredictionState {
    pub fn validate(&self) -> Result<(), ProtocolError> {
        if !self.t.is_finite() || self.format.len() > 64 || self.model_digest.len() > 128 {
            return Err(ProtocolError::OutOfRange(format!(
                "prediction state of cycle {}: time {} must be finite, format and digest short",
                self.cycle, self.t
            )));
        }
        Ok(())
    }

    /// The inflated `state`, refusing more than [`MAX_PREDICTION_STATE_BYTES`].
    pub fn inflated(&self) -> Result<Vec<u8>, ProtocolError> {
        miniz_oxide::inflate::decompress_to_vec_with_limit(&self.state, MAX_PREDICTION_STATE_BYTES)
            .map_err(|e| {
                ProtocolError::OutOfRange(format!(
                    "prediction state of cycle {}: does not inflate within {MAX_PREDICTION_STATE_BYTES} bytes: {e:?}",
                    self.cycle
                ))
            })
    }
}

/// Most cells a downlinked risk map may have (bounds the decompressed size).
pub const MAX_RISK_MAP_CELLS: usize = 1 << 20;

impl RiskMapImage {
    /// The compressed form of dilated values for [`RiskMapImage::dilated_deflate`].
    pub fn encode_dilated(values: &[f32]) -> Vec<u8> {
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        miniz_oxide::deflate::compress_to_vec(&raw, 6)
    }

    /// The dilated values, exactly as the rover had them; `None` when the message has
    /// none (an older rover). An error says what is wrong with them.
    pub fn dilated(&self) -> Result<Option<Vec<f32>>, String> {
        if self.dilated_deflate.is_empty() {
            return Ok(None);
        }
        let cells = (self.width as usize).saturating_mul(self.height as usize);
        if cells == 0 || cells > MAX_RISK_MAP_CELLS {
            return Err(format!(
                "risk map of cycle {}: {}x{} cells, expected 1..={MAX_RISK_MAP_CELLS}",
                self.cycle, self.width, self.height
            ));
        }
        let raw =
            miniz_oxide::inflate::decompress_to_vec_with_limit(&self.dilated_deflate, cells * 4)
                .map_err(|e| {
                    format!(
                        "risk map of cycle {}: dilated layer does not inflate to {} bytes: {e:?}",
                        self.cycle,
                        cells * 4
                    )
                })?;
        if raw.len() != cells * 4 {
            return Err(format!(
                "risk map of cycle {}: dilated layer holds {} bytes, expected {}",
                self.cycle,
                raw.len(),
                cells * 4
            ));
        }
        Ok(Some(
            raw.chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        ))
    }
}

// ---------------------------------------------------------------------------------
// Link (link -> both sides; receivers -> link)

/// Queue depth of one priority.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QueueDepth {
    pub bundles: u32,
    pub bytes: u64,
}

/// A contact window as the console shows it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContactWindowInfo {
    pub start: f64,
    pub end: f64,
    pub rate_bps: f64,
    pub light_time_s: f64,
}

/// Counters of one direction.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkCounters {
    pub offered: u64,
    pub accepted: u64,
    pub refused: u64,
    pub radiated: u64,
    pub lost: u64,
    pub duplicated: u64,
    pub delivered: u64,
    pub retransmitted: u64,
    pub expired: u64,
    pub acked: u64,
    pub bytes_radiated: u64,
    /// Bundles pushed out of a full queue (also counted in `refused`).
    #[serde(default)]
    pub evicted: u64,
    /// Offers the link could not answer: no readable id, or refusals of offers that
    /// failed authentication beyond the link's report rate (set by the link process).
    #[serde(default)]
    pub unanswered: u64,
    /// Offers and acknowledgements dropped because the link's inbound queue was full
    /// (a flood; senders offer again). Counted on the uplink status only.
    #[serde(default)]
    pub inbound_dropped: u64,
}

/// Bundles of one priority that the link dropped undelivered (evicted from a full
/// queue, refused by the keep-newest policy, or expired before any delivery), as a span
/// of their creation times (the envelope's `t`). `count` is exact; after merging (the
/// list is kept short) a span may also contain bundles that were delivered.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DroppedRange {
    /// Priority index (0 command .. 3 bulk).
    pub priority: u8,
    pub count: u64,
    /// Creation time of the first and last dropped bundle of the span.
    pub first_t: f64,
    pub last_t: f64,
}

/// State of one direction of the link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DirectionStatus {
    /// "uplink" (ground -> rover) or "downlink".
    pub direction: String,
    pub in_contact: bool,
    /// One-way light time now (or of the next contact when out of contact), seconds.
    pub light_time_s: f64,
    pub rate_bps: f64,
    /// Start and end of the current or next contact.
    pub next_contact: Option<[f64; 2]>,
    /// The whole contact plan, for timelines.
    pub contacts: Vec<ContactWindowInfo>,
    /// Bundles waiting for transmission, by priority (index = priority).
    pub queue: [QueueDepth; 4],
    /// Bundles radiated and not yet acknowledged.
    pub awaiting_ack: u32,
    pub counters: LinkCounters,
    /// What was dropped undelivered, by priority and creation time (at most
    /// `shared::link::model::MAX_DROPPED_RANGES` spans), so the receiving side knows
    /// what it will never get.
    #[serde(default)]
    pub dropped: Vec<DroppedRange>,
}

/// The link's own state, published periodically on both networks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkStatus {
    pub uplink: DirectionStatus,
    pub downlink: DirectionStatus,
    /// Mission time the link process started: a change tells a sender the link
    /// restarted (it then offers its unsettled bundles again).
    #[serde(default)]
    pub started_at: f64,
}

/// What the link did with a bundle, reported to the bundle's sender.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case", deny_unknown_fields)]
pub enum BundleEvent {
    /// The link took custody: it will deliver the bundle or report its expiry.
    CustodyAccepted,
    /// The link refused the bundle (queue full, malformed, expired on arrival).
    Refused { reason: String },
    /// Transmission started; `eta` is the expected arrival on the mission clock.
    Radiated { attempt: u32, eta: f64 },
    /// The receiver's hop acknowledgement came back: delivered.
    Delivered { receiver_t: f64 },
    /// The lifetime ran out before delivery was confirmed; never delivered.
    Expired,
    /// The lifetime ran out after at least one transmission, with no acknowledgement.
    Unconfirmed,
}

/// A report about one bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkReport {
    pub bundle_id: MessageId,
    pub event: BundleEvent,
}

/// Receiver's hop acknowledgement of bundles it received from the link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HopAck {
    pub ids: Vec<MessageId>,
}
