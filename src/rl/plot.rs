//! Learning curves as PNG (plotters): evaluation success rate, evaluation return, training
//! return and loss against environment steps, one colour per run.
//!
//! Text (titles, axis labels, legend) is drawn with a system sans-serif TrueType font when one
//! is found (DejaVu Sans, Liberation Sans, …); without one the curves are drawn unlabelled and
//! the panel order (success, eval return / train return, loss) is the fixed layout documented
//! here, runs coloured in the order given.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use super::RlError;
use super::metrics::MetricsRow;
use crate::env::write_png_rgb8;

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/Library/Fonts/Arial.ttf",
];

/// Registers a system font once; whether text can be drawn.
fn font_available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

fn palette(i: usize) -> RGBColor {
    const C: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
    ];
    C[i % C.len()]
}

type Series<'a> = (&'a str, Vec<(f64, f64)>);

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    series: &[Series<'_>],
    text: bool,
) -> Result<(), String> {
    let pts = series
        .iter()
        .flat_map(|s| s.1.iter())
        .filter(|p| p.0.is_finite() && p.1.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    let pad = 0.05 * (y1 - y0);
    let mut builder = ChartBuilder::on(area);
    builder.margin(12);
    if text {
        builder
            .caption(title, ("sans-serif", 18))
            .x_label_area_size(32)
            .y_label_area_size(52);
    } else {
        builder.x_label_area_size(4).y_label_area_size(4);
    }
    let mut chart = builder
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(|e| e.to_string())?;
    // Whole numbers of steps, in thousands once the run is long: labels that fit their slots.
    let thousands = x1 - x0 >= 10_000.0;
    let step_label = move |v: &f64| {
        if thousands {
            format!("{:.0}k", v / 1000.0)
        } else {
            format!("{v:.0}")
        }
    };
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("env steps")
            .x_labels(6)
            .x_label_formatter(&step_label)
            .label_style(("sans-serif", 12));
    } else {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw().map_err(|e| e.to_string())?;
    for (i, (label, pts)) in series.iter().enumerate() {
        let color = palette(i);
        let line: Vec<(f64, f64)> = pts
            .iter()
            .copied()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .collect();
        let drawn = chart
            .draw_series(LineSeries::new(line, color.stroke_width(2)))
            .map_err(|e| e.to_string())?;
        if text {
            drawn.label(*label).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
        }
    }
    if text && series.len() > 1 {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 12))
            .draw()
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// Draws the curves of `runs` (label, rows) into a PNG at `out`, `width_px × height_px`.
pub fn plot_runs(
    runs: &[(String, Vec<MetricsRow>)],
    out: &Path,
    width_px: u32,
    height_px: u32,
) -> Result<(), RlError> {
    let text = font_available();
    let fail = |m: String| RlError::Format {
        path: out.to_path_buf(),
        message: format!("cannot draw: {m}"),
    };
    // Drawn into an RGB buffer and encoded with the `png` crate (plotters' own encoder would
    // pull the `image` crate and its colour-management stack into the build).
    let mut rgb = vec![0u8; width_px as usize * height_px as usize * 3];
    draw_panels(runs, &mut rgb, (width_px, height_px), text).map_err(fail)?;
    write_png_rgb8(out, &rgb, width_px, height_px).map_err(|e| fail(e.to_string()))
}

/// The four panels of `plot_runs` into `rgb` (RGB24, `size` px).
fn draw_panels(
    runs: &[(String, Vec<MetricsRow>)],
    rgb: &mut [u8],
    size: (u32, u32),
    text: bool,
) -> Result<(), String> {
    let fail = |e: &dyn std::fmt::Display| e.to_string();
    let root = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let panels = root.split_evenly((2, 2));
    let pick = |f: fn(&MetricsRow) -> f64| -> Vec<Series<'_>> {
        runs.iter()
            .map(|(l, rows)| {
                (
                    l.as_str(),
                    rows.iter().map(|r| (r.env_steps as f64, f(r))).collect(),
                )
            })
            .collect()
    };
    draw_panel(
        &panels[0],
        "greedy success rate",
        &pick(|r| r.eval_success_rate),
        text,
    )?;
    draw_panel(
        &panels[1],
        "greedy return",
        &pick(|r| r.eval_return_mean),
        text,
    )?;
    draw_panel(
        &panels[2],
        "training return (recent episodes)",
        &pick(|r| r.train_return_mean),
        text,
    )?;
    draw_panel(&panels[3], "TD loss", &pick(|r| r.loss), text)?;
    root.present().map_err(|e| fail(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_two_runs_to_a_png() {
        let dir = tempfile::tempdir().expect("tmp");
        let rows = |k: f64| -> Vec<MetricsRow> {
            (1..=10)
                .map(|i| MetricsRow {
                    env_steps: i * 100,
                    eval_success_rate: (i as f64 / 10.0).powf(k),
                    loss: f64::NAN,
                    ..Default::default()
                })
                .collect()
        };
        let out = dir.path().join("curves.png");
        plot_runs(
            &[("a".into(), rows(1.0)), ("b".into(), rows(2.0))],
            &out,
            800,
            600,
        )
        .expect("plot");
        let bytes = std::fs::read(&out).expect("png");
        assert_eq!(&bytes[1..4], b"PNG");
    }
}
