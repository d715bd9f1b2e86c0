//! Scenario files (`sim::scenario`): the presets as files play their
//! built-in episodes tick for tick, the committed schema is current, a
//! user's waters (a GeoJSON coast, a concave breakwater) load and play, and
//! every kind of mistake is refused with its field and place named.

use std::path::PathBuf;

use sim::{Baseline, Env, Preset, Scenario, ScenarioError};

fn scenarios_dir() -> PathBuf {
    sim::scenario::built_in_dir()
}

fn harbour() -> PathBuf {
    scenarios_dir().join("examples/harbour.toml")
}

#[test]
fn each_preset_file_plays_its_built_in_preset_tick_for_tick() {
    for preset in Preset::ALL {
        let from_file = Scenario::resolve(preset.name()).unwrap();
        // The file on disk is what the name resolves to.
        let on_disk = Scenario::load(&scenarios_dir().join(format!("{}.toml", preset.name())));
        assert_eq!(on_disk.unwrap().config, from_file.config);
        assert_eq!(from_file.config, preset.config(), "{}", preset.name());
        for seed in 0..3u64 {
            let built_in = preset.config();
            let mut a = Env::new(built_in.clone(), seed).unwrap();
            let mut b = Env::new(from_file.config.clone(), seed).unwrap();
            let mut ctrl_a = Baseline::Scripted.build(&built_in, seed);
            let mut ctrl_b = Baseline::Scripted.build(&from_file.config, seed);
            let (mut act_a, mut act_b) = (Vec::new(), Vec::new());
            let mut ticks = 0;
            while a.outcome().is_none() {
                assert_eq!(
                    a.observation(),
                    b.observation(),
                    "{} tick {ticks}",
                    preset.name()
                );
                assert_eq!(a.world().escorts, b.world().escorts);
                assert_eq!(a.world().attackers, b.world().attackers);
                assert_eq!(a.world().hvu, b.world().hvu);
                ctrl_a.act_into(a.observation(), &mut act_a);
                ctrl_b.act_into(b.observation(), &mut act_b);
                assert_eq!(act_a, act_b);
                a.step(&act_a);
                b.step(&act_b);
                ticks += 1;
            }
            assert_eq!(a.outcome(), b.outcome());
            assert_eq!(a.summary(), b.summary());
            assert!(ticks > 10);
        }
    }
}

#[test]
fn the_committed_schema_is_current() {
    let committed = std::fs::read_to_string(scenarios_dir().join("scenario.schema.json")).unwrap();
    assert!(
        committed == sim::scenario::schema(),
        "sim-client/scenarios/scenario.schema.json is stale: run \
         `cargo run -p sim --example write_presets`"
    );
    // It describes the format's parts, with their docs.
    for part in [
        "FixedLayout",
        "TacticMix",
        "GeoJsonImport",
        "attacker_bearing_deg",
    ] {
        assert!(committed.contains(part), "schema lacks {part}");
    }
}

#[test]
fn a_harbour_with_a_geojson_coast_loads_and_plays() {
    let s = Scenario::load(&harbour()).unwrap();
    assert_eq!(s.name(), "harbour-approach");
    assert_eq!(s.sha256.len(), 64);
    let sim::LayoutConfig::Fixed(fixed) = &s.config.layout else {
        panic!("a fixed layout")
    };
    // The breakwater, then the mainland and two islands from the GeoJSON.
    assert_eq!(fixed.islands.len(), 4);
    assert!(fixed.islands[1].name.starts_with("coast.geojson feature 0"));
    assert!(fixed.islands[1].points.len() > 200);
    assert!(fixed.geojson.is_empty(), "imports are resolved on load");
    // The projection puts the origin where the file says and keeps scale:
    // the mainland's westernmost point is 5 km west of the origin.
    let west = fixed.islands[1]
        .points
        .iter()
        .map(|p| p[0])
        .fold(f32::INFINITY, f32::min);
    assert!((west - 0.0).abs() < 5.0, "west end at x = {west}");

    let mut outcomes = std::collections::BTreeMap::new();
    let mut contacts = 0;
    for seed in 0..20u64 {
        let mut env = Env::new(s.config.clone(), seed).unwrap();
        let map = &env.world().map;
        for p in env.world().attackers.iter().map(|a| a.boat.position) {
            assert!(
                map.clearance(p, 5.0) >= 0.0,
                "attacker spawned on land at {p:?}"
            );
        }
        let mut ctrl = Baseline::Scripted.build(&s.config, seed);
        let mut actions = Vec::new();
        while env.outcome().is_none() {
            ctrl.act_into(env.observation(), &mut actions);
            env.step(&actions);
            let w = env.world();
            for e in &w.escorts {
                assert!(w.map.clearance(e.position, 6.0) >= -0.01, "escort aground");
            }
        }
        let summary = env.summary();
        contacts += summary.obstacle_contacts;
        *outcomes
            .entry(format!("{:?}", summary.outcome))
            .or_insert(0) += 1;
    }
    eprintln!("harbour, scripted doctrine, 20 episodes: {outcomes:?}, {contacts} contacts");
    assert_eq!(outcomes.values().sum::<i32>(), 20);
    assert!(outcomes.contains_key("Some(Success)"), "{outcomes:?}");
}

#[test]
fn a_ten_thousand_vertex_coast_loads_validates_and_steps() {
    // tests/data/long-coast.toml: the harbour with a wavy 10,000-vertex coast.
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/long-coast.toml");
    let started = std::time::Instant::now();
    let s = Scenario::load(&path).unwrap();
    eprintln!("loaded and validated in {:?}", started.elapsed());
    let sim::LayoutConfig::Fixed(fixed) = &s.config.layout else {
        panic!("fixed")
    };
    assert_eq!(fixed.islands[0].points.len(), 10_000);
    assert_eq!(
        fixed.islands.len(),
        1 + 3,
        "the long coast and the GeoJSON's three"
    );
    let mut env = Env::new(s.config.clone(), 1).unwrap();
    let mut ctrl = Baseline::Scripted.build(&s.config, 1);
    let mut actions = Vec::new();
    for _ in 0..200 {
        ctrl.act_into(env.observation(), &mut actions);
        env.step(&actions);
    }
}

fn tempfile_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("picket-scenario-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The harbour file with `from` replaced by `to`, loaded from beside the
/// original (so its GeoJSON resolves).
fn harbour_with(from: &str, to: &str) -> Result<Scenario, ScenarioError> {
    let text = std::fs::read_to_string(harbour()).unwrap();
    assert!(text.contains(from), "the harbour file lacks {from:?}");
    let text = text.replacen(from, to, 1);
    Scenario::parse(&text, "harbour.toml", harbour().parent().unwrap())
}

fn line_of(text: &str, needle: &str) -> usize {
    text.lines()
        .position(|l| l.contains(needle))
        .unwrap_or_else(|| panic!("no line with {needle:?}"))
        + 1
}

/// Asserts a refusal names `field` (a prefix; "" for a mistake no field
/// owns, such as a syntax error), the line of `line_with`
/// in the edited file when given, and says `says`.
fn refused(
    result: Result<Scenario, ScenarioError>,
    field: &str,
    line_with: Option<(&str, &str, &str)>,
    says: &str,
) {
    let e = result.expect_err("a bad scenario is refused");
    let shown = e.to_string();
    assert!(
        field.is_empty() || e.field.as_deref().is_some_and(|f| f.starts_with(field)),
        "field {:?}, wanted {field}: {shown}",
        e.field
    );
    assert!(shown.contains(says), "{shown:?} does not say {says:?}");
    if let Some((from, to, needle)) = line_with {
        let text = std::fs::read_to_string(harbour())
            .unwrap()
            .replacen(from, to, 1);
        let line = line_of(&text, needle);
        assert_eq!(e.place.map(|p| p.0), Some(line), "{shown}");
        assert!(
            shown.starts_with(&format!("harbour.toml:{line}:")),
            "{shown}"
        );
    }
}

#[test]
fn bad_scenario_files_are_refused_with_the_field_and_place_named() {
    let cases: [(&str, &str, &str, Option<&str>, &str); 14] = [
        // 1. An unknown key.
        ("num_escorts = 4", "num_escorts = 4\nnum_escort = 4", "num_escort", Some("num_escort = 4"), "unknown field"),
        // 2. A wrong type.
        ("num_attackers = 3", "num_attackers = \"three\"", "num_attackers", Some("\"three\""), "invalid type"),
        // 3. A value out of range.
        ("speed_mps = 6.0", "speed_mps = -6.0", "hvu.speed_mps", Some("speed_mps = -6.0"), "must be finite and > 0"),
        // 4. A TOML syntax error.
        ("dt_s = 0.2", "dt_s = = 0.2", "", Some("dt_s = = 0.2"), ""),
        // 5. An unknown tactic in the mix.
        ("pack = 2.0", "packs = 2.0", "opponent.Mix", Some("packs = 2.0"), "unknown field"),
        // 6. A self-intersecting polygon.
        ("[7800.0, 6500.0], [7800.0, 6100.0]", "[7800.0, 5500.0], [7800.0, 6100.0]", "layout.Fixed.islands[0] (\"breakwater\")", Some("[[layout.Fixed.islands]]"), "crosses itself"),
        // 7. A route across an obstacle.
        ("[4500.0, 5450.0]", "[3500.0, 4300.0]", "layout.Fixed.route[1]", Some("route = "), "runs within the HVU's radius"),
        // 8. A waypoint outside the sea.
        ("[6500.0, 5600.0]]", "[16500.0, 5600.0]]", "layout.Fixed.route[2]", Some("route = "), "outside the sea"),
        // 9. A tactic mix that weighs nothing.
        ("pack = 2.0\ndecoy_flank = 2.0\nevasive_charge = 1.0\nadaptive = 1.0", "pack = 0.0", "opponent.Mix", Some("[opponent.Mix]"), "not all 0"),
        // 10. A time limit the HVU cannot make.
        ("time_limit_factor = 1.2", "time_limit_factor = 1.2\ntime_limit_s = 300.0", "hvu.time_limit_s", Some("time_limit_s = 300.0"), "the HVU needs"),
        // 11. A polygon with too few points.
        ("points = [[7200.0, 6000.0], [7900.0, 6000.0], [7900.0, 6500.0], [7800.0, 6500.0], [7800.0, 6100.0], [7200.0, 6100.0]]", "points = [[7200.0, 6000.0], [7900.0, 6000.0]]", "layout.Fixed.islands[0]", Some("[[layout.Fixed.islands]]"), "at least 3 points"),
        // 12. A missing GeoJSON file.
        ("path = \"coast.geojson\"", "path = \"no-such-coast.geojson\"", "layout.Fixed.geojson[0]", Some("[[layout.Fixed.geojson]]"), "cannot read"),
        // 13. A route with one waypoint.
        ("route = [[2500.0, 5500.0], [4500.0, 5450.0], [6500.0, 5600.0]]", "route = [[2500.0, 5500.0]]", "layout.Fixed.route", Some("route = "), "at least two waypoints"),
        // 14. A missing field.
        ("substeps = 1\n", "", "", None, "missing field `substeps`"),
    ];
    for (from, to, field, line, says) in cases {
        let result = harbour_with(from, to);
        eprintln!("{}", result.as_ref().unwrap_err());
        refused(result, field, line.map(|l| (from, to, l)), says);
    }
}

#[test]
fn a_spawn_area_on_land_an_island_outside_the_sea_and_a_bad_geojson_are_refused() {
    // The spawn area pointed north, into the mainland.
    refused(
        harbour_with(
            "attacker_bearing_deg = [75.0, 105.0]",
            "attacker_bearing_deg = [-5.0, 5.0]",
        ),
        "spawn",
        Some((
            "attacker_bearing_deg = [75.0, 105.0]",
            "attacker_bearing_deg = [-5.0, 5.0]",
            "[spawn]",
        )),
        "is land or outside the sea",
    );
    // A rock with no radius.
    refused(
        harbour_with("radius_m = 30.0 }", "radius_m = 0.0 }"),
        "layout.Fixed.rocks[0]",
        Some(("radius_m = 30.0 }", "radius_m = 0.0 }", "rocks = ")),
        "radius_m > 0",
    );
    // An island partly outside the sea.
    refused(
        harbour_with(
            "[[7200.0, 6000.0], [7900.0, 6000.0], [7900.0, 6500.0], [7800.0, 6500.0], [7800.0, 6100.0], [7200.0, 6100.0]]",
            "[[17200.0, 6000.0], [17900.0, 6000.0], [17900.0, 6500.0]]",
        ),
        "layout.Fixed.islands[0]",
        None,
        "wholly outside the sea",
    );
    // GeoJSON that holds a line, not land.
    let dir = tempfile_dir("line");
    std::fs::write(
        dir.join("coast.geojson"),
        r#"{"type":"Feature","properties":{},"geometry":{"type":"LineString","coordinates":[[16.4,43.5],[16.41,43.5]]}}"#,
    )
    .unwrap();
    let text = std::fs::read_to_string(harbour()).unwrap();
    let e = Scenario::parse(&text, "harbour.toml", &dir).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("layout.Fixed.geojson[0]"));
    assert!(e.to_string().contains("is a LineString"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
    // An unknown name that is no file.
    let e = Scenario::resolve("9v9").unwrap_err();
    assert!(e.to_string().contains("neither a built-in scenario"), "{e}");
}

#[test]
fn a_scenario_with_more_boats_than_the_service_takes_is_refused() {
    let s = Scenario::resolve("6v5").unwrap();
    let e = s.check_limits(4, 16).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("num_escorts"));
    assert!(e.to_string().contains("at most 4"), "{e}");
    assert!(s.check_limits(16, 16).is_ok());
}

#[test]
fn every_committed_scenario_file_loads() {
    let mut seen = 0;
    for dir in ["", "examples", "validation", "training"] {
        for entry in std::fs::read_dir(scenarios_dir().join(dir)).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let s = Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"));
                Env::new(s.config, 1).unwrap();
                seen += 1;
            }
        }
    }
    // Five presets, two examples, six validation and twelve training layouts.
    assert_eq!(seen, 25);
}

#[test]
fn a_mix_draws_each_episode_s_scenario_by_weight_from_its_seed() {
    let harbour = harbour().display().to_string();
    let mix = sim::ScenarioMix::parse(&format!("4v3:3, {harbour}")).unwrap();
    assert_eq!(mix.parts.len(), 2);
    assert_eq!(mix.parts[1].1, 1.0);
    assert_eq!(mix.first().name(), "4v3");
    let mut harbours = 0;
    for seed in 0..4_000u64 {
        let picked = mix.pick(seed);
        assert_eq!(picked, mix.pick(seed), "the same seed, the same scenario");
        if picked.name == "harbour-approach" {
            harbours += 1;
        }
    }
    // Weight 1 of 4: about 1,000 of 4,000 (binomial sd 27).
    assert!((900..1100).contains(&harbours), "{harbours}");
    // One swarm size per run; a weight must be positive.
    let e = sim::ScenarioMix::parse("4v3,6v5").unwrap_err();
    assert_eq!(e.field.as_deref(), Some("num_escorts"), "{e}");
    assert!(sim::ScenarioMix::parse("4v3:0").is_err());
    assert!(sim::ScenarioMix::parse("").is_err());
}

#[test]
fn a_file_that_extends_a_built_in_scenario_changes_only_what_it_says() {
    let path = scenarios_dir().join("examples/island-pass.toml");
    let s = Scenario::load(&path).unwrap();
    let mut expected = Preset::V4v3.config();
    expected.name = "island-pass".into();
    expected.hvu.speed_mps = 5.0;
    expected.spawn.attacker_bearing_deg = Some([20.0, 70.0]);
    expected.layout = s.config.layout.clone();
    expected.opponent = s.config.opponent;
    assert_eq!(s.config, expected);
    assert!(matches!(s.config.layout, sim::LayoutConfig::Fixed(_)));
    assert!(
        matches!(s.config.opponent, sim::OpponentConfig::Mix(m) if m.pack == 1.0 && m.straight_charge == 0.0)
    );
    Env::new(s.config, 3).unwrap();
    // A mistake in such a file is placed in it; a base that is not there is named.
    let text = std::fs::read_to_string(&path).unwrap();
    let dir = path.parent().unwrap();
    let e = Scenario::parse(
        &text.replace("speed_mps = 5.0", "speed_mps = -5.0"),
        "pass.toml",
        dir,
    )
    .unwrap_err();
    assert_eq!(e.field.as_deref(), Some("hvu.speed_mps"), "{e}");
    assert_eq!(
        e.place.map(|p| p.0),
        Some(line_of(&text, "speed_mps = 5.0")),
        "{e}"
    );
    let e = Scenario::parse(
        &text.replace("speed_mps = 5.0", "sped_mps = 5.0"),
        "pass.toml",
        dir,
    )
    .unwrap_err();
    assert!(e.to_string().contains("unknown field `sped_mps`"), "{e}");
    assert_eq!(
        e.place.map(|p| p.0),
        Some(line_of(&text, "speed_mps = 5.0")),
        "{e}"
    );
    let e = Scenario::parse(&text.replace("\"4v3\"", "\"9v9\""), "pass.toml", dir).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("extends"), "{e}");
    assert!(e.to_string().contains("neither a built-in scenario"), "{e}");
}

#[test]
fn attackers_find_their_way_around_a_coast_to_an_undefended_hvu() {
    // A coast's bounding circle spans the sea; steering around it (as around
    // a rock) would take the raid away from the HVU for good.
    let s = Scenario::load(&scenarios_dir().join("validation/coastal-transit.toml")).unwrap();
    for tactic in [sim::Tactic::StraightCharge, sim::Tactic::Pack] {
        let mut cfg = s.config.clone();
        cfg.opponent = sim::OpponentConfig::Rule(tactic);
        let mut destroyed = 0;
        for seed in 0..10u64 {
            let mut env = Env::new(cfg.clone(), seed).unwrap();
            let mut ctrl = Baseline::NoEscorts.build(&cfg, seed);
            if sim::run_episode(&mut env, ctrl.as_mut()).outcome == Some(sim::Outcome::HvuDestroyed)
            {
                destroyed += 1;
            }
        }
        assert!(
            destroyed >= 9,
            "{tactic:?}: the HVU destroyed in only {destroyed} of 10"
        );
    }
}

#[test]
fn ranges_draw_attackers_speeds_and_current_per_episode() {
    let path = scenarios_dir().join("examples/island-pass.toml");
    let text = std::fs::read_to_string(&path).unwrap()
        + "\n[randomize]\nnum_attackers = [2, 4]\nattacker_max_speed_mps = [14.0, 18.0]\n\
           hvu_speed_mps = [4.0, 6.0]\ncurrent_mps = [0.2, 1.0]\n";
    let s = Scenario::parse(&text, "ranges.toml", path.parent().unwrap()).unwrap();
    let mut counts = std::collections::BTreeSet::new();
    let mut speeds = Vec::new();
    for seed in 0..40u64 {
        let mut env = Env::new(s.config.clone(), seed).unwrap();
        let cfg = env.config().clone();
        assert_eq!(env.world().attackers.len(), cfg.num_attackers);
        assert!((2..=4).contains(&cfg.num_attackers));
        assert!((14.0..=18.0).contains(&cfg.attacker.max_speed_mps));
        assert!((4.0..=6.0).contains(&cfg.hvu.speed_mps));
        let current = env.world().current.length();
        assert!((0.2..=1.0001).contains(&current), "current {current}");
        counts.insert(cfg.num_attackers);
        speeds.push(cfg.attacker.max_speed_mps);
        // The same seed draws the same episode, after another one too.
        env.reset(seed + 1000);
        env.reset(seed);
        assert_eq!(env.config(), &cfg);
        let mut ctrl = Baseline::Scripted.build(&cfg, seed);
        let summary = sim::run_episode(&mut env, ctrl.as_mut());
        assert_eq!(summary.attackers as usize, cfg.num_attackers);
    }
    assert_eq!(counts.len(), 3, "{counts:?}");
    assert!(speeds.iter().any(|v| *v < 15.0) && speeds.iter().any(|v| *v > 17.0));
    // A range the wrong way round is refused with its field.
    let e = Scenario::parse(
        &text.replace("num_attackers = [2, 4]", "num_attackers = [4, 2]"),
        "ranges.toml",
        path.parent().unwrap(),
    )
    .unwrap_err();
    assert_eq!(e.field.as_deref(), Some("randomize.num_attackers"), "{e}");
    assert!(e.place.is_some(), "{e}");
}

#[test]
fn attackers_spawn_in_a_polygon_and_escorts_start_where_the_file_says() {
    let path = scenarios_dir().join("examples/island-pass.toml");
    let dir = path.parent().unwrap();
    let base = std::fs::read_to_string(&path).unwrap();
    let area = "[[6500.0, 6500.0], [8500.0, 6500.0], [8500.0, 8000.0], [6500.0, 8000.0]]";
    let text = base.replace(
        "attacker_bearing_deg = [20.0, 70.0]",
        &format!(
            "attacker_area = {area}\nescort_offsets_m = [[400.0, 0.0], [-300.0, 200.0], [-300.0, -200.0]]"
        ),
    );
    let s = Scenario::parse(&text, "area.toml", dir).unwrap();
    for seed in 0..20u64 {
        let env = Env::new(s.config.clone(), seed).unwrap();
        let w = env.world();
        for a in &w.attackers {
            let p = a.boat.position;
            assert!(
                (6500.0..=8500.0).contains(&p.x) && (6500.0..=8000.0).contains(&p.y),
                "{p:?}"
            );
        }
        // The route's first leg heads east-north-east: 400 m ahead of the
        // HVU is escort 0; escort 3 is on the ring.
        let (hvu, heading) = (w.hvu.boat.position, w.hvu.boat.heading);
        let ahead = hvu + parry2d::math::Vector::from_angle(heading) * 400.0;
        assert!(w.escorts[0].position.distance(ahead) < 1.0);
        assert!((w.escorts[3].position.distance(hvu) - 350.0).abs() < 1.0);
    }
    // An area that crosses itself, or one that is all land, is refused.
    let crossed = "[[6500.0, 6500.0], [8500.0, 8000.0], [8500.0, 6500.0], [6500.0, 8000.0]]";
    let e = Scenario::parse(&text.replace(area, crossed), "area.toml", dir).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("spawn.attacker_area"), "{e}");
    assert!(e.to_string().contains("crosses itself"), "{e}");
    let on_land = "[[4700.0, 5500.0], [5300.0, 5500.0], [5300.0, 5700.0], [4700.0, 5700.0]]";
    let e = Scenario::parse(&text.replace(area, on_land), "area.toml", dir).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("spawn"), "{e}");
    assert!(e.to_string().contains("the polygon attacker_area"), "{e}");
}
