//! The trainer end to end on a tiny VGGT and one small recorded episode: the loss falls on a fixed
//! frame, a resumed run is bit-identical to an uninterrupted one, `--extend` lengthens a finished
//! run's schedule and nothing else, and bad checkpoints are refused without touching anything.

mod common;

use common::episodes;
use r3dp_train::checkpoint;
use r3dp_train::teacher::{self, RunOptions, VggtJob};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// A tiny job over the test episodes; seed 2 is the validation split (seed % 2 == 0).
fn job(steps: u64, stride: usize) -> VggtJob {
    job_in(episodes(), steps, stride)
}

/// [`job`] over the episodes in `data`.
fn job_in(data: &Path, steps: u64, stride: usize) -> VggtJob {
    let text = format!(
        r#"
job = "vggt"
seed = 3
threads = 0
[data]
episodes = "{}"
validation_seed_modulo = 2
frame_stride = {stride}
[model]
preset = "tiny"
[optim]
steps = {steps}
batch = 2
peak_lr = 3e-3
warmup_steps = 2
[log]
every = 2
validate_every = 4
validation_frames = 2
checkpoint_every = 3
"#,
        data.display()
    );
    VggtJob::parse(Path::new("test.toml"), &text).unwrap()
}

fn tensors(path: &Path) -> HashMap<String, Vec<u8>> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(k, v)| (k, v.data().to_vec()))
        .collect()
}

/// A run's training rows in metrics.csv: (step, loss, lr).
fn train_rows(dir: &Path) -> Vec<(u64, f64, f64)> {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[1] == "train")
        .map(|f| {
            (
                f[0].parse().unwrap(),
                f[2].parse().unwrap(),
                f[3].parse().unwrap(),
            )
        })
        .collect()
}

#[test]
fn loss_falls_on_a_fixed_frame() {
    // Stride 1000: the first frame of the one training episode, seen every step.
    let dir = tempfile::tempdir().unwrap();
    let j = job(60, 1000);
    teacher::train(&j, dir.path(), &RunOptions::default(), &mut |_| {}).unwrap();
    let train: Vec<f64> = train_rows(dir.path()).iter().map(|r| r.1).collect();
    let (first, last) = (train[0], *train.last().unwrap());
    assert!(
        last < 0.5 * first,
        "overfitting one frame: loss {first} → {last} (expected at least halved)"
    );
    assert!(dir.path().join("loss.svg").exists());
    let csv = std::fs::read_to_string(dir.path().join("metrics.csv")).unwrap();
    assert!(csv.contains(",val,"), "validation rows are logged");
    // Weights get the mode of any other file the trainer writes (0666 less the umask), not the
    // 0600 of safetensors' own tempfile writer.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = |f: &std::path::Path| std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
        let csv_mode = mode(&dir.path().join("metrics.csv"));
        for f in [
            dir.path().join("teacher.safetensors"),
            dir.path().join("checkpoint").join(checkpoint::TENSORS),
        ] {
            assert_eq!(mode(&f), csv_mode, "{}: mode {:o}", f.display(), mode(&f));
        }
    }
}

#[test]
fn resume_is_bit_identical() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let j = job(8, 1);
    teacher::train(&j, a.path(), &RunOptions::default(), &mut |_| {}).unwrap();
    let half = RunOptions {
        stop_after: Some(4),
        ..Default::default()
    };
    teacher::train(&j, b.path(), &half, &mut |_| {}).unwrap();
    let resume = RunOptions {
        resume: true,
        ..Default::default()
    };
    let s = teacher::train(&j, b.path(), &resume, &mut |_| {}).unwrap();
    assert_eq!(s.step, 8);
    let (ta, tb) = (
        tensors(&a.path().join("checkpoint").join(checkpoint::TENSORS)),
        tensors(&b.path().join("checkpoint").join(checkpoint::TENSORS)),
    );
    assert_eq!(ta.len(), tb.len());
    assert!(
        ta.keys().any(|k| k.starts_with("adam.m.")) && ta.keys().any(|k| k.starts_with("ema."))
    );
    for (k, v) in &ta {
        assert!(
            tb[k] == *v,
            "{k} differs between 8 steps and 4 + resume + 4"
        );
    }
    // The log of the resumed run is the uninterrupted one's (less the timing column).
    let rows = |d: &Path| -> Vec<String> {
        std::fs::read_to_string(d.join("metrics.csv"))
            .unwrap()
            .lines()
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                [&f[..5], &f[6..]].concat().join(",")
            })
            .collect()
    };
    assert_eq!(rows(a.path()), rows(b.path()));
}

#[test]
fn extend_lengthens_a_finished_run_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    // Its own copy of the episodes, so that one can be renamed (other data, the same config).
    let data = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(episodes()).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, data.path().join(p.file_name().unwrap())).unwrap();
    }
    let job = |steps| job_in(data.path(), steps, 1);
    teacher::train(&job(4), dir.path(), &RunOptions::default(), &mut |_| {}).unwrap();
    let extend = RunOptions {
        resume: true,
        extend: true,
        ..Default::default()
    };
    let resume = RunOptions {
        resume: true,
        ..Default::default()
    };
    let err = |j: &VggtJob, o: &RunOptions| {
        teacher::train(j, dir.path(), o, &mut |_| {})
            .expect_err("refused")
            .to_string()
    };
    // A plain resume with a longer schedule is refused, and says how to lengthen it.
    let e = err(&job(8), &resume);
    assert!(
        e.contains("another config") && e.contains("--extend"),
        "{e}"
    );
    // --extend shortens nothing, and changes nothing but the length.
    let e = err(&job(3), &extend);
    assert!(e.contains("shorten"), "{e}");
    let mut other = job(8);
    other.optim.peak_lr = 1e-4;
    let e = err(&other, &extend);
    assert!(
        e.contains("another config") && !e.contains("--extend"),
        "{e}"
    );
    // A lengthening over other episodes is refused for the episodes.
    let (one, renamed) = (
        data.path().join("pick-place-0001.mcap"),
        data.path().join("pick-place-0003.mcap"),
    );
    std::fs::rename(&one, &renamed).unwrap();
    let e = err(&job(8), &extend);
    assert!(
        e.contains("lengthened (--extend)") && e.contains("the same episodes"),
        "{e}"
    );
    std::fs::rename(&renamed, &one).unwrap();

    // Interrupted after the extension (--stop-after 6), then the same command again: one
    // extension recorded, not two.
    let part = RunOptions {
        stop_after: Some(6),
        ..extend.clone()
    };
    let e = err(
        &job(8),
        &RunOptions {
            stop_after: Some(4),
            ..extend.clone()
        },
    );
    assert!(e.contains("would train nothing"), "{e}");
    assert_eq!(
        teacher::train(&job(8), dir.path(), &part, &mut |_| {})
            .unwrap()
            .step,
        6
    );
    let s = teacher::train(&job(8), dir.path(), &extend, &mut |_| {}).unwrap();
    assert_eq!(s.step, 8);
    let side: checkpoint::Sidecar = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("checkpoint").join(checkpoint::SIDECAR)).unwrap(),
    )
    .unwrap();
    assert_eq!(
        side.extensions,
        [checkpoint::Extension {
            at_step: 4,
            from_steps: 4,
            to_steps: 8
        }]
    );
    assert!(side.config.contains("steps = 8"), "{}", side.config);
    let weights_json = std::fs::read_to_string(dir.path().join("teacher.json")).unwrap();
    assert!(weights_json.contains("\"to_steps\": 8"), "{weights_json}");
    // Rows up to the extension follow the 4-step cosine (its schedule ends at step 4), the rows
    // after it the 8-step one. (Past its end the 4-step formula comes back up, and at step 6 it happens
    // to equal the 8-step rate; at step 8 it does not, so that row tells the schedules apart.)
    let cos = |total: u64, step: u64| {
        r3dp_train::optim::Cosine {
            peak_lr: 3e-3,
            warmup: 2,
            total,
        }
        .lr(step)
    };
    let lrs: Vec<(u64, f64)> = train_rows(dir.path()).iter().map(|r| (r.0, r.2)).collect();
    assert_eq!(lrs.iter().map(|r| r.0).collect::<Vec<_>>(), [2, 4, 6, 8]);
    for &(step, lr) in &lrs {
        let want = cos(if step <= 4 { 4 } else { 8 }, step - 1);
        assert!(
            (lr - want).abs() < 1e-12,
            "step {step}: lr {lr}, want {want}"
        );
    }
    assert!((lrs[3].1 - cos(4, 7)).abs() > 1e-4, "{lrs:?}");
}

#[test]
fn bad_checkpoints_are_refused_and_nothing_is_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let j = job(3, 1);
    teacher::train(&j, dir.path(), &RunOptions::default(), &mut |_| {}).unwrap();
    let ck = dir.path().join("checkpoint");
    let snapshot = || -> Vec<(PathBuf, Vec<u8>)> {
        let mut v: Vec<_> = std::fs::read_dir(&ck)
            .unwrap()
            .map(|e| {
                let p = e.unwrap().path();
                let b = std::fs::read(&p).unwrap();
                (p, b)
            })
            .collect();
        v.sort();
        v
    };
    let resume = RunOptions {
        resume: true,
        ..Default::default()
    };
    let err = |j: &VggtJob| {
        teacher::train(j, dir.path(), &resume, &mut |_| {})
            .expect_err("refused")
            .to_string()
    };

    // A fresh run into a directory that holds a checkpoint.
    let before = snapshot();
    let e = teacher::train(&j, dir.path(), &RunOptions::default(), &mut |_| {})
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("--resume"), "{e}");
    // Another config.
    let mut other = job(3, 1);
    other.optim.peak_lr = 1e-4;
    let e = err(&other);
    assert!(
        e.contains("another config") && e.contains("checkpoint.json"),
        "{e}"
    );
    assert_eq!(snapshot(), before, "nothing was overwritten");

    // Wrong job in the sidecar.
    let side = ck.join(checkpoint::SIDECAR);
    let text = std::fs::read_to_string(&side).unwrap();
    std::fs::write(
        &side,
        text.replace("\"job\": \"vggt\"", "\"job\": \"tfpnet\""),
    )
    .unwrap();
    let e = err(&j);
    assert!(
        e.contains("\"tfpnet\" checkpoint") && e.contains("checkpoint.json"),
        "{e}"
    );
    std::fs::write(&side, &text).unwrap();

    // A truncated tensor file.
    let tensors = ck.join(checkpoint::TENSORS);
    let full = std::fs::read(&tensors).unwrap();
    std::fs::write(&tensors, &full[..full.len() / 2]).unwrap();
    let before = snapshot();
    let e = err(&j);
    assert!(
        e.contains("checkpoint.safetensors") && e.contains("truncated"),
        "{e}"
    );
    assert!(e.contains("nothing was overwritten"), "{e}");
    assert_eq!(snapshot(), before);
    std::fs::write(&tensors, &full).unwrap();

    // Wrong shapes: the checkpoint against a model of another width, named by tensor.
    let loaded = checkpoint::load(&ck, teacher::JOB).unwrap();
    let mut cfg = teacher::preset("tiny").unwrap();
    cfg.dpt_features = 16;
    let (_, params) = teacher::build(&cfg, 0).unwrap();
    let mut opt = r3dp_train::optim::AdamW::new(params, Default::default()).unwrap();
    let mut ema = r3dp_train::optim::Ema::new(opt.params(), Default::default()).unwrap();
    let e = checkpoint::restore(&loaded, &mut opt, &mut ema)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("model.depth_head.") && e.contains("expects"),
        "{e}"
    );

    // And the intact checkpoint still resumes.
    let mut longer = j.clone();
    longer.optim.steps = 3;
    teacher::train(&longer, dir.path(), &resume, &mut |_| {}).unwrap();
}

#[test]
fn configs_reject_unknown_keys_and_other_jobs() {
    let p = Path::new("configs/train/x.toml");
    let e = VggtJob::parse(p, "job = \"vggt\"\n[optim]\nstep = 3\n")
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("x.toml") && e.contains("unknown field") && e.contains("step"),
        "{e}"
    );
    let e = VggtJob::parse(p, "job = \"policy\"\n")
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("\"policy\""), "{e}");
    let e = VggtJob::parse(p, "[model]\npreset = \"huge\"\n")
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("huge") && e.contains("cpu-small"), "{e}");
    // The shipped config parses.
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/train/vggt.toml");
    VggtJob::parse(&shipped, &std::fs::read_to_string(&shipped).unwrap()).unwrap();
}
