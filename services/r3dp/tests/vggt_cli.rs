//! `r3dp vggt run` end to end: outputs, PNGs, and clear errors for bad input.

use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

const R3DP: &str = env!("CARGO_BIN_EXE_r3dp");

fn dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("r3dp-cli-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write_images(path: &Path, s: usize, c: usize, h: usize, w: usize, poison: Option<f32>) {
    let n = s * c * h * w;
    let mut v: Vec<f32> = (0..n)
        .map(|i| 0.5 + 0.4 * (i as f32 * 0.01).sin())
        .collect();
    if let Some(p) = poison {
        v[n / 2] = p;
    }
    let t = Tensor::from_vec(v, (s, c, h, w), &Device::Cpu).unwrap();
    candle_core::safetensors::save(&HashMap::from([("images".to_string(), t)]), path).unwrap();
}

fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(R3DP).args(args).output().unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

#[test]
fn vggt_run_writes_every_layer_depth_and_pngs() {
    let d = dir("ok");
    let (inp, out, png) = (
        d.join("in.safetensors"),
        d.join("out.safetensors"),
        d.join("png"),
    );
    write_images(&inp, 2, 3, 28, 42, None);
    let (ok, text) = run(&[
        "vggt",
        "run",
        "--images",
        inp.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    let t = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    // cpu-small: 8 layers of width 2·128, 5 special tokens + 2×3 patches.
    for i in 0..8 {
        assert_eq!(t[&format!("layer.{i}")].dims(), &[2, 11, 256], "layer.{i}");
    }
    assert_eq!(t["depth"].dims(), &[2, 28, 42]);
    assert_eq!(t["depth_conf"].dims(), &[2, 28, 42]);
    assert_eq!(t["dino_patch_tokens"].dims(), &[2, 6, 128]);
    assert_eq!(t["patch_start_idx"].to_vec1::<f32>().unwrap(), vec![5.0]);
    assert!(png.join("depth_0.png").exists() && png.join("depth_1.png").exists());
    assert!(
        !d.read_dir().unwrap().any(|e| {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            name.contains("tmp") || name.ends_with(".partial")
        }),
        "temporary file left"
    );
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn bad_inputs_give_clear_errors() {
    let d = dir("bad");
    let out = d.join("out.safetensors");
    let case = |name: &str, s, c, h, w, poison| {
        let p = d.join(name);
        write_images(&p, s, c, h, w, poison);
        let (ok, text) = run(&[
            "vggt",
            "run",
            "--images",
            p.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(!ok, "{name} was accepted");
        assert!(!text.contains("panicked"), "{text}");
        text
    };
    assert!(case("size.safetensors", 1, 3, 30, 42, None).contains("not a multiple of 14"));
    assert!(case("gray.safetensors", 1, 1, 28, 42, None).contains("1 channels, expected 3"));
    assert!(case("nan.safetensors", 1, 3, 28, 42, Some(f32::NAN)).contains("non-finite"));
    let other = d.join("other.safetensors");
    candle_core::safetensors::save(
        &HashMap::from([(
            "pixels".to_string(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
        )]),
        &other,
    )
    .unwrap();
    let (ok, text) = run(&[
        "vggt",
        "run",
        "--images",
        other.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !ok && text.contains("no tensor `images` (found: pixels)"),
        "{text}"
    );
    let (ok, text) = run(&[
        "vggt",
        "run",
        "--weights",
        other.to_str().unwrap(),
        "--images",
        d.join("nan.safetensors").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && !text.contains("panicked"), "{text}");
    assert!(!out.exists(), "an output was written for bad input");
    std::fs::remove_dir_all(d).unwrap();
}
