//! Do payloads sent from a [`ShmPool`] arrive intact when the pool runs out
//! and the subscriber holds them for a while (an inference service behind its
//! windows)? Two processes through a `temu router`:
//!
//! ```text
//! temu router --listen tcp/127.0.0.1:7600 --no-multicast &
//! cargo run --release -p temu-runtime --example shm_stress -- sub 7600 20000 400 &
//! cargo run --release -p temu-runtime --example shm_stress -- pub 7600 20000 13479 64 500
//! ```
//!
//! `pub PORT N BYTES POOL_PAYLOADS RATE_HZ`: N payloads of BYTES from a pool with
//! room for POOL_PAYLOADS, at RATE_HZ, with the windows' QoS; each payload
//! is its sequence number followed by bytes derived from it.
//! `sub PORT N HOLD_MS`: holds every payload HOLD_MS before checking it (as a
//! queue would), then prints how many arrived, intact, corrupt, out of order.

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use temu_runtime::qos::{declare_output_publisher, Output};
use temu_runtime::shm::ShmPool;
use temu_runtime::ZenohConfig;

const KEY: &str = "temu/v1/stress/window";

fn client(port: u16) -> ZenohConfig {
    ZenohConfig {
        mode: Some(temu_runtime::config::Mode::Client),
        connect: Some(vec![format!("tcp/127.0.0.1:{port}")]),
        multicast_scouting: Some(false),
        ..Default::default()
    }
}

fn fill(seq: u64, buf: &mut [u8]) {
    buf[..8].copy_from_slice(&seq.to_le_bytes());
    for (i, b) in buf[8..].iter_mut().enumerate() {
        *b = (seq as u8).wrapping_mul(31).wrapping_add(i as u8);
    }
}

fn intact(buf: &[u8]) -> Option<u64> {
    let seq = u64::from_le_bytes(buf.get(..8)?.try_into().ok()?);
    buf[8..].iter().enumerate().all(|(i, &b)| b == (seq as u8).wrapping_mul(31).wrapping_add(i as u8)).then_some(seq)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize| -> Result<u64> { args.get(i).context("missing argument")?.parse().context("not a number") };
    match args.first().map(String::as_str) {
        Some("pub") => {
            let (port, n, bytes, pool_n, rate) = (num(1)? as u16, num(2)?, num(3)? as usize, num(4)? as usize, num(5)?);
            let session = client(port).open().await?;
            let publisher = declare_output_publisher(&session, KEY.into(), Output::Window).await?;
            while !publisher.matching_status().await.map_err(temu_runtime::zerr)?.matching() {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            let pool = ShmPool::new(pool_n * bytes)?;
            let t0 = Instant::now();
            for seq in 0..n {
                let due = t0 + Duration::from_secs_f64(seq as f64 / rate as f64);
                tokio::time::sleep_until(due.into()).await;
                let (payload, _) = pool.payload(bytes, |b| fill(seq, b));
                publisher.put(payload).await.map_err(temu_runtime::zerr)?;
            }
            println!("published {n}: {} from the pool, {} from the heap", pool.allocated(), pool.fallbacks());
            tokio::time::sleep(Duration::from_secs(2)).await;
            session.close().await.map_err(temu_runtime::zerr)?;
        }
        Some("sub") => {
            let (port, n, hold_ms) = (num(1)? as u16, num(2)?, num(3)?);
            let session = client(port).open().await?;
            let (tx, rx) = std::sync::mpsc::channel::<(Instant, zenoh::bytes::ZBytes, bool)>();
            let _sub = session
                .declare_subscriber(KEY)
                .callback(move |s| {
                    let shm = s.payload().as_shm().is_some();
                    let _ = tx.send((Instant::now(), s.payload().clone(), shm));
                })
                .await
                .map_err(temu_runtime::zerr)?;
            let check = std::thread::spawn(move || {
                let (mut got, mut ok, mut corrupt, mut disorder, mut shm_n, mut last) = (0u64, 0u64, 0u64, 0u64, 0u64, None::<u64>);
                while got < n {
                    let Ok((at, payload, shm)) = rx.recv_timeout(Duration::from_secs(10)) else { break };
                    got += 1;
                    shm_n += u64::from(shm);
                    let hold = (at + Duration::from_millis(hold_ms)).saturating_duration_since(Instant::now());
                    std::thread::sleep(hold);
                    match intact(&payload.to_bytes()) {
                        Some(seq) => {
                            ok += 1;
                            if last.is_some_and(|l| seq <= l) {
                                disorder += 1;
                            }
                            last = Some(seq);
                        }
                        None => corrupt += 1,
                    }
                }
                println!("received {got} of {n} ({shm_n} in shared memory): {ok} intact, {corrupt} corrupt, {disorder} out of order");
                corrupt
            });
            let corrupt = tokio::task::spawn_blocking(move || check.join()).await?.map_err(|_| anyhow::anyhow!("checker panicked"))?;
            session.close().await.map_err(temu_runtime::zerr)?;
            if corrupt > 0 {
                bail!("{corrupt} corrupt payloads");
            }
        }
        _ => bail!("usage: shm_stress pub PORT N BYTES POOL_PAYLOADS RATE_HZ | sub PORT N HOLD_MS"),
    }
    Ok(())
}
