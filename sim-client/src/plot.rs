//! `sim-client plot`: [`trajectories`], one recorded episode the way the
//! paper's Figure 10 shows one (chart, HVU route and track, escort and
//! attacker tracks, sensor footprints at one moment, interceptions), as a
//! PNG drawn with plotters in the `charts` style (latency and learning
//! curves are `charts`' own).

use std::path::Path;

use charts::{err, font_available, FONT};

use plotters::coord::Shift;
use plotters::prelude::*;

use proto::sim::v1 as rec;
use wire::log::Episode;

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

    // Where the attackers could spawn.
    for (k, ring) in crate::scene::spawn_area(s).into_iter().enumerate() {
        let mut pts: Vec<(f64, f64)> = ring
            .iter()
            .map(|p| (p[0] as f64 / 1000.0, p[1] as f64 / 1000.0))
            .collect();
        pts.push(pts[0]);
        let spawn = RGBColor(200, 60, 60);
        let series = chart
            .draw_series(DashedLineSeries::new(pts, 4, 4, spawn.stroke_width(1)))
            .map_err(err)?;
        if k == 0 && text {
            series.label("attackers' spawn area").legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], spawn.stroke_width(1))
            });
        }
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
