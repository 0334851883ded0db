//! `temu-recorder`: the recorder as its own binary (same as `temu record`).
use clap::Parser;

#[derive(Parser)]
#[command(name = "temu-recorder", version, about = "Record TEMU streams from Zenoh into a Parquet archive")]
struct Cli {
    #[command(flatten)]
    args: temu_recorder::cli::RecordArgs,
}

fn main() -> std::process::ExitCode {
    match temu_recorder::cli::main(Cli::parse().args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
