//! `plot`: a recorded episode becomes a PNG of its trajectories, and the
//! interceptions it marks are the neutralizations of the recording.

use sim::Baseline;
use sim::Opponent;
use sim_client::record::{self, RecordConfig};
use sim_client::runner::ControllerKind;
use wire::log::{self as replay, Decode};

fn png_size(bytes: &[u8]) -> (u32, u32) {
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "a PNG signature");
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    (be(&bytes[16..20]), be(&bytes[20..24]))
}

#[tokio::test]
async fn a_full_episode_plots_with_its_interceptions() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("one.mcap");
    let cfg = RecordConfig {
        scenario: sim::Scenario::resolve(sim::Preset::V4v3.name()).unwrap(),
        opponents: Opponent::parse_list("pack").unwrap(),
        episodes: 1,
        seed: 1,
        controller: ControllerKind::Baseline(Baseline::Scripted),
        max_ticks: None,
        progress: false,
        attention: None,
        planner: None,
    };
    let done = record::run(&cfg, &mcap, None).await.unwrap();
    let rec = replay::read_file(&mcap, Decode::WithoutScenes).unwrap();
    let ep = &rec.episodes[0];
    let cuts = sim_client::plot::interceptions(ep);
    assert_eq!(cuts.len() as u32, done[0].summary.neutralized);
    assert!(
        !cuts.is_empty(),
        "the scripted escort intercepts some of a pack"
    );
    for c in &cuts {
        assert!(c.tick > 0 && c.tick <= done[0].summary.steps);
    }
    let png = dir.path().join("one.png");
    sim_client::plot::trajectories(ep, &png, 800).unwrap();
    let bytes = std::fs::read(&png).unwrap();
    let (w, h) = png_size(&bytes);
    assert_eq!(w, 800);
    assert!(h >= 800);
    assert!(
        bytes.len() > 20_000,
        "a drawn picture, not a blank one: {} bytes",
        bytes.len()
    );
}

#[test]
fn a_latency_plot_is_drawn() {
    let mut h = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 60_000_000, 3).unwrap();
    for us in [500u64, 800, 1200, 5000, 250_000] {
        h.record(us).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("lat.png");
    let series = [charts::LatencySeries {
        label: "measured".into(),
        hist: &h,
    }];
    charts::latency(&series, 200.0, "test", &png).unwrap();
    assert_eq!(png_size(&std::fs::read(&png).unwrap()), (1100, 700));
}
