//! The secure profile with real processes and real Zenoh: `temu certs` makes a fleet, `temu router` runs
//! its mTLS listener (QUIC: see `temu_runtime::certs::router_config` for why not `tls/`) with the fleet's
//! access control, and the services join with their identities.
//!
//! - the pipeline (ingest → window → infer → an alert consumer) works under the ACL;
//! - a client without a certificate, with one from another CA, or with an expired one cannot connect;
//! - an authenticated ingest identity cannot put alerts, predictions or another robot's sensor data: the
//!   legitimate subscriber receives none of it while legitimate messages of the same run arrive;
//! - a non-operator identity asking the reload queryable gets no reply, the operator gets one; the same for
//!   the services' summary queryables;
//! - a wrong password is refused.

use std::path::{Path, PathBuf};
use std::time::Duration;

use temu_runtime::{free_port, Mode, TlsFiles, ZenohConfig};
use temu_schemas::inference::Prediction;
use temu_schemas::keys::{self, Topic};
use temu_tests::procs::{default_model, temu_ok, wait_services, Proc};

fn s(x: &str) -> String {
    x.to_string()
}

/// A fleet with ingest identities for r0 and r1.
fn fleet(dir: &Path) -> PathBuf {
    let f = dir.join("fleet");
    temu_ok(&["certs", "--out", f.to_str().unwrap(), "--robot", "r0", "--robot", "r1", "--days", "30"]);
    f
}

/// `temu router` with the fleet's config (mTLS + ACL) on a free loopback port.
async fn secure_router(fleet: &Path, logs: &Path) -> (Proc, u16) {
    let port = free_port().unwrap();
    let id = fleet.join("temu-router");
    let p = Proc::spawn(
        "router",
        logs,
        &[
            s("router"),
            s("--listen"),
            format!("quic/127.0.0.1:{port}"),
            s("--no-multicast"),
            s("--zenoh-config"),
            fleet.join("router.json5").display().to_string(),
            s("--tls-ca"),
            fleet.join("ca.pem").display().to_string(),
            s("--tls-cert"),
            id.join("cert.pem").display().to_string(),
            s("--tls-key"),
            id.join("key.pem").display().to_string(),
        ],
    );
    wait_quic(fleet, port).await;
    (p, port)
}

/// Until a fleet identity can open a session with the router (QUIC is UDP: no port to probe).
async fn wait_quic(fleet: &Path, port: u16) {
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        if let Ok(z) = client(port, Some(identity(fleet, "temu-alerts"))).open().await {
            z.close().await.unwrap();
            return;
        }
        assert!(std::time::Instant::now() < deadline, "the router never accepted a fleet identity");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn wait_port(port: u16) {
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(std::time::Instant::now() < deadline, "router never listened");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn identity(fleet: &Path, cn: &str) -> TlsFiles {
    TlsFiles { ca: fleet.join("ca.pem"), cert: fleet.join(cn).join("cert.pem"), key: fleet.join(cn).join("key.pem") }
}

fn client(port: u16, tls: Option<TlsFiles>) -> ZenohConfig {
    ZenohConfig {
        mode: Some(Mode::Client),
        connect: Some(vec![format!("quic/127.0.0.1:{port}")]),
        listen: Some(vec![]),
        multicast_scouting: Some(false),
        tls,
        ..ZenohConfig::default()
    }
}

/// The command-line flags of a service joining as `cn`.
fn service_args(fleet: &Path, port: u16, cn: &str) -> Vec<String> {
    let t = identity(fleet, cn);
    vec![
        s("--mode"),
        s("client"),
        s("--connect"),
        format!("quic/127.0.0.1:{port}"),
        s("--no-multicast"),
        s("--tls-ca"),
        t.ca.display().to_string(),
        s("--tls-cert"),
        t.cert.display().to_string(),
        s("--tls-key"),
        t.key.display().to_string(),
    ]
}

#[tokio::test(flavor = "multi_thread")]
async fn only_fleet_identities_connect() {
    let dir = tempfile::tempdir().unwrap();
    let f = fleet(dir.path());
    let (router, port) = secure_router(&f, &dir.path().join("logs")).await;
    // A fleet identity connects.
    client(port, Some(identity(&f, "temu-alerts"))).open().await.expect("a fleet identity connects").close().await.unwrap();
    // No client certificate (server-side TLS only): refused by mTLS.
    let no_cert = {
        let mut c = client(port, None).to_zenoh().unwrap();
        c.insert_json5("transport/link/tls/root_ca_certificate", &format!("{:?}", f.join("ca.pem").display().to_string())).unwrap();
        zenoh::open(c).await
    };
    assert!(no_cert.is_err(), "a client without a certificate must not connect");
    // A certificate from another CA.
    let other = fleet(&dir.path().join("other"));
    let foreign = TlsFiles { ca: f.join("ca.pem"), ..identity(&other, "temu-alerts") };
    assert!(client(port, Some(foreign)).open().await.is_err(), "a certificate of another CA must not connect");
    // An expired certificate of the right CA.
    let (ca, _) = temu_runtime::certs::load_or_make_ca(&f).unwrap();
    let now = time::OffsetDateTime::now_utc();
    let (cert, key) = temu_runtime::certs::issue(&ca, "temu-alerts", &[], now - time::Duration::days(10), now - time::Duration::days(1)).unwrap();
    let exp = dir.path().join("expired");
    std::fs::create_dir_all(&exp).unwrap();
    std::fs::write(exp.join("cert.pem"), cert).unwrap();
    std::fs::write(exp.join("key.pem"), key).unwrap();
    let expired = TlsFiles { ca: f.join("ca.pem"), cert: exp.join("cert.pem"), key: exp.join("key.pem") };
    assert!(client(port, Some(expired)).open().await.is_err(), "an expired certificate must not connect");
    router.stop(Duration::from_secs(10));
}

#[tokio::test(flavor = "multi_thread")]
async fn an_ingest_identity_cannot_forge_alerts_predictions_or_other_robots() {
    let dir = tempfile::tempdir().unwrap();
    let f = fleet(dir.path());
    let (router, port) = secure_router(&f, &dir.path().join("logs")).await;
    let alerts = client(port, Some(identity(&f, "temu-alerts"))).open().await.unwrap();
    let recorder = client(port, Some(identity(&f, "temu-recorder"))).open().await.unwrap();
    let ingest = client(port, Some(identity(&f, "temu-ingest-r0"))).open().await.unwrap();
    let infer = client(port, Some(identity(&f, "temu-infer"))).open().await.unwrap();
    let got_alerts = alerts.declare_subscriber(keys::topic_selector(None, Topic::SlipAlert)).await.unwrap();
    let got_preds = alerts.declare_subscriber(keys::topic_selector(None, Topic::Prediction)).await.unwrap();
    let got_sensors = recorder.declare_subscriber("temu/v1/*/sensor/*").await.unwrap();
    // The inference identity may read windows and episode events, not raw sensor data.
    let infer_sensors = infer.declare_subscriber("temu/v1/*/sensor/*").await.unwrap();
    // Every subscriber is known to the publishers before anything is put (the legitimate ones prove it).
    let legit_alert = infer.declare_publisher("temu/v1/r0/alert/slip").await.unwrap();
    let legit_sensor = ingest.declare_publisher("temu/v1/r0/sensor/ft").await.unwrap();
    for p in [&legit_alert, &legit_sensor] {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
        while !p.matching_status().await.unwrap().matching() {
            assert!(tokio::time::Instant::now() < deadline, "{} never matched its subscriber", p.key_expr());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    // The forgeries, then the legitimate messages (same links, later).
    ingest.put("temu/v1/r0/alert/slip", "forged alert").await.unwrap();
    ingest.put("temu/v1/r0/prediction", "forged prediction").await.unwrap();
    ingest.put("temu/v1/r1/sensor/ft", "another robot's data").await.unwrap();
    ingest.put("temu/v1/r0/window", "forged window").await.unwrap();
    legit_sensor.put("r0 ft").await.unwrap();
    legit_alert.put("real alert").await.unwrap();
    let a = tokio::time::timeout(Duration::from_secs(20), got_alerts.recv_async()).await.expect("the real alert arrives").unwrap();
    assert_eq!(a.payload().to_bytes().as_ref(), b"real alert");
    let m = tokio::time::timeout(Duration::from_secs(20), got_sensors.recv_async()).await.expect("r0's data arrives").unwrap();
    assert_eq!((m.key_expr().as_str(), m.payload().to_bytes().as_ref()), ("temu/v1/r0/sensor/ft", b"r0 ft".as_slice()));
    // Nothing forged was delivered (it was put before what did arrive).
    legit_alert.put("second real alert").await.unwrap();
    let a = tokio::time::timeout(Duration::from_secs(20), got_alerts.recv_async()).await.unwrap().unwrap();
    assert_eq!(a.payload().to_bytes().as_ref(), b"second real alert");
    assert!(got_alerts.try_recv().unwrap().is_none() && got_preds.try_recv().unwrap().is_none());
    assert!(got_sensors.try_recv().unwrap().is_none(), "r1's key stays r1's");
    assert!(infer_sensors.try_recv().unwrap().is_none(), "the inference identity reads no sensor data");
    for z in [alerts, recorder, ingest, infer] {
        z.close().await.unwrap();
    }
    router.stop(Duration::from_secs(10));
}

#[tokio::test(flavor = "multi_thread")]
async fn the_pipeline_runs_under_the_acl_and_only_the_operator_may_reload() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let f = fleet(dir.path());
    let (router, port) = secure_router(&f, &logs).await;
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    let model = models.join("model.onnx");
    std::fs::copy(default_model(), &model).unwrap();
    let spec = dir.path().join("spec.json");
    std::fs::write(&spec, temu_ok(&["model", "spec", model.to_str().unwrap()]).stdout).unwrap();
    let with = |cn: &str, mut v: Vec<String>| {
        v.extend(service_args(&f, port, cn));
        v
    };
    let window = Proc::spawn("window", &logs, &with("temu-window", vec![s("window"), s("--spec"), spec.display().to_string()]));
    let infer =
        Proc::spawn("infer", &logs, &with("temu-infer", vec![s("infer"), s("--model"), model.display().to_string(), s("--instance"), s("t1")]));
    let operator = client(port, Some(identity(&f, "temu-operator"))).open().await.unwrap();
    wait_services(&operator, &["window", "infer"], Duration::from_secs(60)).await;
    let consumer = client(port, Some(identity(&f, "temu-alerts"))).open().await.unwrap();
    let preds = consumer.declare_subscriber(keys::topic_selector(None, Topic::Prediction)).await.unwrap();
    let mut ingest = Proc::spawn(
        "ingest",
        &logs,
        &with(
            "temu-ingest-r0",
            vec![s("ingest"), s("--robots"), s("1"), s("--seed"), s("7"), s("--episodes"), s("1"), s("--rate"), s("4"), s("--await-subscribers"), s("20")],
        ),
    );
    let mut n = 0;
    while n < 8 {
        let p = tokio::time::timeout(Duration::from_secs(60), preds.recv_async()).await.expect("predictions under the ACL").unwrap();
        let p = Prediction::from_json(&p.payload().to_bytes()).unwrap();
        assert_eq!(p.robot, "r0");
        n += 1;
    }
    ingest.wait(Duration::from_secs(60));

    // The reload queryable: silent to anyone but the operator.
    let key = keys::control_key("infer", "t1", "reload").unwrap();
    let replies = consumer.get(&key).payload(model.display().to_string()).timeout(Duration::from_secs(3)).await.unwrap();
    assert!(replies.recv_async().await.is_err(), "a non-operator gets no reply");
    let replies = operator.get(&key).payload(model.display().to_string()).timeout(Duration::from_secs(20)).await.unwrap();
    let r = replies.recv_async().await.unwrap_or_else(|e| panic!("the operator gets a reply: {e}\n{}\n--- router ---\n{}", infer.log_text(), router.log_text()));
    let text = String::from_utf8_lossy(&r.result().unwrap().payload().to_bytes()).to_string();
    assert!(text.contains("\"ok\":true"), "{text}");

    // The services' summaries: the operator's query is answered by both services, the consumer's by none.
    for service in ["window", "infer"] {
        let theirs = temu_runtime::report::query_summaries(&consumer, service, Duration::from_secs(3)).await.unwrap();
        assert!(theirs.is_empty(), "a non-operator gets no {service} summary: {theirs:?}");
        let ours = temu_runtime::report::query_summaries(&operator, service, Duration::from_secs(20)).await.unwrap();
        assert_eq!(ours.len(), 1, "the operator gets the {service} summary");
        let (field, least) = if service == "window" { ("windows", 8) } else { ("predictions", 8) };
        assert!(ours[0].1[field].as_u64().unwrap() >= least, "{service}: {}", ours[0].1);
    }
    consumer.close().await.unwrap();
    operator.close().await.unwrap();
    let log = infer.stop(Duration::from_secs(30));
    // One reload: the operator's (the consumer's query never reached the service).
    assert!(log.contains("1 reloads (0 rejected)"), "{log}");
    window.stop(Duration::from_secs(30));
    router.stop(Duration::from_secs(10));
}

#[tokio::test(flavor = "multi_thread")]
async fn a_wrong_password_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let users = dir.path().join("users.txt");
    std::fs::write(&users, "infer:right-password\n").unwrap();
    let port = free_port().unwrap();
    let router = Proc::spawn(
        "router",
        &dir.path().join("logs"),
        &[s("router"), s("--listen"), format!("tcp/127.0.0.1:{port}"), s("--no-multicast"), s("--users"), users.display().to_string()],
    );
    wait_port(port);
    let with_password = |pw: &str| {
        let file = dir.path().join(format!("pw-{pw}"));
        std::fs::write(&file, format!("{pw}\n")).unwrap();
        ZenohConfig { user: Some("infer".into()), password_file: Some(file), ..ZenohConfig::loopback(None, &[port]).with_mode(Mode::Client) }
    };
    with_password("right-password").open().await.expect("the right password connects").close().await.unwrap();
    assert!(with_password("wrong-password").open().await.is_err(), "a wrong password is refused");
    router.stop(Duration::from_secs(10));
}

/// `temu demo --secure`: the whole demo over mTLS and the ACL, certificates made on the fly.
#[test]
fn the_demo_runs_secure() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = std::process::Command::new(temu_tests::procs::temu_bin())
        .args(["demo", "--secure", "--robots", "2", "--duration", "15", "--rate", "4", "--no-record", "--out", out.to_str().unwrap()])
        .args(["--model", default_model().to_str().unwrap()])
        .current_dir(temu_tests::procs::repo_root())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{text}");
    assert!(out.join("fleet/temu-ingest-demo/cert.pem").is_file() && out.join("fleet/router.json5").is_file());
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert!(summary["predictions"].as_u64().unwrap() > 20, "{summary}");
    let router_log = std::fs::read_to_string(out.join("logs/router.log")).unwrap();
    assert!(router_log.contains("quic/127.0.0.1"), "{router_log}");
}
