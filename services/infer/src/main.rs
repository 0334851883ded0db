//! `temu-infer`: the inference service alone (same flags as `temu infer`).

use clap::Parser;

#[derive(Parser)]
#[command(name = "temu-infer", version, about = "Model windows from Zenoh → ONNX Runtime → slip predictions and alerts")]
struct Args {
    #[command(flatten)]
    args: temu_infer::cli::InferArgs,
}

fn main() -> std::process::ExitCode {
    match temu_infer::cli::main(Args::parse().args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
