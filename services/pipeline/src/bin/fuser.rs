//! The `fuser` service process (logic in `r3dp_pipeline`). Exit codes: 0 ok, 1 failure, 2 usage.

use clap::Parser;

#[derive(Parser)]
#[command(name = "fuser", about = "R3DP fuser service")]
struct Args {
    #[command(flatten)]
    args: r3dp_pipeline::PipelineArgs,
}

fn main() {
    r3dp_telemetry::init("fuser", r3dp_telemetry::LogFormat::from_env());
    if let Err(e) = r3dp_pipeline::fuser::run(Args::parse().args) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
