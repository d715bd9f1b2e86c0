//! Scenario files: a user's own waters as a TOML file, read into a checked
//! [`ScenarioConfig`].
//!
//! A scenario file is the [`ScenarioConfig`] written out (every field, with
//! `deny_unknown_fields` throughout), so anything the simulator can run a
//! file can say: boats, sensors, engagement rules, rewards, opponents (a
//! [`crate::opponents::TacticMix`] weighs the expected threats), spawn
//! geometry, and the layout. Real waters are a
//! [`crate::geometry::FixedLayout`]: the HVU's route, islands (any simple
//! polygon), rocks and GeoJSON coastlines, in local metres (x east, y north,
//! the sea `[0, sea_size_m]` on both axes). `sim-client/scenarios/` holds
//! the built-in presets as files (the names `2v2`, `4v3`, ... resolve to
//! them; a test keeps each equal to its [`crate::Preset`]) and
//! `scenario.schema.json`, the JSON Schema editors complete and check with
//! ([`schema`]; a test keeps it current).
//!
//! Loading refuses a file that cannot run with a [`ScenarioError`] naming
//! the file, the field, its line and column: a TOML mistake (syntax, an
//! unknown key, a wrong type), a value out of range, and what only the map
//! shows (a route that crosses an obstacle or leaves the sea, a polygon that
//! crosses itself or lies outside the sea, a spawn area that is all land, a
//! time limit the HVU cannot make). [`Scenario::check_limits`] adds the
//! service's limits on boats per swarm.
//!
//! A loaded [`Scenario`] carries its name and the SHA-256 of its text
//! (GeoJSON files included), which every result file and checkpoint that
//! names a scenario records.

use std::path::{Path, PathBuf};

use parry2d::math::Vector as V2;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::ScenarioConfig;
use crate::error::ConfigError;
use crate::geometry::{bounds, point_in_polygon, points, IslandConfig, LayoutConfig, Map};
use crate::setup::Opponent;

/// The built-in scenarios, by name: the presets' files.
const BUILT_IN: [(&str, &str); 5] = [
    ("2v2", include_str!("../../scenarios/2v2.toml")),
    ("4v3", include_str!("../../scenarios/4v3.toml")),
    ("6v5", include_str!("../../scenarios/6v5.toml")),
    ("4v4", include_str!("../../scenarios/4v4.toml")),
    ("4v3-noise", include_str!("../../scenarios/4v3-noise.toml")),
];

/// A scenario read from a file (or a built-in one), checked and ready to run.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Where it came from: `built-in 4v3` or the file's path.
    pub source: String,
    /// SHA-256 of the file's text and of every GeoJSON file it reads, hex.
    pub sha256: String,
    /// What to simulate (its `name` is the scenario's name).
    pub config: ScenarioConfig,
}

/// What a result file or checkpoint records of the scenario it ran on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScenarioId {
    /// The scenario's name.
    pub name: String,
    /// Where it came from.
    pub source: String,
    /// SHA-256 of its text, hex.
    pub sha256: String,
}

/// A scenario that cannot run, and where the mistake is.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}", self.render())]
pub struct ScenarioError {
    /// The file (or `built-in NAME`).
    pub file: String,
    /// The field, dotted with indices (`layout.Fixed.islands[2]`), when known.
    pub field: Option<String>,
    /// Line and column (1-based) in `file`, when known.
    pub place: Option<(usize, usize)>,
    /// What is wrong.
    pub message: String,
}

impl ScenarioError {
    fn render(&self) -> String {
        let mut s = self.file.clone();
        if let Some((line, col)) = self.place {
            s += &format!(":{line}:{col}");
        }
        s += ": ";
        if let Some(f) = &self.field {
            s += &format!("{f}: ");
        }
        s + &self.message
    }
}

impl Scenario {
    /// The built-in scenarios' names.
    pub fn built_in_names() -> Vec<&'static str> {
        BUILT_IN.iter().map(|(n, _)| *n).collect()
    }

    /// `--scenario NAME|PATH`: a built-in name (`4v3`, ...) or the path of
    /// a scenario file.
    pub fn resolve(name_or_path: &str) -> Result<Scenario, ScenarioError> {
        if let Some((name, text)) = BUILT_IN.iter().find(|(n, _)| *n == name_or_path) {
            return Scenario::parse(text, &format!("built-in {name}"), Path::new("."));
        }
        let path = Path::new(name_or_path);
        if !path.exists() && !name_or_path.ends_with(".toml") {
            return Err(ScenarioError {
                file: name_or_path.to_string(),
                field: None,
                place: None,
                message: format!(
                    "neither a built-in scenario ({}) nor a scenario file",
                    Scenario::built_in_names().join(", ")
                ),
            });
        }
        Scenario::load(path)
    }

    /// Reads and checks the scenario file at `path`.
    pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError {
            file: file.clone(),
            field: None,
            place: None,
            message: format!("cannot read it: {e}"),
        })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        Scenario::parse(&text, &file, dir)
    }

    /// Checks a scenario file's `text` (named `file` in errors; GeoJSON
    /// paths are relative to `dir`).
    pub fn parse(text: &str, file: &str, dir: &Path) -> Result<Scenario, ScenarioError> {
        let doc = Document { text, file };
        let mut hash = Sha256::new();
        hash.update(text.as_bytes());
        // `extends = "4v3"` (or a file): the base's fields, the file's over them.
        let merged = extends(text, file, dir, &mut hash, 0)?;
        let mut config: ScenarioConfig = match &merged {
            None => toml::from_str(text).map_err(|e| {
                let span = e.span();
                ScenarioError {
                    file: file.to_string(),
                    field: span.as_ref().and_then(|s| doc.field_at(s.start)),
                    place: span.map(|s| doc.line_col(s.start)),
                    message: e.message().trim().to_string(),
                }
            })?,
            Some((merged, base)) => {
                let merged_doc = Document { text: merged, file };
                toml::from_str(merged).map_err(|e| {
                    let field = e.span().and_then(|s| merged_doc.field_at(s.start));
                    let mut refused = doc.error(
                        field.as_deref().unwrap_or(""),
                        e.message().trim().to_string(),
                    );
                    if refused.place.is_none() && field.is_some() {
                        refused.message += &format!(" (inherited from {base})");
                    }
                    refused
                })?
            }
        };
        let mut from_file = 0;
        if let LayoutConfig::Fixed(fixed) = &mut config.layout {
            from_file = fixed.islands.len();
            for (i, import) in std::mem::take(&mut fixed.geojson).into_iter().enumerate() {
                let field = format!("layout.Fixed.geojson[{i}]");
                let path = dir.join(&import.path);
                let (islands, bytes) =
                    read_geojson(&path, &import).map_err(|message| doc.error(&field, message))?;
                hash.update(&bytes);
                fixed.islands.extend(islands);
            }
        }
        config.validate().map_err(|e| match e {
            ConfigError::Invalid { field, reason } => doc.error(field, reason.to_string()),
            ConfigError::Layout { field, reason } => {
                doc.error(&island_field(&field, from_file, &config), reason)
            }
            other => doc.error("", other.to_string()),
        })?;
        check_map(&config).map_err(|(field, message)| {
            doc.error(&island_field(&field, from_file, &config), message)
        })?;
        Ok(Scenario {
            source: file.to_string(),
            sha256: format!("{:x}", hash.finalize()),
            config,
        })
    }

    /// A few lines on what the scenario holds (`sim-client scenario`).
    pub fn describe(&self) -> String {
        let c = &self.config;
        let mut s = format!(
            "{} ({}, sha256 {}): {} escorts vs {} attackers, {} m sea, opponent {:?}\n",
            c.name,
            self.source,
            &self.sha256[..12],
            c.num_escorts,
            c.num_attackers,
            c.sea_size_m,
            c.opponent
        );
        match &c.layout {
            LayoutConfig::Fixed(f) => {
                let map = f.map(c.sea_size_m);
                let vertices: usize = f.islands.iter().map(|i| i.points.len()).sum();
                s += &format!(
                    "  fixed layout: {} islands ({vertices} vertices), {} rocks; route {} \
                     waypoints, {:.0} m, time limit {:.0} s at {} m/s\n",
                    f.islands.len(),
                    f.rocks.len(),
                    f.route.len(),
                    map.path_length(),
                    c.hvu.time_limit(map.path_length()),
                    c.hvu.speed_mps
                );
            }
            LayoutConfig::Procedural(_) => s += "  procedural layout: a new map every episode\n",
            LayoutConfig::Named(n) => s += &format!("  named layout {n:?}\n"),
        }
        s += &format!("  attackers spawn {}", spawn_description(&c.spawn));
        s
    }

    /// The scenario's name.
    pub fn name(&self) -> &str {
        &self.config.name
    }

    /// What a result file records of it.
    pub fn id(&self) -> ScenarioId {
        ScenarioId {
            name: self.config.name.clone(),
            source: self.source.clone(),
            sha256: self.sha256.clone(),
        }
    }

    /// Parses `--opponent` for this scenario: what [`Opponent::parse_list`]
    /// takes, plus `scenario`, the file's own opponent (its tactic mix).
    pub fn opponents(&self, list: &str) -> Result<Vec<Opponent>, ConfigError> {
        let mut out = Vec::new();
        for part in list.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            if part == "scenario" {
                out.push(Opponent {
                    name: "scenario",
                    config: self.config.opponent,
                });
            } else {
                out.extend(Opponent::parse_list(part)?);
            }
        }
        if out.is_empty() {
            return Err(ConfigError::NoOpponent);
        }
        Ok(out)
    }

    /// The scenario against `opponent` instead of its own.
    pub fn against(&self, opponent: &Opponent) -> ScenarioConfig {
        let mut cfg = self.config.clone();
        cfg.opponent = opponent.config;
        cfg
    }

    /// Refuses more boats than a service configured for `max_escorts`
    /// escorts and `max_tracks` tracks per swarm takes.
    pub fn check_limits(&self, max_escorts: usize, max_tracks: usize) -> Result<(), ScenarioError> {
        let c = &self.config;
        let refuse = |field: &str, message: String| ScenarioError {
            file: self.source.clone(),
            field: Some(field.to_string()),
            place: None,
            message,
        };
        if c.num_escorts > max_escorts {
            return Err(refuse(
                "num_escorts",
                format!(
                    "{} escorts, but the service takes at most {max_escorts} per swarm \
                     (its limits.max_escorts)",
                    c.num_escorts
                ),
            ));
        }
        if c.num_attackers > max_tracks {
            return Err(refuse(
                "num_attackers",
                format!(
                    "{} attackers, but the service takes at most {max_tracks} tracks per escort \
                     (its limits.max_tracks)",
                    c.num_attackers
                ),
            ));
        }
        Ok(())
    }
}

/// Scenarios to train on, each drawn for an episode with its weight:
/// `--scenario 4v3:3,waters.toml:1` (a single name or path is a mix of one).
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioMix {
    /// The scenarios and their weights (> 0), in the order given.
    pub parts: Vec<(Scenario, f64)>,
}

impl ScenarioMix {
    /// Parses `NAME|PATH[:WEIGHT]` items separated by commas (weight 1
    /// when not given); every scenario must have the first one's escorts
    /// (one policy and one critic are trained for them).
    pub fn parse(spec: &str) -> Result<ScenarioMix, ScenarioError> {
        let mut parts = Vec::new();
        for item in spec.split(',').map(str::trim).filter(|i| !i.is_empty()) {
            let (name, weight) = item
                .rsplit_once(':')
                .and_then(|(name, w)| Some((name, w.parse::<f64>().ok()?)))
                .unwrap_or((item, 1.0));
            if !(weight.is_finite() && weight > 0.0) {
                return Err(ScenarioError {
                    file: name.to_string(),
                    field: None,
                    place: None,
                    message: format!("weight {weight} in --scenario must be positive"),
                });
            }
            parts.push((Scenario::resolve(name)?, weight));
        }
        let Some((first, _)) = parts.first() else {
            return Err(ScenarioError {
                file: spec.to_string(),
                field: None,
                place: None,
                message: "names no scenario".into(),
            });
        };
        let escorts = first.config.num_escorts;
        if let Some((other, _)) = parts.iter().find(|(s, _)| s.config.num_escorts != escorts) {
            return Err(ScenarioError {
                file: other.source.clone(),
                field: Some("num_escorts".into()),
                place: None,
                message: format!(
                    "{} escorts, where {} has {escorts}: a run trains one swarm size",
                    other.config.num_escorts,
                    first.name()
                ),
            });
        }
        Ok(ScenarioMix { parts })
    }

    /// A mix of one.
    pub fn one(config: ScenarioConfig) -> ScenarioMix {
        ScenarioMix {
            parts: vec![(
                Scenario {
                    source: "in code".into(),
                    sha256: String::new(),
                    config,
                },
                1.0,
            )],
        }
    }

    /// The first scenario (what a run's own evaluations play).
    pub fn first(&self) -> &Scenario {
        &self.parts[0].0
    }

    /// The scenario of the episode with `seed`: drawn by weight from the
    /// seed alone, so the same seeds play the same scenarios.
    pub fn pick(&self, seed: u64) -> &ScenarioConfig {
        if self.parts.len() == 1 {
            return &self.parts[0].0.config;
        }
        let total: f64 = self.parts.iter().map(|(_, w)| w).sum();
        let mut u = (crate::env::mix(seed, 7) >> 11) as f64 / (1u64 << 53) as f64 * total;
        for (s, w) in &self.parts {
            if u < *w {
                return &s.config;
            }
            u -= w;
        }
        &self.parts[self.parts.len() - 1].0.config
    }
}

/// The JSON Schema of a scenario file, pretty-printed (committed as
/// `sim-client/scenarios/scenario.schema.json`).
pub fn schema() -> String {
    /// A file that `extends` another may leave out any field, so the
    /// schema checks names and types and the loader the rest.
    fn optional(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(map) => {
                map.remove("required");
                map.values_mut().for_each(optional);
            }
            serde_json::Value::Array(items) => items.iter_mut().for_each(optional),
            _ => {}
        }
    }
    let mut schema =
        serde_json::to_value(schemars::schema_for!(ScenarioConfig)).expect("a schema serializes");
    optional(&mut schema);
    schema["properties"]["extends"] = serde_json::json!({
        "description": "The scenario this file starts from: a built-in name (`4v3`, ...) or a \
                        file's path relative to this one; the file's keys replace the base's.",
        "type": "string"
    });
    serde_json::to_string_pretty(&schema).expect("a schema serializes") + "\n"
}

/// Where the built-in scenario files live in the source tree.
pub fn built_in_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios")
}

/// A file that `extends` another scenario: the merged TOML text (the
/// base's tables with the file's keys over them) and the base's name, or
/// `None` for a file that extends nothing. Tables merge key by key; any
/// other value, and an enum's choice (a table of one capitalized key, such
/// as `[layout.Fixed]` or `[opponent.Mix]`), replaces the base's.
fn extends(
    text: &str,
    file: &str,
    dir: &Path,
    hash: &mut Sha256,
    depth: usize,
) -> Result<Option<(String, String)>, ScenarioError> {
    let doc = Document { text, file };
    let mut table: toml::Table = toml::from_str(text).map_err(|e| ScenarioError {
        file: file.to_string(),
        field: e.span().and_then(|s| doc.field_at(s.start)),
        place: e.span().map(|s| doc.line_col(s.start)),
        message: e.message().trim().to_string(),
    })?;
    let Some(base) = table.remove("extends") else {
        return Ok(None);
    };
    let toml::Value::String(base) = base else {
        return Err(doc.error(
            "extends",
            "must be a scenario's name or a file's path".into(),
        ));
    };
    if depth >= 8 {
        return Err(doc.error(
            "extends",
            "extends more than 8 scenarios deep (a cycle?)".into(),
        ));
    }
    let (base_text, base_file, base_dir) = match BUILT_IN.iter().find(|(n, _)| *n == base) {
        Some((name, text)) => (
            text.to_string(),
            format!("built-in {name}"),
            dir.to_path_buf(),
        ),
        None => {
            let path = dir.join(&base);
            let text = std::fs::read_to_string(&path).map_err(|e| {
                doc.error(
                    "extends",
                    format!(
                        "{base:?} is neither a built-in scenario ({}) nor a readable file: {e}",
                        Scenario::built_in_names().join(", ")
                    ),
                )
            })?;
            let base_dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
            (text, path.display().to_string(), base_dir)
        }
    };
    hash.update(base_text.as_bytes());
    let base_merged = extends(&base_text, &base_file, &base_dir, hash, depth + 1)?;
    let base_text = base_merged.map_or(base_text, |(t, _)| t);
    let mut merged: toml::Table = toml::from_str(&base_text).map_err(|e| {
        doc.error(
            "extends",
            format!("its base {base_file} does not parse: {}", e.message()),
        )
    })?;
    merge(&mut merged, table);
    let text = toml::to_string(&merged).map_err(|e| doc.error("", e.to_string()))?;
    Ok(Some((text, base)))
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    let is_choice = |t: &toml::Table| {
        t.len() == 1
            && t.keys()
                .next()
                .is_some_and(|k| k.starts_with(char::is_uppercase))
    };
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o))
                if !is_choice(&o) && !is_choice(b) =>
            {
                merge(b, o)
            }
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

/// Islands past the file's own were read from GeoJSON: name the import
/// and, through the island's name, the file, feature and polygon.
fn island_field(field: &str, from_file: usize, config: &ScenarioConfig) -> String {
    let (Some(rest), LayoutConfig::Fixed(fixed)) =
        (field.strip_prefix("layout.Fixed.islands["), &config.layout)
    else {
        return field.to_string();
    };
    let index: Option<usize> = rest.split(']').next().and_then(|n| n.parse().ok());
    match index.and_then(|i| fixed.islands.get(i).map(|island| (i, island))) {
        Some((i, island)) if i >= from_file => {
            format!("layout.Fixed.geojson ({})", island.name)
        }
        _ => field.to_string(),
    }
}

/// A scenario file's text, for turning fields into places.
struct Document<'a> {
    text: &'a str,
    file: &'a str,
}

impl Document<'_> {
    fn error(&self, field: &str, message: String) -> ScenarioError {
        let field = (!field.is_empty()).then(|| field.to_string());
        let place = field
            .as_deref()
            .and_then(|f| self.span_of(f))
            .map(|start| self.line_col(start));
        ScenarioError {
            file: self.file.to_string(),
            field,
            place,
            message,
        }
    }

    /// 1-based line and column of a byte offset.
    fn line_col(&self, offset: usize) -> (usize, usize) {
        let before = &self.text[..offset.min(self.text.len())];
        let line = before.matches('\n').count() + 1;
        let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
        (line, col)
    }

    /// Where the value of a dotted field (`a.b[2].c`) starts, as far down
    /// the path as the file goes.
    fn span_of(&self, field: &str) -> Option<usize> {
        let doc = toml::de::DeTable::parse(self.text).ok()?;
        let mut at: Option<usize> = None;
        let mut table = Some(doc.get_ref());
        for part in field.split(" (").next()?.split('.') {
            let (key, index) = match part.split_once('[') {
                Some((k, i)) => (k, i.trim_end_matches(']').parse::<usize>().ok()),
                None => (part, None),
            };
            let t = table?;
            let (k, mut v) = t.iter().find(|(k, _)| k.get_ref() == key)?;
            at = Some(k.span().start);
            if let (Some(i), toml::de::DeValue::Array(items)) = (index, v.get_ref()) {
                if let Some(item) = items.get(i) {
                    at = Some(item.span().start);
                    v = item;
                }
            }
            table = match v.get_ref() {
                toml::de::DeValue::Table(t) => Some(t),
                _ => None,
            };
        }
        at
    }

    /// The dotted field whose key or value holds byte `offset` (searched
    /// through every table: one written as `[a.b]` spans only its header).
    fn field_at(&self, offset: usize) -> Option<String> {
        /// The path below `v` to what holds `offset`, innermost part last.
        fn find(v: &toml::Spanned<toml::de::DeValue>, offset: usize) -> Option<Vec<String>> {
            match v.get_ref() {
                toml::de::DeValue::Table(t) => t.iter().find_map(|(k, v)| {
                    if k.span().contains(&offset) {
                        return Some(vec![k.get_ref().to_string()]);
                    }
                    let mut below = find(v, offset)?;
                    below.insert(0, k.get_ref().to_string());
                    Some(below)
                }),
                toml::de::DeValue::Array(items) => {
                    items.iter().enumerate().find_map(|(i, item)| {
                        let mut below = find(item, offset)?;
                        below.insert(0, format!("[{i}]"));
                        Some(below)
                    })
                }
                _ => v.span().contains(&offset).then(Vec::new),
            }
        }
        let doc = toml::de::DeTable::parse(self.text).ok()?;
        let root = toml::Spanned::new(
            0..self.text.len(),
            toml::de::DeValue::Table(doc.into_inner()),
        );
        let parts = find(&root, offset)?;
        let mut field = String::new();
        for p in parts {
            if !field.is_empty() && !p.starts_with('[') {
                field.push('.');
            }
            field += &p;
        }
        (!field.is_empty()).then_some(field)
    }
}

/// The mean Earth radius, m (IUGG).
const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// Reads a GeoJSON file's polygons as islands (outer rings only) and its bytes.
fn read_geojson(
    path: &Path,
    import: &crate::geometry::GeoJsonImport,
) -> Result<(Vec<IslandConfig>, Vec<u8>), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let text =
        std::str::from_utf8(&bytes).map_err(|_| format!("{} is not UTF-8 text", path.display()))?;
    let geojson: geojson::GeoJson = text
        .parse()
        .map_err(|e| format!("{} is not GeoJSON: {e}", path.display()))?;
    let features: Vec<(usize, geojson::Geometry)> = match geojson {
        geojson::GeoJson::FeatureCollection(fc) => fc
            .features
            .into_iter()
            .enumerate()
            .filter_map(|(i, f)| f.geometry.map(|g| (i, g)))
            .collect(),
        geojson::GeoJson::Feature(f) => f.geometry.into_iter().map(|g| (0, g)).collect(),
        geojson::GeoJson::Geometry(g) => vec![(0, g)],
    };
    if !(import.origin_lat_deg.abs() < 85.0 && import.origin_lon_deg.abs() <= 180.0) {
        return Err(format!(
            "origin ({}, {}) is not a latitude within 85 degrees and a longitude within 180",
            import.origin_lat_deg, import.origin_lon_deg
        ));
    }
    let (lat0, lon0) = (import.origin_lat_deg, import.origin_lon_deg);
    let cos0 = lat0.to_radians().cos();
    let name = path
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let mut islands = Vec::new();
    for (k, geometry) in features {
        let polygons = match geometry.value {
            geojson::GeometryValue::Polygon { coordinates } => vec![coordinates],
            geojson::GeometryValue::MultiPolygon { coordinates } => coordinates,
            other => {
                return Err(format!(
                    "{name} feature {k} is a {}; only Polygon and MultiPolygon features are \
                     read as land",
                    other.type_name()
                ))
            }
        };
        for (j, rings) in polygons.into_iter().enumerate() {
            let Some(outer) = rings.into_iter().next() else {
                continue;
            };
            let mut points: Vec<[f32; 2]> = Vec::with_capacity(outer.len());
            for (m, position) in outer.iter().enumerate() {
                let c = position.as_slice();
                if c.len() < 2 || !(c[0].abs() <= 180.0 && c[1].abs() <= 90.0) {
                    return Err(format!(
                        "{name} feature {k} polygon {j} position {m} is {c:?}, not \
                         [longitude, latitude] in degrees"
                    ));
                }
                let x = EARTH_RADIUS_M * (c[0] - lon0).to_radians() * cos0;
                let y = EARTH_RADIUS_M * (c[1] - lat0).to_radians();
                points.push([import.origin_m[0] + x as f32, import.origin_m[1] + y as f32]);
            }
            // GeoJSON rings repeat their first position at the end.
            if points.len() > 1 && points.first() == points.last() {
                points.pop();
            }
            islands.push(IslandConfig {
                name: format!("{name} feature {k} polygon {j}"),
                points,
            });
        }
    }
    if islands.is_empty() {
        return Err(format!("{name} holds no Polygon or MultiPolygon"));
    }
    Ok((islands, bytes))
}

/// What only the map shows; errors are (field, message).
fn check_map(config: &ScenarioConfig) -> Result<(), (String, String)> {
    let LayoutConfig::Fixed(fixed) = &config.layout else {
        return Ok(());
    };
    let sea = config.sea_size_m;
    let inside = |p: [f32; 2]| p[0] >= 0.0 && p[1] >= 0.0 && p[0] <= sea && p[1] <= sea;
    for (i, w) in fixed.route.iter().enumerate() {
        if !inside(*w) {
            return Err((
                format!("layout.Fixed.route[{i}]"),
                format!("waypoint {w:?} lies outside the sea [0, {sea}] x [0, {sea}]"),
            ));
        }
    }
    // Land may run past the sea's edge (a chart's coast does); land wholly
    // outside it is a mistake (a wrong origin, metres for degrees).
    for (i, island) in fixed.islands.iter().enumerate() {
        if !island.points.iter().any(|p| inside(*p)) {
            return Err((
                format!("layout.Fixed.islands[{i}]{}", label(&island.name)),
                format!(
                    "lies wholly outside the sea [0, {sea}] x [0, {sea}] (its first point is \
                     {:?}): check its coordinates or the GeoJSON origin_m",
                    island.points[0]
                ),
            ));
        }
    }
    let map = fixed.map(sea);
    let hull = config.hvu.radius_m;
    // The route, sampled every 5 m, keeps the HVU's hull off every obstacle.
    for (leg, w) in map.path.windows(2).enumerate() {
        let steps = (w[0].distance(w[1]) / 5.0).ceil().max(1.0) as usize;
        for s in 0..=steps {
            let p = w[0].lerp(w[1], s as f32 / steps as f32);
            if let Some(o) = map
                .obstacles
                .iter()
                .position(|o| o.signed_distance(p) < hull)
            {
                return Err((
                    format!("layout.Fixed.route[{}]", leg + 1),
                    format!(
                        "the leg from waypoint {leg} to {} runs within the HVU's radius \
                         ({hull} m) of {} at ({:.0}, {:.0})",
                        leg + 1,
                        obstacle_name(fixed, o),
                        p.x,
                        p.y
                    ),
                ));
            }
        }
    }
    // The time limit the HVU has, at its cruise speed.
    let length = map.path_length();
    let needs = length / config.hvu.speed_mps;
    let limit = config.hvu.time_limit(length);
    if limit < needs {
        return Err((
            "hvu.time_limit_s".into(),
            format!(
                "the HVU needs {needs:.0} s for its {length:.0} m route at {} m/s, more than \
                 its time limit of {limit:.0} s",
                config.hvu.speed_mps
            ),
        ));
    }
    let spawn = &config.spawn;
    if !spawn.attacker_area.is_empty() {
        let pts = points(&spawn.attacker_area);
        if pts.len() < 3 || pts.iter().any(|p| !p.is_finite()) {
            return Err((
                "spawn.attacker_area".into(),
                format!("needs at least 3 finite points, has {}", pts.len()),
            ));
        }
        if let Some((a, b)) = crate::geometry::self_intersection(&pts) {
            return Err((
                "spawn.attacker_area".into(),
                format!("crosses itself: edge {a} crosses edge {b}"),
            ));
        }
    }
    if let Some(k) = spawn
        .escort_offsets_m
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        return Err((
            "spawn.escort_offsets_m".into(),
            format!("offset {k} is not finite"),
        ));
    }
    // The spawn area: where the attackers may appear must not be all land.
    let water = spawn_water_share(config, &map);
    if water < 0.05 {
        return Err((
            "spawn".into(),
            format!(
                "{:.0}% of where the attackers spawn ({}) is land or outside the sea: move it \
                 or widen it",
                100.0 * (1.0 - water),
                spawn_description(spawn)
            ),
        ));
    }
    Ok(())
}

/// Where the attackers spawn, in words (for `describe` and refusals).
fn spawn_description(s: &crate::config::SpawnConfig) -> String {
    if !s.attacker_area.is_empty() {
        return format!(
            "in the polygon attacker_area ({} points)",
            s.attacker_area.len()
        );
    }
    let bearing = match s.attacker_bearing_deg {
        Some([a, b]) => format!("main bearing {a}-{b} deg (compass)"),
        None => "within 90 deg of the route's direction".to_string(),
    };
    format!(
        "{}-{} m from the HVU's start, {bearing} +- {} deg",
        s.attacker_min_range_m, s.attacker_max_range_m, s.attacker_sector_deg
    )
}

fn label(name: &str) -> String {
    if name.is_empty() {
        String::new()
    } else {
        format!(" ({name:?})")
    }
}

fn obstacle_name(fixed: &crate::geometry::FixedLayout, index: usize) -> String {
    // `FixedLayout::map` keeps the islands first, then the rocks, in order.
    match fixed.islands.get(index) {
        Some(island) => format!("islands[{index}]{}", label(&island.name)),
        None => format!("rocks[{}]", index - fixed.islands.len()),
    }
}

/// The outline of where a scenario's attackers may spawn around the HVU's
/// route start `start` (local metres), for drawing: one closed ring for a
/// sector, two (outer, inner) when it goes all round. The main bearing's
/// range plus the sector either side; without a bearing range, within 90
/// degrees of the route's overall direction `travel` (rad) plus the sector.
pub fn spawn_area(config: &ScenarioConfig, start: [f32; 2], travel: f32) -> Vec<Vec<[f32; 2]>> {
    let s = &config.spawn;
    if !s.attacker_area.is_empty() {
        return vec![s.attacker_area.clone()];
    }
    let (lo, hi) = spawn_bearings(s, travel);
    let at = |r: f32, a: f32| [start[0] + r * a.cos(), start[1] + r * a.sin()];
    let arc = |r: f32, from: f32, to: f32| -> Vec<[f32; 2]> {
        (0..=48)
            .map(|i| at(r, from + (to - from) * i as f32 / 48.0))
            .collect()
    };
    let (near, far) = (s.attacker_min_range_m, s.attacker_max_range_m);
    if hi - lo >= std::f32::consts::TAU {
        let tau = std::f32::consts::TAU;
        return vec![arc(far, 0.0, tau), arc(near, 0.0, tau)];
    }
    let mut ring = arc(far, lo, hi);
    ring.extend(arc(near, hi, lo));
    vec![ring]
}

/// The bearings (math radians, low to high) the attackers may spawn at
/// from the HVU's start, the sector either side included, for a route
/// whose overall direction is `travel` (rad): what `Env::reset` draws from.
fn spawn_bearings(s: &crate::config::SpawnConfig, travel: f32) -> (f32, f32) {
    let sector = s.attacker_sector_deg.to_radians();
    match s.attacker_bearing_deg {
        Some([a, b]) => (
            (90.0 - b).to_radians() - sector,
            (90.0 - a).to_radians() + sector,
        ),
        None => (
            travel - std::f32::consts::FRAC_PI_2 - sector,
            travel + std::f32::consts::FRAC_PI_2 + sector,
        ),
    }
}

/// The share of the attackers' spawn area that is open water (sampled on
/// a grid of bearings and ranges around the HVU's start, or inside the
/// polygon).
fn spawn_water_share(config: &ScenarioConfig, map: &Map) -> f32 {
    let s = &config.spawn;
    let start = map.path[0];
    let end = map.path[map.path.len() - 1];
    let (lo, hi) = spawn_bearings(s, (end.y - start.y).atan2(end.x - start.x));
    let sea = config.sea_size_m;
    let (mut water, mut all) = (0, 0);
    let open = |p: V2| {
        p.x > 0.0
            && p.y > 0.0
            && p.x < sea
            && p.y < sea
            && map.clearance(p, config.attacker.radius_m) > 0.0
    };
    if !s.attacker_area.is_empty() {
        let area = points(&s.attacker_area);
        let (lo, hi) = bounds(&area);
        for i in 0..=40 {
            for j in 0..=40 {
                let p = lo + (hi - lo) * V2::new(i as f32 / 40.0, j as f32 / 40.0);
                if point_in_polygon(p, &area) {
                    all += 1;
                    water += open(p) as usize;
                }
            }
        }
        return if all == 0 {
            0.0
        } else {
            water as f32 / all as f32
        };
    }
    for i in 0..=36 {
        let bearing = lo + (hi - lo) * i as f32 / 36.0;
        for j in 0..=8 {
            let range = s.attacker_min_range_m
                + (s.attacker_max_range_m - s.attacker_min_range_m) * j as f32 / 8.0;
            all += 1;
            water += open(start + V2::from_angle(bearing) * range) as usize;
        }
    }
    water as f32 / all as f32
}
