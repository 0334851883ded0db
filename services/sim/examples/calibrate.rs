//! Prints label statistics of the physics alone (no sensor rendering) for
//! tuning: `cargo run --release -p temu-sim --example calibrate -- 2000
//! [CONFIG.toml [OUT.csv]] [--seed S] [--robot R]`. CONFIG is a simulator
//! config as `temu sim --config` takes it (TOML; unset fields keep their
//! defaults); OUT gets one row per labelled episode — robot, episode, object,
//! command, pose, lever arm, friction, actual force, shake, label and the
//! four oracles (full-information, observable, observable for an unseen
//! object, observable without the lever arm) — for analysing what decides
//! the label. The physics is seed S's
//! (default 1) robot R's (default 0): with `--seed 0` the rows are the
//! episodes of robot `r0` in `temu sim --seed 0` with the same config (an
//! empty CONFIG such as `/dev/null` is the default simulator), so
//! `temu-models crossval --unseen-oracle OUT.csv` can score that archive's
//! windows against the unseen-object oracle (it checks the full oracle of
//! every row against the dataset's).
use std::io::Write;

use temu_sim::physics;
use temu_sim::{leave_one_out_majority, SimConfig, Simulator};

fn usage(msg: &str) -> ! {
    eprintln!("calibrate: {msg}\nusage: calibrate [EPISODES [CONFIG.toml [OUT.csv]]] [--seed S] [--robot R]");
    std::process::exit(2)
}

fn main() {
    let mut positional = Vec::new();
    let (mut seed, mut robot) = (1u64, 0u64);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seed" | "--robot" => {
                let v = args.next().unwrap_or_else(|| usage(&format!("{a} needs a value")));
                let v: u64 = v.parse().unwrap_or_else(|_| usage(&format!("{a}: {v:?} is not a non-negative integer")));
                if a == "--seed" { seed = v } else { robot = v }
            }
            _ if a.starts_with("--") => usage(&format!("unknown option {a}")),
            _ => positional.push(a),
        }
    }
    let n: u64 = match positional.first() {
        Some(v) => v.parse().unwrap_or_else(|_| usage(&format!("EPISODES: {v:?} is not a count"))),
        None => 1000,
    };
    let cfg: SimConfig = match positional.get(1) {
        Some(path) => {
            let text = std::fs::read_to_string(path).unwrap_or_else(|e| usage(&format!("{path}: {e}")));
            toml::from_str(&text).unwrap_or_else(|e| usage(&format!("{path}: not a simulator config: {e}")))
        }
        None => SimConfig::default(),
    };
    let mut csv = positional.get(2).map(|p| {
        let file = std::fs::File::create(p).unwrap_or_else(|e| usage(&format!("{p}: {e}")));
        let mut f = std::io::BufWriter::new(file);
        writeln!(f, "robot,episode,object,mass_kg,force_level_n,pose,lever_arm_m,friction,actual_force_n,shake_accel_mps2,unstable,oracle,observable_oracle,unseen_object_oracle,lever_blind_oracle").unwrap();
        f
    });
    let sim = Simulator::new(cfg.clone(), seed, robot).unwrap_or_else(|e| usage(&format!("simulator config: {e}")));
    let mut counts = [0u64; 4];
    let mut by_force = std::collections::BTreeMap::<u64, (u64, u64)>::new();
    let mut by_pose = std::collections::BTreeMap::<u8, (u64, u64)>::new();
    let mut oracle_right = 0u64;
    let mut observable_right = 0u64;
    let mut unseen_right = 0u64;
    let mut lever_blind_right = 0u64;
    let mut labelled = 0u64;
    // (object, command bits, unstable) of each labelled episode.
    let mut cells: Vec<(usize, u64, bool)> = Vec::new();
    for plan in sim.plans().take(n as usize) {
        let (h, shake) = sim.hidden(&plan);
        let traj = physics::simulate(&h, &cfg, &plan.timing, shake);
        let o = traj.tallies[2].outcome(&cfg.physics);
        let idx = match o { None => 0, Some(temu_schemas::Outcome::Pass) => 1, Some(temu_schemas::Outcome::Slip) => 2, Some(temu_schemas::Outcome::Drop) => 3 };
        counts[idx] += 1;
        if let Some(o) = o {
            labelled += 1;
            cells.push((plan.object, plan.force_level_n.to_bits(), o.is_unstable()));
            let e = by_force.entry(plan.force_level_n as u64).or_default();
            e.0 += 1; e.1 += o.is_unstable() as u64;
            let e = by_pose.entry(plan.pose).or_default();
            e.0 += 1; e.1 += o.is_unstable() as u64;
            let (full, observable) = sim.oracles(&plan, &h, &traj);
            if (full.unwrap() >= 0.5) == o.is_unstable() { oracle_right += 1; }
            if (observable.unwrap() >= 0.5) == o.is_unstable() { observable_right += 1; }
            let unseen = sim.unseen_object_oracle(&plan, &h, &traj);
            if (unseen.unwrap() >= 0.5) == o.is_unstable() { unseen_right += 1; }
            let lever_blind = sim.lever_blind_oracle(&plan, &h, &traj);
            if (lever_blind.unwrap() >= 0.5) == o.is_unstable() { lever_blind_right += 1; }
            if let Some(f) = csv.as_mut() {
                writeln!(f, "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}", robot, plan.index, h.object.name, h.object.mass_kg, plan.force_level_n, plan.pose,
                    h.lever_arm_m(), h.friction, h.actual_force_n, shake.accel_mps2, o.is_unstable() as u8,
                    full.unwrap(), observable.unwrap(), unseen.unwrap(), lever_blind.unwrap()).unwrap();
            }
        }
    }
    if let Some(mut f) = csv { f.flush().expect("CSV write"); }
    println!("seed {seed} robot {robot}: n={n} before_stability={} pass={} slip={} drop={}", counts[0], counts[1], counts[2], counts[3]);
    println!("labelled: pass {:.1}% slip {:.1}% drop {:.1}%  (PoseIt 62.4/25.7/11.8); failed before stability {:.1}% (PoseIt ~9%)",
        100.0 * counts[1] as f64 / labelled as f64, 100.0 * counts[2] as f64 / labelled as f64, 100.0 * counts[3] as f64 / labelled as f64,
        100.0 * counts[0] as f64 / n as f64);
    println!(
        "oracle accuracy {:.3}, observable oracle {:.3}, observable oracle of an unseen object {:.3}, without the lever arm {:.3}",
        oracle_right as f64 / labelled as f64,
        observable_right as f64 / labelled as f64,
        unseen_right as f64 / labelled as f64,
        lever_blind_right as f64 / labelled as f64,
    );
    println!(
        "label from the majority of the other episodes with the same command {:.3}, object + command {:.3}",
        leave_one_out_majority(&cells.iter().map(|c| (c.1, c.2)).collect::<Vec<_>>()),
        leave_one_out_majority(&cells.iter().map(|c| ((c.0, c.1), c.2)).collect::<Vec<_>>()),
    );
    for (f, (a, u)) in by_force { println!("  F{f}: unstable {:.2} of {a}", u as f64 / a as f64); }
    for (p, (a, u)) in by_pose { print!(" p{p}:{:.2}", u as f64 / a as f64); }
    println!();
}

