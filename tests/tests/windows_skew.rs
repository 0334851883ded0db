//! Training/serving skew cannot happen: one archive through the offline
//! dataset builder and through `temu replay` → `temu window` (real processes,
//! real Zenoh over loopback TCP) gives bit-identical windows.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use arrow::array::AsArray;
use arrow::datatypes::{Float32Type, Int64Type, UInt8Type};
use temu_runtime::{free_port, Mode, ZenohConfig};
use temu_schemas::keys::{self, RobotId};
use temu_schemas::window::{decode_window, Window, WindowSpec};

use temu_tests::procs::temu_bin;

fn temu(args: &[&str]) {
    let o = Command::new(temu_bin()).args(args).env("RUST_LOG", "warn").output().unwrap();
    assert!(o.status.success(), "temu {args:?}: {}", String::from_utf8_lossy(&o.stderr));
}

/// A short but complete setup: 1 s phases, a 2 s window of 8 × 250 ms steps.
fn write_configs(dir: &Path) -> (PathBuf, PathBuf) {
    let sim = dir.join("sim.toml");
    std::fs::write(
        &sim,
        "oracle_rollouts = 2\n[phases]\ngrasping_s = 1.5\npose_s = 1.0\nstability_s = 1.0\nretract_s = 0.5\nrelease_s = 0.5\njitter_s = 0.1\n",
    )
    .unwrap();
    let mut spec = WindowSpec::seeds_default();
    spec.timestep_ns = 250_000_000;
    spec.timesteps = 8;
    spec.hop_ns = 250_000_000;
    spec.lateness_ns = 200_000_000;
    spec.history_ns = 4_000_000_000;
    spec.images.get_mut("tactile").unwrap().frames = 2;
    spec.images.get_mut("rgb").unwrap().frames = 1;
    spec.ft.as_mut().unwrap().readings = 5;
    let path = dir.join("spec.json");
    std::fs::write(&path, spec.to_json()).unwrap();
    (sim, path)
}

/// (robot, end) → (input name → (data bits, mask)), plus reference_found.
type Table = BTreeMap<(String, i64), (BTreeMap<String, (Vec<u32>, Vec<u8>)>, bool)>;

fn builder_windows(dataset: &Path, names: &[&str]) -> Table {
    let file = std::fs::File::open(dataset.join("windows/part-000000.parquet")).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    let mut out = Table::new();
    for batch in reader {
        let b = batch.unwrap();
        let robot = b.column_by_name("robot").unwrap().as_string::<i32>().clone();
        let end = b.column_by_name("end_ns").unwrap().as_primitive::<Int64Type>().clone();
        let kind = b.column_by_name("kind").unwrap().as_string::<i32>().clone();
        let reference = b.column_by_name("reference_found").unwrap().as_boolean().clone();
        for row in 0..b.num_rows() {
            if kind.value(row) != "sliding" {
                continue;
            }
            let mut inputs = BTreeMap::new();
            for n in names {
                let data = b.column_by_name(n).unwrap().as_fixed_size_list().value(row);
                let data: Vec<u32> = data.as_primitive::<Float32Type>().values().iter().map(|v| v.to_bits()).collect();
                let mask = b.column_by_name(&format!("{n}_mask")).unwrap().as_fixed_size_list().value(row);
                let mask: Vec<u8> = mask.as_primitive::<UInt8Type>().values().to_vec();
                inputs.insert(n.to_string(), (data, mask));
            }
            out.insert((robot.value(row).to_string(), end.value(row)), (inputs, reference.value(row)));
        }
    }
    out
}

fn bits(w: &Window) -> (BTreeMap<String, (Vec<u32>, Vec<u8>)>, bool) {
    let inputs = w.inputs.iter().map(|i| (i.name.clone(), (i.values().iter().map(|v| v.to_bits()).collect(), i.mask.clone()))).collect();
    (inputs, w.reference_found)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn offline_builder_and_live_windowing_agree_bit_for_bit() {
    builder_equals_live(None, false).await;
}

/// The slip-onset model's windows (one per tactile frame, `ends: frames`,
/// the tactile contact rule): the builder finds the same frames as the live
/// service (`temu window --task onset`, on `window/onset`) and makes the
/// same windows.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn offline_builder_and_live_windowing_agree_bit_for_bit_on_frame_ended_windows() {
    builder_equals_live(None, true).await;
}

/// The same with every frame stored and published as JPEG: the archive holds
/// the encoder's bytes unchanged, and the builder and the service decode them
/// to the same windows.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn offline_builder_and_live_windowing_agree_bit_for_bit_on_jpeg_frames() {
    builder_equals_live(Some(90), false).await;
}

/// The shipped onset spec, as `models/onset/spec.json` has it.
fn onset_spec(dir: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let text = std::fs::read_to_string(root.join("models/onset/spec.json")).unwrap();
    let mut spec = WindowSpec::from_json(&text).unwrap();
    spec.history_ns = 4_000_000_000;
    let path = dir.join("onset-spec.json");
    std::fs::write(&path, spec.to_json()).unwrap();
    path
}

async fn builder_equals_live(jpeg: Option<u8>, onset: bool) {
    let tmp = tempfile::tempdir().unwrap();
    let (sim_cfg, spec0) = write_configs(tmp.path());
    let spec0 = if onset { onset_spec(tmp.path()) } else { spec0 };
    let task = if onset { temu_schemas::keys::Task::Onset } else { temu_schemas::keys::Task::Predictive };
    let archive = tmp.path().join("archive");
    let dataset = tmp.path().join("dataset");
    let mut args = vec!["sim", "--episodes", "3", "--robots", "2", "--seed", "11", "--config", sim_cfg.to_str().unwrap(), "--out", archive.to_str().unwrap()];
    let q = jpeg.map(|q| q.to_string());
    if let Some(q) = &q {
        args.extend(["--jpeg-quality", q.as_str()]);
    }
    temu(&args);
    if let Some(q) = jpeg {
        // Every frame in the archive is the JPEG of the simulator's raw frame, byte for byte.
        let text = std::fs::read_to_string(&sim_cfg).unwrap();
        let cfg: temu_sim::SimConfig = toml::from_str(&text).unwrap();
        let a = temu_archive::Archive::open(&archive).unwrap();
        let r0 = RobotId::new("r0").unwrap();
        let raw = temu_tests::simulate(&cfg, 11, 0, 3);
        for s in [temu_schemas::Stream::Tactile, temu_schemas::Stream::Rgb] {
            let stored = a.read_stream(&r0, s).unwrap();
            let want: Vec<_> = raw
                .iter()
                .filter(|m| m.stream() == s)
                .map(|m| {
                    let mut m = m.clone();
                    temu_window::image::encode_message(&mut m, q);
                    m
                })
                .collect();
            assert!(!stored.is_empty());
            assert!(stored == want, "{s}: the archive holds the encoded frames unchanged");
            assert!(stored.iter().all(|m| matches!(m, temu_schemas::Message::Tactile(f) | temu_schemas::Message::Rgb(f) if f.encoding == temu_schemas::ImageEncoding::Jpeg)));
        }
    }
    temu(&["dataset", "build", "--archive", archive.to_str().unwrap(), "--spec", spec0.to_str().unwrap(), "--out", dataset.to_str().unwrap(), "--sliding", "--layout", "rows"]);
    // The builder's spec (with the normalisation it computed) is what the service runs.
    let spec_path = dataset.join("spec.json");
    let spec = WindowSpec::from_json(&std::fs::read_to_string(&spec_path).unwrap()).unwrap();
    let names = spec.input_names();
    let offline = builder_windows(&dataset, &names);
    assert!(offline.len() > 20, "{} sliding windows", offline.len());

    // A router hub in this process; the services connect to it as clients.
    let port = free_port().unwrap();
    let hub = ZenohConfig::loopback(Some(port), &[]).with_mode(Mode::Router).open().await.unwrap();
    let sub = hub.declare_subscriber(keys::topic_selector(None, task.window_topic())).with(zenoh::handlers::FifoChannel::new(1 << 16)).await.unwrap();
    let connect = format!("tcp/127.0.0.1:{port}");
    let client = ["--mode", "client", "--connect", connect.as_str(), "--no-multicast"];
    let mut windower = Command::new(temu_bin())
        .args(["window", "--spec", spec_path.to_str().unwrap(), "--task", task.name()])
        .args(client)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // The service answers with its spec.
    let r0 = RobotId::new("r0").unwrap();
    let mut served = None;
    for _ in 0..100 {
        if let Ok(s) = temu_windower::query_spec(&hub, &r0, task, Duration::from_millis(200)).await {
            served = Some(s);
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(served.expect("windowing service answers its spec").id(), spec.id());

    let replay = Command::new(temu_bin())
        .args(["replay", archive.to_str().unwrap(), "--rate", "2", "--await-subscribers", "20"])
        .args(client)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(replay.success());
    tokio::time::sleep(Duration::from_millis(500)).await;
    temu_runtime::supervise::send_signal(windower.id(), temu_runtime::supervise::Signal::SIGTERM).unwrap();
    windower.wait().unwrap();

    let mut live = BTreeMap::new();
    while let Ok(Some(s)) = sub.try_recv() {
        let (robot, topic) = keys::parse(s.key_expr().as_str()).unwrap();
        assert_eq!(topic, task.window_topic());
        let w = decode_window(&s.payload().to_bytes()).unwrap();
        assert_eq!(w.spec_id, spec.id());
        live.insert((robot.to_string(), w.end_ns), bits(&w));
    }
    // Every offline window the live service could finalise (all but the
    // very last ones, whose lateness bound the data never passed) is there,
    // bit for bit.
    let mut compared = 0;
    let mut missing = Vec::new();
    for (key, want) in &offline {
        match live.get(key) {
            Some(got) => {
                if got != want {
                    let what: Vec<String> = want
                        .0
                        .iter()
                        .filter_map(|(name, (v, m))| match got.0.get(name) {
                            None => Some(format!("{name}: absent live")),
                            Some((_, gm)) if gm != m => Some(format!("{name}: mask live {gm:?} offline {m:?}")),
                            Some((gv, _)) if gv != v => {
                                Some(format!("{name}: {} of {} values differ", gv.iter().zip(v).filter(|(a, b)| a != b).count(), v.len()))
                            }
                            _ => None,
                        })
                        .collect();
                    panic!(
                        "window {key:?} differs between builder and live service: {what:?}; reference found live {} offline {}",
                        got.1, want.1
                    );
                }
                compared += 1;
            }
            None => missing.push(key.clone()),
        }
    }
    assert!(compared * 10 >= offline.len() * 9, "compared {compared} of {} offline windows; missing {missing:?}", offline.len());
    if onset {
        // One window per tactile frame in the episodes (30 Hz), each ending just after its frame.
        let a = temu_archive::Archive::open(&archive).unwrap();
        let frames: std::collections::BTreeSet<i64> = a
            .read_stream(&r0, temu_schemas::Stream::Tactile)
            .unwrap()
            .iter()
            .map(|m| m.header().stamp_ns + 1)
            .collect();
        let ends: Vec<i64> = offline.keys().filter(|(r, _)| r == "r0").map(|(_, e)| *e).collect();
        assert!(ends.len() > 150, "{} onset windows of r0", ends.len());
        assert!(ends.iter().all(|e| frames.contains(e)), "every onset window ends at a frame");
    }
    hub.close().await.unwrap();
}
