//! `temu-windower`: the windowing service as its own binary (same as `temu window`).
use clap::Parser;

#[derive(Parser)]
#[command(name = "temu-windower", version, about = "Sensor streams from Zenoh into model windows")]
struct Cli {
    #[command(flatten)]
    args: temu_windower::cli::WindowArgs,
}

fn main() -> std::process::ExitCode {
    match temu_windower::cli::main(Cli::parse().args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
