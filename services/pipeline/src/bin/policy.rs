//! The `policy` service process (logic in `r3dp_pipeline`). Exit codes: 0 ok, 1 failure, 2 usage.

use clap::Parser;

#[derive(Parser)]
#[command(name = "policy", about = "R3DP policy service")]
struct Args {
    #[command(flatten)]
    args: r3dp_pipeline::PipelineArgs,
}

fn main() {
    r3dp_telemetry::init("policy", r3dp_telemetry::LogFormat::from_env());
    if let Err(e) = r3dp_pipeline::policy::run(Args::parse().args) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
