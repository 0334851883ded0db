//! `temu`: the one user-facing binary. Each subcommand is a thin shell over a
//! library crate.

mod archive_cmd;
mod bench;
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
    /// Simulate PoseIt-style grasps offline into a new archive (no network, no services).
    Sim(sim_cmd::SimArgs),
    /// Inspect archives.
    #[command(subcommand)]
    Archive(ArchiveCommand),
    /// Benchmarks: print a table of throughput figures.
    Bench(bench::BenchArgs),
}

#[derive(Subcommand)]
enum ArchiveCommand {
    /// Print an archive's manifest summary and episode label balance.
    Info {
        /// Archive folder.
        dir: PathBuf,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim(args) => sim_cmd::run(args),
        Command::Archive(ArchiveCommand::Info { dir }) => archive_cmd::info(&dir),
        Command::Bench(args) => bench::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
