//! Plots a person would rather look at than read (plotters, PNG):
//! [`trajectories`], one recorded episode the way the paper's Figure 10 shows
//! one (chart, HVU route and track, escort and attacker tracks, sensor
//! footprints at one moment, interceptions), and [`latency`], a latency
//! percentile distribution against the deadline.
//!
//! Text needs a TrueType font: the first of a few common system fonts (or
//! `$PICKET_FONT`) is loaded at run time; without one the plots are drawn
//! without text rather than not at all.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::pb::sim as rec;
use crate::replay::Episode;

const FONT: &str = "sans-serif";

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

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("plot: {e}")
}

fn km(p: &Option<rec::Point>) -> (f64, f64) {
    p.as_ref()
        .map_or((0.0, 0.0), |p| (p.x as f64 / 1000.0, p.y as f64 / 1000.0))
}

fn circle_km(c: (f64, f64), r_km: f64, n: usize) -> Vec<(f64, f64)> {
    (0..=n)
        .map(|i| {
            let a = i as f64 * std::f64::consts::TAU / n as f64;
            (c.0 + r_km * a.cos(), c.1 + r_km * a.sin())
        })
        .collect()
}

fn outcome_text(end: Option<&rec::EpisodeEnd>) -> &'static str {
    match end.and_then(|e| rec::Outcome::try_from(e.outcome).ok()) {
        Some(rec::Outcome::Success) => "HVU got through",
        Some(rec::Outcome::HvuDestroyed) => "HVU destroyed",
        Some(rec::Outcome::Timeout) => "timed out",
        Some(rec::Outcome::Truncated) => "cut short",
        _ => "incomplete",
    }
}

/// One interception: where and when an attacker was neutralized.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interception {
    /// Attacker index.
    pub attacker: usize,
    /// Tick of the neutralization.
    pub tick: u64,
    /// Position, km.
    pub at: (f64, f64),
    /// Whether it was double-teamed just before.
    pub double_team: bool,
}

/// The neutralizations in an episode's ground truth.
pub fn interceptions(ep: &Episode) -> Vec<Interception> {
    let mut out = Vec::new();
    for w in ep.truth.windows(2) {
        for (j, (a, b)) in w[0].attackers.iter().zip(&w[1].attackers).enumerate() {
            if a.alive && !b.alive {
                out.push(Interception {
                    attacker: j,
                    tick: w[1].tick,
                    at: km(&b.boat.as_ref().and_then(|x| x.position)),
                    double_team: a.double_teamed,
                });
            }
        }
    }
    out
}

/// Draws episode `ep` to a PNG at `out`, `size` pixels square.
pub fn trajectories(ep: &Episode, out: &Path, size: u32) -> anyhow::Result<()> {
    anyhow::ensure!(
        !ep.truth.is_empty(),
        "the episode has no ground truth to plot"
    );
    let text = font_available();
    let s = &ep.start;
    let pos = |b: &Option<rec::BoatTruth>| km(&b.as_ref().and_then(|b| b.position));

    // Extent: everything that moved, plus the route; square, padded.
    let mut xs: Vec<(f64, f64)> = s.hvu_path.iter().map(|p| km(&Some(*p))).collect();
    for t in &ep.truth {
        xs.push(pos(&t.hvu));
        xs.extend(t.escorts.iter().map(|b| pos(&Some(*b))));
        xs.extend(t.attackers.iter().map(|a| pos(&a.boat)));
    }
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in &xs {
        x0 = x0.min(*x);
        x1 = x1.max(*x);
        y0 = y0.min(*y);
        y1 = y1.max(*y);
    }
    let pad = 0.08 * (x1 - x0).max(y1 - y0) + 0.3;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let half = (x1 - x0).max(y1 - y0) / 2.0 + pad;

    let image =
        BitMapBackend::new(out, (size, size + if text { 30 } else { 0 })).into_drawing_area();
    image.fill(&WHITE).map_err(err)?;
    let (root, footer) = image.split_vertically(size);
    let (label_x, label_y) = if text { (45, 55) } else { (0, 0) };
    // Square data range in a plotting area made square by the label areas.
    let mut builder = ChartBuilder::on(&root);
    builder
        .margin(15)
        .margin_right(15 + label_y - label_x)
        .x_label_area_size(label_x)
        .y_label_area_size(label_y);
    if text {
        let title = format!(
            "{}  {} vs {}: {}, HVU damage {:.0}, {} of {} attackers neutralized",
            s.scenario,
            s.controller,
            s.opponent,
            outcome_text(ep.end.as_ref()),
            ep.end.as_ref().map_or(0.0, |e| e.damage),
            ep.end.as_ref().map_or(0, |e| e.neutralized),
            s.num_attackers,
        );
        builder.caption(title, (FONT, 20));
    }
    let mut chart = builder
        .build_cartesian_2d((cx - half)..(cx + half), (cy - half)..(cy + half))
        .map_err(err)?;
    let mut mesh = chart.configure_mesh();
    mesh.light_line_style(RGBColor(246, 246, 246))
        .bold_line_style(RGBColor(215, 215, 215));
    if text {
        mesh.x_desc("east, km")
            .y_desc("north, km")
            .label_style((FONT, 14));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(err)?;

    let land = RGBColor(196, 172, 128);
    let land_edge = RGBColor(120, 100, 70);
    let blue = RGBColor(30, 80, 220);
    let escort_colors = [
        RGBColor(0, 140, 60),
        RGBColor(60, 180, 75),
        RGBColor(0, 110, 110),
        RGBColor(110, 170, 0),
        RGBColor(0, 170, 140),
        RGBColor(40, 100, 40),
    ];
    let attacker_colors = [
        RGBColor(220, 30, 30),
        RGBColor(170, 0, 90),
        RGBColor(230, 100, 40),
        RGBColor(140, 20, 20),
        RGBColor(240, 60, 120),
    ];

    // Obstacles.
    let mut first = true;
    for o in &s.obstacles {
        let pts: Vec<(f64, f64)> = if o.polygon.is_empty() {
            circle_km(km(&o.center), o.radius_m as f64 / 1000.0, 32)
        } else {
            o.polygon.iter().map(|p| km(&Some(*p))).collect()
        };
        let series = chart
            .draw_series(std::iter::once(Polygon::new(pts.clone(), land.filled())))
            .map_err(err)?;
        if first && text {
            series
                .label("obstacles")
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 18, y + 5)], land.filled()));
        }
        first = false;
        let mut closed = pts;
        closed.push(closed[0]);
        chart
            .draw_series(std::iter::once(PathElement::new(
                closed,
                land_edge.stroke_width(1),
            )))
            .map_err(err)?;
    }

    // Sensor footprints at one moment: the first interception, else mid-episode.
    let cuts = interceptions(ep);
    let snap_tick = cuts
        .first()
        .map_or(ep.truth[ep.truth.len() / 2].tick, |c| c.tick);
    let snap = ep
        .truth
        .iter()
        .find(|t| t.tick == snap_tick)
        .unwrap_or(&ep.truth[0]);
    let sensors = s.sensors.unwrap_or_default();
    let fov = (sensors.optical_fov_deg as f64).to_radians();
    for (i, b) in snap.escorts.iter().enumerate() {
        let c = escort_colors[i % escort_colors.len()];
        let p = pos(&Some(*b));
        let r = sensors.optical_range_m as f64 / 1000.0;
        let mut wedge = vec![p];
        for k in 0..=24 {
            let a = b.heading as f64 - fov / 2.0 + fov * k as f64 / 24.0;
            wedge.push((p.0 + r * a.cos(), p.1 + r * a.sin()));
        }
        let series = chart
            .draw_series(std::iter::once(Polygon::new(wedge, c.mix(0.15).filled())))
            .map_err(err)?;
        if i == 0 && text {
            series
                .label(format!(
                    "optical FOV ({:.0} m, {:.0} deg) at t={:.0}s",
                    sensors.optical_range_m, sensors.optical_fov_deg, snap.sim_time
                ))
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 18, y + 5)], c.mix(0.3).filled())
                });
        }
        let ring = circle_km(p, sensors.radar_range_m as f64 / 1000.0, 120);
        let series = chart
            .draw_series(DashedLineSeries::new(
                ring,
                4,
                6,
                c.mix(0.35).stroke_width(1),
            ))
            .map_err(err)?;
        if i == 0 && text {
            series
                .label(format!(
                    "radar range ({:.1} km)",
                    sensors.radar_range_m / 1000.0
                ))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.mix(0.5)));
        }
    }
    let hvu_snap = pos(&snap.hvu);
    let weapon = circle_km(hvu_snap, s.weapon_range_m as f64 / 1000.0, 90);
    let red_ring = RGBColor(220, 30, 30);
    let series = chart
        .draw_series(DashedLineSeries::new(
            weapon,
            5,
            4,
            red_ring.mix(0.7).stroke_width(2),
        ))
        .map_err(err)?;
    if text {
        series
            .label(format!(
                "attackers' weapon range ({:.0} m)",
                s.weapon_range_m
            ))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], red_ring.stroke_width(2))
            });
    }

    // HVU route and track.
    let route: Vec<(f64, f64)> = s.hvu_path.iter().map(|p| km(&Some(*p))).collect();
    let series = chart
        .draw_series(DashedLineSeries::new(
            route,
            8,
            6,
            RGBColor(120, 120, 120).stroke_width(2),
        ))
        .map_err(err)?;
    if text {
        series
            .label("HVU planned route")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], RGBColor(120, 120, 120)));
    }
    let hvu_track: Vec<(f64, f64)> = ep.truth.iter().map(|t| pos(&t.hvu)).collect();
    let series = chart
        .draw_series(LineSeries::new(hvu_track.clone(), blue.stroke_width(4)))
        .map_err(err)?;
    if text {
        series.label("HVU track").legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 18, y)], blue.stroke_width(4))
        });
    }

    // Escort tracks.
    let n_esc = ep.truth[0].escorts.len();
    for i in 0..n_esc {
        let c = escort_colors[i % escort_colors.len()];
        let track: Vec<(f64, f64)> = ep
            .truth
            .iter()
            .filter_map(|t| t.escorts.get(i).map(|b| pos(&Some(*b))))
            .collect();
        let series = chart
            .draw_series(LineSeries::new(track.clone(), c.stroke_width(2)))
            .map_err(err)?;
        if text {
            series.label(format!("escort {i}")).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
            });
        }
        if let (Some(a), Some(b)) = (track.first(), track.last()) {
            chart
                .draw_series([Circle::new(*a, 5, c.stroke_width(2))])
                .map_err(err)?;
            chart
                .draw_series([TriangleMarker::new(*b, 7, c.filled())])
                .map_err(err)?;
        }
    }

    // Attacker tracks (while alive), double-team stretches, neutralizations.
    let n_att = ep.truth[0].attackers.len();
    for j in 0..n_att {
        let c = attacker_colors[j % attacker_colors.len()];
        let mut track = Vec::new();
        let mut dt_pts = Vec::new();
        for t in &ep.truth {
            if let Some(a) = t.attackers.get(j) {
                let p = pos(&a.boat);
                track.push(p);
                if a.double_teamed && a.alive {
                    dt_pts.push(p);
                }
                if !a.alive {
                    break;
                }
            }
        }
        let series = chart
            .draw_series(LineSeries::new(track.clone(), c.stroke_width(2)))
            .map_err(err)?;
        if text {
            series.label(format!("attacker {j}")).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
            });
        }
        let orange = RGBColor(255, 150, 0);
        let series = chart
            .draw_series(dt_pts.iter().map(|p| Circle::new(*p, 3, orange.filled())))
            .map_err(err)?;
        if j == 0 && text {
            series
                .label("double-teamed")
                .legend(move |(x, y)| Circle::new((x + 9, y), 4, orange.filled()));
        }
        if let Some(a) = track.first() {
            chart
                .draw_series([Circle::new(*a, 5, c.stroke_width(2))])
                .map_err(err)?;
        }
        let alive_at_end = ep
            .truth
            .last()
            .and_then(|t| t.attackers.get(j))
            .is_some_and(|a| a.alive);
        if alive_at_end {
            if let Some(b) = track.last() {
                chart
                    .draw_series([TriangleMarker::new(*b, 7, c.filled())])
                    .map_err(err)?;
            }
        }
    }
    let series = chart
        .draw_series(
            cuts.iter()
                .map(|c| Cross::new(c.at, 9, BLACK.stroke_width(3))),
        )
        .map_err(err)?;
    if text && !cuts.is_empty() {
        series
            .label("interception (neutralized)")
            .legend(|(x, y)| Cross::new((x + 9, y), 6, BLACK.stroke_width(2)));
        for c in &cuts {
            let label = format!(
                "t={:.0}s{}",
                c.tick as f64 * s.dt_s as f64,
                if c.double_team { " DT" } else { "" }
            );
            chart
                .draw_series([Text::new(
                    label,
                    (c.at.0 + half * 0.015, c.at.1 + half * 0.015),
                    (FONT, 14),
                )])
                .map_err(err)?;
        }
    }
    // Start and end of the HVU's run on top.
    if let (Some(a), Some(b)) = (hvu_track.first(), hvu_track.last()) {
        chart
            .draw_series([Circle::new(*a, 7, blue.filled())])
            .map_err(err)?;
        chart
            .draw_series([Rectangle::new(
                [
                    (b.0 - half * 0.012, b.1 - half * 0.012),
                    (b.0 + half * 0.012, b.1 + half * 0.012),
                ],
                blue.filled(),
            )])
            .map_err(err)?;
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font((FONT, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .draw()
            .map_err(err)?;
        draw_footer(&footer, ep)?;
    }
    image.present().map_err(err)?;
    Ok(())
}

fn draw_footer(area: &DrawingArea<BitMapBackend<'_>, Shift>, ep: &Episode) -> anyhow::Result<()> {
    let s = &ep.start;
    let note = format!(
        "episode {} (seed {:#x}), {} ticks at {:.0} Hz; circles: starts, triangles: ends; \
         HVU start dot, end square",
        s.episode_id,
        s.seed,
        ep.steps.len(),
        1.0 / s.dt_s.max(1e-3),
    );
    area.draw(&Text::new(note, (20, 6), (FONT, 13)))
        .map_err(err)?;
    Ok(())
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
