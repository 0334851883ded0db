//! A minimal Prometheus text-format endpoint (`GET /metrics`) on tokio.
//!
//! One request per connection, `Connection: close`; anything but
//! `GET /metrics` gets 404. Enough for a Prometheus scrape or `curl`,
//! without an HTTP framework.

use std::fmt::Write as _;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

use crate::core::Summary;

/// Renders a summary in the Prometheus text exposition format.
pub fn render(s: &Summary) -> String {
    let mut o = String::new();
    let mut gauge = |name: &str, help: &str, kind: &str, v: f64, labels: &str| {
        if !o.contains(&format!("# HELP {name} ")) {
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} {kind}");
        }
        let _ = writeln!(o, "{name}{labels} {v}");
    };
    gauge("temu_predictions_total", "Predictions received.", "counter", s.predictions as f64, "");
    gauge("temu_degraded_predictions_total", "Predictions with an imputed modality.", "counter", s.degraded_predictions as f64, "");
    gauge("temu_alerts_total", "Slip alerts received.", "counter", s.alerts as f64, "");
    gauge("temu_slipping_alerts_total", "Slipping alerts (slip-onset model) received.", "counter", s.slipping_alerts as f64, "");
    gauge("temu_episodes_total", "Episodes seen in events.", "counter", s.episodes_seen as f64, "");
    gauge("temu_episodes_labelled_total", "Finalised episodes with a label.", "counter", s.episodes_labelled as f64, "");
    gauge("temu_malformed_messages_total", "Messages that could not be read.", "counter", s.malformed as f64, "");
    for (scope, sc) in [("decision", &s.decision), ("sliding", &s.sliding), ("alert", &s.alert_episodes)] {
        for (cell, v) in [("tp", sc.tp), ("fp", sc.fp), ("tn", sc.tn), ("fn", sc.fn_)] {
            gauge("temu_confusion", "Confusion counts by scope (decision point, sliding windows, alerted episodes).", "gauge", v as f64, &format!("{{scope=\"{scope}\",cell=\"{cell}\"}}"));
        }
        for (m, v) in [("accuracy", sc.accuracy), ("precision", sc.precision), ("recall", sc.recall), ("f1", sc.f1)] {
            if let Some(v) = v {
                gauge("temu_score", "Online scores by scope.", "gauge", v, &format!("{{scope=\"{scope}\",metric=\"{m}\"}}"));
            }
        }
    }
    for (m, v) in &s.rho {
        gauge("temu_modality_rho", "Discrepancy ratio per modality (R3 eq. 2) at the decision point.", "gauge", *v, &format!("{{modality=\"{m}\"}}"));
    }
    for (stage, st) in &s.latency_ms {
        for (q, v) in [("0.5", st.p50), ("0.99", st.p99), ("1", st.max)] {
            if let Some(v) = v {
                gauge("temu_latency_ms", "Latency per pipeline stage, ms.", "summary", v, &format!("{{stage=\"{stage}\",quantile=\"{q}\"}}"));
            }
        }
        gauge("temu_latency_ms_count", "Samples per stage.", "counter", st.n as f64, &format!("{{stage=\"{stage}\"}}"));
    }
    if let Some(on) = &s.onset {
        for (m, v) in [
            ("detection_rate", on.detection_rate),
            ("false_alarms_per_stable_episode", on.false_alarms_per_stable_episode),
            ("onset_to_alert_ms_p50", on.onset_to_alert_ms.p50),
            ("onset_to_alert_ms_p99", on.onset_to_alert_ms.p99),
        ] {
            if let Some(v) = v {
                gauge("temu_onset", "Slip-onset model: detection during the slip, false alarms, onset to alert.", "gauge", v, &format!("{{metric=\"{m}\"}}"));
            }
        }
    }
    if let Some(v) = s.lead_time_s.mean {
        gauge("temu_lead_time_seconds_mean", "Mean slip onset − first alert, sensor seconds.", "gauge", v, "");
    }
    o
}

/// Serves `/metrics` from `snapshot` until the task is aborted. Returns the
/// bound address (port 0 picks a free one).
pub async fn serve(listen: &str, snapshot: Arc<Mutex<Summary>>) -> Result<(std::net::SocketAddr, tokio::task::JoinHandle<()>)> {
    let listener = TcpListener::bind(listen).await.with_context(|| format!("binding the Prometheus endpoint {listen}"))?;
    let addr = listener.local_addr()?;
    let task = tokio::spawn(async move {
        loop {
            let Ok((mut sock, _)) = listener.accept().await else { continue };
            let snapshot = snapshot.clone();
            tokio::spawn(async move {
                let mut buf = vec![0u8; 4096];
                let mut n = 0;
                // Read the request head (bounded).
                while n < buf.len() {
                    match tokio::time::timeout(std::time::Duration::from_secs(5), sock.read(&mut buf[n..])).await {
                        Ok(Ok(0)) | Err(_) | Ok(Err(_)) => break,
                        Ok(Ok(k)) => n += k,
                    }
                    if buf[..n].windows(4).any(|w| w == b"\r\n\r\n") {
                        break;
                    }
                }
                let head = String::from_utf8_lossy(&buf[..n]);
                let ok = head.starts_with("GET /metrics ") || head.starts_with("GET /metrics?");
                let (status, body) = if ok {
                    ("200 OK", render(&snapshot.lock().expect("snapshot lock")))
                } else {
                    ("404 Not Found", "only GET /metrics is served\n".to_string())
                };
                let resp = format!(
                    "HTTP/1.1 {status}\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                    body.len()
                );
                let _ = sock.write_all(resp.as_bytes()).await;
                let _ = sock.shutdown().await;
            });
        }
    });
    Ok((addr, task))
}
