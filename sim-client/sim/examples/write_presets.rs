//! Writes the built-in presets as scenario files and the scenario JSON
//! Schema into `sim-client/scenarios/` (run after changing a preset or a
//! config type; the `scenario_files` tests fail until the files match).
//!
//! `cargo run -p sim --example write_presets`

use sim::Preset;

fn main() -> std::io::Result<()> {
    let dir = sim::scenario::built_in_dir();
    for preset in Preset::ALL {
        let text = toml::to_string(&preset.config()).expect("a preset serializes");
        let header = format!(
            "# The built-in `{}` scenario (sim::Preset::{preset:?}) as a file: `--scenario {}`\n\
             # resolves to it. Copy it to start a scenario of your own; the JSON Schema\n\
             # beside it (scenario.schema.json) lets an editor complete and check it.\n\n",
            preset.name(),
            preset.name()
        );
        std::fs::write(dir.join(format!("{}.toml", preset.name())), header + &text)?;
    }
    std::fs::write(dir.join("scenario.schema.json"), sim::scenario::schema())?;
    println!("wrote {}", dir.display());
    Ok(())
}
