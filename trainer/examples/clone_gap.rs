//! Where a clone departs from its teacher on the states it reaches itself:
//! the checkpoint's deterministic episodes, each tick labelled with the
//! teacher's answer (as a DAgger round labels them), the action error per
//! dimension split by what the teacher ordered there: full thrust or
//! rudder (the label at +-1) or an order inside the helm's linear zone.
//!
//! `cargo run --release -p trainer --example clone_gap -- CHECKPOINT [EPISODES]`

use candle_core::Device;
use sim::{episode_seed, Opponent, Outcome, Preset};
use trainer::rollout::{Controller, EpisodeSpec, Fleet, Teacher};

/// Error statistics of one action dimension in one regime of the label.
#[derive(Default)]
struct Cell {
    n: u64,
    abs: f64,
    sq: f64,
    far: u64,
    opposite: u64,
}

impl Cell {
    fn add(&mut self, action: f32, label: f32) {
        let e = f64::from(action - label);
        self.n += 1;
        self.abs += e.abs();
        self.sq += e * e;
        self.far += u64::from(e.abs() > 0.25);
        self.opposite += u64::from(action * label < 0.0 && label.abs() > 0.05);
    }

    fn row(&self, name: &str, total: u64) {
        let n = self.n.max(1) as f64;
        println!(
            "| {name} | {:.1}% | {:.4} | {:.4} | {:.2}% | {:.2}% |",
            100.0 * self.n as f64 / total.max(1) as f64,
            self.abs / n,
            self.sq / n,
            100.0 * self.far as f64 / n,
            100.0 * self.opposite as f64 / n
        );
    }
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .ok_or_else(|| anyhow::anyhow!("usage: clone_gap CHECKPOINT [EPISODES]"))?;
    let episodes: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(60);
    let ck = policy::checkpoint::load(dir.as_ref(), &Device::Cpu)?;
    let specs = (0..episodes)
        .map(|k| EpisodeSpec {
            opponent: Opponent::all()[(k % 6) as usize],
            seed: episode_seed(4242, k),
            controller: Controller::Policy,
            record: true,
            labeller: Some(Teacher::labeller()),
        })
        .collect();
    let mut fleet = Fleet::new(&Preset::V4v3.config(), 16);
    // [dimension][saturated, linear zone]
    let mut cells: [[Cell; 2]; 2] = Default::default();
    let (mut wins, mut eps) = (0, 0);
    fleet.run_all(specs, &ck.policy, |f| {
        eps += 1;
        wins += usize::from(f.summary.outcome == Some(Outcome::Success));
        let Some(ep) = f.stored else { return };
        let Some(labels) = ep.labels else { return };
        for (i, (a, l)) in ep.actions.iter().zip(&labels).enumerate() {
            let saturated = usize::from(l.abs() < 0.999);
            cells[i % 2][saturated].add(*a, *l);
        }
    })?;
    println!(
        "checkpoint {} on {eps} of its own 4v3 episodes (seeds 4242, won {wins}), labelled by its teacher",
        ck.manifest.version
    );
    println!();
    println!("| action, label | share of ticks | mean abs error | mean sq error | error > 0.25 | opposite sign |");
    println!("|---|---|---|---|---|---|");
    for (d, name) in ["thrust", "rudder"].iter().enumerate() {
        let total = cells[d][0].n + cells[d][1].n;
        cells[d][0].row(&format!("{name}, at +-1"), total);
        cells[d][1].row(&format!("{name}, linear zone"), total);
    }
    Ok(())
}
