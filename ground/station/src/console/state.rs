//! The console's state model: what has been heard, what the operator is editing, and the
//! derived views the panels draw (safe-set preview, ETAs, staleness, downsampled series).
//! No drawing here, so all of it is unit-tested without a window.

use shared::link::stages;
use shared::protocol::{
    CameraFrame, Command, GoalImage, GuidanceSettings, KeepOutZone, LinkStatus, Opened, Payload,
    RiskMapImage, RiskSettings, Telemetry,
};

use crate::console::prediction::PredictionView;
use crate::station::CommandRecord;
use autonomy::prediction::Draft;
use shared::protocol::PredictionState;
use shared::scenario::world::RoverSpec;

/// One telemetry message, reduced to what tracks and plots need.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TelemetrySample {
    /// Generation time on the rover (mission seconds).
    pub t: f64,
    /// Ground receive time (mission seconds).
    pub rx: f64,
    pub x: f32,
    pub y: f32,
    pub speed: f32,
    /// Absolute risk of the executed trajectory (NaN when the rover stood still).
    pub executed_risk: f32,
    /// The gamma the rover held that trajectory to.
    pub gamma_in_force: f32,
    pub max_cvar: f32,
    pub safe_fraction: f32,
    pub compute_ms: f32,
}

impl TelemetrySample {
    pub fn of(t: f64, rx: f64, tel: &Telemetry) -> Self {
        let r = tel.risk.clone().unwrap_or_default();
        Self {
            t,
            rx,
            x: tel.pose.x as f32,
            y: tel.pose.y as f32,
            speed: tel.velocity[0],
            executed_risk: tel.executed_risk.unwrap_or(f32::NAN),
            gamma_in_force: tel.gamma_in_force,
            max_cvar: r.max_cvar,
            safe_fraction: r.safe_fraction,
            compute_ms: tel.compute.total_ms,
        }
    }
}

/// Which series a plot shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Series {
    /// Absolute risk of the executed trajectory.
    ExecutedRisk,
    /// The gamma in force (the commanded gamma, higher during an escape).
    GammaInForce,
    MaxCvar,
    SafeFraction,
    Speed,
    ComputeMs,
}

impl Series {
    pub fn value(self, s: &TelemetrySample) -> f32 {
        match self {
            Series::ExecutedRisk => s.executed_risk,
            Series::GammaInForce => s.gamma_in_force,
            Series::MaxCvar => s.max_cvar,
            Series::SafeFraction => s.safe_fraction,
            Series::Speed => s.speed,
            Series::ComputeMs => s.compute_ms,
        }
    }
}

/// A downlinked risk map, decoded (CVaR per cell, NaN where unknown).
#[derive(Debug, Clone, PartialEq)]
pub struct RiskGrid {
    pub t: f64,
    pub rx: f64,
    pub cycle: u64,
    pub origin: [f64; 2],
    pub resolution: f64,
    pub width: usize,
    pub height: usize,
    pub alpha: f32,
    pub cvar: Vec<f32>,
    /// The footprint-dilated CVaR, exactly as the rover had it (`None` from a rover that
    /// did not send it: the safe set then falls back to the quantised per-cell CVaR and
    /// is only approximate).
    pub dilated: Option<Vec<f32>>,
}

/// How a cell's membership of the safe set changes from the rover's gamma to the previewed one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CellChange {
    Unknown,
    SafeBoth,
    UnsafeBoth,
    /// Unsafe now, safe with the previewed gamma.
    BecomesSafe,
    /// Safe now, unsafe with the previewed gamma.
    BecomesUnsafe,
}

/// Cell counts of a safe set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SafeCounts {
    pub safe: usize,
    pub unsafe_: usize,
    pub unknown: usize,
}

impl SafeCounts {
    /// Fraction of known cells that are safe.
    pub fn safe_fraction(&self) -> f64 {
        let k = self.safe + self.unsafe_;
        if k == 0 {
            0.0
        } else {
            self.safe as f64 / k as f64
        }
    }
}

impl RiskGrid {
    pub fn from_image(t: f64, rx: f64, m: &RiskMapImage) -> Result<Self, String> {
        let (w, h) = (m.width as usize, m.height as usize);
        if w == 0 || h == 0 || w.saturating_mul(h) != m.cvar_q.len() {
            return Err(format!(
                "risk map of cycle {}: {}x{} cells but {} values",
                m.cycle,
                m.width,
                m.height,
                m.cvar_q.len()
            ));
        }
        if !(m.resolution.is_finite() && m.resolution > 0.0) {
            return Err(format!(
                "risk map of cycle {}: resolution {}",
                m.cycle, m.resolution
            ));
        }
        let cvar = m
            .cvar_q
            .iter()
            .map(|&q| {
                if q == 255 {
                    f32::NAN
                } else {
                    q as f32 / 254.0 * m.cvar_max
                }
            })
            .collect();
        let dilated = m.dilated()?;
        if let Some(d) = &dilated
            && d.len() != w * h
        {
            return Err(format!(
                "risk map of cycle {}: {} dilated values for {w}x{h} cells",
                m.cycle,
                d.len()
            ));
        }
        Ok(Self {
            t,
            rx,
            cycle: m.cycle,
            origin: m.origin,
            resolution: m.resolution,
            width: w,
            height: h,
            alpha: m.alpha,
            cvar,
            dilated,
        })
    }

    /// The safe set at `gamma`, computed as the rover computes it ([`risk::safe_set`] on
    /// the dilated values, gamma as the rover's `f32`); `None` without dilated values.
    pub fn safe_set(&self, gamma: f64) -> Option<Vec<bool>> {
        self.dilated
            .as_ref()
            .map(|d| risk::safe_set(d, gamma as f32))
    }

    /// Whether cell `i` is in the safe set at `gamma`; `None` for an unobserved cell.
    fn safe_at(&self, i: usize, gamma: f64) -> Option<bool> {
        let v = self.cvar.get(i).copied().unwrap_or(f32::NAN);
        if v.is_nan() {
            return None;
        }
        Some(match &self.dilated {
            Some(d) => risk::within(d.get(i).copied().unwrap_or(f32::INFINITY), gamma as f32),
            None => v as f64 <= gamma,
        })
    }

    /// Cell counts of the safe set at `gamma` (observed cells only).
    pub fn counts(&self, gamma: f64) -> SafeCounts {
        let mut c = SafeCounts::default();
        for i in 0..self.cvar.len() {
            match self.safe_at(i, gamma) {
                None => c.unknown += 1,
                Some(true) => c.safe += 1,
                Some(false) => c.unsafe_ += 1,
            }
        }
        c
    }

    pub fn change(&self, i: usize, gamma_now: f64, gamma_new: f64) -> CellChange {
        let (Some(a), Some(b)) = (self.safe_at(i, gamma_now), self.safe_at(i, gamma_new)) else {
            return CellChange::Unknown;
        };
        match (a, b) {
            (true, true) => CellChange::SafeBoth,
            (false, false) => CellChange::UnsafeBoth,
            (false, true) => CellChange::BecomesSafe,
            (true, false) => CellChange::BecomesUnsafe,
        }
    }

    /// RGBA pixels of the preview, row 0 at the highest y (image order).
    pub fn preview_rgba(&self, gamma_now: f64, gamma_new: f64) -> Vec<u8> {
        let mut out = vec![0u8; self.width * self.height * 4];
        for j in 0..self.height {
            let row = self.height - 1 - j;
            for i in 0..self.width {
                let px = match self.change(j * self.width + i, gamma_now, gamma_new) {
                    CellChange::Unknown => [0, 0, 0, 0],
                    CellChange::SafeBoth => [40, 200, 80, 90],
                    CellChange::UnsafeBoth => [230, 40, 30, 140],
                    CellChange::BecomesSafe => [40, 220, 240, 200],
                    CellChange::BecomesUnsafe => [255, 150, 0, 220],
                };
                let k = (row * self.width + i) * 4;
                out[k..k + 4].copy_from_slice(&px);
            }
        }
        out
    }

    /// World bounds [x0, y0, x1, y1] of the map's cells.
    pub fn bounds(&self) -> [f64; 4] {
        let h = self.resolution / 2.0;
        [
            self.origin[0] - h,
            self.origin[1] - h,
            self.origin[0] - h + self.width as f64 * self.resolution,
            self.origin[1] - h + self.height as f64 * self.resolution,
        ]
    }
}

/// A goal image in the library.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalEntry {
    pub label: String,
    pub png: Vec<u8>,
    /// Where the goal is, when known (goals rendered from the scenario's world).
    pub pose: Option<[f64; 2]>,
    /// Where it came from (file or scenario).
    pub source: String,
}

impl GoalEntry {
    pub fn image(&self) -> GoalImage {
        GoalImage {
            label: self.label.clone(),
            png: self.png.clone(),
            at: self.pose,
        }
    }
}

/// Terrain colours for the map view (row 0 at the highest y, RGBA).
#[derive(Debug, Clone, PartialEq)]
pub struct TerrainView {
    pub width: usize,
    pub height: usize,
    /// World size covered, metres (from (0, 0)).
    pub size_m: [f64; 2],
    pub rgba: Vec<u8>,
}

impl TerrainView {
    /// From `nx` x `ny` terrain cells (row 0 at the lowest y) spaced `res` apart,
    /// downsampled so that no side exceeds `max_side` pixels.
    pub fn from_cells(nx: usize, ny: usize, res: f64, rgb: &[[u8; 3]], max_side: usize) -> Self {
        let step = nx.max(ny).div_ceil(max_side.max(1)).max(1);
        let w = nx.div_ceil(step).max(1);
        let h = ny.div_ceil(step).max(1);
        let mut rgba = Vec::with_capacity(w * h * 4);
        for r in 0..h {
            let j = ((h - 1 - r) * step).min(ny.saturating_sub(1));
            for c in 0..w {
                let i = (c * step).min(nx.saturating_sub(1));
                let px = rgb.get(j * nx + i).copied().unwrap_or([0, 0, 0]);
                rgba.extend_from_slice(&[px[0], px[1], px[2], 255]);
            }
        }
        Self {
            width: w,
            height: h,
            size_m: [(nx - 1).max(1) as f64 * res, (ny - 1).max(1) as f64 * res],
            rgba,
        }
    }
}

/// A line of the event log.
#[derive(Debug, Clone, PartialEq)]
pub struct LogLine {
    /// Mission time.
    pub t: f64,
    /// "rover" (an event), "console" (the operator's actions), "error".
    pub source: &'static str,
    pub text: String,
}

/// The latest camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraView {
    pub t: f64,
    pub rx: f64,
    pub frame: CameraFrame,
}

/// Guidance methods in the form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    None,
    Classifier,
    Filter,
    Projection,
}

impl Method {
    pub const ALL: [Method; 4] = [
        Method::None,
        Method::Classifier,
        Method::Filter,
        Method::Projection,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Method::None => "none (vanilla)",
            Method::Classifier => "classifier",
            Method::Filter => "filter",
            Method::Projection => "projection",
        }
    }
}

/// The risk settings form, as typed (text fields, parsed on send).
#[derive(Debug, Clone, PartialEq)]
pub struct RiskForm {
    pub gamma: String,
    pub alpha: String,
    pub samples: String,
    pub method: Method,
    pub eta: String,
    pub t1: String,
    pub t2: String,
    pub a: String,
    pub max_rejections: String,
    pub max_projection_iters: String,
    /// Escape ceiling, or `never`.
    pub escape_gamma: String,
    /// Seconds before a latched safe stop, or `never`.
    pub stop_after_s: String,
}

impl RiskForm {
    pub fn from_settings(s: &RiskSettings) -> Self {
        let mut f = Self {
            gamma: format!("{}", s.gamma),
            alpha: format!("{}", s.alpha),
            samples: format!("{}", s.samples),
            method: Method::Projection,
            eta: "1.0".into(),
            t1: "3".into(),
            t2: "6".into(),
            a: "0.3".into(),
            max_rejections: "20".into(),
            max_projection_iters: "30".into(),
            escape_gamma: s
                .escape_gamma
                .map_or_else(|| "never".to_string(), |g| format!("{g}")),
            stop_after_s: s
                .stop_after_s
                .map_or_else(|| "never".to_string(), |g| format!("{g}")),
        };
        match &s.guidance {
            GuidanceSettings::None => f.method = Method::None,
            GuidanceSettings::Filter => f.method = Method::Filter,
            GuidanceSettings::Classifier { eta } => {
                f.method = Method::Classifier;
                f.eta = format!("{eta}");
            }
            GuidanceSettings::Projection {
                t1,
                t2,
                a,
                max_rejections,
                max_projection_iters,
            } => {
                f.method = Method::Projection;
                f.t1 = t1.to_string();
                f.t2 = t2.to_string();
                f.a = format!("{a}");
                f.max_rejections = max_rejections.to_string();
                f.max_projection_iters = max_projection_iters.to_string();
            }
        }
        f
    }

    /// The gamma being typed, when it is a number (drives the preview).
    pub fn preview_gamma(&self) -> Option<f64> {
        self.gamma
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|g| g.is_finite())
    }

    /// Parses and range-checks the form; the error names the field.
    pub fn parse(&self) -> Result<RiskSettings, String> {
        fn num(name: &str, v: &str) -> Result<f64, String> {
            let x: f64 = v
                .trim()
                .parse()
                .map_err(|_| format!("{name}: '{}' is not a number", v.trim()))?;
            if !x.is_finite() {
                return Err(format!(
                    "{name}: must be a finite number, got '{}'",
                    v.trim()
                ));
            }
            Ok(x)
        }
        fn int(name: &str, v: &str) -> Result<u32, String> {
            v.trim().parse().map_err(|_| {
                format!(
                    "{name}: '{}' is not a whole number in 0..={}",
                    v.trim(),
                    u32::MAX
                )
            })
        }
        let guidance = match self.method {
            Method::None => GuidanceSettings::None,
            Method::Filter => GuidanceSettings::Filter,
            Method::Classifier => GuidanceSettings::Classifier {
                eta: num("eta", &self.eta)?,
            },
            Method::Projection => GuidanceSettings::Projection {
                t1: int("t1", &self.t1)?,
                t2: int("t2", &self.t2)?,
                a: num("a", &self.a)?,
                max_rejections: int("max rejections", &self.max_rejections)?,
                max_projection_iters: int("max projection iterations", &self.max_projection_iters)?,
            },
        };
        let limit = |name: &str, v: &str| -> Result<Option<f64>, String> {
            if v.trim().eq_ignore_ascii_case("never") {
                Ok(None)
            } else {
                num(name, v)
                    .map(Some)
                    .map_err(|e| format!("{e} (or 'never')"))
            }
        };
        let s = RiskSettings {
            gamma: num("gamma", &self.gamma)?,
            alpha: num("alpha", &self.alpha)?,
            guidance,
            samples: int("samples (N)", &self.samples)?,
            escape_gamma: limit("escape gamma", &self.escape_gamma)?,
            stop_after_s: limit("stop after s", &self.stop_after_s)?,
        };
        s.validate().map_err(|e| e.to_string())?;
        Ok(s)
    }
}

/// When a command is expected at the rover, as the queue shows it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Eta {
    /// The rover has it (its receive time).
    Arrived(f64),
    /// Radiated: the link's expected arrival.
    Link(f64),
    /// Not radiated yet: estimated from the uplink's light time and next contact.
    Estimate(f64),
    /// Settled without arriving, or nothing known about the link.
    None,
}

/// A command's next stages as the queue shows them ([`ConsoleState::stage_view`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StageView {
    pub at_rover: String,
    /// Its answer is overdue and the ground has no word that it arrived.
    pub at_rover_overdue: bool,
    pub answer: String,
    pub answer_overdue: bool,
}

/// Map view state (pan and zoom).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapView {
    /// Metres per point.
    pub zoom: Option<f32>,
    /// World point at the centre of the view.
    pub centre: Option<[f64; 2]>,
    pub show_samples: bool,
    pub show_risk: bool,
    /// Show the prediction's risk map (the planner state's map with the draft's keep-out
    /// zones: its safe set) instead of the last downlinked one.
    pub show_predicted_risk: bool,
}

impl Default for MapView {
    fn default() -> Self {
        Self {
            zoom: None,
            centre: None,
            show_samples: true,
            show_risk: true,
            show_predicted_risk: false,
        }
    }
}

/// A request waiting for a second operator's approval.
#[derive(Debug, Clone, PartialEq)]
pub struct PendingApproval {
    pub request: u64,
    /// Who submitted it.
    pub operator: String,
    pub description: String,
    /// Why it waits.
    pub hazard: String,
}

/// Everything the console knows and shows.
#[derive(Debug, Clone, Default)]
pub struct ConsoleState {
    /// Mission time now (set by the backend every frame).
    pub now: f64,
    pub telemetry: Vec<TelemetrySample>,
    /// The last telemetry, whole: (generation time, receive time, telemetry).
    pub latest: Option<(f64, f64, Box<Telemetry>)>,
    pub risk: Option<RiskGrid>,
    pub camera: Option<CameraView>,
    /// (receive time, status).
    pub link: Option<(f64, LinkStatus)>,
    pub log: Vec<LogLine>,
    pub commands: Vec<CommandRecord>,
    /// Requests waiting for a second operator's approval (a console on a ground server).
    pub approvals: Vec<PendingApproval>,
    /// The operator this console acts as (a console on a ground server).
    pub operator: Option<String>,
    pub goals: Vec<GoalEntry>,
    pub selected_goal: Option<usize>,
    /// Goals of the route being built, in order (indices into `goals`).
    pub route: Vec<usize>,
    pub form: RiskForm,
    pub terrain: Option<TerrainView>,
    /// The last operator action's outcome: (is an error, text).
    pub status: Option<(bool, String)>,
    /// Plots show the last this many mission seconds (None: everything).
    pub plot_window_s: Option<f64>,
    pub map: MapView,
    pub problems: u64,
    pub keep_out: KeepOutDraft,
    /// The newest downlinked planner state: (receive time, message).
    pub planner_state: Option<(f64, PredictionState)>,
    /// The last prediction shown, and the outcome of the last request.
    pub prediction: Option<PredictionView>,
    pub predict: PredictOptions,
    /// The rover body (the scenario's `[rover]`) the prediction's world model drives.
    pub rover: Option<RoverSpec>,
}

/// What the Predict panel's next prediction uses.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictOptions {
    /// Predict with the risk form's settings (else the rover's in force).
    pub draft_settings: bool,
    /// Predict with the draft keep-out zones (else the rover's in force).
    pub draft_keep_out: bool,
    /// Predict with the goal selected in the library (the first of the route being
    /// built, if any), else the rover's goal.
    pub draft_goal: bool,
    pub horizon_s: f64,
}

impl Default for PredictOptions {
    fn default() -> Self {
        Self {
            draft_settings: true,
            draft_keep_out: false,
            draft_goal: false,
            horizon_s: 60.0,
        }
    }
}

/// The keep-out zones the operator is preparing: the set to send (it replaces the
/// rover's), and the zone being drawn.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct KeepOutDraft {
    /// The set that "Send keep-out zones" sends (starts as the scenario's orbital
    /// knowledge, when the console has a scenario).
    pub zones: Vec<KeepOutZone>,
    /// The zone being drawn: its name, its vertices as text (`x, y; x, y; ...`, world
    /// metres; map clicks append to it while `drawing`), and an optional expiry (mission
    /// time, empty: never).
    pub name: String,
    pub vertices: String,
    pub expires_at: String,
    pub drawing: bool,
}

impl KeepOutDraft {
    /// The vertices typed or clicked so far (what does not parse is left out).
    pub fn points(&self) -> Vec<[f64; 2]> {
        self.vertices
            .split(';')
            .filter_map(|p| {
                let mut it = p.split(',').map(|v| v.trim().parse::<f64>());
                match (it.next(), it.next(), it.next()) {
                    (Some(Ok(x)), Some(Ok(y)), None) if x.is_finite() && y.is_finite() => {
                        Some([x, y])
                    }
                    _ => None,
                }
            })
            .collect()
    }

    /// Appends a vertex (a click on the map).
    pub fn push_point(&mut self, p: [f64; 2]) {
        if !self.vertices.trim().is_empty() {
            self.vertices.push_str("; ");
        }
        self.vertices.push_str(&format!("{:.2}, {:.2}", p[0], p[1]));
    }

    /// Adds the zone being drawn to the set (replacing one of the same name); the error
    /// says what is wrong with it.
    pub fn finish(&mut self) -> Result<(), String> {
        let bad = self
            .vertices
            .split(';')
            .filter(|p| !p.trim().is_empty())
            .count()
            != self.points().len();
        if bad {
            return Err(format!(
                "keep-out vertices must be 'x, y; x, y; ...' in metres, got '{}'",
                self.vertices.trim()
            ));
        }
        let expires_at = match self.expires_at.trim() {
            "" => None,
            t => Some(
                t.parse::<f64>()
                    .map_err(|_| format!("keep-out expiry: '{t}' is not a mission time"))?,
            ),
        };
        let zone = KeepOutZone {
            name: self.name.trim().to_string(),
            polygon: self.points(),
            expires_at,
        };
        zone.validate().map_err(|e| e.to_string())?;
        self.zones.retain(|z| z.name != zone.name);
        self.zones.push(zone);
        if self.zones.len() > shared::protocol::MAX_KEEP_OUT_ZONES {
            self.zones.pop();
            return Err(format!(
                "at most {} keep-out zones",
                shared::protocol::MAX_KEEP_OUT_ZONES
            ));
        }
        self.vertices.clear();
        self.name.clear();
        self.expires_at.clear();
        self.drawing = false;
        Ok(())
    }

    /// The command that replaces the rover's zones with the set.
    pub fn command(&self) -> Result<Command, String> {
        let c = Command::KeepOut {
            zones: self.zones.clone(),
        };
        c.validate().map_err(|e| e.to_string())?;
        Ok(c)
    }
}

impl Default for RiskForm {
    fn default() -> Self {
        Self::from_settings(&RiskSettings::default())
    }
}

impl ConsoleState {
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes in one distinct downlink envelope received at mission time `rx`.
    pub fn ingest(&mut self, rx: f64, o: &Opened) {
        let t = o.envelope.t;
        match &o.payload {
            Payload::Telemetry(tel) => self.ingest_telemetry(t, rx, tel),
            Payload::Event(e) => self.log.push(LogLine {
                t,
                source: "rover",
                text: format!("{:?}: {}", e.kind, e.detail),
            }),
            Payload::CameraFrame(f) => {
                self.camera = Some(CameraView {
                    t,
                    rx,
                    frame: f.clone(),
                })
            }
            Payload::RiskMap(m) => match RiskGrid::from_image(t, rx, m) {
                Ok(g) => self.risk = Some(g),
                Err(e) => {
                    self.problems += 1;
                    self.note_error(rx, e)
                }
            },
            Payload::LinkStatus(st) => self.link = Some((rx, (**st).clone())),
            Payload::PredictionState(p) => {
                let newer = self.planner_state.as_ref().is_none_or(|(_, q)| p.t >= q.t);
                if newer {
                    self.planner_state = Some((rx, p.clone()));
                }
            }
            _ => {}
        }
    }

    /// The draft the Predict panel's options make: the risk form's settings and/or the
    /// draft keep-out zones.
    pub fn prediction_draft(&self) -> Result<(Draft, String), String> {
        let mut d = Draft::default();
        let mut what = Vec::new();
        if self.predict.draft_settings {
            let st = self.form.parse()?;
            what.push(format!("gamma {}", st.gamma));
            d.settings = Some(st);
        }
        if self.predict.draft_keep_out {
            what.push(format!("{} keep-out zone(s)", self.keep_out.zones.len()));
            d.keep_out = Some(self.keep_out.zones.clone());
        }
        if self.predict.draft_goal {
            let i = self
                .route
                .first()
                .copied()
                .or(self.selected_goal)
                .ok_or("no goal selected in the library")?;
            let g = self.goals.get(i).ok_or("the selected goal is gone")?;
            let image = vehicle::Image::decode_png(&g.png)
                .map_err(|e| format!("goal '{}': {e}", g.label))?;
            what.push(format!("goal '{}'", g.label));
            // An id the rover never uses: a new goal for the planner.
            d.goal = Some(Some(autonomy::Goal {
                id: u64::MAX - i as u64,
                image,
                // A goal command is a new route.
                route: u64::MAX - i as u64,
            }));
            d.goal_at = g.pose;
        }
        let label = if what.is_empty() {
            "the rover's settings in force".to_string()
        } else {
            format!("draft: {}", what.join(", "))
        };
        Ok((d, label))
    }

    pub fn ingest_telemetry(&mut self, t: f64, rx: f64, tel: &Telemetry) {
        self.push_sample(TelemetrySample::of(t, rx, tel));
        let newer = self.latest.as_ref().is_none_or(|(lt, _, _)| t >= *lt);
        if newer {
            self.latest = Some((t, rx, Box::new(tel.clone())));
        }
    }

    /// Adds a telemetry sample, keeping the series ordered by generation time (the link
    /// may reorder and retransmit).
    pub fn push_sample(&mut self, s: TelemetrySample) {
        match self.telemetry.last() {
            Some(l) if s.t < l.t => {
                let k = self.telemetry.partition_point(|x| x.t <= s.t);
                self.telemetry.insert(k, s);
            }
            _ => self.telemetry.push(s),
        }
    }

    pub fn set_link(&mut self, rx: f64, st: LinkStatus) {
        self.link = Some((rx, st));
    }

    pub fn note(&mut self, text: impl Into<String>) {
        let text = text.into();
        self.log.push(LogLine {
            t: self.now,
            source: "console",
            text: text.clone(),
        });
        self.status = Some((false, text));
    }

    pub fn note_error(&mut self, t: f64, text: impl Into<String>) {
        let text = text.into();
        self.log.push(LogLine {
            t,
            source: "error",
            text: text.clone(),
        });
        self.status = Some((true, text));
    }

    /// The rover's gamma, from its last telemetry (the default before any).
    pub fn rover_gamma(&self) -> f64 {
        self.latest
            .as_ref()
            .map(|(_, _, t)| t.settings.gamma)
            .unwrap_or(RiskSettings::default().gamma)
    }

    /// Age of a value generated (or received) at mission time `t`.
    pub fn age(&self, t: f64) -> f64 {
        (self.now - t).max(0.0)
    }

    /// When command `c` is (or was) expected at the rover.
    pub fn eta(&self, c: &CommandRecord) -> Eta {
        if let Some(r) = c.received {
            return Eta::Arrived(r);
        }
        if c.status.is_some()
            || matches!(
                c.link_outcome.as_deref(),
                Some("expired" | "refused" | "unconfirmed")
            )
        {
            return Eta::None;
        }
        if let Some(e) = c.eta {
            return Eta::Link(e);
        }
        let Some((_, st)) = &self.link else {
            return Eta::None;
        };
        let up = &st.uplink;
        let start = if up.in_contact {
            self.now
        } else {
            match up.next_contact {
                Some([s, _]) => s.max(self.now),
                None => return Eta::None,
            }
        };
        Eta::Estimate(start + up.light_time_s)
    }

    /// When command `c`'s next stages are expected and whether they are overdue: at the
    /// rover (the link's ETA once radiated, else the contact-plan prediction) and its
    /// answer on the ground (the first downlink contact after it reached the rover, plus
    /// the downlink light time); see `shared::link::stages`.
    pub fn stage_view(&self, c: &CommandRecord) -> StageView {
        let now = self.now;
        let live = self
            .link
            .as_ref()
            .map(|(_, l)| stages::predict(&l.uplink.contacts, &l.downlink.contacts, c.sent));
        let predicted = c.predicted.or(live).unwrap_or_default();
        let settled_early = c.status.as_deref().is_some_and(|s| s != "accepted")
            || matches!(
                c.link_outcome.as_deref(),
                Some("expired" | "refused" | "unconfirmed")
            );
        let mut v = StageView::default();
        let at_rover = match self.eta(c) {
            Eta::Arrived(t) => {
                v.at_rover = format!("received t = {t:.1}");
                Some(t)
            }
            _ if settled_early => {
                v.at_rover = "-".into();
                None
            }
            eta => {
                let expected = match eta {
                    Eta::Link(t) => Some(t),
                    Eta::Estimate(t) => predicted.at_rover.or(Some(t)),
                    _ => predicted.at_rover,
                };
                // Past its ETA the ground cannot know until the answer comes: the
                // answer column says when that can be, and flags it when overdue.
                if let Some(t) = expected {
                    v.at_rover = if t < now {
                        format!(
                            "ETA t = {t:.1} passed {} ago: confirmed by its answer",
                            format_span(now - t)
                        )
                    } else {
                        format!("ETA t = {t:.1} (in {})", format_span(t - now))
                    };
                } else {
                    v.at_rover = "-".into();
                }
                expected
            }
        };
        if let Some(t) = c.answered {
            v.answer = format!("on the ground t = {t:.1}");
        } else if settled_early {
            v.answer = "-".into();
        } else if let Some(base) = at_rover {
            let next = self
                .link
                .as_ref()
                .and_then(|(_, l)| stages::next_open(&l.downlink.contacts, base));
            match next {
                Some((open, lt)) => {
                    let t = open + lt;
                    let pass = if open > base + 1.0 {
                        format!(", waits for the downlink pass at t = {open:.0}")
                    } else {
                        String::new()
                    };
                    if now > stages::overdue_after(t, base) {
                        v.answer_overdue = true;
                        v.at_rover_overdue = c.received.is_none();
                        v.answer = format!(
                            "OVERDUE: expected t = {t:.1} ({} ago{pass})",
                            format_span(now - t)
                        );
                    } else {
                        v.answer =
                            format!("expected t = {t:.1} (in {}{pass})", format_span(t - now));
                    }
                }
                None => v.answer = "no downlink contact left in the plan".into(),
            }
        } else {
            v.answer = predicted
                .answered
                .map_or_else(|| "-".into(), |t| format!("expected t = {t:.1}"));
        }
        v
    }

    /// The track, at most `max` points (evenly thinned, with the last point).
    pub fn track(&self, max: usize) -> Vec<[f32; 2]> {
        let pts: Vec<[f32; 2]> = if self.telemetry.len() <= max {
            self.telemetry.iter().map(|s| [s.x, s.y]).collect()
        } else {
            let stride = self.telemetry.len().div_ceil(max.max(2) - 1);
            let mut v: Vec<[f32; 2]> = self
                .telemetry
                .iter()
                .step_by(stride)
                .map(|s| [s.x, s.y])
                .collect();
            if let Some(l) = self.telemetry.last() {
                v.push([l.x, l.y]);
            }
            v
        };
        pts
    }

    /// A series over the plot window, reduced to at most `buckets` (min, max) pairs of
    /// (time, value) points: what a plot `buckets` pixels wide can show.
    pub fn series(&self, s: Series, buckets: usize) -> Vec<[f64; 2]> {
        let first = match (self.plot_window_s, self.telemetry.last()) {
            (Some(w), Some(l)) => {
                let t0 = l.t - w;
                self.telemetry.partition_point(|x| x.t < t0)
            }
            _ => 0,
        };
        let data = &self.telemetry[first..];
        let buckets = buckets.max(1);
        if data.len() <= 2 * buckets {
            return data.iter().map(|x| [x.t, s.value(x) as f64]).collect();
        }
        let per = data.len().div_ceil(buckets);
        let mut out = Vec::with_capacity(2 * buckets);
        for chunk in data.chunks(per) {
            let (mut lo, mut hi) = (&chunk[0], &chunk[0]);
            for x in chunk {
                if s.value(x) < s.value(lo) {
                    lo = x;
                }
                if s.value(x) > s.value(hi) {
                    hi = x;
                }
            }
            let (a, b) = if lo.t <= hi.t { (lo, hi) } else { (hi, lo) };
            out.push([a.t, s.value(a) as f64]);
            out.push([b.t, s.value(b) as f64]);
        }
        out
    }

    /// The goal command for the selected goal.
    pub fn goal_command(&self) -> Result<Command, String> {
        let i = self
            .selected_goal
            .ok_or("pick a goal image in the library first")?;
        let g = self
            .goals
            .get(i)
            .ok_or_else(|| format!("goal {i} is not in the library"))?;
        let c = Command::Goal { goal: g.image() };
        c.validate().map_err(|e| e.to_string())?;
        Ok(c)
    }

    /// The route command for the goals added to the route, in order.
    pub fn route_command(&self) -> Result<Command, String> {
        if self.route.is_empty() {
            return Err("the route is empty: add goals with '+ route'".into());
        }
        let goals = self
            .route
            .iter()
            .map(|&i| {
                self.goals
                    .get(i)
                    .map(GoalEntry::image)
                    .ok_or_else(|| format!("goal {i} is not in the library"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let c = Command::Route { goals };
        c.validate().map_err(|e| e.to_string())?;
        Ok(c)
    }

    pub fn risk_command(&self) -> Result<Command, String> {
        let settings = self.form.parse()?;
        Ok(Command::RiskSettings { settings })
    }

    /// World bounds the map should show: terrain, else everything heard.
    pub fn map_bounds(&self) -> [f64; 4] {
        if let Some(t) = &self.terrain {
            return [0.0, 0.0, t.size_m[0], t.size_m[1]];
        }
        let mut b = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
        let mut grow = |x: f64, y: f64| {
            b[0] = b[0].min(x);
            b[1] = b[1].min(y);
            b[2] = b[2].max(x);
            b[3] = b[3].max(y);
        };
        for s in &self.telemetry {
            grow(s.x as f64, s.y as f64);
        }
        if let Some(r) = &self.risk {
            let rb = r.bounds();
            grow(rb[0], rb[1]);
            grow(rb[2], rb[3]);
        }
        for g in &self.goals {
            if let Some(p) = g.pose {
                grow(p[0], p[1]);
            }
        }
        if b[0] > b[2] {
            return [-10.0, -10.0, 10.0, 10.0];
        }
        [b[0] - 2.0, b[1] - 2.0, b[2] + 2.0, b[3] + 2.0]
    }
}

/// "12.3 s", "4.2 min", "1.5 h".
pub fn format_span(s: f64) -> String {
    let a = s.abs();
    if a < 120.0 {
        format!("{s:.1} s")
    } else if a < 7200.0 {
        format!("{:.1} min", s / 60.0)
    } else {
        format!("{:.1} h", s / 3600.0)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use shared::protocol::{
        ComputeTimes, ContactWindowInfo, DirectionStatus, Health, LinkCounters, Pose, QueueDepth,
        RiskSummary, RoverMode,
    };

    pub fn telemetry(cycle: u64, x: f64, speed: f32) -> Telemetry {
        Telemetry {
            cycle,
            mode: RoverMode::Driving,
            pose: Pose {
                x,
                y: 1.0,
                ..Default::default()
            },
            velocity: [speed, 0.0],
            executed: vec![[x as f32, 1.0], [x as f32 + 1.0, 1.0]],
            samples: vec![],
            guidance: None,
            risk: Some(RiskSummary::default()),
            compute: ComputeTimes {
                total_ms: 12.0,
                ..Default::default()
            },
            health: Health::default(),
            goal: None,
            settings: RiskSettings::default(),
            gamma_in_force: 0.5,
            executed_risk: Some(0.4),
            escape: false,
            keep_out: Vec::new(),
        }
    }

    fn dir(in_contact: bool, next: Option<[f64; 2]>, lt: f64) -> DirectionStatus {
        DirectionStatus {
            direction: "uplink".into(),
            in_contact,
            light_time_s: lt,
            rate_bps: 1000.0,
            next_contact: next,
            contacts: vec![ContactWindowInfo {
                start: 100.0,
                end: 200.0,
                rate_bps: 1000.0,
                light_time_s: lt,
            }],
            queue: [QueueDepth::default(); 4],
            awaiting_ack: 0,
            counters: LinkCounters::default(),
            dropped: Vec::new(),
        }
    }

    #[test]
    fn preview_classifies_cells_between_two_gammas() {
        let m = RiskMapImage {
            cycle: 1,
            origin: [0.0, 0.0],
            resolution: 0.1,
            width: 4,
            height: 1,
            alpha: 0.9,
            // CVaR 0, 0.5, 1.0 and unknown (cvar_max = 1).
            cvar_q: vec![0, 127, 254, 255],
            cvar_max: 1.0,
            dilated_deflate: Vec::new(),
        };
        let g = RiskGrid::from_image(0.0, 0.0, &m).unwrap();
        assert_eq!(
            g.counts(0.4),
            SafeCounts {
                safe: 1,
                unsafe_: 2,
                unknown: 1
            }
        );
        assert_eq!(g.counts(0.6).safe, 2);
        assert_eq!(g.change(1, 0.4, 0.6), CellChange::BecomesSafe);
        assert_eq!(g.change(1, 0.6, 0.4), CellChange::BecomesUnsafe);
        assert_eq!(g.change(0, 0.4, 0.6), CellChange::SafeBoth);
        assert_eq!(g.change(2, 0.4, 0.6), CellChange::UnsafeBoth);
        assert_eq!(g.change(3, 0.4, 0.6), CellChange::Unknown);
        let px = g.preview_rgba(0.4, 0.6);
        assert_eq!(px.len(), 16);
        assert_eq!(&px[4..8], &[40, 220, 240, 200]);
        // A map whose sizes do not match is refused with a reason.
        let mut bad = m.clone();
        bad.width = 5;
        assert!(
            RiskGrid::from_image(0.0, 0.0, &bad)
                .unwrap_err()
                .contains("5x1")
        );
    }

    #[test]
    fn form_errors_name_the_field() {
        let mut f = RiskForm::default();
        assert!(f.parse().is_ok());
        f.gamma = "abc".into();
        assert_eq!(f.parse().unwrap_err(), "gamma: 'abc' is not a number");
        assert_eq!(f.preview_gamma(), None);
        f.gamma = "-1".into();
        assert!(f.parse().unwrap_err().contains("gamma must be in"));
        f.gamma = "0.3".into();
        f.alpha = "1.5".into();
        assert!(f.parse().unwrap_err().contains("alpha"));
        f.alpha = "0.9".into();
        f.method = Method::Projection;
        f.t1 = "x".into();
        assert!(f.parse().unwrap_err().starts_with("t1:"));
        f.method = Method::Filter;
        let s = f.parse().unwrap();
        assert_eq!(s.guidance, GuidanceSettings::Filter);
        assert_eq!(s.gamma, 0.3);
    }

    #[test]
    fn a_command_sent_late_in_a_pass_says_its_answer_waits_for_the_next_pass() {
        // Mars relay: 20-min passes every 2 h, 8 min light time; a goal sent at 15 min
        // into the first pass, radiated at once (the link's ETA 23 min).
        let pass = |s: f64| ContactWindowInfo {
            start: s,
            end: s + 1200.0,
            rate_bps: 8000.0,
            light_time_s: 480.0,
        };
        let dir = |name: &str| DirectionStatus {
            direction: name.into(),
            in_contact: false,
            light_time_s: 480.0,
            rate_bps: 8000.0,
            next_contact: Some([7200.0, 8400.0]),
            contacts: vec![pass(0.0), pass(7200.0)],
            queue: Default::default(),
            awaiting_ack: 0,
            counters: Default::default(),
            dropped: Vec::new(),
        };
        let mut st = ConsoleState::new();
        st.set_link(
            1800.0,
            LinkStatus {
                uplink: dir("uplink"),
                downlink: dir("downlink"),
                started_at: 0.0,
            },
        );
        let c = CommandRecord {
            description: "goal 'flag'".into(),
            sent: 900.0,
            custody: Some(900.0),
            radiated: Some(900.0),
            eta: Some(1380.0),
            ..Default::default()
        };
        // 7.5 min after the ETA: not overdue, and the answer waits for the next pass.
        st.now = 1830.0;
        let v = st.stage_view(&c);
        assert_eq!(
            v.at_rover,
            "ETA t = 1380.0 passed 7.5 min ago: confirmed by its answer"
        );
        assert!(!v.at_rover_overdue && !v.answer_overdue);
        assert_eq!(
            v.answer,
            "expected t = 7680.0 (in 97.5 min, waits for the downlink pass at t = 7200)"
        );
        // Well past the predicted answer with none: both flagged.
        st.now = 8400.0;
        let v = st.stage_view(&c);
        assert!(v.answer_overdue && v.at_rover_overdue, "{v:?}");
        assert!(
            v.answer
                .starts_with("OVERDUE: expected t = 7680.0 (12.0 min ago"),
            "{}",
            v.answer
        );
        // Answered: says when.
        let done = CommandRecord {
            received: Some(1380.0),
            answered: Some(7680.0),
            status: Some("accepted".into()),
            ..c
        };
        let v = st.stage_view(&done);
        assert_eq!(v.at_rover, "received t = 1380.0");
        assert_eq!(v.answer, "on the ground t = 7680.0");
    }

    #[test]
    fn eta_comes_from_the_link_or_the_light_time() {
        let mut st = ConsoleState::new();
        st.now = 50.0;
        let mut c = CommandRecord {
            sent: 49.0,
            ..Default::default()
        };
        assert_eq!(st.eta(&c), Eta::None);
        // Out of contact: next contact start + light time.
        st.set_link(
            50.0,
            LinkStatus {
                uplink: dir(false, Some([100.0, 200.0]), 480.0),
                downlink: dir(false, Some([100.0, 200.0]), 480.0),
                started_at: 0.0,
            },
        );
        assert_eq!(st.eta(&c), Eta::Estimate(580.0));
        // In contact: now + light time.
        st.link.as_mut().unwrap().1.uplink.in_contact = true;
        assert_eq!(st.eta(&c), Eta::Estimate(530.0));
        c.eta = Some(531.0);
        assert_eq!(st.eta(&c), Eta::Link(531.0));
        c.received = Some(530.5);
        assert_eq!(st.eta(&c), Eta::Arrived(530.5));
        let rejected = CommandRecord {
            status: Some("rejected".into()),
            ..Default::default()
        };
        assert_eq!(st.eta(&rejected), Eta::None);
    }

    #[test]
    fn an_hour_of_telemetry_is_downsampled_for_drawing() {
        let mut st = ConsoleState::new();
        for i in 0..14_400u64 {
            let tel = telemetry(i, i as f64 * 0.01, if i == 7000 { 9.0 } else { 0.2 });
            st.ingest_telemetry(i as f64 * 0.25, i as f64 * 0.25 + 480.0, &tel);
        }
        let tr = st.track(1000);
        assert!(tr.len() <= 1001, "{}", tr.len());
        assert_eq!(tr.last().unwrap()[0], 143.99);
        let s = st.series(Series::Speed, 300);
        assert!(s.len() <= 600, "{}", s.len());
        // The one spike survives the reduction.
        assert!(s.iter().any(|p| p[1] == 9.0));
        st.plot_window_s = Some(60.0);
        let w = st.series(Series::Speed, 1000);
        assert_eq!(w.len(), 241);
        assert_eq!(format_span(30.0), "30.0 s");
        assert_eq!(format_span(600.0), "10.0 min");
    }

    #[test]
    fn late_telemetry_is_kept_in_time_order() {
        let mut st = ConsoleState::new();
        st.ingest_telemetry(2.0, 10.0, &telemetry(2, 2.0, 0.1));
        st.ingest_telemetry(1.0, 11.0, &telemetry(1, 1.0, 0.1));
        st.ingest_telemetry(3.0, 12.0, &telemetry(3, 3.0, 0.1));
        let t: Vec<f64> = st.telemetry.iter().map(|s| s.t).collect();
        assert_eq!(t, [1.0, 2.0, 3.0]);
        assert_eq!(st.latest.as_ref().unwrap().2.cycle, 3);
        st.ingest_telemetry(2.5, 13.0, &telemetry(9, 2.5, 0.1));
        assert_eq!(
            st.latest.as_ref().unwrap().2.cycle,
            3,
            "a late message is not the latest"
        );
    }

    #[test]
    fn goal_and_route_commands_need_a_choice() {
        let mut st = ConsoleState::new();
        assert!(st.goal_command().unwrap_err().contains("pick a goal"));
        assert!(st.route_command().unwrap_err().contains("route is empty"));
        st.goals.push(GoalEntry {
            label: "not-a-png".into(),
            png: vec![1, 2, 3],
            pose: None,
            source: "test".into(),
        });
        st.selected_goal = Some(0);
        assert!(st.goal_command().unwrap_err().contains("not a PNG"));
    }

    #[test]
    fn terrain_view_flips_rows_and_downsamples() {
        let rgb: Vec<[u8; 3]> = (0..(5 * 3)).map(|k| [k as u8, 0, 0]).collect();
        let t = TerrainView::from_cells(5, 3, 0.5, &rgb, 100);
        assert_eq!((t.width, t.height), (5, 3));
        // Image row 0 is terrain row 2 (highest y).
        assert_eq!(t.rgba[0], 10);
        assert_eq!(t.size_m, [2.0, 1.0]);
        let small = TerrainView::from_cells(5, 3, 0.5, &rgb, 2);
        assert!(small.width <= 2 && small.height <= 2);
    }
}
