//! End to end through the real `temu` binary: `temu sim` writes an archive
//! that reads back equal to what the simulator produced, byte-identically for
//! a seed, and bad input is refused with a clear error and nothing overwritten.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use temu_archive::Archive;
use temu_schemas::keys::RobotId;
use temu_schemas::{Message, Stream};
use temu_sim::{EventSeq, SimConfig, Simulator};

/// The `temu` binary built by this `cargo test` (target/<profile>/temu).
fn temu_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    let dir = exe.parent().and_then(Path::parent).expect("target/<profile>");
    let bin = dir.join(format!("temu{}", std::env::consts::EXE_SUFFIX));
    assert!(bin.exists(), "{} not built: run the workspace tests (cargo test --workspace)", bin.display());
    bin
}

fn temu(args: &[&str]) -> Output {
    Command::new(temu_bin()).args(args).env("RUST_LOG", "warn").output().expect("run temu")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn files(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}

#[test]
fn archive_reads_back_equal_to_the_simulation() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("a");
    let o = temu(&["sim", "--episodes", "3", "--seed", "5", "--robots", "2", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "temu sim failed: {}", stderr(&o));

    let archive = Archive::open(&out).unwrap();
    let robots = archive.robots().unwrap();
    assert_eq!(robots, vec![RobotId::new("r0").unwrap(), RobotId::new("r1").unwrap()]);
    for (r, robot) in robots.iter().enumerate() {
        let sim = Simulator::new(SimConfig::default(), 5, r as u64).unwrap();
        let mut seq = EventSeq::default();
        let mut expected: Vec<Message> = Vec::new();
        let mut records = Vec::new();
        for plan in sim.plans().take(3) {
            let mut ep = sim.generate(&plan);
            seq.assign(&mut ep);
            expected.extend(ep.messages);
            records.push(ep.record);
        }
        assert_eq!(archive.streams(robot), Stream::ALL.to_vec());
        for stream in Stream::ALL {
            let want: Vec<&Message> = expected.iter().filter(|m| m.stream() == stream).collect();
            let got = archive.read_stream(robot, stream).unwrap();
            assert_eq!(got.len(), want.len(), "{robot}/{stream}: message count");
            assert!(got.iter().zip(&want).all(|(g, w)| g == *w), "{robot}/{stream}: messages differ");
            let count = archive.manifest().robots[robot.as_str()].streams[stream.name()];
            assert_eq!(count.messages, want.len() as u64);
        }
        assert_eq!(archive.read_episodes(robot).unwrap(), records);
    }
    // Robots under one seed are independent.
    let a = archive.read_stream(&robots[0], Stream::ForceTorque).unwrap();
    let b = archive.read_stream(&robots[1], Stream::ForceTorque).unwrap();
    assert_ne!(a[..100], b[..100]);
}

#[test]
fn same_seed_gives_byte_identical_archives() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("c"));
    for (dir, seed) in [(&a, "9"), (&b, "9"), (&c, "10")] {
        let o = temu(&["sim", "--episodes", "2", "--seed", seed, "--out", dir.to_str().unwrap()]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let fa = files(&a);
    assert_eq!(fa, files(&b));
    assert!(fa.iter().any(|p| p.ends_with("manifest.json")));
    assert!(fa.iter().any(|p| p.starts_with("episodes")));
    for f in &fa {
        assert_eq!(std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap(), "{} differs", f.display());
    }
    let tactile = Path::new("robot=r0/stream=tactile/part-000000.parquet");
    assert_ne!(std::fs::read(a.join(tactile)).unwrap(), std::fs::read(c.join(tactile)).unwrap());
}

#[test]
fn bad_input_is_refused_clearly_and_nothing_is_overwritten() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let out_s = out.to_str().unwrap();

    let o = temu(&["sim", "--episodes", "0", "--out", out_s]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--episodes"), "{}", stderr(&o));
    assert!(!out.exists(), "nothing is created for a refused run");

    let o = temu(&["sim", "--episodes", "1", "--out", out_s, "--frobnicate"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--frobnicate"), "{}", stderr(&o));

    let cfg = tmp.path().join("bad.toml");
    std::fs::write(&cfg, "[rates]\nft_hz = -5.0\n").unwrap();
    let o = temu(&["sim", "--episodes", "1", "--out", out_s, "--config", cfg.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("rates.ft_hz") && stderr(&o).contains("bad.toml"), "{}", stderr(&o));

    std::fs::write(&cfg, "[rates]\nft_hzz = 100.0\n").unwrap();
    let o = temu(&["sim", "--episodes", "1", "--out", out_s, "--config", cfg.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("ft_hzz"), "unknown keys are named: {}", stderr(&o));

    let o = temu(&["sim", "--episodes", "1", "--out", out_s, "--config", "/nonexistent/sim.toml"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("/nonexistent/sim.toml"), "{}", stderr(&o));

    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), b"precious").unwrap();
    let o = temu(&["sim", "--episodes", "1", "--out", out_s]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not empty"), "{}", stderr(&o));
    assert_eq!(files(&out), vec![PathBuf::from("keep.txt")]);
    assert_eq!(std::fs::read(out.join("keep.txt")).unwrap(), b"precious");

    let o = temu(&["archive", "info", tmp.path().to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("manifest.json"), "{}", stderr(&o));
}

#[test]
fn a_good_config_file_changes_the_output() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("sim.toml");
    std::fs::write(&cfg, "[resolutions.tactile]\nwidth = 16\nheight = 12\n\n[rates]\nft_hz = 50.0\n").unwrap();
    let out = tmp.path().join("a");
    let o = temu(&["sim", "--episodes", "1", "--out", out.to_str().unwrap(), "--config", cfg.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let archive = Archive::open(&out).unwrap();
    let robot = RobotId::new("r0").unwrap();
    let tactile = archive.read_stream(&robot, Stream::Tactile).unwrap();
    let frame = tactile[0].as_image().unwrap();
    assert_eq!((frame.width, frame.height, frame.data.len()), (16, 12, 16 * 12 * 3));
    let ft = archive.read_stream(&robot, Stream::ForceTorque).unwrap();
    assert_eq!(ft[1].header().stamp_ns - ft[0].header().stamp_ns, 20_000_000);
    let o = temu(&["archive", "info", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("| r0 | tactile |"));
}
