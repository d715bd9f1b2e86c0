//! The rows of the tables, as data: `variants.toml` beside this file,
//! compiled in and read by [`variants`]. Adding a row (an ablation, a
//! baseline learner's preset, a scripted escort) is a block there.

use policy::{Ablation, Part};
use serde::Deserialize;
use sim::Baseline;

use crate::config::Progression;

/// Who drives the escorts in a row.
#[derive(Debug, Clone, PartialEq)]
pub enum Escort {
    /// A policy trained by this trainer with `ablation` switched off and
    /// its opponents ordered by the `progression`.
    Learned(Ablation, Progression),
    /// A baseline learner: the training preset of that name
    /// (`TrainConfig::preset`), its architecture and algorithm, under its
    /// own budget (`trainer/presets/_baseline-budget.toml`).
    Baseline(String),
    /// A scripted escort, not trained.
    Scripted(Baseline),
}

/// One row of the tables.
#[derive(Debug, Clone, PartialEq)]
pub struct Variant {
    /// Its directory and command-line name.
    pub name: String,
    /// Its label in the tables.
    pub label: String,
    /// What drives the escorts.
    pub escort: Escort,
    /// The full model: Table 2 lists it among the baselines, Table 4
    /// measures every change from it.
    pub reference: bool,
    /// The paper's rows it stands beside.
    pub paper: PaperRows,
}

/// The paper's row a variant stands beside, per table, by its name there.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperRows {
    /// Table 2's (the algorithms).
    pub table2: Option<String>,
    /// Table 4's (the ablations).
    pub table4: Option<String>,
}

/// The rows of `variants.toml`, in table order.
pub fn variants() -> anyhow::Result<Vec<Variant>> {
    parse(include_str!("variants.toml"))
        .map_err(|e| anyhow::anyhow!("trainer/src/tables/variants.toml: {e:#}"))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    variant: Vec<Row>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Row {
    name: String,
    label: String,
    #[serde(default)]
    reference: bool,
    learned: Option<Learned>,
    baseline: Option<String>,
    scripted: Option<String>,
    #[serde(default)]
    paper: PaperRows,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Learned {
    #[serde(default)]
    without: Vec<String>,
    #[serde(default)]
    progression: Progression,
}

fn parse(text: &str) -> anyhow::Result<Vec<Variant>> {
    let file: File = toml::from_str(text)?;
    file.variant
        .into_iter()
        .map(|row| {
            let escort = match (row.learned, row.baseline, row.scripted) {
                (Some(l), None, None) => {
                    let mut ablation = Ablation::default();
                    for part in &l.without {
                        let part: Part = part
                            .parse()
                            .map_err(|e| anyhow::anyhow!("variant {}: {e}", row.name))?;
                        ablation = ablation.without(part);
                    }
                    Escort::Learned(ablation, l.progression)
                }
                (None, Some(preset), None) => Escort::Baseline(preset),
                (None, None, Some(name)) => Escort::Scripted(
                    Baseline::ALL
                        .into_iter()
                        .find(|b| b.name() == name)
                        .ok_or_else(|| {
                            anyhow::anyhow!("variant {}: no scripted escort {name:?}", row.name)
                        })?,
                ),
                _ => anyhow::bail!(
                    "variant {}: give exactly one of learned, baseline and scripted",
                    row.name
                ),
            };
            Ok(Variant {
                name: row.name,
                label: row.label,
                escort,
                reference: row.reference,
                paper: row.paper,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_is_one_kind_of_escort_with_known_parts() {
        let row = |body: &str| parse(&format!("[[variant]]\nname = \"x\"\nlabel = \"x\"\n{body}"));
        assert!(row("learned = {}\nscripted = \"scripted\"")
            .unwrap_err()
            .to_string()
            .contains("exactly one"));
        assert!(row("learned = { without = [\"gat\"] }").is_err());
        assert!(row("scripted = \"nobody\"")
            .unwrap_err()
            .to_string()
            .contains("nobody"));
        let v =
            row("learned = { without = [\"temporal\"], progression = \"final-stage\" }").unwrap();
        assert_eq!(
            v[0].escort,
            Escort::Learned(
                Ablation::default().without(Part::Temporal),
                Progression::FinalStage
            )
        );
    }
}
