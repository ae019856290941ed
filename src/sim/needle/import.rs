//! Importer for the original Needle Master level files (`environment_N.txt`, spec §2.1): lines
//! `Key: v1,v2,...` giving the canvas, N gate blocks of 7 lines and M surface blocks of 3.
//!
//! It converts the file's mixed conventions into a `Level` exactly as the reference loads it
//! (gate centres normalised with y from the bottom, gate and cap corners in screen px, surface
//! vertices with y from the bottom flipped to screen y, the gate angle corrected into the
//! state-vector convention, caps swapped so `top_cap` has the larger mean screen y), and
//! reports every defect as `file:line: message`. It is stricter than the reference: it rejects
//! non-finite numbers, gate polygons without exactly 4 corners, surfaces with fewer than 3
//! vertices and trailing garbage, and it tolerates blank lines and CRLF endings.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use super::geometry::{Point, Polygon};
use super::level::{Gate, Level, LevelError, MAX_CANVAS_PX, MAX_GATES, Surface};

struct Lines<'a> {
    file: &'a str,
    iter: std::iter::Peekable<std::iter::Enumerate<std::str::Lines<'a>>>,
    last_line: usize,
}

impl<'a> Lines<'a> {
    fn new(text: &'a str, file: &'a str) -> Self {
        Self {
            file,
            iter: text.lines().enumerate().peekable(),
            last_line: 0,
        }
    }

    fn error(&self, line: usize, message: String) -> LevelError {
        LevelError::Parse {
            file: self.file.to_string(),
            line,
            message,
        }
    }

    /// The next non-blank line, as (1-based number, text).
    fn next_line(&mut self) -> Option<(usize, &'a str)> {
        for (i, text) in self.iter.by_ref() {
            self.last_line = i + 1;
            let text = text.trim();
            if !text.is_empty() {
                return Some((i + 1, text));
            }
        }
        None
    }

    /// The values of the next line, which must be `key: values`.
    fn expect_key(
        &mut self,
        key: &str,
        context: &str,
    ) -> Result<(usize, Vec<&'a str>), LevelError> {
        let Some((line, text)) = self.next_line() else {
            return Err(self.error(
                self.last_line + 1,
                format!(
                    "unexpected end of file: expected `{key}:` ({context}); the file is truncated"
                ),
            ));
        };
        let Some((found, rest)) = text.split_once(':') else {
            return Err(self.error(
                line,
                format!("expected `{key}: values` ({context}), found {text:?}"),
            ));
        };
        if found.trim() != key {
            return Err(self.error(
                line,
                format!("expected key `{key}` ({context}), found `{}`", found.trim()),
            ));
        }
        let rest = rest.trim();
        let values = if rest.is_empty() {
            Vec::new()
        } else {
            rest.split(',').map(str::trim).collect()
        };
        Ok((line, values))
    }

    fn numbers(&self, line: usize, key: &str, values: &[&str]) -> Result<Vec<f64>, LevelError> {
        values
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let x: f64 = v.parse().map_err(|_| {
                    self.error(
                        line,
                        format!("{key} value {} ({v:?}) is not a number", i + 1),
                    )
                })?;
                if !x.is_finite() {
                    return Err(self.error(
                        line,
                        format!("{key} value {} is {v}; coordinates must be finite", i + 1),
                    ));
                }
                Ok(x)
            })
            .collect()
    }

    fn count(&mut self, key: &str, context: &str) -> Result<(usize, usize), LevelError> {
        let (line, values) = self.expect_key(key, context)?;
        match values.as_slice() {
            [v] => v.parse::<usize>().map(|n| (line, n)).map_err(|_| {
                self.error(
                    line,
                    format!("{key} must be a non-negative integer, found {v:?}"),
                )
            }),
            _ => Err(self.error(
                line,
                format!("{key} takes one value, found {}", values.len()),
            )),
        }
    }

    /// A `KeyX` / `KeyY` pair of equally long coordinate lists.
    fn xy(
        &mut self,
        key_x: &str,
        key_y: &str,
        context: &str,
    ) -> Result<(usize, Vec<f64>, Vec<f64>), LevelError> {
        let (line_x, vx) = self.expect_key(key_x, context)?;
        let xs = self.numbers(line_x, key_x, &vx)?;
        let (line_y, vy) = self.expect_key(key_y, context)?;
        let ys = self.numbers(line_y, key_y, &vy)?;
        if xs.len() != ys.len() {
            return Err(self.error(
                line_y,
                format!(
                    "{key_y} has {} values but {key_x} (line {line_x}) has {}",
                    ys.len(),
                    xs.len()
                ),
            ));
        }
        Ok((line_x, xs, ys))
    }

    /// A gate quadrilateral: exactly 4 corners, already in screen px.
    fn quad(&mut self, key_x: &str, key_y: &str, context: &str) -> Result<Polygon, LevelError> {
        let (line, xs, ys) = self.xy(key_x, key_y, context)?;
        if xs.len() != 4 {
            return Err(self.error(
                line,
                format!(
                    "{key_x} has {} corners; a gate polygon needs exactly 4 ({context})",
                    xs.len()
                ),
            ));
        }
        Ok(Polygon::new(
            xs.iter()
                .zip(&ys)
                .map(|(&x, &y)| Point::new(x, y))
                .collect(),
        ))
    }
}

/// The reference's correction of the file's gate angle into the state-vector convention:
/// negate, wrap into [0, 2π), fold (π, 2π) onto (0, π), subtract π/2.
pub fn state_gate_angle_rad(file_angle_rad: f64) -> f64 {
    let mut w = -file_angle_rad;
    if w < 0.0 {
        w += TAU;
    }
    if w > PI {
        w -= PI;
    }
    w - FRAC_PI_2
}

/// Parses the original text format; `file` names the source in errors.
pub fn parse_original(text: &str, file: &str) -> Result<Level, LevelError> {
    let mut lines = Lines::new(text, file);

    let (line, dims) = lines.expect_key("Dimensions", "the canvas size")?;
    let parsed: Vec<Option<u32>> = dims.iter().map(|v| v.parse::<u32>().ok()).collect();
    let (width_px, height_px) = match parsed.as_slice() {
        [Some(w), Some(h)]
            if (1..=MAX_CANVAS_PX).contains(w) && (1..=MAX_CANVAS_PX).contains(h) =>
        {
            (*w, *h)
        }
        _ => {
            return Err(lines.error(
                line,
                format!("Dimensions must be two integers in 1..={MAX_CANVAS_PX} (width,height), found {dims:?}"),
            ));
        }
    };
    let w = f64::from(width_px);
    let h = f64::from(height_px);

    let (line, n_gates) = lines.count("Gates", "the number of gates")?;
    if n_gates > MAX_GATES {
        return Err(lines.error(
            line,
            format!("{n_gates} gates; at most {MAX_GATES} are supported"),
        ));
    }
    let mut gates = Vec::with_capacity(n_gates);
    for i in 0..n_gates {
        let context = format!("gate {} of {n_gates}", i + 1);
        let (line, pos) = lines.expect_key("GatePos", &context)?;
        let pos = lines.numbers(line, "GatePos", &pos)?;
        let [px, py, pw] = pos.as_slice() else {
            return Err(lines.error(
                line,
                format!("GatePos takes 3 values (x,y,w), found {}", pos.len()),
            ));
        };
        let frame = lines.quad("GateX", "GateY", &context)?;
        let mut top_cap = lines.quad("TopX", "TopY", &context)?;
        let mut bottom_cap = lines.quad("BottomX", "BottomY", &context)?;
        if top_cap.centroid_of_vertices().y < bottom_cap.centroid_of_vertices().y {
            std::mem::swap(&mut top_cap, &mut bottom_cap);
        }
        gates.push(Gate {
            centre_x_px: w * px,
            centre_y_up_px: h * py,
            angle_rad: state_gate_angle_rad(*pw),
            frame,
            top_cap,
            bottom_cap,
        });
    }

    let (_, n_surfaces) = lines.count("Surfaces", "the number of tissue surfaces")?;
    let mut surfaces = Vec::with_capacity(n_surfaces.min(1024));
    for i in 0..n_surfaces {
        let context = format!("surface {} of {n_surfaces}", i + 1);
        let (line, deep) = lines.expect_key("IsDeepTissue", &context)?;
        let deep = match deep.as_slice() {
            ["true"] => true,
            ["false"] => false,
            _ => {
                return Err(lines.error(
                    line,
                    format!("IsDeepTissue must be true or false, found {deep:?}"),
                ));
            }
        };
        let (line, xs, ys) = lines.xy("SurfaceX", "SurfaceY", &context)?;
        let vertices: Vec<Point> = xs
            .iter()
            .zip(&ys)
            .map(|(&x, &y)| Point::new(x, h - y))
            .collect();
        let outline = Polygon::new(vertices);
        if outline.vertices().len() < 3 {
            return Err(lines.error(
                line,
                format!(
                    "SurfaceX has {} distinct vertices; a polygon needs at least 3",
                    outline.vertices().len()
                ),
            ));
        }
        surfaces.push(Surface { deep, outline });
    }

    if let Some((line, text)) = lines.next_line() {
        return Err(lines.error(
            line,
            format!("unexpected content after the last surface: {text:?}"),
        ));
    }

    let level = Level {
        name: String::new(),
        width_px,
        height_px,
        start: Level::default_start(height_px),
        gates,
        surfaces,
    };
    level.validate(file)?;
    Ok(level)
}

#[cfg(test)]
mod tests {
    use super::*;

    const LEVEL_9: &str = "Dimensions: 1920,1080\nGates: 2\nGatePos: 0.4,0.5,1.5707963267948966\nGateX: 832.8,832.8,703.2,703.2\nGateY: 648.0,432.0,432.0,648.0\nTopX: 832.8,832.8,703.2,703.2\nTopY: 648.0,628.0,628.0,648.0\nBottomX: 832.8,832.8,703.2,703.2\nBottomY: 432.0,452.0,452.0,432.0\nGatePos: 0.6,0.5,1.5707963267948966\nGateX: 1216.8,1216.8,1087.2,1087.2\nGateY: 648.0,432.0,432.0,648.0\nTopX: 1216.8,1216.8,1087.2,1087.2\nTopY: 648.0,628.0,628.0,648.0\nBottomX: 1216.8,1216.8,1087.2,1087.2\nBottomY: 432.0,452.0,452.0,432.0\nSurfaces: 1\nIsDeepTissue: false\nSurfaceX: 480.0,480.0,1440.0,1440.0,480.0\nSurfaceY: 0.0,1080.0,1080.0,0.0,0.0\n";

    #[test]
    fn level_9_matches_the_built_in_two_gates() {
        let mut level = parse_original(LEVEL_9, "environment_9.txt").expect("parses");
        level.name = "two-gates".into();
        let built_in = Level::two_gates().expect("parses");
        assert_eq!(level, built_in);
    }

    #[test]
    fn gate_angles_follow_the_reference_correction() {
        assert_eq!(state_gate_angle_rad(FRAC_PI_2), 0.0);
        assert_eq!(state_gate_angle_rad(0.0), -FRAC_PI_2);
        assert!(
            (state_gate_angle_rad(-std::f64::consts::FRAC_PI_4) + std::f64::consts::FRAC_PI_4)
                .abs()
                < 1e-15
        );
    }

    fn err(text: &str) -> String {
        parse_original(text, "lvl.txt")
            .expect_err("must fail")
            .to_string()
    }

    #[test]
    fn defects_name_file_and_line() {
        let three = LEVEL_9
            .replacen(
                "GateX: 832.8,832.8,703.2,703.2",
                "GateX: 832.8,832.8,703.2",
                1,
            )
            .replacen(
                "GateY: 648.0,432.0,432.0,648.0",
                "GateY: 648.0,432.0,432.0",
                1,
            );
        let e = err(&three);
        assert!(
            e.starts_with("lvl.txt:4:") && e.contains("exactly 4"),
            "{e}"
        );

        let truncated: String = LEVEL_9.lines().take(7).map(|l| format!("{l}\n")).collect();
        let e = err(&truncated);
        assert!(
            e.starts_with("lvl.txt:8:") && e.contains("truncated") && e.contains("BottomX"),
            "{e}"
        );

        let nan = LEVEL_9.replacen("GateY: 648.0,432.0", "GateY: NaN,432.0", 1);
        let e = err(&nan);
        assert!(e.starts_with("lvl.txt:5:") && e.contains("finite"), "{e}");

        let word = LEVEL_9.replacen("TopX: 832.8", "TopX: abc", 1);
        assert!(err(&word).starts_with("lvl.txt:6:"));

        let key = LEVEL_9.replacen("Gates: 2", "Gatez: 2", 1);
        let e = err(&key);
        assert!(e.starts_with("lvl.txt:2:") && e.contains("`Gates`"), "{e}");

        let many = LEVEL_9.replacen("Gates: 2", "Gates: 9", 1);
        assert!(err(&many).contains("at most 8"));

        let trailing = format!("{LEVEL_9}Extra: 1\n");
        assert!(err(&trailing).starts_with("lvl.txt:21:"));

        let mismatch = LEVEL_9.replacen(
            "SurfaceY: 0.0,1080.0,1080.0,0.0,0.0",
            "SurfaceY: 0.0,1080.0",
            1,
        );
        assert!(err(&mismatch).starts_with("lvl.txt:20:"));

        assert!(err("").starts_with("lvl.txt:1:"));
        assert!(err("Dimensions: 0,1080\nGates: 0\nSurfaces: 0\n").starts_with("lvl.txt:1:"));
    }

    #[test]
    fn crlf_and_missing_final_newline_are_fine() {
        let crlf = LEVEL_9.replace('\n', "\r\n");
        assert!(parse_original(&crlf, "x").is_ok());
        assert!(parse_original(LEVEL_9.trim_end(), "x").is_ok());
        assert!(parse_original("Dimensions: 1920,1080\nGates: 0\nSurfaces: 0", "x").is_ok());
    }
}
