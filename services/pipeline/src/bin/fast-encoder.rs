//! The `fast-encoder` service process (logic in `r3dp_pipeline`). Exit codes: 0 ok, 1 failure, 2 usage.

use clap::Parser;

#[derive(Parser)]
#[command(name = "fast-encoder", about = "R3DP fast-encoder service")]
struct Args {
    #[command(flatten)]
    args: r3dp_pipeline::PipelineArgs,
}

fn main() {
    r3dp_telemetry::init("fast-encoder", r3dp_telemetry::LogFormat::from_env());
    if let Err(e) = r3dp_pipeline::fast_encoder::run(Args::parse().args) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
