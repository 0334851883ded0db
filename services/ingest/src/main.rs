//! `temu-ingest`: the ingest service as its own binary (same as `temu ingest`).
use clap::Parser;

#[derive(Parser)]
#[command(name = "temu-ingest", version, about = "Publish canonical sensor streams of a robot fleet onto Zenoh")]
struct Cli {
    #[command(flatten)]
    args: temu_ingest::cli::IngestArgs,
}

fn main() -> std::process::ExitCode {
    match temu_ingest::cli::main(Cli::parse().args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
