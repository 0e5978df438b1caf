//! What the console loads from files: the scenario's terrain and goal images (rendered
//! from its world, as the rehearsal does), and directories of goal PNGs.

use std::path::Path;

use anyhow::Context;
use shared::scenario::{OpsAction, Scenario};

use super::state::{GoalEntry, TerrainView};

/// Largest side of the terrain texture, pixels.
pub const TERRAIN_MAX_SIDE: usize = 1024;

/// Terrain and goals of a scenario.
pub struct ScenarioAssets {
    pub name: String,
    pub terrain: Option<TerrainView>,
    pub goals: Vec<GoalEntry>,
    pub world: Option<sim::World>,
    /// The scenario's keep-out zones (the mission's orbital knowledge).
    pub keep_out: Vec<shared::protocol::KeepOutZone>,
}

/// Loads a scenario's terrain and the goals of its operations timeline.
pub fn load_scenario(path: &Path) -> anyhow::Result<ScenarioAssets> {
    let sc = Scenario::load(path)?;
    let s = &sc.scenario;
    let world = match (&s.terrain, &s.rover) {
        (Some(_), Some(_)) => Some(
            sim::World::from_scenario(s).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?,
        ),
        _ => None,
    };
    let terrain = world.as_ref().map(|w| {
        let t = &w.terrain;
        TerrainView::from_cells(t.nx(), t.ny(), t.resolution(), t.colors(), TERRAIN_MAX_SIDE)
    });
    let mut goals: Vec<GoalEntry> = Vec::new();
    for (i, op) in s.operations.iter().enumerate() {
        let specs = match op
            .action()
            .map_err(|e| anyhow::anyhow!("operations[{i}]: {e}"))?
        {
            OpsAction::Goal(g) => vec![g.clone()],
            OpsAction::Route(r) => r.to_vec(),
            _ => continue,
        };
        for g in specs {
            if goals.iter().any(|e| e.label == g.label) {
                continue;
            }
            let img = crate::rehearse::goal_image(&sc, world.as_ref(), &g)?;
            goals.push(GoalEntry {
                label: img.label,
                png: img.png,
                pose: g.flag.or(g.pose.map(|p| [p[0], p[1]])),
                source: format!("{} (operations[{i}])", path.display()),
            });
        }
    }
    Ok(ScenarioAssets {
        name: s.name.clone(),
        terrain,
        goals,
        world,
        keep_out: s.keep_out.clone(),
    })
}

/// Every `*.png` in `dir` that is a valid goal image (8-bit RGB/RGBA, sides <= 1024),
/// labelled by its file stem; the others are reported, not loaded.
pub fn load_goal_dir(dir: &Path) -> anyhow::Result<(Vec<GoalEntry>, Vec<String>)> {
    let mut goals = Vec::new();
    let mut problems = Vec::new();
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("reading goal images from {}", dir.display()))?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().and_then(|e| e.to_str()) == Some("png"))
        .collect();
    entries.sort();
    for p in entries {
        let label = p
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("goal")
            .chars()
            .take(shared::protocol::validate::MAX_LABEL_BYTES)
            .collect::<String>();
        match std::fs::read(&p) {
            Ok(png) => {
                let g = shared::protocol::GoalImage {
                    label: label.clone(),
                    png,
                    at: None,
                };
                match g.validate() {
                    Ok(()) => goals.push(GoalEntry {
                        label,
                        png: g.png,
                        pose: None,
                        source: p.display().to_string(),
                    }),
                    Err(e) => problems.push(format!("{}: {e}", p.display())),
                }
            }
            Err(e) => problems.push(format!("{}: {e}", p.display())),
        }
    }
    Ok((goals, problems))
}

/// Decodes a PNG into RGBA pixels (for thumbnails and the camera view).
pub fn decode_png_rgba(bytes: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec
        .read_info()
        .map_err(|e| format!("not a PNG image: {e}"))?;
    let (w, h) = {
        let i = reader.info();
        (i.width as usize, i.height as usize)
    };
    if w == 0 || h == 0 || w > 4096 || h > 4096 {
        return Err(format!("PNG is {w}x{h}; sides must be 1..=4096"));
    }
    let mut buf = vec![0u8; reader.output_buffer_size().unwrap_or(w * h * 4)];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("PNG does not decode: {e}"))?;
    let data = &buf[..info.buffer_size()];
    let rgba = match info.color_type {
        png::ColorType::Rgba => data.to_vec(),
        png::ColorType::Rgb => data
            .chunks_exact(3)
            .flat_map(|c| [c[0], c[1], c[2], 255])
            .collect(),
        png::ColorType::Grayscale => data.iter().flat_map(|&g| [g, g, g, 255]).collect(),
        png::ColorType::GrayscaleAlpha => data
            .chunks_exact(2)
            .flat_map(|c| [c[0], c[0], c[0], c[1]])
            .collect(),
        png::ColorType::Indexed => return Err("indexed PNG was not expanded".into()),
    };
    if rgba.len() != w * h * 4 {
        return Err(format!("PNG {w}x{h} decoded to {} bytes", rgba.len()));
    }
    Ok((w, h, rgba))
}
