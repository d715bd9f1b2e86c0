//! Charts Picket draws as PNG with plotters, in one style: [`curves`]
//! (learning curves, e.g. win rate against environment steps like the
//! paper's Figure 9: `trainer` draws them) and [`latency`] (a latency
//! percentile distribution against the deadline: `sim-client load`).
//! Episode plots (the paper's Figure 10) are `sim-client plot`'s own and
//! use this crate's [`FONT`] and [`font_available`].
//!
//! Text needs a TrueType font: the first of a few common system fonts (or
//! `$PICKET_FONT`) is loaded at run time; without one the charts are drawn
//! without text rather than not at all.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

/// The font family chart text is drawn in (registered by [`font_available`]).
pub const FONT: &str = "sans-serif";

/// Loads a font for plot text once; false if none could be found.
pub fn font_available() -> bool {
    static LOADED: OnceLock<bool> = OnceLock::new();
    *LOADED.get_or_init(|| {
        let mut candidates: Vec<std::path::PathBuf> = Vec::new();
        if let Some(p) = std::env::var_os("PICKET_FONT") {
            candidates.push(p.into());
        }
        for p in [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
            "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
            "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
            "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
            "/Library/Fonts/Arial.ttf",
            "/System/Library/Fonts/Supplemental/Arial.ttf",
        ] {
            candidates.push(p.into());
        }
        for p in candidates {
            if let Ok(bytes) = std::fs::read(&p) {
                // plotters keeps fonts for the life of the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(FONT, FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        tracing::warn!("no TrueType font found (set PICKET_FONT): plots are drawn without text");
        false
    })
}

/// A plotters error as an `anyhow` error.
pub fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("plot: {e}")
}

/// One latency distribution to plot.
pub struct LatencySeries<'a> {
    /// Legend label.
    pub label: String,
    /// Microseconds.
    pub hist: &'a hdrhistogram::Histogram<u64>,
}

/// A latency percentile plot (x: percentile on a log scale of 1/(1-q), y:
/// milliseconds) of `series`, with the deadline drawn, to a PNG at `out`.
pub fn latency(
    series: &[LatencySeries<'_>],
    deadline_ms: f64,
    title: &str,
    out: &Path,
) -> anyhow::Result<()> {
    let text = font_available();
    let root = BitMapBackend::new(out, (1100, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    const NINES: f64 = 4.0; // up to 99.99%
    let max_ms = series
        .iter()
        .map(|s| s.hist.max() as f64 / 1000.0)
        .fold(0.0, f64::max);
    let show_deadline = max_ms >= 0.25 * deadline_ms;
    let y_top = if show_deadline {
        (max_ms.max(deadline_ms) * 1.1).max(1e-3)
    } else {
        (max_ms * 1.15).max(1e-3)
    };
    let mut b = ChartBuilder::on(&root);
    b.margin(20)
        .x_label_area_size(if text { 45 } else { 0 })
        .y_label_area_size(if text { 70 } else { 0 });
    if text {
        let t = if show_deadline {
            title.to_string()
        } else {
            format!("{title} (deadline {deadline_ms:.0} ms is off the scale)")
        };
        b.caption(t, (FONT, 20));
    }
    let mut chart = b.build_cartesian_2d(0.0..NINES, 0.0..y_top).map_err(err)?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("percentile")
            .y_desc("latency, ms")
            .label_style((FONT, 14))
            .x_labels(NINES as usize + 1)
            .x_label_formatter(&|v| {
                // v nines: 0 -> 0%, 1 -> 90%, 2 -> 99%, 3 -> 99.9%, ...
                let nines = v.round() as usize;
                match nines {
                    0 => "0%".to_string(),
                    1 => "90%".to_string(),
                    n => format!("99.{}%", "9".repeat(n - 2)).replace(".%", "%"),
                }
            });
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(err)?;
    let colors = [
        RGBColor(250, 170, 60),
        RGBColor(30, 80, 220),
        RGBColor(0, 150, 70),
        RGBColor(150, 0, 150),
    ];
    for (i, s) in series.iter().enumerate() {
        if s.hist.is_empty() {
            continue;
        }
        let c = colors[i % colors.len()];
        let pts: Vec<(f64, f64)> = (0..=400)
            .map(|k| {
                let v = NINES * k as f64 / 400.0;
                let q = 1.0 - 10f64.powf(-v);
                (v, s.hist.value_at_quantile(q) as f64 / 1000.0)
            })
            .collect();
        let series = chart
            // The first series is drawn wider, so that an identical later one
            // (corrected = measured when nothing stalled) leaves it visible.
            .draw_series(LineSeries::new(
                pts,
                c.stroke_width(if i == 0 { 5 } else { 2 }),
            ))
            .map_err(err)?;
        if text {
            series.label(s.label.clone()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
            });
        }
    }
    if show_deadline {
        let red = RGBColor(220, 30, 30);
        let series = chart
            .draw_series(DashedLineSeries::new(
                vec![(0.0, deadline_ms), (NINES, deadline_ms)],
                8,
                6,
                red.stroke_width(2),
            ))
            .map_err(err)?;
        if text {
            series
                .label(format!("deadline {deadline_ms:.0} ms"))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], red.stroke_width(2))
                });
        }
    }
    if text {
        draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// One named line of a [`curves`] chart.
pub struct Curve {
    /// Legend label.
    pub label: String,
    /// Points `(x, y)`, in x order.
    pub points: Vec<(f64, f64)>,
    /// Dashed (a reference level) rather than solid.
    pub dashed: bool,
}

/// A line chart of several curves over a shared x axis (learning curves:
/// win rate against environment steps, like the paper's Figure 9).
pub fn curves(
    curves: &[Curve],
    title: &str,
    x_desc: &str,
    y_desc: &str,
    y_range: std::ops::Range<f64>,
    out: &Path,
) -> anyhow::Result<()> {
    let text = font_available();
    let root = BitMapBackend::new(out, (1100, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let x_max = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let mut b = ChartBuilder::on(&root);
    b.margin(20)
        .x_label_area_size(if text { 45 } else { 0 })
        .y_label_area_size(if text { 70 } else { 0 });
    if text {
        b.caption(title, (FONT, 20));
    }
    let mut chart = b.build_cartesian_2d(0.0..x_max, y_range).map_err(err)?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc(x_desc).y_desc(y_desc).label_style((FONT, 14));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(err)?;
    for (i, c) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let style = color.stroke_width(if c.dashed { 1 } else { 2 });
        let series = if c.dashed {
            chart
                .draw_series(DashedLineSeries::new(c.points.clone(), 8, 6, style))
                .map_err(err)?
        } else {
            chart
                .draw_series(LineSeries::new(c.points.clone(), style))
                .map_err(err)?
        };
        if text {
            series
                .label(c.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
        }
    }
    if text {
        draw_legend(&mut chart, SeriesLabelPosition::LowerRight)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// The series legend of a line chart, in the plots' common style.
fn draw_legend<'a>(
    chart: &mut ChartContext<
        'a,
        BitMapBackend<'a>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    position: SeriesLabelPosition,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .position(position)
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .draw()
        .map_err(err)
}
