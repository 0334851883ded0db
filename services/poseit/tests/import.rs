//! PoseIt import on small synthetic PoseIt-layout trees.

use std::path::Path;

use temu_archive::Archive;
use temu_poseit::{import, ImportOptions, ImportReport};
use temu_schemas::keys::RobotId;
use temu_schemas::window::{FtInput, ImageInput, WindowSpec};
use temu_schemas::{EventKind, Message, Outcome, Phase, Stream};

const W: u32 = 16;
const H: u32 = 12;

fn jpeg(path: &Path, colour: [u8; 3]) {
    let img = image::RgbImage::from_pixel(W, H, image::Rgb(colour));
    img.save_with_format(path, image::ImageFormat::Jpeg).unwrap();
}

struct Folder<'a> {
    name: &'a str,
    t0: i64,
    stages: Option<&'a str>,
    labels: &'a str,
    side_cam: bool,
    empty_gripper: bool,
    bad_ft_row: bool,
}

/// A folder: 8 s episode from t0 (whole seconds); gelsight 4 frames per whole second
/// (sharing the stamp), rgb 2 per second at .25/.75, top/side 2 per second (whole s).
fn make(root: &Path, f: &Folder) {
    let d = root.join(f.name);
    std::fs::create_dir_all(&d).unwrap();
    let t0 = f.t0;
    let stages_default = format!(
        "stage,time\ngrasping,{}\npose,{}\nstability,{}\nretract,{}\nrelease,{}\nfin,{}\n",
        t0, t0 + 2, t0 + 4, t0 + 6, t0 + 7, t0 + 8
    );
    if let Some(s) = f.stages {
        let text = if s == "default" { stages_default } else { s.to_string() };
        std::fs::write(d.join("stages.csv"), text).unwrap();
    }
    std::fs::write(d.join("label.csv"), f.labels).unwrap();
    let mut ft = String::from("time,Fx,Fy,Fz,Tx,Ty,Tz\n");
    for i in 0..80 {
        ft += &format!("{:.2},{},0.1,-2.0,0.01,0.0,0.0\n", t0 as f64 + i as f64 * 0.1, 0.5 + i as f64 * 0.01);
        if f.bad_ft_row && i == 10 {
            ft += "oops,1,2\n";
        }
    }
    std::fs::write(d.join("f_t.csv"), ft).unwrap();
    let mut g = String::new();
    if !f.empty_gripper {
        g += "timestamp,left,right\n";
        for i in 0..40 {
            g += &format!("{:.2},0.02,0.021\n", t0 as f64 + i as f64 * 0.2);
        }
    }
    std::fs::write(d.join("gripper.csv"), g).unwrap();
    let mut r = String::from("time");
    for j in 1..=6 {
        r += &format!(",joint{j}_pos");
    }
    for j in 1..=6 {
        r += &format!(",joint{j}_vel");
    }
    r += ",effort1\n";
    for i in 0..80 {
        r += &format!("{:.2}", t0 as f64 + i as f64 * 0.1);
        for j in 0..12 {
            r += &format!(",{}", j as f64 * 0.1);
        }
        r += ",9\n";
    }
    std::fs::write(d.join("robot.csv"), r).unwrap();
    let gs = d.join("gelsight");
    std::fs::create_dir_all(&gs).unwrap();
    let mut idx = 0;
    for s in 0..8 {
        for _ in 0..4 {
            jpeg(&gs.join(format!("gelsight_{idx}_{}.jpg", t0 + s)), [200, 10, 10]);
            idx += 1;
        }
    }
    let rgb = d.join("rgb");
    std::fs::create_dir_all(&rgb).unwrap();
    for i in 0..16 {
        jpeg(&rgb.join(format!("rgb_{i}_{:.2}.jpg", t0 as f64 + 0.25 + i as f64 * 0.5)), [10, 200, 10]);
    }
    let mut cams = vec!["top_cam"];
    if f.side_cam {
        cams.push("side_cam");
    }
    for c in cams {
        let cd = d.join(c);
        std::fs::create_dir_all(&cd).unwrap();
        for i in 0..16 {
            jpeg(&cd.join(format!("{c}_{i}_{}.jpg", t0 + i / 2)), [10, 10, 200]);
        }
    }
    std::fs::create_dir_all(d.join("depth")).unwrap();
    std::fs::write(d.join("depth/depth_0_1.tif"), b"not imported").unwrap();
}

const LABELS_SLIP: &str = "phase,result\ngrasp,pass\npose,pass\nstability,slip\nretract,drop\n";
const LABELS_ODD: &str = "grasp,pass\npose,notpresent\nstability,wobble\nretract,pass\n";
const LABELS_PASS: &str = "phase,result\ngrasp,pass\npose,pass\nstability,pass\nretract,notpresent\n";

fn tree(root: &Path, with_late: bool) {
    make(root, &Folder { name: "mug_1613780000_F40_pose3", t0: 1613780000, stages: Some("default"), labels: LABELS_SLIP, side_cam: false, empty_gripper: true, bad_ft_row: true });
    make(root, &Folder { name: "cup_1613780100_F80_pose10", t0: 1613780100, stages: Some("default"), labels: LABELS_ODD, side_cam: true, empty_gripper: false, bad_ft_row: false });
    make(root, &Folder { name: "nostages_1613780150_F5_pose1", t0: 1613780150, stages: None, labels: LABELS_PASS, side_cam: true, empty_gripper: false, bad_ft_row: false });
    if with_late {
        make(root, &Folder { name: "box_1613780200_F15_pose0", t0: 1613780200, stages: Some("default"), labels: LABELS_PASS, side_cam: true, empty_gripper: false, bad_ft_row: false });
        // Unparsable name: ordered by its first stage time (after box).
        make(root, &Folder { name: "weird folder", t0: 1613780300, stages: Some("default"), labels: LABELS_SLIP, side_cam: true, empty_gripper: false, bad_ft_row: false });
    }
}

fn folder<'a>(r: &'a ImportReport, name: &str) -> &'a temu_poseit::FolderReport {
    r.folders.iter().find(|f| f.folder == name).unwrap_or_else(|| panic!("{name} not in report"))
}

fn has(ws: &[String], needle: &str) -> bool {
    ws.iter().any(|w| w.contains(needle))
}

#[test]
fn imports_quirky_tree() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    tree(&src, true);
    let out = tmp.path().join("arch");
    let mut opts = ImportOptions::new(&src, &out);
    opts.chunk = 2;
    let report = import(&opts, |_, _| {}).unwrap();
    assert_eq!(report.folders_seen, 5);
    assert_eq!(report.imported, 4);
    assert_eq!(report.skipped, 1);
    let ns = folder(&report, "nostages_1613780150_F5_pose1");
    assert!(ns.reason.as_deref().unwrap().contains("stages.csv"));
    let mug = folder(&report, "mug_1613780000_F40_pose3");
    assert!(has(&mug.warnings, "gripper.csv: empty"), "{:?}", mug.warnings);
    assert!(has(&mug.warnings, "side_cam/: missing"), "{:?}", mug.warnings);
    assert!(has(&mug.warnings, "f_t.csv: 1 malformed"), "{:?}", mug.warnings);
    assert_eq!(mug.depth_files_ignored, 1);
    assert!(has(&mug.notes, "robot.csv: columns not mapped: [\"effort1\"]"), "{:?}", mug.notes);
    let cup = folder(&report, "cup_1613780100_F80_pose10");
    assert!(has(&cup.warnings, "unexpected stability value `wobble`"), "{:?}", cup.warnings);
    assert!(has(&cup.notes, "pose label notpresent"), "{:?}", cup.notes);
    let weird = folder(&report, "weird folder");
    assert!(has(&weird.warnings, "folder name is not"), "{:?}", weird.warnings);
    assert!(out.join("import_report.json").exists());
    assert!(out.join("import_state.json").exists());
    assert!(!out.join(".staging").exists());

    let a = Archive::open(&out).unwrap();
    let robot = RobotId::new("poseit").unwrap();
    // counts per stream: 4 episodes
    let count = |s: Stream| a.read_stream(&robot, s).unwrap().len();
    assert_eq!(count(Stream::Tactile), 4 * 32);
    assert_eq!(count(Stream::Rgb), 4 * 16);
    assert_eq!(count(Stream::TopCam), 4 * 16);
    assert_eq!(count(Stream::SideCam), 3 * 16);
    assert_eq!(count(Stream::ForceTorque), 4 * 80);
    assert_eq!(count(Stream::Gripper), 3 * 40);
    assert_eq!(count(Stream::Joints), 4 * 80);
    let m = a.manifest();
    assert_eq!(m.robots["poseit"].episodes, 4);
    assert_eq!(m.robots["poseit"].streams["tactile"].messages, 128);
    assert_eq!(m.source["kind"], "poseit");

    // every stream: seq 0.., stamps non-decreasing
    for s in Stream::ALL {
        let msgs = a.read_stream(&robot, s).unwrap();
        for (i, msg) in msgs.iter().enumerate() {
            assert_eq!(msg.header().seq, i as u64, "{s}");
        }
        assert!(msgs.windows(2).all(|w| w[0].header().stamp_ns <= w[1].header().stamp_ns), "{s}");
    }
    // whole-second rule: 4 gelsight frames sharing a second → s + 0, .25, .5, .75
    let tac = a.read_stream(&robot, Stream::Tactile).unwrap();
    let s0 = 1_613_780_000i64 * 1_000_000_000;
    let first: Vec<i64> = tac[..8].iter().map(|m| m.header().stamp_ns - s0).collect();
    assert_eq!(first, vec![0, 250_000_000, 500_000_000, 750_000_000, 1_000_000_000, 1_250_000_000, 1_500_000_000, 1_750_000_000]);
    let f = tac[0].as_image().unwrap();
    assert_eq!((f.width, f.height, f.encoding), (W, H, temu_schemas::ImageEncoding::Jpeg));
    let px = image::load_from_memory(&f.data).unwrap().to_rgb8();
    assert_eq!(px.dimensions(), (W, H));
    assert!(px.as_raw()[0] > 150 && px.as_raw()[1] < 60);
    // Every stored frame is one of the tree's JPEG files, byte for byte (passed through, not re-encoded).
    let mut files = std::collections::BTreeSet::new();
    let mut dirs = vec![src.clone()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "jpg") {
                files.insert(std::fs::read(&p).unwrap());
            }
        }
    }
    for s in [Stream::Tactile, Stream::Rgb, Stream::SideCam, Stream::TopCam] {
        for m in a.read_stream(&robot, s).unwrap() {
            let f = m.as_image().unwrap();
            assert_eq!(f.encoding, temu_schemas::ImageEncoding::Jpeg);
            assert!(files.contains(&f.data), "{s}: a frame that is not one of the source files");
        }
    }
    // rgb fractional stamps kept exactly
    let rgb = a.read_stream(&robot, Stream::Rgb).unwrap();
    assert_eq!(rgb[0].header().stamp_ns - s0, 250_000_000);
    // gripper: width = left + right, force 0, command = F
    let g = a.read_stream(&robot, Stream::Gripper).unwrap();
    let Message::Gripper(g0) = &g[0] else { panic!() };
    assert!((g0.width_m - 0.041).abs() < 1e-6 && g0.force_n == 0.0 && g0.command_force_n == 80.0);
    let j = a.read_stream(&robot, Stream::Joints).unwrap();
    let Message::Joints(j0) = &j[0] else { panic!() };
    assert!((j0.position[5] - 0.5).abs() < 1e-6 && (j0.velocity[0] - 0.6).abs() < 1e-6);

    // episodes table: numbers by folder order (nostages is index 2 and skipped)
    let eps = a.read_episodes(&robot).unwrap();
    let by = |n: u64| eps.iter().find(|e| e.episode == n).unwrap_or_else(|| panic!("episode {n}"));
    let mug = by(0);
    assert_eq!((mug.object.as_str(), mug.force_level_n, mug.pose), ("mug", 40.0, 3));
    assert_eq!(mug.outcome(Phase::Stability), Some(Outcome::Slip));
    assert_eq!(mug.outcome(Phase::Retract), Some(Outcome::Drop));
    assert_eq!(mug.unstable, Some(true));
    assert_eq!(mug.phase_start(Phase::Stability), Some(s0 + 4_000_000_000));
    for p in [Phase::Grasping, Phase::Pose, Phase::Retract, Phase::Release] {
        assert!(mug.phase_start(p).is_some());
    }
    let cup = by(1);
    assert_eq!((cup.object.as_str(), cup.force_level_n, cup.pose), ("cup", 80.0, 10));
    assert_eq!(cup.outcome(Phase::Grasping), Some(Outcome::Pass));
    assert_eq!(cup.outcome(Phase::Pose), None);
    assert_eq!(cup.outcome(Phase::Stability), None);
    assert_eq!(cup.unstable, None);
    let bx = by(3);
    assert_eq!((bx.object.as_str(), bx.unstable, bx.outcome(Phase::Retract)), ("box", Some(false), None));
    let weird = by(4);
    assert_eq!((weird.object.as_str(), weird.pose, weird.unstable), ("weird folder", 255, Some(true)));
    assert!(eps.iter().all(|e| e.slip_onset_ns.is_none() && e.oracle_p_unstable.is_none()));
    // events: Done phase and ground truth present
    let ev = a.read_stream(&robot, Stream::Events).unwrap();
    let kinds: Vec<EventKind> = ev.iter().map(|m| if let Message::Event(e) = m { e.kind } else { panic!() }).collect();
    assert_eq!(kinds.iter().filter(|k| matches!(k, EventKind::PhaseStart { phase: Phase::Done })).count(), 4);
    assert_eq!(kinds.iter().filter(|k| matches!(k, EventKind::GroundTruth { .. })).count(), 4);

    // the dataset builder runs on it
    let mut spec = WindowSpec::seeds_default();
    spec.timesteps = 2;
    spec.images.insert("tactile".into(), ImageInput { frames: 1, width: W, height: H });
    spec.images.insert("rgb".into(), ImageInput { frames: 1, width: W, height: H });
    spec.ft = Some(FtInput { readings: 2 });
    let ds = tmp.path().join("ds");
    let summary = temu_dataset::build(
        &temu_dataset::BuildOptions { sliding: true, ..temu_dataset::BuildOptions::new(out.clone(), spec, ds.clone()) },
        |_, _| {},
    )
    .unwrap();
    assert_eq!(summary.decision_windows, 3, "{summary:?}");
    assert!(summary.sliding_windows > 0);
    assert!(ds.join("windows/part-000000.parquet").exists());
}

#[test]
fn resume_skips_imported_folders_and_continues_seq() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    tree(&src, false);
    let out = tmp.path().join("arch");
    let first = import(&ImportOptions::new(&src, &out), |_, _| {}).unwrap();
    assert_eq!(first.imported, 2);
    // refuses a non-empty output without --resume
    assert!(import(&ImportOptions::new(&src, &out), |_, _| {}).is_err());
    // more folders appear; a crashed chunk left a staging folder behind
    tree(&src, true);
    std::fs::create_dir_all(out.join(".staging/robot=poseit")).unwrap();
    let mut opts = ImportOptions::new(&src, &out);
    opts.resume = true;
    opts.chunk = 1;
    let second = import(&opts, |_, _| {}).unwrap();
    assert_eq!(second.already_imported, 2);
    assert_eq!(second.imported, 4);
    let a = Archive::open(&out).unwrap();
    let robot = RobotId::new("poseit").unwrap();
    let eps = a.read_episodes(&robot).unwrap();
    let mut nums: Vec<u64> = eps.iter().map(|e| e.episode).collect();
    nums.sort();
    assert_eq!(nums, vec![0, 1, 3, 4]);
    let j = a.read_stream(&robot, Stream::Joints).unwrap();
    assert_eq!(j.len(), 4 * 80);
    assert!(j.iter().enumerate().all(|(i, m)| m.header().seq == i as u64));
    assert!(j.windows(2).all(|w| w[0].header().stamp_ns <= w[1].header().stamp_ns));
    assert_eq!(a.manifest().robots["poseit"].streams["joints"].messages, 320);
    // nothing left to do
    let third = import(&opts, |_, _| {}).unwrap();
    assert_eq!(third.already_imported, 4);
    assert_eq!(Archive::open(&out).unwrap().read_episodes(&robot).unwrap().len(), 4);
}

#[test]
fn downscale_keeps_aspect() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    make(&src, &Folder { name: "mug_1613780000_F40_pose3", t0: 1613780000, stages: Some("grasping,1613780000\nstability,1613780004\nfin,1613780008\n"), labels: LABELS_PASS, side_cam: true, empty_gripper: false, bad_ft_row: false });
    let out = tmp.path().join("arch");
    let mut opts = ImportOptions::new(&src, &out);
    opts.max_width = Some(8);
    import(&opts, |_, _| {}).unwrap();
    let a = Archive::open(&out).unwrap();
    let robot = RobotId::new("poseit").unwrap();
    let f = a.read_stream(&robot, Stream::Rgb).unwrap();
    let f = f[0].as_image().unwrap();
    // Re-encoded at the downscaled size.
    assert_eq!((f.width, f.height, f.encoding), (8, 6, temu_schemas::ImageEncoding::Jpeg));
    assert_eq!(image::load_from_memory(&f.data).unwrap().to_rgb8().dimensions(), (8, 6));
    let eps = a.read_episodes(&robot).unwrap();
    assert_eq!(eps[0].unstable, Some(false));
}

#[test]
fn time_and_name_parsing() {
    assert_eq!(temu_poseit::parse_time_ns("1613780549"), Some(1_613_780_549_000_000_000));
    assert_eq!(temu_poseit::parse_time_ns("1613780549.5"), Some(1_613_780_549_500_000_000));
    assert_eq!(temu_poseit::parse_time_ns("x"), None);
    let mut s = vec![5_000_000_000, 5_000_000_000, 5_000_000_000, 6_500_000_000];
    temu_poseit::spread_whole_seconds(&mut s);
    assert_eq!(s, vec![5_000_000_000, 5_333_333_333, 5_666_666_666, 6_500_000_000]);
    assert_eq!(
        temu_poseit::parse_folder_name("airQualityMonitor_1613780549_F80_pose10"),
        Some(("airQualityMonitor".into(), 1613780549, 80.0, 10))
    );
    assert_eq!(temu_poseit::parse_folder_name("my_obj_1_F5_pose0").unwrap().0, "my_obj");
    assert!(temu_poseit::parse_folder_name("weird folder").is_none());
}

#[test]
fn overlapping_folders_are_reported_and_streams_stay_ordered() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    make(&src, &Folder { name: "a_1613780000_F40_pose3", t0: 1613780000, stages: Some("default"), labels: LABELS_PASS, side_cam: true, empty_gripper: false, bad_ft_row: false });
    // starts 4 s into the previous folder
    make(&src, &Folder { name: "b_1613780004_F40_pose3", t0: 1613780004, stages: Some("default"), labels: LABELS_SLIP, side_cam: true, empty_gripper: false, bad_ft_row: false });
    let out = tmp.path().join("arch");
    let report = import(&ImportOptions::new(&src, &out), |_, _| {}).unwrap();
    let b = folder(&report, "b_1613780004_F40_pose3");
    assert!(has(&b.warnings, "overlap in time"), "{:?}", b.warnings);
    let a = Archive::open(&out).unwrap();
    let robot = RobotId::new("poseit").unwrap();
    for s in Stream::ALL {
        let msgs = a.read_stream(&robot, s).unwrap();
        assert!(msgs.windows(2).all(|w| w[0].header().stamp_ns <= w[1].header().stamp_ns), "{s}");
        assert!(msgs.iter().enumerate().all(|(i, m)| m.header().seq == i as u64), "{s}");
    }
    let eps = a.read_episodes(&robot).unwrap();
    assert_eq!(eps.len(), 2);
    assert_eq!(eps.iter().find(|e| e.episode == 1).unwrap().unstable, Some(true));
}
