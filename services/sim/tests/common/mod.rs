//! Helpers shared by the simulator's test files.

use temu_sim::{Episode, EventSeq, SimConfig, Simulator};

/// The first `n` episodes of robot 0 under `seed`, default config, event seqs assigned.
pub fn episodes(n: usize, seed: u64) -> Vec<Episode> {
    let sim = Simulator::new(SimConfig::default(), seed, 0).unwrap();
    let mut seq = EventSeq::default();
    sim.plans()
        .take(n)
        .map(|p| {
            let mut e = sim.generate(&p);
            seq.assign(&mut e);
            e
        })
        .collect()
}
