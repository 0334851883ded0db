//! How the simulated grasps slip during the shake, by stability outcome: how
//! many stick–slip intervals, how long in total, the longest (physics alone,
//! robot 0 of `temu sim --seed SEED`):
//! `cargo run --release -p temu-sim --example slip_stats -- 600 3`.
use temu_sim::physics;
use temu_sim::{SimConfig, Simulator};

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(600);
    let seed: u64 = std::env::args().nth(2).and_then(|a| a.parse().ok()).unwrap_or(3);
    let cfg = SimConfig::default();
    let sim = Simulator::new(cfg.clone(), seed, 0).unwrap();
    let mut rows = vec![];
    let mut speeds_mm_s: Vec<f64> = vec![];
    for plan in sim.plans().take(n) {
        let (h, shake) = sim.hidden(&plan);
        let traj = physics::simulate(&h, &cfg, &plan.timing, shake);
        let Some(o) = traj.tallies[2].outcome(&cfg.physics) else { continue };
        let t0 = plan.timing.phase_start_ns(2);
        let t1 = plan.timing.phase_start_ns(3);
        let mut intervals = vec![];
        let mut start: Option<i64> = None;
        let mut dropped_at = None;
        let mut slid = 0.0f64;
        for (i, s) in traj.samples.iter().enumerate() {
            let t = plan.timing.start_ns + i as i64 * physics::DT_NS;
            if t < t0 || t >= t1 { continue; }
            if s.slip.slipping && start.is_none() { start = Some(t); }
            if !s.slip.slipping { if let Some(a) = start.take() { intervals.push((a, t, slid)); } }
            if s.slip.slipping {
                slid += s.slip.slide_speed * 1e-3;
                if !s.slip.dropped && o.is_unstable() {
                    speeds_mm_s.push(s.slip.slide_speed * 1e3);
                }
            }
            if s.slip.dropped && dropped_at.is_none() { dropped_at = Some(t); }
        }
        if let Some(a) = start { intervals.push((a, t1, slid)); }
        let total: i64 = intervals.iter().map(|(a, b, _)| b - a).sum();
        let first = intervals.first().map(|(a, _, _)| (a - t0) / 1_000_000);
        let longest = intervals.iter().map(|(a, b, _)| b - a).max().unwrap_or(0) / 1_000_000;
        rows.push((o, intervals.len(), total / 1_000_000, first, longest, dropped_at.map(|d| (d - t0) / 1_000_000)));
    }
    for kind in [temu_schemas::Outcome::Pass, temu_schemas::Outcome::Slip, temu_schemas::Outcome::Drop] {
        let r: Vec<_> = rows.iter().filter(|r| r.0 == kind).collect();
        let with = r.iter().filter(|r| r.1 > 0).count();
        let mut tot: Vec<i64> = r.iter().map(|r| r.2).collect(); tot.sort();
        let mut cnt: Vec<usize> = r.iter().map(|r| r.1).collect(); cnt.sort();
        let mut lng: Vec<i64> = r.iter().map(|r| r.4).collect(); lng.sort();
        let q = |v: &Vec<i64>, f: f64| v.get(((v.len() as f64 - 1.0) * f) as usize).copied().unwrap_or(0);
        println!("{kind:?}: n={} with_slip={} intervals median {} p90 {}; slipping ms median {} p90 {} max {}; longest ms p50 {} p90 {} max {}",
            r.len(), with, cnt.get(cnt.len()/2).unwrap_or(&0), cnt.get(cnt.len()*9/10).unwrap_or(&0), q(&tot,0.5), q(&tot,0.9), q(&tot,1.0), q(&lng,0.5), q(&lng,0.9), q(&lng,1.0));
    }
    speeds_mm_s.sort_by(f64::total_cmp);
    let q = |f: f64| speeds_mm_s.get(((speeds_mm_s.len() as f64 - 1.0) * f) as usize).copied().unwrap_or(f64::NAN);
    println!(
        "slide speed while slipping in the shake of unstable episodes (per ms): p10 {:.2} p50 {:.2} p90 {:.2} p99 {:.2} mm/s",
        q(0.1), q(0.5), q(0.9), q(0.99)
    );
    println!("(outcome, intervals, slipping ms, first slip ms after the shake's start, longest ms, dropped at ms):");
    for r in rows.iter().filter(|r| r.0 != temu_schemas::Outcome::Pass).take(10) {
        println!("  {r:?}");
    }
    for r in rows.iter().filter(|r| r.0 == temu_schemas::Outcome::Pass && r.1 > 0).take(5) {
        println!("  {r:?}");
    }
}
