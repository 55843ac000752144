//! The `camera` service process (logic in `r3dp_pipeline`). Exit codes: 0 ok, 1 failure, 2 usage.

use clap::Parser;

#[derive(Parser)]
#[command(name = "camera", about = "R3DP camera service")]
struct Args {
    #[command(flatten)]
    args: r3dp_pipeline::camera::CameraArgs,
}

fn main() {
    r3dp_telemetry::init("camera", r3dp_telemetry::LogFormat::from_env());
    if let Err(e) = r3dp_pipeline::camera::run(Args::parse().args) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
