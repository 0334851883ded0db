//! The `ros2` source: ROS 2 topics on Zenoh → TEMU's canonical streams.
//!
//! Subscribes to every topic of the map (`[ros2]`, see [`temu_ros2::map`])
//! in the configured key layout, decodes each sample's CDR, converts it with
//! [`temu_ros2::Converter`] and publishes the result on
//! `temu/v1/<robot>/sensor/<stream>` with the same publishers and QoS as the
//! simulator source, so recorder, windowing, inference and metrics see no
//! difference. Receive time (for `stamp = "receive"` topics) is the Unix
//! clock when the sample reaches the subscriber task. Runs until shutdown.

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use temu_replay::publish::put_message;
use temu_ros2::zkeys::KeySpace;
use temu_ros2::{Converter, RosType, TopicMap, TopicReport};
use temu_runtime::qos::{declare_stream_publisher, QosProfile};
use temu_runtime::telemetry::DropCounter;
use temu_runtime::ServiceContext;
use temu_schemas::inference::unix_now_ns;
use temu_schemas::keys::RobotId;
use temu_schemas::{Message, Stream};
use zenoh::pubsub::Publisher;

use crate::IngestSummary;

/// One subscription: the robot and full ROS name it stands for, its type and routes.
struct Sub {
    robot: RobotId,
    topic: String,
    ty: RosType,
    routes: Vec<usize>,
}

/// Runs the ROS 2 source until `ctx.shutdown`.
pub async fn run_ros2(
    map: &TopicMap,
    queue: usize,
    profile: QosProfile,
    jpeg: Option<u8>,
    ctx: &ServiceContext,
    report: &temu_runtime::report::Report<IngestSummary>,
) -> Result<IngestSummary> {
    let started = std::time::Instant::now();
    let map = map.check().context("invalid ingest config: `ros2`")?;
    let space = KeySpace { layout: map.layout, bridge_namespace: map.bridge_namespace.clone(), domain_id: map.domain_id };
    let subs: Vec<Sub> =
        map.subscriptions().into_iter().map(|(robot, topic, ty, routes)| Sub { robot, topic, ty, routes }).collect();
    let selectors: Vec<String> = subs.iter().map(|s| space.subscribe_key(&s.topic, s.ty.name())).collect();
    let mut publishers: BTreeMap<(RobotId, Stream), Publisher<'static>> = BTreeMap::new();
    for s in &subs {
        for &r in &s.routes {
            let stream = map.routes[r].stream;
            if !publishers.contains_key(&(s.robot.clone(), stream)) {
                let p = declare_stream_publisher(&ctx.session, &s.robot, stream, profile).await?;
                publishers.insert((s.robot.clone(), stream), p);
            }
        }
    }
    let (mut rx, subscriptions) = temu_runtime::subscribe_with(&ctx.session, &selectors, queue, |i, sample| {
        (i, unix_now_ns(), sample.payload().to_bytes().into_owned())
    })
    .await?;
    tracing::info!(layout = ?map.layout, selectors = ?selectors, robots = ?map.robots.ids(), "ROS 2 source subscribed");

    let mut conv = Converter::new(map);
    let drops = DropCounter::new("publish failed");
    let mut summary = IngestSummary::default();
    let mut out: Vec<Message> = Vec::new();
    let mut shutdown = ctx.shutdown.clone();
    let mut refresh = tokio::time::interval(temu_runtime::report::REFRESH);
    refresh.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let (i, rx_ns, payload) = tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            _ = refresh.tick() => {
                summary.wall_s = started.elapsed().as_secs_f64();
                summary.ros2 = Some(conv.reports().clone());
                report.set(&summary);
                continue;
            }
            m = rx.recv() => match m { Some(m) => m, None => break },
        };
        let s = &subs[i];
        conv.accept(&s.robot, &s.topic, s.ty, &s.routes, &payload, rx_ns, &mut out);
        for mut msg in out.drain(..) {
            if let Some(q) = jpeg {
                temu_window::image::encode_message(&mut msg, q);
            }
            let publisher = &publishers[&(s.robot.clone(), msg.stream())];
            match put_message(&ctx.session, publisher, &msg, &drops).await? {
                Some(n) => {
                    summary.messages += 1;
                    summary.payload_bytes += n as u64;
                }
                None => summary.publish_errors += 1,
            }
        }
    }
    subscriptions.stop();
    let mut reports = conv.reports().clone();
    for s in &subs {
        reports.entry(s.topic.clone()).or_insert_with(|| TopicReport { ty: s.ty.name().into(), ..Default::default() });
    }
    summary.wall_s = started.elapsed().as_secs_f64();
    summary.ros2 = Some(reports);
    Ok(summary)
}
