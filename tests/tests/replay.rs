//! Replay-driven regression tests: the golden sessions under `tests/data/golden` replay through the
//! real pipeline (bit-exact on the CPU that recorded them, within float noise on any other); a changed τ or weight seed is caught with the first divergent stage and
//! frame; bad session files are clear errors; `--bless` rewrites a golden only when asked.
//!
//! Binaries are looked up in `target/release/` (run with `cargo test --release --workspace`).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn r3dp() -> PathBuf {
    r3dp_tests::bin_dir().join("r3dp")
}

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("data/golden")
}

fn goldens() -> Vec<PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(golden_dir())
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    v.sort();
    assert!(
        !v.is_empty(),
        "no golden sessions in {}",
        golden_dir().display()
    );
    v
}

/// `r3dp replay SESSION --check …`, from a working directory unrelated to the session's (relative
/// paths in its embedded config resolve against the session's folder).
fn replay(session: &Path, extra: &[&str]) -> Output {
    Command::new(r3dp())
        .current_dir(std::env::temp_dir())
        .arg("replay")
        .arg(session)
        .arg("--check")
        .args(extra)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// What a golden may differ by on another CPU than the one that recorded it: the matrix kernels
/// (AVX-512 or AVX2, chosen at run time) sum in another order. Measured: max |Δ| 1.5e-6 (S3DF),
/// 2.9e-6 (actions) between the Xeon that recorded the goldens and an AMD EPYC; a changed weight
/// seed moves the R3DF by 3. Recording and replay on one machine stay bit-exact
/// (`a_fresh_recording_with_full_tensors_replays_bit_exact`).
const ACROSS_CPUS: &[&str] = &[
    "--tolerance",
    "s3df=1e-4,0.99999",
    "--tolerance",
    "r3df=1e-4,0.99999",
    "--tolerance",
    "fused=1e-4,0.99999",
    "--tolerance",
    "actions=1e-4,0.99999",
];

#[test]
fn golden_sessions_replay_within_float_noise_on_any_cpu() {
    let _one = r3dp_tests::one_pipeline();
    for g in goldens() {
        let o = replay(&g, ACROSS_CPUS);
        assert!(o.status.success(), "{}: {}", g.display(), text(&o));
        assert!(
            String::from_utf8_lossy(&o.stdout).contains("identical"),
            "{}",
            text(&o)
        );
    }
}

#[test]
fn the_trained_golden_finds_its_bundle_beside_it_and_a_wrong_config_dir_names_the_bundle() {
    let g = golden_dir().join("trained-pick-place.mcap");
    assert!(g.is_file(), "the trained golden {} is missing", g.display());
    // It guards the shipped weights: the embedded config names the bundle, relative to the folder.
    let config = r3dp_supervisor::session::Session::read(&g).unwrap().config;
    assert!(
        config.contains("bundle = \"../../../checkpoints/policy-r3dp-pick-place.safetensors\""),
        "{config}"
    );
    // The replay itself runs in golden_sessions_replay_within_float_noise_on_any_cpu; resolved
    // against another folder the bundle is not there, and the error says which key and file.
    let elsewhere = tempfile::tempdir().unwrap();
    let o = replay(&g, &["--config-dir", elsewhere.path().to_str().unwrap()]);
    assert!(!o.status.success(), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("pipeline.models.bundle")
            && err.contains("policy-r3dp-pick-place.safetensors does not exist"),
        "{}",
        text(&o)
    );
}

#[test]
fn a_changed_tau_or_weight_seed_fails_naming_the_first_divergent_stage_and_frame() {
    let _one = r3dp_tests::one_pipeline();
    let g = &goldens()[0];
    let mut args = vec!["--tau", "4"];
    args.extend_from_slice(ACROSS_CPUS);
    let o = replay(g, &args);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains(
            "first divergence: stage s3df, frame 2: recorded 1 message(s), replay produced 0"
        ),
        "{}",
        text(&o)
    );
    let o = replay(g, &["--seed", "8"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("first divergence: stage s3df, frame 0: not bit-exact: max |Δ| = "),
        "{}",
        text(&o)
    );
}

#[test]
fn a_fresh_recording_with_full_tensors_replays_bit_exact() {
    let _one = r3dp_tests::one_pipeline();
    let dir = tempfile::tempdir().unwrap();
    let session = dir.path().join("fresh.mcap");
    let ns = r3dp_schemas::Namespace::unique("rec-fresh");
    let o = Command::new(r3dp())
        .arg("up")
        .arg(golden_dir().join("pipeline.toml"))
        .args(["--namespace", ns.as_str(), "--out"])
        .arg(dir.path().join("run"))
        .arg("--record")
        .arg(&session)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    foxglove_channels_mirror_the_wire_channels(&session);
    let o = replay(&session, &[]);
    assert!(o.status.success(), "{}", text(&o));
    // Full tensors: a tolerance check passes with a zero tolerance too, and reports the stages.
    let o = replay(
        &session,
        &[
            "--tolerance",
            "r3df=0,1",
            "--tolerance",
            "actions=1e-6,0.999999",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("r3df"),
        "{}",
        text(&o)
    );
}

#[test]
fn bless_rewrites_a_golden_only_when_asked() {
    let _one = r3dp_tests::one_pipeline();
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("g.mcap");
    std::fs::copy(&goldens()[0], &copy).unwrap();
    // A failing check does not touch the file.
    let before = std::fs::read(&copy).unwrap();
    assert_eq!(replay(&copy, &["--seed", "8"]).status.code(), Some(1));
    assert_eq!(
        std::fs::read(&copy).unwrap(),
        before,
        "a check never rewrites its session"
    );
    // --bless does: afterwards the new weights match and the old ones diverge.
    let o = replay(&copy, &["--seed", "8", "--bless"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = replay(&copy, &["--seed", "8"]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(replay(&copy, &[]).status.code(), Some(1));
}

#[test]
fn truncated_or_corrupt_sessions_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(&goldens()[0]).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let o = replay(&cut, &[]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("cut.mcap") && e.contains("truncated"),
        "{}",
        text(&o)
    );
    assert!(!e.contains("panicked"), "{}", text(&o));
    let mut bad = bytes.clone();
    bad[0] = b'X';
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, &bad).unwrap();
    let o = replay(&junk, &[]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("junk.mcap") && e.contains("byte offset 0"),
        "{}",
        text(&o)
    );
    let o = replay(&goldens()[0], &["--tolerance", "vibes=1,1"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("s3df, r3df"),
        "{}",
        text(&o)
    );
}

/// A session carries Foxglove's schemas beside the wire channels: one PNG per view per frame, K,
/// proprio, and each action chunk as JSON whose values are the wire chunk's.
fn foxglove_channels_mirror_the_wire_channels(session: &Path) {
    let rec = r3dp_recording::Recording::read(session).unwrap();
    let frames = rec.on("/frames").count();
    let actions: Vec<_> = rec.on("/actions").collect();
    assert!(frames > 0 && !actions.is_empty());
    for view in ["head", "front"] {
        let topic = format!("/camera/{view}/image");
        let ch = rec
            .channel(&topic)
            .unwrap_or_else(|| panic!("{topic} missing"));
        assert_eq!(
            (ch.schema_name.as_str(), ch.schema_encoding.as_str()),
            ("foxglove.CompressedImage", "jsonschema")
        );
        assert_eq!(rec.on(&topic).count(), frames, "{topic}");
        let cal = format!("/camera/{view}/calibration");
        assert_eq!(
            rec.channel(&cal).unwrap().schema_name,
            "foxglove.CameraCalibration"
        );
        let m: serde_json::Value = serde_json::from_slice(&rec.on(&topic).next().unwrap().data)
            .expect("an image message is JSON");
        assert_eq!(
            (m["format"].as_str(), m["frame_id"].as_str()),
            (Some("png"), Some(view))
        );
    }
    let fox: Vec<_> = rec.on("/foxglove/actions").collect();
    assert_eq!(fox.len(), actions.len());
    let h = std::mem::size_of::<r3dp_schemas::ActionChunkHeader>();
    let wire: Vec<f32> = actions[0].data[h..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let j: serde_json::Value = serde_json::from_slice(&fox[0].data).unwrap();
    let steps: Vec<Vec<f32>> = serde_json::from_value(j["steps"].clone()).unwrap();
    let flat: Vec<f32> = steps.concat();
    assert_eq!(flat, wire[..flat.len()].to_vec());
    assert_eq!(rec.on("/foxglove/proprio").count(), frames);
}
