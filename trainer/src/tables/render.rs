//! The tables as written: `tables.md` (Tables 2-6 beside the paper's
//! numbers, and every cell), `tables.json` (everything collected) and
//! `learning_curves.png`, from what [`super::collect`] reads.

use std::path::{Path, PathBuf};

use super::results::{evaluations, write_json};
use super::{cell_order, collect, CellResult, Class, Collected, Escort, Variant};

/// The paper's numbers the tables stand beside (Tables 2-6).
mod paper {
    /// Table 2: (algorithm, win % rule-based, win % learning, HVU damage rule, learning).
    pub const TABLE2: [(&str, f64, f64, f64, f64); 4] = [
        ("QMIX", 65.4, 38.2, 125.8, 210.5),
        ("MADDPG", 81.0, 59.5, 90.1, 148.3),
        ("GNN-AC (Ablation)", 85.5, 67.5, 68.2, 110.6),
        ("Adv-TransAC (Ours)", 92.5, 78.5, 48.5, 75.4),
    ];
    /// Table 3: (algorithm, parameters M, inference ms per step).
    pub const TABLE3: [(&str, f64, f64); 4] = [
        ("QMIX", 1.2, 3.5),
        ("MADDPG", 2.5, 6.8),
        ("GNN-AC (Ablation)", 4.1, 11.2),
        ("Adv-TransAC (Ours)", 5.7, 18.6),
    ];
    /// Table 4 (learning opponents, 4v3): (variant, win %, HVU damage).
    pub const TABLE4: [(&str, f64, f64); 7] = [
        ("Adv-TransAC (Full model)", 78.5, 74.4),
        ("w/o Transformer", 67.0, 112.4),
        ("w/o GAT", 71.3, 98.6),
        ("w/o Multi-modal Attention", 74.8, 88.9),
        ("w/o Adversarial Curriculum", 70.2, 105.7),
        ("w/o Opponent Encoder", 72.5, 95.2),
        ("w/o Parameter Sharing", 63.1, 130.5),
    ];
    /// Table 5: (algorithm, 4v3 %, 4v3 noise %, 4v4 %).
    pub const TABLE5: [(&str, f64, f64, f64); 3] = [
        ("MADDPG", 59.5, 35.2, 28.1),
        ("GNN-AC (Ablation)", 67.5, 48.9, 41.5),
        ("Adv-TransAC (Ours)", 78.5, 65.3, 59.8),
    ];
    /// Table 6: (scale, MADDPG %, Adv-TransAC %).
    pub const TABLE6: [(&str, f64, f64); 3] = [
        ("2v2", 91.2, 96.8),
        ("4v3", 59.5, 78.5),
        ("6v5", 35.1, 68.5),
    ];
}

/// A win rate with its interval, in percent, or `—` when not run.
fn win(cell: Option<&CellResult>) -> String {
    cell.map(|c| {
        let w = &c.metrics.win_rate;
        format!(
            "{:.1} [{:.1}, {:.1}]",
            100.0 * w.value,
            100.0 * w.lo,
            100.0 * w.hi
        )
    })
    .unwrap_or_else(|| "—".into())
}

fn damage(cell: Option<&CellResult>) -> String {
    cell.map(|c| format!("{:.1}", c.metrics.avg_hvu_damage.value))
        .unwrap_or_else(|| "—".into())
}

/// The difference of two win rates in points with a 95% interval (normal
/// approximation of the difference of two independent proportions).
fn difference(a: &CellResult, b: &CellResult) -> String {
    let (p, q) = (a.metrics.win_rate.value, b.metrics.win_rate.value);
    let (n, m) = (a.metrics.episodes as f64, b.metrics.episodes as f64);
    let se = (p * (1.0 - p) / n + q * (1.0 - q) / m).sqrt();
    let d = p - q;
    format!(
        "{:+.1} [{:+.1}, {:+.1}]",
        100.0 * d,
        100.0 * (d - 1.96 * se),
        100.0 * (d + 1.96 * se)
    )
}

/// One row per variant of its win rates against the learned attackers in
/// `scenarios`, and with `changes` each later scenario's change from the
/// first with its interval.
fn by_scenario<'a>(
    variants: &[Variant],
    cell: &dyn Fn(&str, &str, Class) -> Option<&'a CellResult>,
    scenarios: &[&str],
    changes: bool,
) -> Vec<String> {
    variants
        .iter()
        .map(|v| {
            let cells: Vec<Option<&CellResult>> = scenarios
                .iter()
                .map(|s| cell(&v.name, s, Class::Learned))
                .collect();
            let mut row = format!("| {} |", v.label);
            for c in &cells {
                row.push_str(&format!(" {} |", win(*c)));
            }
            if changes {
                for c in &cells[1..] {
                    let change = match (c, cells[0]) {
                        (Some(a), Some(b)) => difference(a, b),
                        _ => "—".into(),
                    };
                    row.push_str(&format!(" {change} |"));
                }
            }
            row
        })
        .collect()
}

/// Writes `tables.md`, `tables.json` and `learning_curves.png` from what
/// `out` holds; returns the Markdown's path.
pub fn write_tables(out: &Path, variants: &[Variant]) -> anyhow::Result<PathBuf> {
    let c = collect(out, variants)?;
    let cell = |v: &str, scenario: &str, class: Class| {
        c.cells
            .get(v)
            .and_then(|s| s.get(scenario))
            .and_then(|k| k.get(class.name()))
    };
    let mut md = String::new();
    let mut line = |s: String| {
        md.push_str(&s);
        md.push('\n');
    };
    line("# Tables 2-6, reproduced (`trainer tables`)".into());
    line(String::new());
    line(
        "Escorts' win % [95% interval] over fixed-seed episodes (seed and episodes in each \
         cell's JSON), the final checkpoint of each variant's run. `—`: not run yet. \
         The baselines MAPPO, MADDPG, GNN-AC and QMIX are learners of this trainer (presets \
         `mappo`, `maddpg`, `gnn-ac`, `qmix`) under the full model's compute; the paper's \
         numbers are listed beside ours."
            .into(),
    );
    line(String::new());
    let budgets: Vec<String> = c
        .training
        .iter()
        .map(|(v, t)| {
            format!(
                "| {v} | {} | {} | {} | {:.0} | {} | {} | {} |",
                t.budget.preset,
                t.updates,
                t.env_steps,
                t.wall_s,
                t.version,
                &t.weights_sha256[..t.weights_sha256.len().min(12)],
                t.live_parameters
            )
        })
        .collect();
    line("## Training (the `cpu` budget for the full model and its ablations; the baselines under the same env steps and seconds)".into());
    line(String::new());
    line("| variant | preset | updates | env-steps | train s | checkpoint | weights sha256 | parameters read |".into());
    line("|---|---|---|---|---|---|---|---|".into());
    budgets.into_iter().for_each(&mut line);
    line(String::new());
    let train_s: f64 = c.training.values().map(|t| t.wall_s).sum();
    let cells: Vec<&CellResult> = c
        .cells
        .values()
        .flat_map(|s| s.values().flat_map(|k| k.values()))
        .collect();
    let eval_s: f64 = cells.iter().map(|x| x.wall_s).sum();
    line(format!(
        "Compute so far: {:.1} h of training ({} variants) and {:.1} h of evaluation ({} cells, {} episodes), \
         each job on one core (`RAYON_NUM_THREADS=1`).",
        train_s / 3600.0,
        c.training.len(),
        eval_s / 3600.0,
        cells.len(),
        cells.iter().map(|x| x.metrics.episodes).sum::<u64>()
    ));
    line(String::new());

    line("## Table 2: against rule-based, learned and adaptive attackers (4v3)".into());
    line(String::new());
    line("| escort | rule-based win % | learned win % | adaptive win % | HVU damage (rule / learned) | paper: rule / learned |".into());
    line("|---|---|---|---|---|---|".into());
    for v in variants
        .iter()
        .filter(|v| v.reference || !matches!(v.escort, Escort::Learned(..)))
    {
        let paper = paper::TABLE2
            .iter()
            .find(|r| Some(r.0) == v.paper.table2.as_deref())
            .map(|r| format!("{:.1} / {:.1}", r.1, r.2))
            .unwrap_or_else(|| "—".into());
        line(format!(
            "| {} | {} | {} | {} | {} / {} | {paper} |",
            v.label,
            win(cell(&v.name, "4v3", Class::Rule)),
            win(cell(&v.name, "4v3", Class::Learned)),
            win(cell(&v.name, "4v3", Class::Adaptive)),
            damage(cell(&v.name, "4v3", Class::Rule)),
            damage(cell(&v.name, "4v3", Class::Learned)),
        ));
    }
    for (name, rule, learned, dr, dl) in paper::TABLE2 {
        line(format!(
            "| paper: {name} | {rule:.1} | {learned:.1} | — | {dr:.1} / {dl:.1} | |"
        ));
    }
    line(String::new());
    line(
        "Learned attackers against the default scripted escort beside the rule attackers: \
         the row `scripted escort, default doctrine` (a lower escort win rate is a stronger attacker)."
            .into(),
    );
    line(String::new());

    line("## Table 3: parameters and `Act` latency".into());
    line(String::new());
    line(
        "| variant | parameters (checkpoint) | parameters read | Act p50 ms | Act p99 ms |".into(),
    );
    line("|---|---|---|---|---|".into());
    for v in variants {
        if let Some(t) = c.training.get(&v.name) {
            let (p50, p99) = c
                .latency
                .get(&v.name)
                .map(|l| (format!("{:.2}", l.p50_ms), format!("{:.2}", l.p99_ms)))
                .unwrap_or(("—".into(), "—".into()));
            line(format!(
                "| {} | {} | {} | {p50} | {p99} |",
                v.label, t.parameters, t.live_parameters
            ));
        }
    }
    for (name, m, ms) in paper::TABLE3 {
        line(format!(
            "| paper: {name} | {m:.1} M | | {ms:.1} (per step) | |"
        ));
    }
    line(String::new());

    line("## Table 4: ablations (learned attackers, 4v3)".into());
    line(String::new());
    line("| variant | win % | change from the full model, points | HVU damage | destruction % | paper (win %, HVU damage) |".into());
    line("|---|---|---|---|---|---|".into());
    let full = variants
        .iter()
        .find(|v| v.reference)
        .and_then(|v| cell(&v.name, "4v3", Class::Learned));
    for v in variants
        .iter()
        .filter(|v| !matches!(v.escort, Escort::Baseline(_)))
    {
        let mine = cell(&v.name, "4v3", Class::Learned);
        let change = match (mine, full) {
            (Some(a), Some(b)) if !v.reference => difference(a, b),
            _ => "—".into(),
        };
        let destroyed = mine
            .map(|c| format!("{:.1}", 100.0 * c.metrics.opponent_destruction_rate.value))
            .unwrap_or_else(|| "—".into());
        let paper = v
            .paper
            .table4
            .as_deref()
            .and_then(|p| paper::TABLE4.iter().find(|r| r.0 == p))
            .map(|r| format!("{:.1}, {:.1}", r.1, r.2))
            .unwrap_or_else(|| "not in the paper".into());
        line(format!(
            "| {} | {} | {change} | {} | {destroyed} | {paper} |",
            v.label,
            win(mine),
            damage(mine)
        ));
    }
    for (name, why) in [
        (
            "w/o GAT",
            "not run: under this budget (cloning and DAgger) no update reads the critic, \
             so the MLP critic (`method.critic.kind = mlp`, MADDPG's) gives the same checkpoint, \
             byte for byte (test `under_the_cloning_recipe_the_critic_kind_leaves_the_policy_unchanged`)",
        ),
        (
            "w/o Parameter Sharing",
            "not built: one actor per escort changes the policy's structure (both act paths, \
             the caches, the checkpoint) and needs a rule for escorts past the trained count",
        ),
    ] {
        let paper = paper::TABLE4
            .iter()
            .find(|r| r.0 == name)
            .map(|r| format!("{:.1}, {:.1}", r.1, r.2))
            .unwrap_or_default();
        line(format!("| {name}: {why} | — | — | — | — | {paper} |"));
    }
    line(String::new());

    line("## Table 5: robustness and zero-shot scale (learned attackers)".into());
    line(String::new());
    line("| escort | 4v3 | 4v3, sensor noise tripled | 4v4 (unseen scale) | change to noise, points | change to 4v4, points |".into());
    line("|---|---|---|---|---|---|".into());
    for row in by_scenario(variants, &cell, &["4v3", "4v3-noise", "4v4"], true) {
        line(row);
    }
    for (name, a, b, d) in paper::TABLE5 {
        line(format!(
            "| paper: {name} | {a:.1} | {b:.1} | {d:.1} | {:+.1} | {:+.1} |",
            b - a,
            d - a
        ));
    }
    line(String::new());

    line("## Table 6: scale (learned attackers)".into());
    line(String::new());
    line("| escort | 2v2 | 4v3 | 6v5 |".into());
    line("|---|---|---|---|".into());
    for row in by_scenario(variants, &cell, &["2v2", "4v3", "6v5"], false) {
        line(row);
    }
    for (scale, maddpg, ours) in paper::TABLE6 {
        line(format!(
            "| paper {scale}: MADDPG {maddpg:.1}, Adv-TransAC {ours:.1} | | | |"
        ));
    }
    line(String::new());

    line("## Every cell".into());
    line(String::new());
    line("| variant | scenario | class | win % | HVU damage | collisions / 100 steps | destruction % | episodes |".into());
    line("|---|---|---|---|---|---|---|---|".into());
    for v in variants {
        for (preset, class) in cell_order() {
            if let Some(x) = cell(&v.name, preset.name(), class) {
                let m = &x.metrics;
                line(format!(
                    "| {} | {} | {} | {} | {:.1} | {:.2} | {:.1} | {} |",
                    v.name,
                    preset.name(),
                    class.name(),
                    win(Some(x)),
                    m.avg_hvu_damage.value,
                    m.friendly_collisions_per_100_steps.value,
                    100.0 * m.opponent_destruction_rate.value,
                    m.episodes
                ));
            }
        }
    }
    let path = out.join("tables.md");
    let tmp = out.join(format!(".tables.md.{}", std::process::id()));
    std::fs::write(&tmp, md)?;
    std::fs::rename(&tmp, &path)?;
    write_json(&out.join("tables.json"), &c)?;
    learning_curves(out, variants, &c)?;
    Ok(path)
}

/// Every trained variant's periodic evaluations (overall win rate) against
/// environment steps, one chart.
fn learning_curves(out: &Path, variants: &[Variant], c: &Collected) -> anyhow::Result<()> {
    let mut curves = Vec::new();
    for v in variants.iter().filter(|v| c.training.contains_key(&v.name)) {
        let path = out.join(&v.name).join("training/eval.jsonl");
        if !path.is_file() {
            continue;
        }
        let points = evaluations(&path)?
            .iter()
            .filter_map(|e| {
                let win = e.metrics.get("win_rate.overall")?;
                Some((e.env_steps as f64, 100.0 * win))
            })
            .collect();
        curves.push(charts::Curve {
            label: v.label.clone(),
            points,
            dashed: false,
        });
    }
    if curves.is_empty() {
        return Ok(());
    }
    charts::curves(
        &curves,
        "Learning curves under one budget (periodic evaluations, all opponents)",
        "environment steps",
        "escorts' win %",
        0.0..100.0,
        &out.join("learning_curves.png"),
    )
}
