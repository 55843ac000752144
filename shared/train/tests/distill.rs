//! TFPNet distillation end to end on tiny models and two small recorded episodes: the teacher-feature
//! cache is keyed by the teacher (a new teacher recomputes, the same one reads it back), and a few
//! training steps lower the validation loss.

mod common;

use common::episodes;
use r3dp_train::data::{self, Split};
use r3dp_train::teacher::{self, VggtJob};
use r3dp_train::tfpnet::{self, RunOptions, Teacher, TfpnetJob};
use std::path::{Path, PathBuf};

/// A tiny teacher trained for two updates with `seed`: its run directory's exported weights.
fn tiny_teacher(seed: u64, dir: &Path) -> PathBuf {
    let text = format!(
        r#"
job = "vggt"
seed = {seed}
[data]
episodes = "{}"
validation_seed_modulo = 2
frame_stride = 4
[model]
preset = "tiny"
[optim]
steps = 2
warmup_steps = 1
"#,
        episodes().display()
    );
    let job = VggtJob::parse(Path::new("teacher.toml"), &text).unwrap();
    teacher::train(&job, dir, &RunOptions::default(), &mut |_| {}).unwrap();
    dir.join("teacher.safetensors")
}

#[test]
fn a_new_teacher_invalidates_the_cache() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (
        tiny_teacher(3, &tmp.path().join("a")),
        tiny_teacher(4, &tmp.path().join("b")),
    );
    let cache = tmp.path().join("cache");
    let files = data::list_episodes(episodes()).unwrap();
    let set = data::load_geo(&files, Split::All, 0, 1).unwrap();
    let (ta, tb) = (Teacher::load(&a).unwrap(), Teacher::load(&b).unwrap());
    assert_ne!(ta.key, tb.key);
    let run = |t: &Teacher| {
        let mut computed = Vec::new();
        let f = tfpnet::features(t, &set, &cache, &mut |_, _, c| computed.push(c)).unwrap();
        (f, computed)
    };
    let (fa, ca) = run(&ta);
    assert_eq!(ca, vec![true, true], "a cold cache computes every episode");
    let (fa2, ca2) = run(&ta);
    assert_eq!(
        ca2,
        vec![false, false],
        "the same teacher reads its cache back"
    );
    let (fb, cb) = run(&tb);
    assert_eq!(cb, vec![true, true], "another teacher recomputes");
    for ((x, y), z) in fa.iter().zip(&fa2).zip(&fb) {
        let d = |p: &candle_core::Tensor, q: &candle_core::Tensor| {
            (p.to_dtype(candle_core::DType::F32).unwrap()
                - q.to_dtype(candle_core::DType::F32).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
        };
        assert_eq!(d(x, y), 0.0);
        assert!(d(x, z) > 0.0, "two teachers gave the same features");
    }
    for f in &files {
        assert_ne!(
            tfpnet::cache_path(&cache, &ta.key, f).unwrap(),
            tfpnet::cache_path(&cache, &tb.key, f).unwrap()
        );
        assert!(tfpnet::cache_path(&cache, &tb.key, f).unwrap().exists());
    }
}

#[test]
fn a_few_steps_lower_the_validation_loss() {
    let tmp = tempfile::tempdir().unwrap();
    let teacher = tiny_teacher(3, &tmp.path().join("teacher"));
    let text = format!(
        r#"
job = "tfpnet"
seed = 1
[data]
episodes = "{}"
validation_seed_modulo = 2
[teacher]
weights = "{}"
cache = "{}"
[model]
preset = "tiny"
# Drawn heads: the untrained loss is far above reuse, so a few updates must show learning. With
# zero heads (the default) the tiny network starts at reuse, which 40 updates of a width-16
# network do not beat on a random teacher (the unit test checks that start instead).
zero_heads = false
[sequence]
frames = 3
max_gap = 2
[optim]
steps = 40
batch = 2
peak_lr = 3e-3
warmup_steps = 2
[log]
every = 5
validate_every = 20
validation_frames = 4
checkpoint_every = 20
"#,
        episodes().display(),
        teacher.display(),
        tmp.path().join("cache").display()
    );
    let job = TfpnetJob::parse(Path::new("tfpnet.toml"), &text).unwrap();
    let out = tmp.path().join("run");
    let s = tfpnet::train(
        &job,
        &out,
        &RunOptions::default(),
        &mut |_, _, _| {},
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(s.step, 40);
    let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    let val: Vec<f64> = csv
        .lines()
        .skip(1)
        .filter(|l| l.split(',').nth(1) == Some("val"))
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    assert!(val.len() >= 2, "{csv}");
    let (first, last) = (val[0], *val.last().unwrap());
    assert!(
        last < 0.8 * first,
        "validation roll-out loss {first} → {last} (expected a 20 % drop)"
    );
    // The exported weights load back with their description.
    let w = tmp.path().join("tfpnet.safetensors");
    r3dp_train::run::export(&out, &w, candle_core::DType::F16).unwrap();
    let (_, info) = tfpnet::load_weights(&w).unwrap();
    assert_eq!(info.provenance.step, 40);
    assert_eq!(info.teacher_key, Teacher::load(&teacher).unwrap().key);
}
