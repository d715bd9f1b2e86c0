//! The policy's recorded attention (`sim-client record --attention`: each
//! `/picket/action` answer carries `ActResponse.attention`), read back and
//! drawn: [`plot`] draws one escort over a few successive ticks the way the
//! paper's Figure 11 does (the escort, its track, the attackers it sees,
//! lines to what it weighs, the modality weights, the temporal attention
//! over its window); [`shares`] and [`locate`] are what it and the Foxglove
//! scene ([`crate::scene`]) share.

use std::path::Path;

use charts::{err, font_available, FONT};
use domain::{AttendedEntity, EntityKind};
use plotters::prelude::*;
use proto::policy::v1 as pb;
use wire::convert;
use wire::log::Episode;

/// Names of the modalities, in `ModalityWeights` order.
const MODALITIES: [&str; 6] = domain::MODALITY_NAMES;

/// The modality weights as an array in [`MODALITIES`]' order.
pub fn modality_weights(a: &pb::EscortAttention) -> [f32; 6] {
    convert::attention_from_proto(a).modalities
}

/// The modality an entity set is pooled into: radar, optical, friendly,
/// threats follow ego in [`MODALITIES`], as [`EntityKind::ALL`] orders them.
fn modality_of(kind: EntityKind) -> usize {
    1 + kind as usize
}

/// Each reported entity with its share of the escort's whole attention:
/// its weight within its set times the set's modality weight.
pub fn shares(a: &pb::EscortAttention) -> Vec<(AttendedEntity, f32)> {
    let a = convert::attention_from_proto(a);
    a.entities
        .iter()
        .map(|e| (*e, e.weight * a.modalities[modality_of(e.kind)]))
        .collect()
}

/// Where an entity the escort `escort_id` weighed was in the observation
/// the weights are of (what the escort believed, not the truth); `None`
/// when the observation does not hold it.
pub fn locate(req: &pb::ActRequest, escort_id: u32, e: &AttendedEntity) -> Option<(f32, f32)> {
    let at = |p: &Option<pb::Vec2>| p.as_ref().map(|p| (p.x, p.y));
    let escort = req.escorts.iter().find(|x| x.escort_id == escort_id)?;
    match e.kind {
        EntityKind::Radar => at(&escort
            .radar_tracks
            .iter()
            .find(|t| t.track_id == e.id)?
            .position),
        EntityKind::Optical => at(&escort.optical_detections.get(e.id as usize)?.position),
        EntityKind::Friendly => at(&req
            .escorts
            .iter()
            .find(|x| x.escort_id == e.id)?
            .nav
            .as_ref()?
            .position),
        EntityKind::Threat => at(&req.attackers.iter().find(|a| a.track_id == e.id)?.position),
    }
}

/// A weight for people: three decimals, or two significant digits below 0.01.
fn weight(w: f32) -> String {
    if w >= 0.01 {
        format!("{w:.3}")
    } else {
        format!("{w:.1e}")
    }
}

/// The largest share of the escort's attention an entity has (lines and
/// discs are drawn relative to it).
fn top_share(a: &pb::EscortAttention) -> f32 {
    shares(a)
        .iter()
        .map(|(_, s)| *s)
        .fold(f32::MIN_POSITIVE, f32::max)
}

/// What the plot of `escort_id` at `ticks` shows, in words: per tick the
/// modality weights, the entity with the largest share and where the
/// temporal attention peaks; then the modality weights averaged over every
/// explained tick of the episode and every escort.
pub fn describe(ep: &Episode, escort_id: u32, ticks: &[u64]) -> String {
    let names = |m: [f32; 6]| {
        MODALITIES
            .iter()
            .zip(m)
            .map(|(n, w)| format!("{n} {}", weight(w)))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut out = String::new();
    for r in ep.actions.iter().filter(|r| ticks.contains(&r.tick)) {
        let Some(a) = r.attention.iter().find(|a| a.escort_id == escort_id) else {
            continue;
        };
        let top = shares(a)
            .into_iter()
            .max_by(|x, y| x.1.total_cmp(&y.1))
            .map_or("none".to_string(), |(e, s)| {
                format!(
                    "{} {} (weight {:.2}, share {})",
                    e.kind.name(),
                    e.id,
                    e.weight,
                    weight(s)
                )
            });
        let peak = a
            .temporal
            .iter()
            .enumerate()
            .max_by(|x, y| x.1.total_cmp(y.1))
            .map_or("none".to_string(), |(i, w)| {
                format!("{} ticks ago ({w:.2})", a.temporal.len() - 1 - i)
            });
        out += &format!(
            "tick {}: modalities {}; top entity {top}; temporal peak {peak}\n",
            r.tick,
            names(modality_weights(a))
        );
    }
    let (mut sum, mut n) = ([0f64; 6], 0usize);
    for a in ep.actions.iter().flat_map(|r| &r.attention) {
        for (s, w) in sum.iter_mut().zip(modality_weights(a)) {
            *s += f64::from(w);
        }
        n += 1;
    }
    if n > 0 {
        let mean = sum.map(|s| (s / n as f64) as f32);
        out += &format!(
            "mean over the episode's {n} escort-ticks with attention: {}\n",
            names(mean)
        );
    }
    out
}

/// The colour each set is drawn in (radar, optical, friendly, threat).
pub fn entity_rgb(kind: EntityKind) -> (u8, u8, u8) {
    match kind {
        EntityKind::Radar => (230, 160, 0),
        EntityKind::Optical => (0, 160, 200),
        EntityKind::Friendly => (40, 170, 80),
        EntityKind::Threat => (200, 0, 160),
    }
}

fn position(req: &pb::ActRequest, escort_id: u32) -> Option<(f32, f32)> {
    let e = req.escorts.iter().find(|e| e.escort_id == escort_id)?;
    let p = e.nav.as_ref()?.position.as_ref()?;
    Some((p.x, p.y))
}

/// The ticks of `ep` whose answer carries attention.
pub fn explained(ep: &Episode) -> Vec<u64> {
    ep.actions
        .iter()
        .filter(|r| !r.attention.is_empty())
        .map(|r| r.tick)
        .collect()
}

/// Draws `escort_id`'s attention at each of `ticks` (one panel each, side
/// by side) into `out`, `width` pixels wide. Every tick must carry the
/// attention (`record --attention`), or the error says which does not.
pub fn plot(
    ep: &Episode,
    escort_id: u32,
    ticks: &[u64],
    out: &Path,
    width: u32,
) -> anyhow::Result<()> {
    anyhow::ensure!(!ticks.is_empty(), "no tick to plot");
    let text = font_available();
    let mut panels = Vec::new();
    for &t in ticks {
        let resp = ep
            .actions
            .iter()
            .find(|r| r.tick == t)
            .ok_or_else(|| anyhow::anyhow!("the episode has no tick {t}"))?;
        let req = ep
            .observations
            .iter()
            .find(|r| r.tick == t)
            .ok_or_else(|| anyhow::anyhow!("the episode has no observation at tick {t}"))?;
        let a = resp
            .attention
            .iter()
            .find(|a| a.escort_id == escort_id)
            .ok_or_else(|| {
                let ticks = explained(ep);
                let which = match (ticks.first(), ticks.last()) {
                    (Some(a), Some(b)) => format!("this episode explains ticks {a} to {b}"),
                    _ => "this episode explains no tick: record it with `sim-client record \
                          --controller policy --attention`"
                        .to_string(),
                };
                anyhow::anyhow!("tick {t} carries no attention for escort {escort_id} ({which})")
            })?;
        let me = position(req, escort_id)
            .ok_or_else(|| anyhow::anyhow!("tick {t} has no escort {escort_id}"))?;
        panels.push((t, req, a, me));
    }
    // One extent for every panel: the escort, what it weighs, the attackers
    // it sees, padded, square, in km around the last tick's escort.
    let centre = panels.last().expect("one panel at least").3;
    let mut half = 0.4f32;
    for (_, req, a, me) in &panels {
        let mut reach = |p: (f32, f32)| {
            half = half
                .max((p.0 - centre.0).abs() / 1000.0)
                .max((p.1 - centre.1).abs() / 1000.0);
        };
        reach(*me);
        for (e, _) in shares(a) {
            if let Some(p) = locate(req, escort_id, &e) {
                reach(p);
            }
        }
    }
    let half = (half * 1.15) as f64;
    let (cx, cy) = (centre.0 as f64 / 1000.0, centre.1 as f64 / 1000.0);
    let km = |p: (f32, f32)| (p.0 as f64 / 1000.0, p.1 as f64 / 1000.0);

    let panel_w = width / panels.len() as u32;
    let height = panel_w + panel_w / 2 + if text { 40 } else { 0 };
    let root = BitMapBackend::new(out, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = if text {
        root.titled(
            &format!(
                "escort {escort_id}'s attention, {} vs {}, ticks {}",
                ep.start.controller,
                ep.start.opponent,
                ticks
                    .iter()
                    .map(|t| t.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            (FONT, 20),
        )
        .map_err(err)?
    } else {
        root
    };
    let columns = root.split_evenly((1, panels.len()));
    let blue = RGBColor(30, 80, 220);
    let red = RGBColor(220, 30, 30);
    for (column, (t, req, a, me)) in columns.iter().zip(&panels) {
        let (map, below) = column.split_vertically(panel_w);
        let (bars, window) = below.split_vertically((panel_w / 4) as i32);
        let mut chart = ChartBuilder::on(&map);
        chart.margin(10);
        if text {
            chart
                .caption(
                    format!(
                        "t = {:.1} s (tick {t}), top entity share {}",
                        req.sim_time,
                        weight(top_share(a))
                    ),
                    (FONT, 15),
                )
                .x_label_area_size(25)
                .y_label_area_size(35);
        }
        let mut chart = chart
            .build_cartesian_2d((cx - half)..(cx + half), (cy - half)..(cy + half))
            .map_err(err)?;
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(RGBColor(246, 246, 246))
            .bold_line_style(RGBColor(220, 220, 220));
        if text {
            mesh.x_desc("east, km")
                .y_desc("north, km")
                .label_style((FONT, 11));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(err)?;
        // The escort's own track so far (blue dashed), as it observed itself.
        let track: Vec<(f64, f64)> = ep
            .observations
            .iter()
            .filter(|r| r.tick <= *t)
            .filter_map(|r| position(r, escort_id))
            .map(km)
            .collect();
        chart
            .draw_series(DashedLineSeries::new(
                track,
                5,
                4,
                blue.mix(0.7).stroke_width(2),
            ))
            .map_err(err)?;
        // What it sees: the fused attackers (red) and the other escorts.
        for k in &req.attackers {
            if let Some(p) = &k.position {
                chart
                    .draw_series(std::iter::once(Circle::new(
                        km((p.x, p.y)),
                        6,
                        red.filled(),
                    )))
                    .map_err(err)?;
            }
        }
        for e in req.escorts.iter().filter(|e| e.escort_id != escort_id) {
            if let Some(p) = position(req, e.escort_id) {
                chart
                    .draw_series(std::iter::once(Circle::new(
                        km(p),
                        4,
                        blue.mix(0.4).filled(),
                    )))
                    .map_err(err)?;
            }
        }
        if let Some(h) = req.hvu.as_ref().and_then(|h| h.position.as_ref()) {
            let (x, y) = km((h.x, h.y));
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [
                        (x - half / 60.0, y - half / 60.0),
                        (x + half / 60.0, y + half / 60.0),
                    ],
                    RGBColor(20, 20, 90).filled(),
                )))
                .map_err(err)?;
        }
        // Lines to what it weighs, width and opacity by share, and a disc
        // at each entity sized by it.
        let all = shares(a);
        let top = top_share(a);
        for (e, share) in &all {
            let Some(p) = locate(req, escort_id, e) else {
                continue;
            };
            let rel = (share / top) as f64;
            let (r, g, b) = entity_rgb(e.kind);
            let c = RGBColor(r, g, b);
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![km(*me), km(p)],
                    c.mix(0.25 + 0.75 * rel)
                        .stroke_width(1 + (6.0 * rel).round() as u32),
                )))
                .map_err(err)?;
            chart
                .draw_series(std::iter::once(Circle::new(
                    km(p),
                    (4.0 + 14.0 * rel).round() as i32,
                    c.mix(0.15 + 0.35 * rel).filled(),
                )))
                .map_err(err)?;
        }
        chart
            .draw_series(std::iter::once(Circle::new(km(*me), 7, blue.filled())))
            .map_err(err)?;

        // The modality weights, one bar each.
        let m = modality_weights(a);
        let mut mb = ChartBuilder::on(&bars);
        mb.margin(8);
        if text {
            mb.x_label_area_size(20).y_label_area_size(35);
        }
        let mut mb = mb
            .build_cartesian_2d(-0.5f64..MODALITIES.len() as f64 - 0.5, 0f32..1f32)
            .map_err(err)?;
        let mut mesh = mb.configure_mesh();
        mesh.disable_x_mesh().y_labels(3).x_labels(MODALITIES.len());
        if text {
            mesh.x_label_formatter(&|v| {
                let i = v.round();
                if (v - i).abs() < 1e-6 && i >= 0.0 {
                    MODALITIES
                        .get(i as usize)
                        .copied()
                        .unwrap_or("")
                        .to_string()
                } else {
                    String::new()
                }
            })
            .label_style((FONT, 11));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(err)?;
        mb.draw_series(m.iter().enumerate().map(|(i, w)| {
            let x = i as f64;
            Rectangle::new([(x - 0.35, 0.0), (x + 0.35, *w)], blue.mix(0.7).filled())
        }))
        .map_err(err)?;

        // The temporal attention over the window, oldest tick left.
        let w = &a.temporal;
        let mut tb = ChartBuilder::on(&window);
        tb.margin(8);
        if text {
            tb.x_label_area_size(30).y_label_area_size(35);
        }
        let n = w.len().max(1);
        let peak = w.iter().copied().fold(0.05f32, f32::max);
        let mut tb = tb
            .build_cartesian_2d(-(n as f64) + 0.5..0.5, 0f32..peak * 1.1)
            .map_err(err)?;
        let mut mesh = tb.configure_mesh();
        mesh.disable_x_mesh().y_labels(3);
        if text {
            mesh.x_desc("temporal attention: ticks ago (0 = now)")
                .x_label_formatter(&|v| format!("{}", (-v).round() as i64))
                .label_style((FONT, 11));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(err)?;
        tb.draw_series(w.iter().enumerate().map(|(i, v)| {
            let x = i as f64 - (w.len() as f64 - 1.0);
            Rectangle::new([(x - 0.4, 0.0), (x + 0.4, *v)], red.mix(0.6).filled())
        }))
        .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}
