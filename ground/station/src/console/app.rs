//! The console's drawing: panels over a [`ConsoleState`], commands through a [`Backend`].

use std::path::PathBuf;

use egui::{
    Align2, Color32, ColorImage, FontId, Pos2, Rect, Sense, Shape, Stroke, TextureHandle,
    TextureOptions, Vec2,
};
use shared::protocol::{Command, ModeCommand};

use super::backend::Backend;
use super::prediction::{Job, PredictWorker};
use super::state::{CellChange, ConsoleState, Method, Series, format_span};
use crate::predict::Outcome;

/// Most track points drawn (the track is thinned to this).
pub const TRACK_DRAW_POINTS: usize = 1500;

/// A screenshot to take of the real window, then close (tests, README figure).
#[derive(Debug, Clone)]
pub struct ScreenshotPlan {
    pub path: PathBuf,
    /// Frames to draw before taking it.
    pub after_frames: u64,
    /// Wall seconds to wait at least before taking it (data arriving).
    pub after_s: f64,
}

#[derive(Default)]
struct Textures {
    terrain: Option<TextureHandle>,
    risk: Option<(u64, u64, u64, TextureHandle)>,
    camera: Option<(u64, TextureHandle)>,
    thumbs: Vec<Option<TextureHandle>>,
}

/// The operator console.
pub struct ConsoleApp {
    pub state: ConsoleState,
    pub backend: Box<dyn Backend>,
    tex: Textures,
    pub frames: u64,
    pub screenshot: Option<ScreenshotPlan>,
    screenshot_requested: bool,
    started: std::time::Instant,
    /// Set when the screenshot was written (or failed): (ok, message).
    pub screenshot_result: Option<(bool, String)>,
    shot: std::sync::Arc<std::sync::Mutex<Option<std::sync::Arc<ColorImage>>>>,
    /// The prediction worker (started at the first prediction).
    pub predictor: Option<PredictWorker>,
    /// The model the prediction uses (default: the shipped one).
    pub model: Option<std::path::PathBuf>,
    /// With several rovers: the name of the one shown (`state`, `backend`) and the others,
    /// each kept up to date in the background; the top bar switches between them.
    pub rover: Option<String>,
    pub others: Vec<OtherRover>,
}

/// A rover the console is not showing now: its own state and backend, polled every frame.
pub struct OtherRover {
    pub name: String,
    pub state: ConsoleState,
    pub backend: Box<dyn Backend>,
}

fn stage_color(stage: &str) -> Color32 {
    match stage {
        "applied" => Color32::from_rgb(80, 200, 120),
        "accepted" => Color32::from_rgb(150, 220, 120),
        "rejected" | "refused" | "expired" => Color32::from_rgb(255, 90, 80),
        "in flight" => Color32::from_rgb(120, 180, 255),
        _ => Color32::from_rgb(220, 200, 120),
    }
}

impl ConsoleApp {
    pub fn new(state: ConsoleState, backend: Box<dyn Backend>) -> Self {
        Self {
            state,
            backend,
            tex: Textures::default(),
            frames: 0,
            screenshot: None,
            screenshot_requested: false,
            started: std::time::Instant::now(),
            screenshot_result: None,
            shot: Default::default(),
            predictor: None,
            model: None,
            rover: None,
            others: Vec::new(),
        }
    }

    /// A console over several rovers (`rovers[0]` shown first), each with its own state
    /// and backend; the top bar switches between them.
    pub fn fleet(mut rovers: Vec<OtherRover>) -> anyhow::Result<Self> {
        if rovers.is_empty() {
            anyhow::bail!("a fleet console needs at least one rover");
        }
        let first = rovers.remove(0);
        let mut app = Self::new(first.state, first.backend);
        app.rover = Some(first.name);
        app.others = rovers;
        Ok(app)
    }

    /// Shows rover `name` (one of [`ConsoleApp::others`]); false when there is none by
    /// that name. Its textures are made again from its own state.
    pub fn switch_to(&mut self, name: &str) -> bool {
        let Some(i) = self.others.iter().position(|o| o.name == name) else {
            return false;
        };
        let o = &mut self.others[i];
        std::mem::swap(&mut self.state, &mut o.state);
        std::mem::swap(&mut self.backend, &mut o.backend);
        if let Some(cur) = self.rover.as_mut() {
            std::mem::swap(cur, &mut o.name);
        }
        self.tex = Textures::default();
        self.predictor = None;
        true
    }

    /// Starts a prediction on the newest planner state with the Predict panel's draft
    /// (and a gamma sweep when `sweep`).
    pub fn start_prediction(&mut self, sweep: bool) {
        let now = self.state.now;
        let Some((_, state)) = self.state.planner_state.clone() else {
            self.state.note_error(
                now,
                "predict: no planner state downlinked yet (request one)",
            );
            return;
        };
        let (draft, label) = match self.state.prediction_draft() {
            Ok(d) => d,
            Err(e) => {
                self.state.note_error(now, format!("predict: {e}"));
                return;
            }
        };
        let rover = self
            .state
            .rover
            .clone()
            .unwrap_or_else(crate::predict::default_rover);
        let model = self.model.clone();
        let w = self
            .predictor
            .get_or_insert_with(|| PredictWorker::start(model, rover));
        let job = Job {
            state,
            draft,
            label,
            sweep,
            horizon_s: self.state.predict.horizon_s,
        };
        match w.submit(job) {
            Ok(()) => self.state.note("prediction started".to_string()),
            Err(e) => self.state.note_error(now, format!("predict: {e}")),
        }
    }

    /// Takes a finished prediction into the state.
    fn poll_prediction(&mut self) {
        let Some(w) = &mut self.predictor else {
            return;
        };
        match w.poll() {
            Some(Ok(v)) => {
                self.state.note(format!(
                    "predicted ({}): {} after {:.1} s",
                    v.label,
                    v.outcome.as_str(),
                    v.duration_s
                ));
                self.state.prediction = Some(v);
            }
            Some(Err(e)) => {
                let now = self.state.now;
                self.state.note_error(now, format!("predict: {e}"));
            }
            None => {}
        }
    }

    /// Whether a prediction is running.
    pub fn predicting(&self) -> bool {
        self.predictor.as_ref().is_some_and(|w| w.busy)
    }

    fn predict_controls(&mut self, ui: &mut egui::Ui) {
        ui.heading("Prediction");
        match &self.state.planner_state {
            Some((rx, p)) => ui.label(format!(
                "planner state of cycle {} from t = {:.1} s ({} old, received {} ago)",
                p.cycle,
                p.t,
                format_span(self.state.age(p.t)),
                format_span(self.state.age(*rx))
            )),
            None => ui.label("no planner state downlinked yet"),
        };
        if ui.button("Request planner state").clicked() {
            self.send(Ok(Command::PredictionState { period_s: None }));
        }
        ui.checkbox(
            &mut self.state.predict.draft_settings,
            "with the draft risk settings",
        );
        ui.checkbox(
            &mut self.state.predict.draft_keep_out,
            "with the draft keep-out zones",
        );
        ui.checkbox(
            &mut self.state.predict.draft_goal,
            "with the selected goal (or the route's first)",
        );
        let busy = self.predicting();
        ui.horizontal(|ui| {
            let ready = !busy && self.state.planner_state.is_some();
            if ui
                .add_enabled(ready, egui::Button::new("Predict"))
                .clicked()
            {
                self.start_prediction(false);
            }
            if ui
                .add_enabled(ready, egui::Button::new("Gamma sweep"))
                .clicked()
            {
                self.start_prediction(true);
            }
            if busy {
                ui.spinner();
            }
        });
        let Some(v) = &self.state.prediction else {
            return;
        };
        ui.label(format!(
            "prediction ({}) from the state of t = {:.1} s, {} old now:",
            v.label,
            v.state_t,
            format_span(self.state.age(v.state_t))
        ));
        let col = match v.outcome {
            Outcome::SafeStop | Outcome::Error => Color32::from_rgb(255, 120, 90),
            Outcome::Arrived => Color32::from_rgb(120, 230, 120),
            _ => Color32::LIGHT_GRAY,
        };
        ui.colored_label(
            col,
            format!(
                "{}: {} (max executed risk {}, {} escape cycles)",
                v.outcome.as_str(),
                v.detail,
                v.max_risk.map_or_else(|| "-".into(), |r| format!("{r:.3}")),
                v.escape_cycles
            ),
        );
        if let Some(same) = v.identical {
            ui.label(if same {
                "first cycle: identical to the rover's decision"
            } else {
                "first cycle: differs from the rover's decision"
            });
        }
        if !v.sweep.is_empty() {
            self.gamma_plot(ui);
        }
    }

    /// The gamma sweep: progress (blue) and seconds stopped (red) against gamma.
    fn gamma_plot(&self, ui: &mut egui::Ui) {
        let Some(v) = &self.state.prediction else {
            return;
        };
        let (rect, _) = ui.allocate_exact_size(
            Vec2::new(ui.available_width().min(320.0), 120.0),
            Sense::hover(),
        );
        let p = ui.painter_at(rect);
        p.rect_filled(rect, 2.0, Color32::from_gray(25));
        p.text(
            rect.left_top() + Vec2::new(4.0, 2.0),
            Align2::LEFT_TOP,
            "gamma sweep: progress m (blue), stopped s (red)",
            FontId::proportional(11.0),
            Color32::GRAY,
        );
        let gmax = v.sweep.iter().map(|r| r.gamma).fold(0.1, f64::max);
        let pmax = v
            .sweep
            .iter()
            .map(|r| r.progress_m.abs())
            .fold(0.5, f64::max);
        let smax = v.sweep.iter().map(|r| r.stopped_s).fold(1.0, f64::max);
        let x = |g: f64| rect.left() + 8.0 + (g / gmax) as f32 * (rect.width() - 16.0);
        let y = |f: f64| rect.bottom() - 14.0 - f.clamp(-1.0, 1.0) as f32 * (rect.height() - 34.0);
        for (vals, col) in [
            (
                v.sweep
                    .iter()
                    .map(|r| Pos2::new(x(r.gamma), y(r.progress_m / pmax)))
                    .collect::<Vec<_>>(),
                Color32::from_rgb(90, 160, 255),
            ),
            (
                v.sweep
                    .iter()
                    .map(|r| Pos2::new(x(r.gamma), y(r.stopped_s / smax)))
                    .collect::<Vec<_>>(),
                Color32::from_rgb(255, 110, 80),
            ),
        ] {
            for q in &vals {
                p.circle_filled(*q, 3.0, col);
            }
            p.add(Shape::line(vals, Stroke::new(1.2, col)));
        }
        p.text(
            rect.right_bottom() + Vec2::new(-4.0, -2.0),
            Align2::RIGHT_BOTTOM,
            format!("gamma 0..{gmax:.2}; progress up to {pmax:.1} m, stopped up to {smax:.0} s"),
            FontId::monospace(10.0),
            Color32::GRAY,
        );
        for r in &v.sweep {
            ui.label(format!(
                "gamma {:.2}: {} , progress {:.1} m, stopped {:.1} s, max risk {}",
                r.gamma,
                r.outcome.as_str(),
                r.progress_m,
                r.stopped_s,
                r.max_risk.map_or_else(|| "-".into(), |m| format!("{m:.3}"))
            ));
        }
    }

    fn send(&mut self, c: Result<Command, String>) {
        let c = match c {
            Ok(c) => c,
            Err(e) => {
                let now = self.state.now;
                self.state.note_error(now, format!("not sent: {e}"));
                return;
            }
        };
        let what = c.describe();
        match self.backend.send(c) {
            Ok(i) => self.state.note(format!("sent #{i}: {what}")),
            Err(e) => {
                let now = self.state.now;
                self.state.note_error(now, format!("not sent: {e}"))
            }
        }
    }

    /// One frame: poll the backend, draw every panel.
    pub fn frame(&mut self, ui: &mut egui::Ui) {
        self.frames += 1;
        self.backend.poll(&mut self.state);
        for o in &mut self.others {
            o.backend.poll(&mut o.state);
        }
        self.poll_prediction();
        egui::Panel::top("top").show(ui, |ui| self.top_bar(ui));
        egui::Panel::left("left")
            .default_size(330.0)
            .resizable(true)
            .show(ui, |ui| {
                egui::ScrollArea::vertical()
                    .id_salt("left_scroll")
                    .show(ui, |ui| {
                        self.goal_library(ui);
                        ui.separator();
                        self.risk_controls(ui);
                        ui.separator();
                        self.keep_out_controls(ui);
                        ui.separator();
                        self.predict_controls(ui);
                        ui.separator();
                        self.mode_buttons(ui);
                    });
            });
        egui::Panel::right("right")
            .default_size(330.0)
            .resizable(true)
            .show(ui, |ui| {
                self.link_panel(ui);
                ui.separator();
                self.camera_panel(ui);
                ui.separator();
                self.event_log(ui);
            });
        egui::Panel::bottom("bottom")
            .default_size(250.0)
            .resizable(true)
            .show(ui, |ui| {
                egui::Panel::right("plots_panel")
                    .default_size(380.0)
                    .resizable(true)
                    .show(ui, |ui| self.plots(ui));
                egui::CentralPanel::default().show(ui, |ui| self.command_queue(ui));
            });
        egui::CentralPanel::default().show(ui, |ui| self.map_view(ui));
    }

    fn top_bar(&mut self, ui: &mut egui::Ui) {
        if let Some(cur) = self.rover.clone() {
            let mut to = None;
            ui.horizontal(|ui| {
                let _ = ui.selectable_label(true, format!("rover {cur}"));
                for o in &self.others {
                    let mode = o
                        .state
                        .latest
                        .as_ref()
                        .map(|(_, _, t)| format!(" ({:?})", t.mode))
                        .unwrap_or_default();
                    if ui
                        .selectable_label(false, format!("rover {}{mode}", o.name))
                        .clicked()
                    {
                        to = Some(o.name.clone());
                    }
                }
            });
            if let Some(name) = to {
                self.switch_to(&name);
            }
        }
        ui.horizontal(|ui| {
            ui.strong("RGD operator console");
            ui.label(self.backend.describe());
            ui.separator();
            ui.label(format!("mission t = {:.1} s", self.state.now));
            if let Some((t, _, tel)) = &self.state.latest {
                ui.separator();
                ui.label(format!(
                    "rover {:?} (as of t = {t:.1} s, {} old)",
                    tel.mode,
                    format_span(self.state.age(*t))
                ));
                ui.separator();
                ui.label(gamma_line(tel));
                if tel.escape {
                    ui.colored_label(
                        Color32::from_rgb(255, 170, 60),
                        format!(
                            "ESCAPE: holding gamma {:.3} above the commanded {:.3} ({} escape cycles so far)",
                            tel.gamma_in_force, tel.settings.gamma, tel.health.escape_cycles
                        ),
                    );
                }
            } else {
                ui.separator();
                ui.label("no telemetry yet");
            }
        });
        if let Some(tl) = self.backend.timeline() {
            ui.horizontal(|ui| {
                let mut at = tl.at;
                let mut playing = tl.playing;
                let mut speed = tl.speed;
                if ui
                    .button(if playing { "Pause replay" } else { "Play" })
                    .clicked()
                {
                    playing = !playing;
                    if playing && at >= tl.end {
                        at = tl.start;
                    }
                }
                ui.label("speed");
                ui.add(
                    egui::DragValue::new(&mut speed)
                        .range(0.1..=10_000.0)
                        .speed(1.0)
                        .suffix("x"),
                );
                ui.spacing_mut().slider_width = (ui.available_width() - 60.0).max(100.0);
                let r = ui.add(
                    egui::Slider::new(&mut at, tl.start..=tl.end.max(tl.start + 1e-3))
                        .text("mission time")
                        .fixed_decimals(1),
                );
                if r.changed() || playing != tl.playing || speed != tl.speed {
                    self.backend.seek(at, playing, speed);
                }
            });
            if tl.playing {
                ui.ctx().request_repaint();
            }
        }
        if let Some((err, text)) = &self.state.status {
            let c = if *err {
                Color32::from_rgb(255, 110, 100)
            } else {
                Color32::from_rgb(150, 220, 150)
            };
            ui.colored_label(c, text);
        }
    }

    fn goal_library(&mut self, ui: &mut egui::Ui) {
        ui.heading("Goal library");
        if self.state.goals.is_empty() {
            ui.label("No goal images: start with --scenario or --goals DIR.");
        }
        self.tex.thumbs.resize(self.state.goals.len(), None);
        let mut clicked = None;
        ui.horizontal_wrapped(|ui| {
            for (i, g) in self.state.goals.iter().enumerate() {
                if self.tex.thumbs[i].is_none()
                    && let Ok((w, h, rgba)) = super::assets::decode_png_rgba(&g.png)
                {
                    self.tex.thumbs[i] = Some(ui.ctx().load_texture(
                        format!("goal-{i}"),
                        ColorImage::from_rgba_unmultiplied([w, h], &rgba),
                        TextureOptions::LINEAR,
                    ));
                }
                let selected = self.state.selected_goal == Some(i);
                let label = match self.state.route.iter().position(|&r| r == i) {
                    Some(k) => format!("{} [{}]", g.label, k + 1),
                    None => g.label.clone(),
                };
                let b = match &self.tex.thumbs[i] {
                    Some(t) => egui::Button::image_and_text(
                        egui::Image::new(egui::load::SizedTexture::new(t.id(), Vec2::splat(64.0))),
                        label,
                    ),
                    None => egui::Button::new(format!("{label} (bad image)")),
                };
                let r = ui.add(b.selected(selected)).on_hover_text(&g.source);
                if r.clicked() {
                    clicked = Some(i);
                }
            }
        });
        if let Some(i) = clicked {
            self.state.selected_goal = Some(i);
        }
        ui.horizontal(|ui| {
            if ui.button("Send goal").clicked() {
                let c = self.state.goal_command();
                self.send(c);
            }
            if ui.button("+ route").clicked() {
                match self.state.selected_goal {
                    Some(i) => self.state.route.push(i),
                    None => {
                        let now = self.state.now;
                        self.state
                            .note_error(now, "pick a goal image to add to the route");
                    }
                }
            }
            if ui.button("Clear route").clicked() {
                self.state.route.clear();
            }
            if ui.button("Send route").clicked() {
                let c = self.state.route_command();
                self.send(c);
            }
        });
        if !self.state.route.is_empty() {
            let names: Vec<&str> = self
                .state
                .route
                .iter()
                .filter_map(|&i| self.state.goals.get(i).map(|g| g.label.as_str()))
                .collect();
            ui.label(format!("route: {}", names.join(" -> ")));
        }
    }

    fn risk_controls(&mut self, ui: &mut egui::Ui) {
        ui.heading("Risk settings");
        let field = |ui: &mut egui::Ui, name: &str, v: &mut String| {
            ui.horizontal(|ui| {
                let l = ui.label(name);
                ui.add(
                    egui::TextEdit::singleline(v)
                        .id_salt(name)
                        .desired_width(90.0),
                )
                .labelled_by(l.id);
            });
        };
        let f = &mut self.state.form;
        field(ui, "gamma", &mut f.gamma);
        field(ui, "alpha", &mut f.alpha);
        field(ui, "samples N", &mut f.samples);
        egui::ComboBox::from_label("method")
            .selected_text(f.method.name())
            .show_ui(ui, |ui| {
                for m in Method::ALL {
                    ui.selectable_value(&mut f.method, m, m.name());
                }
            });
        match f.method {
            Method::Classifier => field(ui, "eta", &mut f.eta),
            Method::Projection => {
                field(ui, "t1", &mut f.t1);
                field(ui, "t2", &mut f.t2);
                field(ui, "a", &mut f.a);
                field(ui, "max rejections", &mut f.max_rejections);
                field(ui, "max projection iterations", &mut f.max_projection_iters);
            }
            _ => {}
        }
        field(ui, "escape gamma", &mut f.escape_gamma);
        field(ui, "stop after s", &mut f.stop_after_s);
        // Preview on the last downlinked risk map.
        let now_g = self.state.rover_gamma();
        match (&self.state.risk, self.state.form.preview_gamma()) {
            (Some(r), Some(g)) => {
                let a = r.counts(now_g);
                let b = r.counts(g);
                ui.label(format!(
                    "preview on risk map of cycle {} ({} old): safe set {:.0} % at rover gamma {now_g} -> {:.0} % at gamma {g} ({:+} cells)",
                    r.cycle,
                    format_span(self.state.age(r.t)),
                    a.safe_fraction() * 100.0,
                    b.safe_fraction() * 100.0,
                    b.safe as i64 - a.safe as i64
                ));
            }
            (None, _) => {
                ui.label("preview: no risk map downlinked yet");
            }
            (_, None) => {
                ui.colored_label(
                    Color32::from_rgb(255, 150, 80),
                    "preview: gamma is not a number",
                );
            }
        }
        if ui.button("Send risk settings").clicked() {
            let c = self.state.risk_command();
            self.send(c);
        }
    }

    fn keep_out_controls(&mut self, ui: &mut egui::Ui) {
        ui.heading("Keep-out zones");
        if let Some((_, _, tel)) = &self.state.latest {
            ui.label(if tel.keep_out.is_empty() {
                "in force on the rover: none".to_string()
            } else {
                format!("in force on the rover: {}", tel.keep_out.join(", "))
            });
        }
        let mut remove = None;
        for (i, z) in self.state.keep_out.zones.iter().enumerate() {
            ui.horizontal(|ui| {
                ui.label(format!(
                    "{} ({} vertices{})",
                    z.name,
                    z.polygon.len(),
                    z.expires_at
                        .map_or_else(String::new, |e| format!(", until t = {e:.0} s"))
                ));
                if ui.button(format!("remove {}", z.name)).clicked() {
                    remove = Some(i);
                }
            });
        }
        if let Some(i) = remove {
            self.state.keep_out.zones.remove(i);
        }
        let field = |ui: &mut egui::Ui, name: &str, v: &mut String, w: f32| {
            ui.horizontal(|ui| {
                let l = ui.label(name);
                ui.add(egui::TextEdit::singleline(v).id_salt(name).desired_width(w))
                    .labelled_by(l.id);
            });
        };
        let d = &mut self.state.keep_out;
        field(ui, "zone name", &mut d.name, 140.0);
        field(ui, "vertices x, y; ...", &mut d.vertices, 200.0);
        field(ui, "expires at t (s)", &mut d.expires_at, 80.0);
        let mut add = false;
        ui.horizontal(|ui| {
            ui.toggle_value(&mut d.drawing, "draw on map");
            add = ui.button("Add zone").clicked();
        });
        if add && let Err(e) = self.state.keep_out.finish() {
            let now = self.state.now;
            self.state.note_error(now, format!("keep-out zone: {e}"));
        }
        ui.horizontal(|ui| {
            if ui.button("Send keep-out zones").clicked() {
                let c = self.state.keep_out.command();
                self.send(c);
            }
            if ui.button("Clear all zones").clicked() {
                self.state.keep_out.zones.clear();
                let c = self.state.keep_out.command();
                self.send(c);
            }
        });
    }

    fn mode_buttons(&mut self, ui: &mut egui::Ui) {
        ui.heading("Mode");
        ui.horizontal(|ui| {
            for (name, m) in [
                ("Start", ModeCommand::Start),
                ("Pause", ModeCommand::Pause),
                ("Safe stop", ModeCommand::SafeStop),
                ("Resume", ModeCommand::Resume),
            ] {
                if ui.button(name).clicked() {
                    self.send(Ok(Command::Mode { mode: m }));
                }
            }
        });
    }

    fn link_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Link");
        let now = self.state.now;
        let Some((rx, st)) = self.state.link.clone() else {
            ui.label("no link status heard yet");
            return;
        };
        ui.label(format!(
            "status received t = {rx:.1} s ({} old)",
            format_span(now - rx)
        ));
        egui::Grid::new("link_grid").striped(true).show(ui, |ui| {
            ui.strong("");
            ui.strong("uplink");
            ui.strong("downlink");
            ui.end_row();
            let d = [&st.uplink, &st.downlink];
            let row = |ui: &mut egui::Ui, name: &str, f: &dyn Fn(usize) -> String| {
                ui.label(name);
                ui.label(f(0));
                ui.label(f(1));
                ui.end_row();
            };
            row(ui, "contact", &|i| {
                if d[i].in_contact {
                    "in contact".into()
                } else {
                    "no contact".into()
                }
            });
            row(ui, "light time", &|i| format_span(d[i].light_time_s));
            row(ui, "rate", &|i| format!("{:.0} bit/s", d[i].rate_bps));
            row(ui, "next contact", &|i| match d[i].next_contact {
                Some([s, e]) if s <= now => format!("ends in {}", format_span(e - now)),
                Some([s, _]) => format!("in {}", format_span(s - now)),
                None => "none planned".into(),
            });
            row(ui, "queue cmd/evt/tlm/bulk", &|i| {
                let q = &d[i].queue;
                format!(
                    "{}/{}/{}/{}",
                    q[0].bundles, q[1].bundles, q[2].bundles, q[3].bundles
                )
            });
            row(ui, "awaiting ack", &|i| d[i].awaiting_ack.to_string());
        });
        self.contact_timeline(ui, &st);
        let age = |t: Option<f64>| {
            t.map(|t| format_span(now - t))
                .unwrap_or_else(|| "never".into())
        };
        ui.label(format!(
            "age of telemetry {} · risk map {} · camera {}",
            age(self.state.latest.as_ref().map(|l| l.0)),
            age(self.state.risk.as_ref().map(|r| r.t)),
            age(self.state.camera.as_ref().map(|c| c.t)),
        ));
    }

    fn contact_timeline(&self, ui: &mut egui::Ui, st: &shared::protocol::LinkStatus) {
        let now = self.state.now;
        let span = 6.0 * 3600.0;
        let (t0, t1) = (now - span * 0.2, now + span * 0.8);
        let (rect, _) =
            ui.allocate_exact_size(Vec2::new(ui.available_width(), 44.0), Sense::hover());
        let p = ui.painter_at(rect);
        p.rect_filled(rect, 2.0, Color32::from_gray(30));
        let x = |t: f64| rect.left() + ((t - t0) / (t1 - t0)) as f32 * rect.width();
        for (k, d) in [&st.uplink, &st.downlink].iter().enumerate() {
            let y0 = rect.top() + 4.0 + k as f32 * 18.0;
            p.text(
                Pos2::new(rect.left() + 2.0, y0 + 7.0),
                Align2::LEFT_CENTER,
                if k == 0 { "up" } else { "down" },
                FontId::proportional(10.0),
                Color32::GRAY,
            );
            for c in &d.contacts {
                if c.end < t0 || c.start > t1 {
                    continue;
                }
                let r = Rect::from_min_max(
                    Pos2::new(x(c.start).max(rect.left() + 30.0), y0),
                    Pos2::new(x(c.end).min(rect.right()), y0 + 14.0),
                );
                if r.width() > 0.0 {
                    p.rect_filled(r, 1.0, Color32::from_rgb(60, 140, 220));
                }
            }
        }
        p.line_segment(
            [
                Pos2::new(x(now), rect.top()),
                Pos2::new(x(now), rect.bottom()),
            ],
            Stroke::new(1.5, Color32::YELLOW),
        );
        ui.label(format!(
            "contact windows, {} before to {} after now (yellow)",
            format_span(now - t0),
            format_span(t1 - now)
        ));
    }

    fn camera_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Camera");
        let Some(c) = &self.state.camera else {
            ui.label("no camera frame downlinked yet");
            return;
        };
        let cycle = c.frame.cycle;
        if self.tex.camera.as_ref().map(|(k, _)| *k) != Some(cycle) {
            match super::assets::decode_png_rgba(&c.frame.png) {
                Ok((w, h, rgba)) => {
                    let t = ui.ctx().load_texture(
                        "camera",
                        ColorImage::from_rgba_unmultiplied([w, h], &rgba),
                        TextureOptions::NEAREST,
                    );
                    self.tex.camera = Some((cycle, t));
                }
                Err(e) => {
                    ui.colored_label(Color32::RED, format!("camera frame {cycle}: {e}"));
                    return;
                }
            }
        }
        if let Some((_, t)) = &self.tex.camera {
            ui.image(egui::load::SizedTexture::new(t.id(), Vec2::splat(160.0)));
        }
        ui.label(format!(
            "cycle {cycle}, t = {:.1} s ({} old)",
            c.t,
            format_span(self.state.age(c.t))
        ));
    }

    fn event_log(&mut self, ui: &mut egui::Ui) {
        ui.heading("Event log");
        egui::ScrollArea::vertical()
            .id_salt("event_log")
            .stick_to_bottom(true)
            .auto_shrink([false, false])
            .show(ui, |ui| {
                let n = self.state.log.len();
                for l in &self.state.log[n.saturating_sub(300)..] {
                    let c = match l.source {
                        "error" => Color32::from_rgb(255, 110, 100),
                        "console" => Color32::from_rgb(160, 200, 255),
                        _ => ui.visuals().text_color(),
                    };
                    ui.colored_label(c, format!("{:>9.1}  {}", l.t, l.text));
                }
            });
    }

    /// Requests waiting for a second operator (a console on a ground server): approve
    /// (not one's own) or cancel.
    fn approvals(&mut self, ui: &mut egui::Ui) {
        if self.state.approvals.is_empty() {
            return;
        }
        ui.heading("Awaiting approval");
        let me = self.state.operator.clone().unwrap_or_default();
        let mut clicked: Option<(u64, bool)> = None;
        // Buttons first, text wrapped below: the queue shares its row with the plots.
        for a in &self.state.approvals {
            ui.horizontal(|ui| {
                let own = a.operator == me;
                let b = ui
                    .add_enabled(!own, egui::Button::new(format!("approve {}", a.request)))
                    .on_disabled_hover_text("a second operator must approve it");
                if b.clicked() {
                    clicked = Some((a.request, true));
                }
                if ui.button(format!("cancel {}", a.request)).clicked() {
                    clicked = Some((a.request, false));
                }
                ui.label(format!("request {} from {}", a.request, a.operator));
            });
            ui.label(&a.description);
            ui.colored_label(Color32::from_rgb(255, 170, 60), &a.hazard);
        }
        if let Some((id, approve)) = clicked {
            let r = if approve {
                self.backend.approve(id)
            } else {
                self.backend.cancel(id)
            };
            let now = self.state.now;
            match r {
                Ok(m) => self.state.note(m),
                Err(e) => self.state.note_error(now, e),
            }
        }
        ui.separator();
    }

    fn command_queue(&mut self, ui: &mut egui::Ui) {
        self.approvals(ui);
        ui.heading("Command queue");
        if self.state.commands.is_empty() {
            ui.label("no commands sent");
            return;
        }
        egui::ScrollArea::both()
            .id_salt("queue")
            .stick_to_bottom(true)
            .show(ui, |ui| {
                egui::Grid::new("queue_grid")
                    .striped(true)
                    .num_columns(7)
                    .show(ui, |ui| {
                        for h in [
                            "#",
                            "command",
                            "stage",
                            "sent",
                            "at the rover",
                            "answer on the ground",
                            "answer",
                        ] {
                            ui.strong(h);
                        }
                        ui.end_row();
                        for c in &self.state.commands {
                            ui.label(c.index.to_string());
                            ui.label(&c.description);
                            let stage = c.stage();
                            ui.colored_label(stage_color(stage), stage);
                            ui.label(format!("{:.1}", c.sent));
                            let v = self.state.stage_view(c);
                            let warn = Color32::from_rgb(255, 110, 80);
                            if v.at_rover_overdue {
                                ui.colored_label(warn, &v.at_rover);
                            } else {
                                ui.label(&v.at_rover);
                            }
                            if v.answer_overdue {
                                ui.colored_label(warn, &v.answer);
                            } else {
                                ui.label(&v.answer);
                            }
                            let answer = match (stage, &c.reason, &c.link_detail) {
                                ("rejected", Some(r), _) => format!(
                                    "rejected ({}): {r}",
                                    c.rejection_code.clone().unwrap_or_default()
                                ),
                                (_, _, Some(d)) => d.clone(),
                                _ => match c.applied {
                                    Some(t) => format!("applied t = {t:.1}"),
                                    None => c.status.clone().unwrap_or_default(),
                                },
                            };
                            ui.label(answer);
                            ui.end_row();
                        }
                    });
            });
    }

    fn plots(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            ui.heading("Plots");
            let mut w = self.state.plot_window_s.is_some();
            if ui.checkbox(&mut w, "last 10 min only").changed() {
                self.state.plot_window_s = w.then_some(600.0);
            }
        });
        let h = ((ui.available_height() - 10.0) / 3.0).clamp(40.0, 120.0);
        for (s, name, c) in [
            (
                Series::ExecutedRisk,
                "risk of executed trajectory (red) against gamma in force (yellow)",
                Color32::from_rgb(255, 120, 90),
            ),
            (
                Series::Speed,
                "speed (m/s)",
                Color32::from_rgb(120, 200, 255),
            ),
            (
                Series::ComputeMs,
                "compute per cycle (ms)",
                Color32::from_rgb(200, 200, 120),
            ),
        ] {
            self.plot(ui, s, name, c, h);
        }
    }

    fn plot(&self, ui: &mut egui::Ui, s: Series, name: &str, color: Color32, h: f32) {
        let (rect, _) = ui.allocate_exact_size(Vec2::new(ui.available_width(), h), Sense::hover());
        let p = ui.painter_at(rect);
        p.rect_filled(rect, 2.0, Color32::from_gray(25));
        let pts = self.state.series(s, rect.width().max(1.0) as usize);
        // The executed risk is drawn against the gamma it was held to.
        let limit = if s == Series::ExecutedRisk {
            self.state
                .series(Series::GammaInForce, rect.width().max(1.0) as usize)
        } else {
            Vec::new()
        };
        p.text(
            rect.left_top() + Vec2::new(4.0, 2.0),
            Align2::LEFT_TOP,
            name,
            FontId::proportional(11.0),
            Color32::GRAY,
        );
        if pts.len() < 2 {
            return;
        }
        let (t0, t1) = (pts[0][0], pts[pts.len() - 1][0].max(pts[0][0] + 1e-6));
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for q in pts.iter().chain(&limit) {
            if q[1].is_finite() {
                lo = lo.min(q[1]);
                hi = hi.max(q[1]);
            }
        }
        if lo > hi {
            return;
        }
        if hi - lo < 1e-9 {
            hi += 0.5;
            lo -= 0.5;
        }
        let to = |q: &[f64; 2]| {
            Pos2::new(
                rect.left() + ((q[0] - t0) / (t1 - t0)) as f32 * rect.width(),
                rect.bottom() - 14.0 - ((q[1] - lo) / (hi - lo)) as f32 * (rect.height() - 30.0),
            )
        };
        if limit.len() >= 2 {
            let line: Vec<Pos2> = limit.iter().map(to).collect();
            p.add(Shape::line(
                line,
                Stroke::new(1.0, Color32::from_rgb(230, 210, 80)),
            ));
        }
        // NaN (the rover stood still) breaks the line.
        for run in pts.split(|q| !q[1].is_finite()) {
            if run.len() >= 2 {
                let line: Vec<Pos2> = run.iter().map(to).collect();
                p.add(Shape::line(line, Stroke::new(1.2, color)));
            }
        }
        p.text(
            rect.right_top() + Vec2::new(-4.0, 2.0),
            Align2::RIGHT_TOP,
            format!("{hi:.3}"),
            FontId::monospace(10.0),
            Color32::GRAY,
        );
        p.text(
            rect.right_bottom() + Vec2::new(-4.0, -2.0),
            Align2::RIGHT_BOTTOM,
            format!("{lo:.3}   t = {t0:.0}..{t1:.0} s"),
            FontId::monospace(10.0),
            Color32::GRAY,
        );
    }

    fn map_view(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            ui.heading("Map");
            ui.checkbox(&mut self.state.map.show_risk, "risk map");
            ui.add_enabled(
                self.state
                    .prediction
                    .as_ref()
                    .is_some_and(|v| v.risk.is_some()),
                egui::Checkbox::new(
                    &mut self.state.map.show_predicted_risk,
                    "predicted safe set",
                ),
            );
            ui.checkbox(&mut self.state.map.show_samples, "sampled trajectories");
            if ui.button("Fit").clicked() {
                self.state.map.zoom = None;
                self.state.map.centre = None;
            }
        });
        let (rect, resp) = ui.allocate_exact_size(ui.available_size(), Sense::click_and_drag());
        let p = ui.painter_at(rect);
        p.rect_filled(rect, 0.0, Color32::from_gray(18));
        let b = self.state.map_bounds();
        let fit = ((rect.width() as f64) / (b[2] - b[0]).max(1e-3))
            .min((rect.height() as f64) / (b[3] - b[1]).max(1e-3));
        let mut scale = self.state.map.zoom.map(|z| z as f64).unwrap_or(fit);
        let mut centre = self
            .state
            .map
            .centre
            .unwrap_or([(b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0]);
        if resp.hovered() {
            let dz = ui.input(|i| i.smooth_scroll_delta.y);
            if dz != 0.0 {
                scale = (scale * (1.0 + dz as f64 * 0.002)).clamp(fit * 0.2, fit * 50.0);
                self.state.map.zoom = Some(scale as f32);
            }
        }
        if resp.dragged() {
            let d = resp.drag_delta();
            centre[0] -= d.x as f64 / scale;
            centre[1] += d.y as f64 / scale;
            self.state.map.centre = Some(centre);
            self.state.map.zoom = Some(scale as f32);
        }
        let c = rect.center();
        let to = move |x: f64, y: f64| {
            Pos2::new(
                c.x + ((x - centre[0]) * scale) as f32,
                c.y - ((y - centre[1]) * scale) as f32,
            )
        };
        let world_rect =
            |x0: f64, y0: f64, x1: f64, y1: f64| Rect::from_min_max(to(x0, y1), to(x1, y0));
        let uv = Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0));
        // Terrain.
        if let Some(t) = &self.state.terrain {
            let tex = self.tex.terrain.get_or_insert_with(|| {
                ui.ctx().load_texture(
                    "terrain",
                    ColorImage::from_rgba_unmultiplied([t.width, t.height], &t.rgba),
                    TextureOptions::LINEAR,
                )
            });
            p.image(
                tex.id(),
                world_rect(0.0, 0.0, t.size_m[0], t.size_m[1]),
                uv,
                Color32::WHITE,
            );
        }
        // Risk map with the safe-set preview.
        let now_g = self.state.rover_gamma();
        let new_g = self.state.form.preview_gamma().unwrap_or(now_g);
        let predicted = self
            .state
            .prediction
            .as_ref()
            .and_then(|v| v.risk.as_ref())
            .filter(|_| self.state.map.show_predicted_risk);
        if let (true, Some(r)) = (
            self.state.map.show_risk,
            predicted.or(self.state.risk.as_ref()),
        ) {
            // The predicted map's texture under its own key (top bit of the cycle).
            let tag = if predicted.is_some() { 1u64 << 63 } else { 0 };
            let key = (r.cycle | tag, now_g.to_bits(), new_g.to_bits());
            let stale = self
                .tex
                .risk
                .as_ref()
                .map(|(a, b2, c2, _)| (*a, *b2, *c2) != key)
                .unwrap_or(true);
            if stale {
                let t = ui.ctx().load_texture(
                    "risk",
                    ColorImage::from_rgba_unmultiplied(
                        [r.width, r.height],
                        &r.preview_rgba(now_g, new_g),
                    ),
                    TextureOptions::NEAREST,
                );
                self.tex.risk = Some((key.0, key.1, key.2, t));
            }
            if let Some((_, _, _, t)) = &self.tex.risk {
                let rb = r.bounds();
                let wr = world_rect(rb[0], rb[1], rb[2], rb[3]);
                p.image(t.id(), wr, uv, Color32::WHITE);
                p.rect_stroke(
                    wr,
                    0.0,
                    Stroke::new(1.0, Color32::from_gray(200)),
                    egui::StrokeKind::Outside,
                );
            }
        }
        // Keep-out zones: the set to send (orange), the one being drawn (dashed).
        for z in &self.state.keep_out.zones {
            let pts: Vec<Pos2> = z.polygon.iter().map(|q| to(q[0], q[1])).collect();
            p.add(Shape::closed_line(
                pts.clone(),
                Stroke::new(2.0, Color32::from_rgb(255, 140, 0)),
            ));
            if let Some(first) = pts.first() {
                p.text(
                    *first,
                    Align2::LEFT_BOTTOM,
                    &z.name,
                    FontId::proportional(11.0),
                    Color32::from_rgb(255, 170, 60),
                );
            }
        }
        let drawn: Vec<Pos2> = self
            .state
            .keep_out
            .points()
            .iter()
            .map(|q| to(q[0], q[1]))
            .collect();
        if drawn.len() >= 2 {
            p.add(Shape::dashed_line(
                &drawn,
                Stroke::new(1.5, Color32::from_rgb(255, 200, 120)),
                6.0,
                4.0,
            ));
        }
        if self.state.keep_out.drawing
            && resp.clicked()
            && let Some(pos) = resp.interact_pointer_pos()
        {
            let w = [
                centre[0] + f64::from(pos.x - c.x) / scale,
                centre[1] - f64::from(pos.y - c.y) / scale,
            ];
            self.state.keep_out.push_point(w);
        }
        // Track.
        // A world-frame polyline (at least two points) on the map.
        let line = |pts: &[[f32; 2]], stroke: Stroke| {
            let l: Vec<Pos2> = pts
                .iter()
                .map(|q| to(f64::from(q[0]), f64::from(q[1])))
                .collect();
            if l.len() >= 2 {
                p.add(Shape::line(l, stroke));
            }
        };
        line(
            &self.state.track(TRACK_DRAW_POINTS),
            Stroke::new(2.0, Color32::from_rgb(255, 220, 60)),
        );
        if let Some((_, _, tel)) = &self.state.latest {
            if self.state.map.show_samples {
                for s in tel.samples.iter().take(256) {
                    line(
                        s,
                        Stroke::new(1.0, Color32::from_rgba_unmultiplied(210, 210, 255, 90)),
                    );
                }
            }
            line(
                &tel.executed,
                Stroke::new(3.0, Color32::from_rgb(40, 120, 255)),
            );
            let at = to(tel.pose.x, tel.pose.y);
            let (sy, cy) = tel.pose.yaw.sin_cos();
            p.circle_filled(at, 6.0, Color32::WHITE);
            p.line_segment(
                [at, at + Vec2::new(cy as f32, -sy as f32) * 14.0],
                Stroke::new(2.5, Color32::BLACK),
            );
        }
        // The prediction: candidates (pale magenta: unsafe dimmer), the executed
        // trajectory (magenta) and the predicted path (dashed magenta).
        if let Some(v) = &self.state.prediction {
            for (c, safe) in &v.candidates {
                let a = if *safe { 120 } else { 45 };
                line(
                    c,
                    Stroke::new(1.0, Color32::from_rgba_unmultiplied(255, 120, 255, a)),
                );
            }
            line(
                &v.executed,
                Stroke::new(3.0, Color32::from_rgb(255, 60, 230)),
            );
            let path: Vec<Pos2> = v
                .path
                .iter()
                .map(|q| to(q[0] as f64, q[1] as f64))
                .collect();
            if path.len() >= 2 {
                p.extend(Shape::dashed_line(
                    &path,
                    Stroke::new(2.0, Color32::from_rgb(255, 60, 230)),
                    6.0,
                    4.0,
                ));
            }
        }
        // Goals with known positions.
        for (i, g) in self.state.goals.iter().enumerate() {
            let Some(q) = g.pose else { continue };
            let at = to(q[0], q[1]);
            let sel = self.state.selected_goal == Some(i);
            let col = if sel {
                Color32::from_rgb(255, 80, 200)
            } else {
                Color32::from_rgb(255, 255, 255)
            };
            p.circle_stroke(at, if sel { 9.0 } else { 7.0 }, Stroke::new(2.0, col));
            let route_k = self.state.route.iter().position(|&r| r == i);
            let text = match route_k {
                Some(k) => format!("{} [{}]", g.label, k + 1),
                None => g.label.clone(),
            };
            p.text(
                at + Vec2::new(10.0, -10.0),
                Align2::LEFT_BOTTOM,
                text,
                FontId::proportional(12.0),
                col,
            );
        }
        // Legend.
        let mut legend = vec![
            "track (yellow), executed (blue), samples (pale); predicted (magenta)".to_string(),
            format!(
                "safe set: green; gamma {now_g} -> {new_g}: cyan becomes safe, orange becomes unsafe"
            ),
        ];
        if let Some(r) = &self.state.risk {
            let a = r.counts(now_g);
            let n = (0..r.cvar.len())
                .filter(|&k| {
                    matches!(
                        r.change(k, now_g, new_g),
                        CellChange::BecomesSafe | CellChange::BecomesUnsafe
                    )
                })
                .count();
            legend.push(format!(
                "risk map cycle {}: {} safe / {} unsafe / {} unknown cells; {n} change with the preview",
                r.cycle, a.safe, a.unsafe_, a.unknown
            ));
        }
        for (k, l) in legend.iter().enumerate() {
            p.text(
                rect.left_top() + Vec2::new(6.0, 6.0 + 14.0 * k as f32),
                Align2::LEFT_TOP,
                l,
                FontId::proportional(11.0),
                Color32::from_gray(235),
            );
        }
        // Scale bar.
        let metres = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]
            .into_iter()
            .find(|m| m * scale > 60.0)
            .unwrap_or(100.0);
        let y = rect.bottom() - 12.0;
        let x0 = rect.left() + 12.0;
        p.line_segment(
            [Pos2::new(x0, y), Pos2::new(x0 + (metres * scale) as f32, y)],
            Stroke::new(2.0, Color32::WHITE),
        );
        p.text(
            Pos2::new(x0, y - 3.0),
            Align2::LEFT_BOTTOM,
            format!("{metres} m"),
            FontId::proportional(11.0),
            Color32::WHITE,
        );
    }

    /// The screenshot plan's part of a frame: ask for it, then save it and close.
    fn handle_screenshot(&mut self, ctx: &egui::Context) {
        let Some(plan) = self.screenshot.clone() else {
            return;
        };
        if !self.screenshot_requested
            && self.frames >= plan.after_frames
            && self.started.elapsed().as_secs_f64() >= plan.after_s
        {
            let slot = self.shot.clone();
            let c2 = ctx.clone();
            ctx.send_viewport_cmd(egui::ViewportCommand::Screenshot(
                egui::ScreenshotCallback::new(move |img| {
                    if let Ok(mut g) = slot.lock() {
                        *g = Some(img);
                    }
                    c2.request_repaint();
                }),
            ));
            self.screenshot_requested = true;
        }
        let shot = self.shot.lock().ok().and_then(|mut g| g.take());
        if let Some(img) = shot {
            let r = save_png(&plan.path, &img);
            self.screenshot_result = Some(match &r {
                Ok(()) => (
                    true,
                    format!("screenshot written to {}", plan.path.display()),
                ),
                Err(e) => (false, e.clone()),
            });
            match r {
                Ok(()) => println!("console: screenshot written to {}", plan.path.display()),
                Err(e) => eprintln!("console: {e}"),
            }
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
        }
        ctx.request_repaint();
    }
}

fn save_png(path: &std::path::Path, img: &ColorImage) -> Result<(), String> {
    let [w, h] = img.size;
    let mut bytes = Vec::with_capacity(w * h * 4);
    for c in &img.pixels {
        bytes.extend_from_slice(&c.to_srgba_unmultiplied());
    }
    let f =
        std::fs::File::create(path).map_err(|e| format!("screenshot {}: {e}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgba);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc
        .write_header()
        .map_err(|e| format!("screenshot {}: {e}", path.display()))?;
    wr.write_image_data(&bytes)
        .map_err(|e| format!("screenshot {}: {e}", path.display()))?;
    Ok(())
}

impl eframe::App for ConsoleApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.frame(ui);
        let ctx = ui.ctx().clone();
        self.handle_screenshot(&ctx);
        // Live data keeps arriving: redraw at least every 100 ms.
        ctx.request_repaint_after(std::time::Duration::from_millis(100));
    }
}

/// Opens the console in a native window (glow backend) and runs until it is closed.
pub fn run_native(
    app: ConsoleApp,
    title: &str,
    size: [f32; 2],
) -> anyhow::Result<Option<(bool, String)>> {
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title(title)
            .with_inner_size(size),
        renderer: eframe::Renderer::Glow,
        ..Default::default()
    };
    let result = std::sync::Arc::new(std::sync::Mutex::new(None));
    let r2 = result.clone();
    struct Wrapper {
        app: ConsoleApp,
        out: std::sync::Arc<std::sync::Mutex<Option<(bool, String)>>>,
    }
    impl eframe::App for Wrapper {
        fn ui(&mut self, ui: &mut egui::Ui, frame: &mut eframe::Frame) {
            self.app.ui(ui, frame);
            if let Some(r) = &self.app.screenshot_result
                && let Ok(mut g) = self.out.lock()
            {
                *g = Some(r.clone());
            }
        }
    }
    eframe::run_native(
        title,
        options,
        Box::new(move |_cc| Ok(Box::new(Wrapper { app, out: r2 }))),
    )
    .map_err(|e| anyhow::anyhow!("the console window failed: {e}"))?;
    let r = result.lock().map(|g| g.clone()).unwrap_or(None);
    Ok(r)
}

/// The commanded gamma, the gamma in force and the executed risk, as the top bar shows
/// them.
pub fn gamma_line(tel: &shared::protocol::Telemetry) -> String {
    let risk = tel
        .executed_risk
        .map_or_else(|| "standing".to_string(), |r| format!("{r:.3}"));
    format!(
        "gamma commanded {:.3}, in force {:.3}; executed risk {risk}",
        tel.settings.gamma, tel.gamma_in_force
    )
}
