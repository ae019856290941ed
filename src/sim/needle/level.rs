//! Needle Master levels: the canvas, the needle's start pose, the gates (frame and two end
//! caps) and the tissue surfaces, plus hbl's own JSON level format under `datasets/levels/`
//! and the built-in `two-gates` layout (the reference's level 9, written in that format).
//!
//! Conventions, in every in-memory `Level`: polygons are in **screen pixels** (x right, y down
//! from the top-left corner, as drawn and as collisions are tested); gate centres and the
//! needle pose keep the reference's **y measured from the bottom** (`*_y_up_px`), because the
//! state vector and the reward use them. The importer for the original game's files is in
//! `import`, the random generator in `random_level`; this file does not simulate anything.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::geometry::{Point, Polygon};

/// The most gates a level may have (the sim-state record holds one status per gate slot).
pub const MAX_GATES: usize = 8;

/// Largest canvas side accepted, in pixels.
pub const MAX_CANVAS_PX: u32 = 100_000;
/// The largest level file read (the original game's are under 2 KB).
pub const MAX_LEVEL_BYTES: u64 = 1 << 20;
/// The largest angle (start heading, gate angle) a level may give, in radians.
pub const MAX_ANGLE_RAD: f64 = 1000.0;

/// The built-in two-gate layout, in hbl's level format.
const TWO_GATES_JSON: &str = include_str!("../../../datasets/levels/two-gates.json");

/// Failures to read, parse or validate a level; every message names the file (and the line
/// where there is one).
#[derive(Debug, thiserror::Error)]
pub enum LevelError {
    #[error("{file}:{line}: {message}")]
    Parse {
        file: String,
        line: usize,
        message: String,
    },
    #[error("{file}: {message}")]
    Invalid { file: String, message: String },
    #[error("cannot read level file {file}")]
    Io {
        file: String,
        #[source]
        source: std::io::Error,
    },
}

impl From<LevelError> for crate::env::EnvError {
    fn from(e: LevelError) -> Self {
        crate::env::EnvError::Sim(Box::new(e))
    }
}

/// Where the needle starts an episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedlePose {
    pub x_px: f64,
    /// Measured from the bottom of the canvas.
    pub y_up_px: f64,
    /// Heading in the reference convention: π faces right (+x), the tip moves along
    /// (−cos w, +sin w) in y-up coordinates.
    pub heading_rad: f64,
}

/// A gate: a quadrilateral to land the needle tip in, with a cap at each end that fails the
/// gate when the needle's path touches it.
#[derive(Debug, Clone, PartialEq)]
pub struct Gate {
    pub centre_x_px: f64,
    /// Measured from the bottom of the canvas.
    pub centre_y_up_px: f64,
    /// Direction of the way through the gate (its normal), y-up, about (−π/2, π/2]; 0 for a
    /// vertical gate. This is the reference's state-vector gate angle.
    pub angle_rad: f64,
    /// The whole gate quadrilateral (screen px).
    pub frame: Polygon,
    /// The end caps (screen px); `top_cap` is drawn red, `bottom_cap` pink.
    pub top_cap: Polygon,
    pub bottom_cap: Polygon,
}

/// A tissue polygon: light tissue damps rotation and takes damage; deep tissue is fatal.
#[derive(Debug, Clone, PartialEq)]
pub struct Surface {
    pub deep: bool,
    /// Outline in screen px.
    pub outline: Polygon,
}

/// A complete level.
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    /// Short name (file stem, or the built-in's name).
    pub name: String,
    pub width_px: u32,
    pub height_px: u32,
    pub start: NeedlePose,
    pub gates: Vec<Gate>,
    pub surfaces: Vec<Surface>,
}

impl Level {
    /// The reference's fixed start pose on a canvas: x = 96, 108 px below the top, facing right.
    pub fn default_start(height_px: u32) -> NeedlePose {
        NeedlePose {
            x_px: 96.0,
            y_up_px: f64::from(height_px) - 108.0,
            heading_rad: std::f64::consts::PI,
        }
    }

    /// The paper's fixed two-gate layout (`needle:two-gates`): two vertical gates 129.6 ×
    /// 216 px centred at (0.4, 0.5) and (0.6, 0.5) of a 1920 × 1080 canvas, 20 px caps, inside
    /// one light-tissue band spanning x 480–1440 over the whole height.
    pub fn two_gates() -> Result<Level, LevelError> {
        Level::from_json(TWO_GATES_JSON, "datasets/levels/two-gates.json")
    }

    /// Reads a level file in either format: hbl's JSON (content starts with `{`) or the
    /// original game's `Key: values` text format.
    pub fn load(path: &Path) -> Result<Level, LevelError> {
        let file = path.display().to_string();
        let text = read_level_text(path, &file)?;
        let mut level = if text.trim_start().starts_with('{') {
            Level::from_json(&text, &file)?
        } else {
            super::import::parse_original(&text, &file)?
        };
        if level.name.is_empty() {
            level.name = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
        }
        Ok(level)
    }

    /// Parses hbl's JSON level format; `file` names the source in errors.
    pub fn from_json(text: &str, file: &str) -> Result<Level, LevelError> {
        let raw: LevelFile = serde_json::from_str(text).map_err(|e| LevelError::Parse {
            file: file.to_string(),
            line: e.line(),
            message: strip_position(&e.to_string()),
        })?;
        let level = raw.into_level();
        level.validate(file)?;
        Ok(level)
    }

    /// The level in hbl's JSON format (pretty-printed, stable field order).
    pub fn to_json(&self) -> String {
        let file = LevelFile::from_level(self);
        serde_json::to_string_pretty(&file).unwrap_or_default()
    }

    pub fn width(&self) -> f64 {
        f64::from(self.width_px)
    }

    pub fn height(&self) -> f64 {
        f64::from(self.height_px)
    }

    /// Checks what no parser can: sizes, counts and finiteness.
    pub fn validate(&self, file: &str) -> Result<(), LevelError> {
        let invalid = |message: String| LevelError::Invalid {
            file: file.to_string(),
            message,
        };
        if self.width_px == 0
            || self.height_px == 0
            || self.width_px > MAX_CANVAS_PX
            || self.height_px > MAX_CANVAS_PX
        {
            return Err(invalid(format!(
                "canvas {}x{} px is outside 1..{MAX_CANVAS_PX}",
                self.width_px, self.height_px
            )));
        }
        if self.gates.len() > MAX_GATES {
            return Err(invalid(format!(
                "{} gates; at most {MAX_GATES} are supported",
                self.gates.len()
            )));
        }
        // Finite is not enough: 1e308 is finite and makes infinite geometry. Every point lies
        // within one canvas of the canvas, every angle within a thousand radians.
        let (w, h) = (self.width(), self.height());
        let near = |x: f64, y: f64| (-w..=2.0 * w).contains(&x) && (-h..=2.0 * h).contains(&y);
        let on_canvas = |p: &super::geometry::Point| near(p.x, p.y);
        let angle = |a: f64| (-MAX_ANGLE_RAD..=MAX_ANGLE_RAD).contains(&a);
        let s = self.start;
        if !(near(s.x_px, s.y_up_px) && angle(s.heading_rad)) {
            return Err(invalid(format!(
                "needle start pose ({}, {}, {} rad) is off the canvas or not finite",
                s.x_px, s.y_up_px, s.heading_rad
            )));
        }
        for (i, g) in self.gates.iter().enumerate() {
            if !(near(g.centre_x_px, g.centre_y_up_px) && angle(g.angle_rad)) {
                return Err(invalid(format!(
                    "gate {i}: centre or angle is off the canvas or not finite"
                )));
            }
            for (what, poly) in [
                ("frame", &g.frame),
                ("top cap", &g.top_cap),
                ("bottom cap", &g.bottom_cap),
            ] {
                if poly.vertices().len() != 4 {
                    return Err(invalid(format!(
                        "gate {i}: {what} has {} corners; a gate polygon needs 4",
                        poly.vertices().len()
                    )));
                }
                if !poly.vertices().iter().all(on_canvas) {
                    return Err(invalid(format!(
                        "gate {i}: {what} has a coordinate off the canvas or not finite"
                    )));
                }
            }
        }
        for (i, s) in self.surfaces.iter().enumerate() {
            if s.outline.vertices().len() < 3 {
                return Err(invalid(format!(
                    "surface {i}: {} vertices; a polygon needs 3",
                    s.outline.vertices().len()
                )));
            }
            if !s.outline.vertices().iter().all(on_canvas) {
                return Err(invalid(format!(
                    "surface {i}: a coordinate is off the canvas or not finite"
                )));
            }
        }
        Ok(())
    }
}

/// A level file's text: a regular file of at most `MAX_LEVEL_BYTES` (`/dev/zero` or a FIFO is
/// refused before it is read).
fn read_level_text(path: &Path, file: &str) -> Result<String, LevelError> {
    use std::io::Read;
    let io = |source| LevelError::Io {
        file: file.to_string(),
        source,
    };
    let too_big = || LevelError::Invalid {
        file: file.to_string(),
        message: format!("not a level file of at most {MAX_LEVEL_BYTES} bytes"),
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() || meta.len() > MAX_LEVEL_BYTES {
        return Err(too_big());
    }
    let mut text = String::new();
    std::fs::File::open(path)
        .map_err(io)?
        .take(MAX_LEVEL_BYTES + 1)
        .read_to_string(&mut text)
        .map_err(io)?;
    if text.len() as u64 > MAX_LEVEL_BYTES {
        return Err(too_big());
    }
    Ok(text)
}

/// serde_json appends " at line L column C"; the line travels separately.
fn strip_position(message: &str) -> String {
    match message.rfind(" at line ") {
        Some(i) => message[..i].to_string(),
        None => message.to_string(),
    }
}

/// Version of hbl's level format.
pub const LEVEL_FORMAT_VERSION: u32 = 1;

/// hbl's level file: every point in screen pixels (x right, y down from the top-left).
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LevelFile {
    /// Always `hbl-needle-level`.
    format: FormatTag,
    version: FormatVersion,
    #[serde(default)]
    name: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    description: String,
    canvas_px: [u32; 2],
    /// Start pose: `[x_px, y_px (screen, from the top), heading_rad]`; default
    /// `[96, 108, π]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    needle_start: Option<[FiniteF64; 3]>,
    #[serde(default)]
    gates: Vec<GateFile>,
    #[serde(default)]
    tissue: Vec<TissueFile>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GateFile {
    /// Centre, screen px.
    centre_px: [FiniteF64; 2],
    /// Direction of the way through the gate, y-up radians (0: a vertical gate).
    angle_rad: FiniteF64,
    frame_px: [[FiniteF64; 2]; 4],
    top_cap_px: [[FiniteF64; 2]; 4],
    bottom_cap_px: [[FiniteF64; 2]; 4],
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TissueFile {
    deep: bool,
    outline_px: Outline,
}

/// A polygon outline of at least 3 points (checked while parsing, so errors carry a line).
#[derive(Debug, Serialize, Deserialize)]
#[serde(try_from = "Vec<[FiniteF64; 2]>")]
struct Outline(Vec<[FiniteF64; 2]>);

impl TryFrom<Vec<[FiniteF64; 2]>> for Outline {
    type Error = String;

    fn try_from(v: Vec<[FiniteF64; 2]>) -> Result<Self, String> {
        if v.len() < 3 {
            return Err(format!(
                "tissue outline has {} points; a polygon needs at least 3",
                v.len()
            ));
        }
        Ok(Outline(v))
    }
}

/// A JSON number that must be finite (JSON has no NaN; this rejects overflowing literals).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(try_from = "f64")]
struct FiniteF64(f64);

impl TryFrom<f64> for FiniteF64 {
    type Error = String;

    fn try_from(v: f64) -> Result<Self, String> {
        if v.is_finite() {
            Ok(FiniteF64(v))
        } else {
            Err(format!("{v} is not a finite number"))
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
struct FormatTag;

impl TryFrom<String> for FormatTag {
    type Error = String;

    fn try_from(s: String) -> Result<Self, String> {
        if s == "hbl-needle-level" {
            Ok(FormatTag)
        } else {
            Err(format!("format {s:?} is not \"hbl-needle-level\""))
        }
    }
}

impl From<FormatTag> for String {
    fn from(_: FormatTag) -> String {
        "hbl-needle-level".into()
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "u32", into = "u32")]
struct FormatVersion;

impl TryFrom<u32> for FormatVersion {
    type Error = String;

    fn try_from(v: u32) -> Result<Self, String> {
        if v == LEVEL_FORMAT_VERSION {
            Ok(FormatVersion)
        } else {
            Err(format!(
                "level format version {v} is not supported (this hbl reads version {LEVEL_FORMAT_VERSION})"
            ))
        }
    }
}

impl From<FormatVersion> for u32 {
    fn from(_: FormatVersion) -> u32 {
        LEVEL_FORMAT_VERSION
    }
}

fn points(corners: &[[FiniteF64; 2]]) -> Vec<Point> {
    corners.iter().map(|[x, y]| Point::new(x.0, y.0)).collect()
}

fn corners4(poly: &Polygon) -> [[FiniteF64; 2]; 4] {
    let mut out = [[FiniteF64(0.0); 2]; 4];
    for (slot, v) in out.iter_mut().zip(poly.vertices()) {
        *slot = [FiniteF64(v.x), FiniteF64(v.y)];
    }
    out
}

impl LevelFile {
    fn into_level(self) -> Level {
        let [width_px, height_px] = self.canvas_px;
        let h = f64::from(height_px);
        let start = match self.needle_start {
            Some([x, y, w]) => NeedlePose {
                x_px: x.0,
                y_up_px: h - y.0,
                heading_rad: w.0,
            },
            None => Level::default_start(height_px),
        };
        let gates = self
            .gates
            .into_iter()
            .map(|g| Gate {
                centre_x_px: g.centre_px[0].0,
                centre_y_up_px: h - g.centre_px[1].0,
                angle_rad: g.angle_rad.0,
                frame: Polygon::new(points(&g.frame_px)),
                top_cap: Polygon::new(points(&g.top_cap_px)),
                bottom_cap: Polygon::new(points(&g.bottom_cap_px)),
            })
            .collect();
        let surfaces = self
            .tissue
            .into_iter()
            .map(|t| Surface {
                deep: t.deep,
                outline: Polygon::new(points(&t.outline_px.0)),
            })
            .collect();
        Level {
            name: self.name,
            width_px,
            height_px,
            start,
            gates,
            surfaces,
        }
    }

    fn from_level(level: &Level) -> LevelFile {
        let h = level.height();
        let s = level.start;
        LevelFile {
            format: FormatTag,
            version: FormatVersion,
            name: level.name.clone(),
            description: String::new(),
            canvas_px: [level.width_px, level.height_px],
            needle_start: Some([
                FiniteF64(s.x_px),
                FiniteF64(h - s.y_up_px),
                FiniteF64(s.heading_rad),
            ]),
            gates: level
                .gates
                .iter()
                .map(|g| GateFile {
                    centre_px: [FiniteF64(g.centre_x_px), FiniteF64(h - g.centre_y_up_px)],
                    angle_rad: FiniteF64(g.angle_rad),
                    frame_px: corners4(&g.frame),
                    top_cap_px: corners4(&g.top_cap),
                    bottom_cap_px: corners4(&g.bottom_cap),
                })
                .collect(),
            tissue: level
                .surfaces
                .iter()
                .map(|s| TissueFile {
                    deep: s.deep,
                    outline_px: Outline(
                        s.outline
                            .vertices()
                            .iter()
                            .map(|p| [FiniteF64(p.x), FiniteF64(p.y)])
                            .collect(),
                    ),
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_gates_has_level_9_geometry() {
        let level = Level::two_gates().expect("built-in level parses");
        assert_eq!((level.width_px, level.height_px), (1920, 1080));
        assert_eq!(level.gates.len(), 2);
        assert_eq!(
            level.start,
            NeedlePose {
                x_px: 96.0,
                y_up_px: 972.0,
                heading_rad: std::f64::consts::PI
            }
        );
        let g = &level.gates[0];
        assert_eq!(
            (g.centre_x_px, g.centre_y_up_px, g.angle_rad),
            (768.0, 540.0, 0.0)
        );
        assert!(g.frame.contains(Point::new(768.0, 540.0)));
        assert_eq!(level.gates[1].centre_x_px, 1152.0);
        assert_eq!(level.surfaces.len(), 1);
        assert!(!level.surfaces[0].deep);
    }

    #[test]
    fn json_round_trips() {
        let level = Level::two_gates().expect("parses");
        let again = Level::from_json(&level.to_json(), "again.json").expect("round trip parses");
        assert_eq!(level, again);
    }

    #[test]
    fn json_errors_name_file_and_line() {
        let text = Level::two_gates().expect("parses").to_json();
        // Drop one corner of the first gate frame: its array then has 3 corners.
        let broken = text.replacen(
            "\"frame_px\": [\n        [\n          832.8,\n          648.0\n        ],",
            "\"frame_px\": [",
            1,
        );
        assert_ne!(broken, text, "the edit must apply");
        let err = Level::from_json(&broken, "bad.json")
            .expect_err("3 corners")
            .to_string();
        assert!(err.starts_with("bad.json:"), "{err}");
        assert!(err.contains("length 3"), "{err}");
        let err = Level::from_json(
            "{\"format\": \"hbl-needle-level\",\n \"version\": 1,\n \"canvas_px\": [1920",
            "t.json",
        )
        .expect_err("truncated")
        .to_string();
        assert!(err.starts_with("t.json:3:"), "{err}");
        let err = Level::from_json(
            "{\"format\": \"hbl-needle-level\", \"version\": 1, \"canvas_px\": [10, 10],\n\"tissue\": [{\"deep\": true, \"outline_px\": [[0, 0], [1, 1]]}]}",
            "s.json",
        )
        .expect_err("2-point outline")
        .to_string();
        assert!(
            err.starts_with("s.json:2:") && err.contains("at least 3"),
            "{err}"
        );
    }
}
