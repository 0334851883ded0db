//! `temu-replay`: replay as its own binary (same as `temu replay`).
use clap::Parser;

#[derive(Parser)]
#[command(name = "temu-replay", version, about = "Publish a TEMU archive back onto Zenoh with its recorded timing")]
struct Cli {
    #[command(flatten)]
    args: temu_replay::cli::ReplayArgs,
}

fn main() -> std::process::ExitCode {
    match temu_replay::cli::main(Cli::parse().args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
