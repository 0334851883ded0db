//! `temu-metrics`: the metrics service alone (same flags as `temu metrics`).

use clap::Parser;

#[derive(Parser)]
#[command(name = "temu-metrics", version, about = "Predictions, alerts and ground truth → online scores, Rerun, Prometheus")]
struct Args {
    #[command(flatten)]
    args: temu_metrics::cli::MetricsArgs,
}

fn main() -> std::process::ExitCode {
    match temu_metrics::cli::main(Args::parse().args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
