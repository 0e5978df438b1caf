//! rerun recording (`.rrd`) of what the ground receives: the scenario's terrain, the rover
//! track and pose, executed and sampled trajectories, downlinked risk maps (with the safe
//! set), camera frames, scalar plots and events. Written with the rerun SDK's file sink
//! (`RecordingStreamBuilder::save`); open it with `rerun FILE.rrd`.
//!
//! Entities (timeline `mission_time`, the rover's generation time of each message, and
//! `ground_receive_time`; times before mission time 0 are logged at 0):
//!
//! | entity              | archetype        | content                                        |
//! |---------------------|------------------|------------------------------------------------|
//! | `map/terrain`       | `Image` (static) | terrain colours, one pixel per terrain cell    |
//! | `map/risk`          | `Image`          | CVaR map: green safe, red unsafe, clear unknown |
//! | `map/track`         | `LineStrips2D`   | the rover's track so far (thinned)             |
//! | `map/rover`         | `Points2D`       | the rover's position                           |
//! | `map/executed`      | `LineStrips2D`   | the trajectory being executed                  |
//! | `map/samples`       | `LineStrips2D`   | the N sampled trajectories of the last cycle   |
//! | `camera`            | `EncodedImage`   | downlinked camera frames (PNG)                 |
//! | `plots/*`           | `Scalars`        | c_risk, max CVaR, speed, compute time          |
//! | `events`            | `TextLog`        | rover events                                   |
//!
//! Map entities are in world metres (x east, y north): images carry a `Transform3D` that
//! maps pixel (i, j) to the world position of cell (i, j). rerun's 2-D view draws y
//! downwards, so the map appears mirrored top to bottom compared with the console.

use std::path::Path;

use anyhow::Context;
use shared::protocol::{Opened, Payload};

/// Most points of the track logged at once.
const TRACK_POINTS: usize = 2000;

/// An open `.rrd` recording.
pub struct RrdRecorder {
    rec: rerun::RecordingStream,
    path: String,
    track: Vec<[f32; 2]>,
    telemetry: u64,
    /// The rover's gamma from the last telemetry (splits the risk map into the safe set).
    gamma: f32,
    /// Messages logged.
    pub logged: u64,
}

/// Terrain colours for the map: `nx` x `ny` RGB cells, row 0 at the lowest y.
pub struct TerrainImage<'a> {
    pub nx: usize,
    pub ny: usize,
    pub resolution: f64,
    pub rgb: &'a [[u8; 3]],
}

fn cell_transform(origin: [f64; 2], res: f64) -> rerun::Transform3D {
    // Pixel (i, j) covers [i, i + 1) x [j, j + 1) in image space; its centre (i + 0.5)
    // must land on origin + i * res.
    let half = res / 2.0;
    rerun::Transform3D::from_translation_scale(
        [(origin[0] - half) as f32, (origin[1] - half) as f32, 0.0],
        rerun::Scale3D::from([res as f32, res as f32, 1.0]),
    )
}

impl RrdRecorder {
    /// Creates the file; logs the terrain (static) when given.
    pub fn create(path: &Path, terrain: Option<TerrainImage<'_>>) -> anyhow::Result<RrdRecorder> {
        let rec = rerun::RecordingStreamBuilder::new("rgd_ground")
            .save(path)
            .with_context(|| format!("creating the rerun recording {}", path.display()))?;
        let mut r = RrdRecorder {
            rec,
            path: path.display().to_string(),
            track: Vec::new(),
            telemetry: 0,
            gamma: shared::protocol::RiskSettings::default().gamma as f32,
            logged: 0,
        };
        if let Some(t) = terrain {
            let mut bytes = Vec::with_capacity(t.nx * t.ny * 3);
            for c in t.rgb.iter().take(t.nx * t.ny) {
                bytes.extend_from_slice(c);
            }
            let img =
                rerun::Image::from_rgb24(bytes, [t.nx as u32, t.ny as u32]).with_draw_order(-10.0);
            r.static_log("map/terrain", &img);
            r.static_log("map/terrain", &cell_transform([0.0, 0.0], t.resolution));
        }
        Ok(r)
    }

    fn static_log<A: rerun::AsComponents + ?Sized>(&mut self, entity: &str, a: &A) {
        match self.rec.log_static(entity, a) {
            Ok(()) => self.logged += 1,
            Err(e) => tracing::warn!("rerun recording {}: {e}", self.path),
        }
    }

    fn log<A: rerun::AsComponents + ?Sized>(&mut self, entity: &str, a: &A) {
        match self.rec.log(entity, a) {
            Ok(()) => self.logged += 1,
            Err(e) => tracing::warn!("rerun recording {}: {e}", self.path),
        }
    }

    /// Logs the keep-out zones the ground commanded at mission time `t` (the set that
    /// replaces the rover's; an empty set clears the entity).
    pub fn keep_out(&mut self, t: f64, zones: &[shared::protocol::KeepOutZone]) {
        self.rec.set_duration_secs("mission_time", t.max(0.0));
        let strips: Vec<Vec<[f32; 2]>> = zones
            .iter()
            .map(|z| {
                let mut v: Vec<[f32; 2]> = z
                    .polygon
                    .iter()
                    .map(|p| [p[0] as f32, p[1] as f32])
                    .collect();
                if let Some(first) = v.first().copied() {
                    v.push(first);
                }
                v
            })
            .collect();
        let labels: Vec<String> = zones.iter().map(|z| z.name.clone()).collect();
        self.log(
            "map/keep_out",
            &rerun::LineStrips2D::new(strips)
                .with_labels(labels)
                .with_colors([rerun::Color::from_rgb(255, 140, 0)])
                .with_radii([0.08]),
        );
    }

    /// Logs what a distinct downlink envelope carries (received at mission time `rx`).
    pub fn received(&mut self, rx: f64, o: &Opened) {
        // rerun durations cannot be negative: what the rover sends before mission time 0
        // (while a rehearsal starts) is logged at 0.
        self.rec
            .set_duration_secs("mission_time", o.envelope.t.max(0.0));
        self.rec
            .set_duration_secs("ground_receive_time", rx.max(0.0));
        match &o.payload {
            Payload::Telemetry(tel) => {
                let p = [tel.pose.x as f32, tel.pose.y as f32];
                self.track.push(p);
                self.telemetry += 1;
                self.gamma = tel.settings.gamma as f32;
                self.log(
                    "map/rover",
                    &rerun::Points2D::new([p])
                        .with_radii([0.3])
                        .with_colors([rerun::Color::from_rgb(255, 255, 255)]),
                );
                if self.telemetry % 4 == 1 || self.track.len() < 8 {
                    let track = thin(&self.track, TRACK_POINTS);
                    self.log(
                        "map/track",
                        &rerun::LineStrips2D::new([track])
                            .with_colors([rerun::Color::from_rgb(255, 220, 60)]),
                    );
                }
                if !tel.executed.is_empty() {
                    self.log(
                        "map/executed",
                        &rerun::LineStrips2D::new([tel.executed.clone()])
                            .with_colors([rerun::Color::from_rgb(40, 120, 255)])
                            .with_radii([0.06]),
                    );
                }
                if !tel.samples.is_empty() {
                    self.log(
                        "map/samples",
                        &rerun::LineStrips2D::new(tel.samples.clone())
                            .with_colors([rerun::Color::from_unmultiplied_rgba(200, 200, 255, 90)]),
                    );
                }
                let speed = tel.velocity[0] as f64;
                self.log("plots/speed_mps", &rerun::Scalars::new([speed]));
                self.log(
                    "plots/compute_ms",
                    &rerun::Scalars::new([tel.compute.total_ms as f64]),
                );
                if let Some(r) = tel.executed_risk {
                    self.log("plots/executed_risk", &rerun::Scalars::new([r as f64]));
                }
                self.log(
                    "plots/gamma_in_force",
                    &rerun::Scalars::new([tel.gamma_in_force as f64]),
                );
                if let Some(r) = &tel.risk {
                    self.log("plots/max_cvar", &rerun::Scalars::new([r.max_cvar as f64]));
                }
            }
            Payload::RiskMap(m) => {
                let w = m.width as usize;
                let h = m.height as usize;
                if m.cvar_q.len() == w * h && w > 0 && h > 0 {
                    let g = gamma_q(m, self.gamma);
                    let mut rgba = Vec::with_capacity(w * h * 4);
                    for &q in &m.cvar_q {
                        let px = if q == 255 {
                            [0, 0, 0, 0]
                        } else if q <= g {
                            [40, 200, 80, 110]
                        } else {
                            [230, 40, 30, 150]
                        };
                        rgba.extend_from_slice(&px);
                    }
                    self.log(
                        "map/risk",
                        &rerun::Image::from_rgba32(rgba, [w as u32, h as u32])
                            .with_draw_order(-5.0),
                    );
                    self.log("map/risk", &cell_transform(m.origin, m.resolution));
                }
            }
            Payload::CameraFrame(f) => {
                self.log(
                    "camera",
                    &rerun::EncodedImage::from_file_contents(f.png.clone()),
                );
            }
            Payload::Event(e) => {
                self.log(
                    "events",
                    &rerun::TextLog::new(format!("{:?}: {}", e.kind, e.detail)),
                );
            }
            _ => {}
        }
    }

    /// Flushes and closes the file; returns the number of messages logged.
    pub fn finish(self) -> anyhow::Result<u64> {
        self.rec
            .flush_blocking()
            .map_err(|e| anyhow::anyhow!("rerun recording {}: {e}", self.path))?;
        let n = self.logged;
        drop(self.rec);
        Ok(n)
    }
}

/// The quantised CVaR level of the safe-set boundary (CVaR <= gamma) of a downlinked map.
/// The map does not carry gamma: the rover's gamma from the last telemetry is used.
fn gamma_q(m: &shared::protocol::RiskMapImage, gamma: f32) -> u8 {
    if m.cvar_max <= 0.0 {
        return 254;
    }
    ((gamma / m.cvar_max) * 254.0).floor().clamp(0.0, 254.0) as u8
}

/// At most `max` points of `pts`, evenly strided, always with the last one.
pub fn thin(pts: &[[f32; 2]], max: usize) -> Vec<[f32; 2]> {
    if pts.len() <= max || max < 2 {
        return pts.to_vec();
    }
    let stride = pts.len().div_ceil(max - 1);
    let mut out: Vec<[f32; 2]> = pts.iter().step_by(stride).copied().collect();
    if let Some(l) = pts.last()
        && out.last() != Some(l)
    {
        out.push(*l);
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn thinning_keeps_the_ends_and_the_bound() {
        let pts: Vec<[f32; 2]> = (0..10_000).map(|i| [i as f32, 0.0]).collect();
        let t = thin(&pts, 100);
        assert!(t.len() <= 101, "{}", t.len());
        assert_eq!(t[0], [0.0, 0.0]);
        assert_eq!(*t.last().unwrap(), [9999.0, 0.0]);
        assert_eq!(thin(&pts[..5], 100).len(), 5);
    }
}
