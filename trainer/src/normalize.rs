//! Observation normalization statistics, measured once on the warm-start
//! data and carried in every checkpoint's manifest (the service standardizes
//! with them; the adversary part is also the reference for the anomaly flag).

use policy::encoding::{FeatureStats, Normalization, TickFeatures};

#[derive(Default)]
struct Moments {
    n: f64,
    sum: Vec<f64>,
    sq: Vec<f64>,
}

impl Moments {
    fn add(&mut self, row: &[f32]) {
        if self.sum.is_empty() {
            self.sum = vec![0.0; row.len()];
            self.sq = vec![0.0; row.len()];
        }
        self.n += 1.0;
        for (i, v) in row.iter().enumerate() {
            self.sum[i] += f64::from(*v);
            self.sq[i] += f64::from(*v) * f64::from(*v);
        }
    }

    fn stats(&self, len: usize) -> FeatureStats {
        if self.n < 2.0 {
            return FeatureStats::identity(len);
        }
        let mean: Vec<f32> = self.sum.iter().map(|s| (s / self.n) as f32).collect();
        let std = self
            .sq
            .iter()
            .zip(&self.sum)
            .map(|(q, s)| {
                let m = s / self.n;
                // A constant feature keeps unit scale instead of dividing by ~0.
                ((q / self.n - m * m).max(0.0).sqrt() as f32).max(1e-2)
            })
            .collect();
        FeatureStats { mean, std }
    }
}

/// Per-feature mean and deviation of every element of every modality in `ticks`.
pub fn measure<'a>(ticks: impl IntoIterator<Item = &'a TickFeatures>) -> Normalization {
    use policy::encoding::*;
    let [mut ego, mut radar, mut optical, mut friendly, mut threats, mut tactical, mut adversary] =
        std::array::from_fn(|_| Moments::default());
    for t in ticks {
        t.adversary.iter().for_each(|r| adversary.add(r));
        for e in &t.escorts {
            ego.add(&e.ego);
            e.radar.iter().for_each(|r| radar.add(r));
            e.optical.iter().for_each(|r| optical.add(r));
            e.friendly.iter().for_each(|r| friendly.add(r));
            e.threats.iter().for_each(|r| threats.add(r));
            tactical.add(&e.tactical);
        }
    }
    Normalization {
        ego: ego.stats(EGO_FEATURES),
        radar: radar.stats(RADAR_FEATURES),
        optical: optical.stats(OPTICAL_FEATURES),
        friendly: friendly.stats(FRIENDLY_FEATURES),
        threats: threats.stats(THREAT_FEATURES),
        tactical: tactical.stats(TACTICAL_FEATURES),
        adversary: adversary.stats(ADVERSARY_FEATURES),
    }
}
