//! The `slow-encoder` service process (logic in `r3dp_pipeline`). Exit codes: 0 ok, 1 failure, 2 usage.

use clap::Parser;

#[derive(Parser)]
#[command(name = "slow-encoder", about = "R3DP slow-encoder service")]
struct Args {
    #[command(flatten)]
    args: r3dp_pipeline::slow_encoder::SlowArgs,
}

fn main() {
    r3dp_telemetry::init("slow-encoder", r3dp_telemetry::LogFormat::from_env());
    if let Err(e) = r3dp_pipeline::slow_encoder::run(Args::parse().args) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
