//! `temu`: the one user-facing binary. Each subcommand is a thin shell over a
//! library crate.

mod archive_cmd;
mod bench;
mod bench_pipeline;
mod certs_cmd;
mod dataset_cmd;
mod demo;
mod router_cmd;
mod schema_cmd;
mod sim_cmd;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "temu", version, about = "TEMU: tactile slip detection services over Zenoh", propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The whole pipeline on simulated robots (router, ingest, window, infer, metrics, record), alerts live, then the metrics table.
    Demo(demo::DemoArgs),
    /// Simulate PoseIt-style grasps offline into a new archive (no network, no services).
    Sim(sim_cmd::SimArgs),
    /// Inspect archives.
    #[command(subcommand)]
    Archive(ArchiveCommand),
    /// Benchmarks: print a table of throughput figures.
    Bench(bench::BenchArgs),
    /// Publish sensor streams of simulated robots (or an archive) onto Zenoh (the ingest service).
    Ingest(temu_ingest::cli::IngestArgs),
    /// Record streams from Zenoh into an archive (the recorder service).
    Record(temu_recorder::cli::RecordArgs),
    /// Publish an archive back onto Zenoh with its recorded timing.
    Replay(temu_replay::cli::ReplayArgs),
    /// Sensor streams from Zenoh into model windows (the windowing service).
    Window(temu_windower::cli::WindowArgs),
    /// Windows from Zenoh → ONNX Runtime → slip predictions and alerts (the inference service).
    Infer(temu_infer::cli::InferArgs),
    /// Predictions, alerts and ground truth → online scores, Rerun, Prometheus (the metrics service).
    Metrics(temu_metrics::cli::MetricsArgs),
    /// Print slip alerts live.
    Alerts(temu_infer::cli::AlertsArgs),
    /// Inspect models, print their window spec, reload running services.
    #[command(subcommand)]
    Model(temu_infer::cli::ModelCommand),
    /// Training datasets from archives.
    #[command(subcommand)]
    Dataset(dataset_cmd::DatasetCommand),
    /// A Zenoh router in-process, for networks without zenohd.
    Router(router_cmd::RouterArgs),
    /// A fleet CA, one TLS identity per service role, and the router's access control.
    Certs(certs_cmd::CertsArgs),
    /// TEMU's JSON Schemas: list, print, validate captured messages and service summaries.
    #[command(subcommand)]
    Schema(schema_cmd::SchemaCommand),
    /// Import external datasets into an archive.
    #[command(subcommand)]
    Import(ImportCommand),
}

#[derive(Subcommand)]
enum ImportCommand {
    #[command(flatten)]
    Poseit(temu_poseit::cli::ImportCommand),
    /// Convert a rosbag2 bag (MCAP or sqlite3) into an archive, by a ROS 2 topic map.
    Rosbag(temu_ros2::cli::RosbagArgs),
}

#[derive(Subcommand)]
enum ArchiveCommand {
    /// Print an archive's manifest summary and episode label balance.
    Info {
        /// Archive folder.
        dir: PathBuf,
    },
    /// Verify every segment reads back whole and report what an interrupted
    /// recording left; exits 1 if anything needs attention.
    Check {
        dir: PathBuf,
    },
    /// Salvage an interrupted recording: convert write-ahead logs into
    /// segments, remove half-written files, rebuild episodes and manifest.
    Recover {
        dir: PathBuf,
    },
}

fn main() -> ExitCode {
    temu_runtime::telemetry::init_tracing();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Sim(args) => sim_cmd::run(args),
        Command::Archive(ArchiveCommand::Info { dir }) => archive_cmd::info(&dir),
        Command::Archive(ArchiveCommand::Check { dir }) => archive_cmd::check(&dir),
        Command::Archive(ArchiveCommand::Recover { dir }) => archive_cmd::recover(&dir),
        Command::Bench(args) => bench::run(args),
        Command::Ingest(args) => temu_ingest::cli::main(args),
        Command::Record(args) => temu_recorder::cli::main(args),
        Command::Replay(args) => temu_replay::cli::main(args),
        Command::Window(args) => temu_windower::cli::main(args),
        Command::Infer(args) => temu_infer::cli::main(args),
        Command::Metrics(args) => temu_metrics::cli::main(args),
        Command::Alerts(args) => temu_infer::cli::alerts_main(args),
        Command::Model(cmd) => temu_infer::cli::model_main(cmd),
        Command::Dataset(cmd) => dataset_cmd::run(cmd),
        Command::Router(args) => router_cmd::run(args),
        Command::Certs(args) => certs_cmd::run(args),
        Command::Schema(cmd) => schema_cmd::run(cmd),
        Command::Import(ImportCommand::Poseit(cmd)) => temu_poseit::cli::main(cmd),
        Command::Import(ImportCommand::Rosbag(args)) => temu_ros2::cli::main(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<archive_cmd::ProblemsFound>().is_some() => ExitCode::FAILURE,
        Err(e) if e.downcast_ref::<schema_cmd::Invalid>().is_some() => {
            eprintln!("{e}");
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
