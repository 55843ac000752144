//! A trained policy in the services. `[pipeline.models] bundle` names a policy's exported weights
//! (`r3dp train export`); the `.json` beside them gives its variant, normalisers and the settings it
//! was trained with, and names the teacher VGGT and TFPNet its features came from, which are looked
//! up in the bundle's folder (the shipped layout: `checkpoints/`). The fuser runs the policy's
//! encoder half, the policy service its head, the slow and fast encoders the frozen networks.
//!
//! [`check`] is the one fit test: `r3dp check`, `r3dp up` and every service at start-up run it, so
//! a bundle that does not fit the pipeline is refused with the same `key: message` everywhere.

use crate::models;
use r3dp_models::policy::Variant;
use r3dp_settings::{Execution, Pipeline, SettingsError, Source};
use r3dp_train::policy::{PolicyInfo, PolicyNet};
use std::path::{Path, PathBuf};

/// What a bundle names, checked against the pipeline.
#[derive(Debug, Clone)]
pub struct Bundle {
    /// The policy's weights.
    pub policy: PathBuf,
    pub info: PolicyInfo,
    /// The teacher VGGT (the slow encoder).
    pub teacher: PathBuf,
    /// TFPNet (the fast encoder; `r3dp` only).
    pub tfpnet: Option<PathBuf>,
}

impl Bundle {
    /// Loads the policy (encoder, head and normalisers).
    pub fn policy_net(&self) -> Result<PolicyNet, SettingsError> {
        PolicyNet::load(&self.policy).map_err(|e| bad(format!("{e}")))
    }
}

fn bad(message: String) -> SettingsError {
    at("pipeline.models.bundle", message)
}

fn at(key: &str, message: String) -> SettingsError {
    SettingsError {
        key: key.into(),
        message,
    }
}

/// A frozen network the description names, looked up beside the bundle.
fn beside(bundle: &Path, named: &Path, what: &str) -> Result<PathBuf, SettingsError> {
    let name = named.file_name().unwrap_or(named.as_os_str());
    let path = bundle.parent().unwrap_or(Path::new(".")).join(name);
    if !path.is_file() {
        return Err(bad(format!(
            "{}: its policy was trained on features of the {what} {}, expected beside it at {}",
            bundle.display(),
            named.display(),
            path.display()
        )));
    }
    Ok(path)
}

/// Checks the bundle `p` names against the pipeline (description, files, and that the policy's
/// weights load with the shapes it describes); `None` without a bundle.
pub fn check(p: &Pipeline) -> Result<Option<Bundle>, SettingsError> {
    let Some(path) = &p.models.bundle else {
        return Ok(None);
    };
    let info: PolicyInfo = r3dp_train::run::read_description(path, "policy").map_err(|e| {
        bad(format!(
            "{e} (a bundle is a policy exported by `r3dp train export`)"
        ))
    })?;
    let name = path.display();
    if info.job != "policy" {
        return Err(bad(format!(
            "{name} holds a {:?} network, not a policy (a bundle is a policy exported by `r3dp \
             train export`; its .json names the teacher and TFPNet)",
            info.job
        )));
    }
    if !matches!(info.variant, Variant::R3dp | Variant::DpVggtMvff) {
        return Err(bad(format!(
            "{name}: a {} policy; the services run the variants with 3-D tokens through MVFF \
             (r3dp, dp-vggt-mvff) — evaluate this one with `r3dp eval policy`",
            info.variant.name()
        )));
    }
    let runs = models::variant(p);
    if runs != info.variant {
        let hint = match info.variant {
            Variant::DpVggtMvff => "VGGT on every observation: use mode = \"naive\"",
            _ => "use mode = \"realtime\", \"lockstep\" or \"inline\" (τ > 1 unless realtime)",
        };
        return Err(at(
            "pipeline.mode",
            format!(
                "the bundle's policy is {}; this pipeline runs {} (mode {}, τ {}): {hint}",
                info.variant.name(),
                runs.name(),
                p.mode.as_str(),
                p.tau
            ),
        ));
    }
    if info.views != p.views as usize {
        return Err(at(
            "pipeline.views",
            format!(
                "the bundle's policy sees {} views; the pipeline has {}",
                info.views, p.views
            ),
        ));
    }
    let (cw, ch) = info.camera_size;
    if (cw, ch) != (p.width as usize, p.height as usize) {
        return Err(at(
            "pipeline.width",
            format!(
                "the bundle's policy was trained on {cw}×{ch} camera images (its features and `K` \
                 refer to them); the pipeline has {}×{}",
                p.width, p.height
            ),
        ));
    }
    let (d, taps) = models::feature_shape();
    if (info.feature_dim, info.num_taps) != (d, taps.len()) {
        return Err(bad(format!(
            "{name}: its policy reads 3-D tokens {} wide at {} taps; the services' VGGT preset \
             gives {d} at {}",
            info.feature_dim,
            info.num_taps,
            taps.len()
        )));
    }
    let (pd, ad) = (r3dp_sim::PROPRIO_DIM as u32, r3dp_sim::ACTION_DIM as u32);
    if (p.proprio_dim, p.action_dim) != (pd, ad) {
        return Err(at(
            "pipeline.proprio_dim",
            format!(
                "the bundle's policy takes {pd} proprio and gives {ad} action values; the pipeline \
                 has {} and {}",
                p.proprio_dim, p.action_dim
            ),
        ));
    }
    if p.camera.source == Source::Sim && info.task.name() != p.camera.task {
        return Err(at(
            "pipeline.camera.task",
            format!(
                "the bundle's policy was trained on {}; the simulator runs {}",
                info.task, p.camera.task
            ),
        ));
    }
    if info.variant == Variant::R3dp && p.camera.source == Source::Sim {
        // TFPNet was chained once per policy inference in training, over observations 8 control
        // periods apart; `receding` would silently turn that into every period, so it is refused.
        // Fewer executed steps per chunk (`n_action_steps` 1–7) also chain it over closer
        // observations, off the training distribution, but as a stated choice — the key says what
        // it does, and 4 is measured (EVAL.md § Four action steps: better than 8, in process and
        // live). A replay publishes its frames as recorded.
        if p.execution != Execution::Chunk {
            return Err(at(
                "pipeline.execution",
                format!(
                    "the bundle's r3dp policy was trained on TFPNet features chained once per \
                     chunk of {} steps; \"{}\" would chain them every control step: use \
                     execution = \"chunk\"",
                    r3dp_models::policy::N_ACTION_STEPS,
                    p.execution.as_str()
                ),
            ));
        }
    }
    let teacher = beside(path, &info.features.teacher, "teacher VGGT")?;
    let tfpnet = match info.variant {
        Variant::R3dp => Some(beside(path, &info.features.tfpnet, "TFPNet")?),
        _ => None,
    };
    let b = Bundle {
        policy: path.clone(),
        info,
        teacher,
        tfpnet,
    };
    // The weights themselves: every tensor the description implies, with its shape.
    b.policy_net()?;
    Ok(Some(b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use r3dp_settings::Mode;

    /// The shipped bundle (policy, teacher and TFPNet in `checkpoints/`).
    fn shipped() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../checkpoints/policy-r3dp-pick-place.safetensors")
    }

    fn fitting() -> Pipeline {
        let mut p = Pipeline {
            execution: Execution::Chunk,
            ..Pipeline::default()
        };
        p.models.bundle = Some(shipped());
        p
    }

    fn key_of(p: &Pipeline) -> (String, String) {
        let e = check(p).unwrap_err();
        (e.key, e.message)
    }

    #[test]
    fn the_shipped_bundle_fits_the_chunk_pipeline_and_names_its_frozen_networks() {
        let b = check(&fitting()).unwrap().unwrap();
        assert_eq!(b.info.variant, Variant::R3dp);
        assert!(
            b.teacher.ends_with("teacher-vggt.safetensors"),
            "{:?}",
            b.teacher
        );
        assert!(b.tfpnet.as_ref().unwrap().ends_with("tfpnet.safetensors"));
        assert!(check(&Pipeline::default()).unwrap().is_none());
        // Lockstep and inline at τ > 1 run R3DP as well, and so does executing fewer of each
        // chunk's steps (re-observing sooner, TFPNet chained once per observation).
        for mode in [Mode::Lockstep, Mode::Inline] {
            let p = Pipeline { mode, ..fitting() };
            check(&p).unwrap();
        }
        for n_action_steps in [1, 4, 8] {
            let p = Pipeline {
                n_action_steps,
                ..fitting()
            };
            check(&p).unwrap();
        }
    }

    #[test]
    fn a_pipeline_the_policy_was_not_trained_for_is_refused_naming_the_key() {
        type Case = (&'static str, Box<dyn Fn(&mut Pipeline)>, &'static str);
        let cases: Vec<Case> = vec![
            (
                "pipeline.mode",
                Box::new(|p| p.mode = Mode::Naive),
                "the bundle's policy is r3dp",
            ),
            (
                "pipeline.mode",
                Box::new(|p| {
                    p.mode = Mode::Lockstep;
                    p.tau = 1
                }),
                "runs dp-vggt-mvff",
            ),
            (
                "pipeline.execution",
                Box::new(|p| p.execution = Execution::Receding),
                "chained once per chunk",
            ),
            ("pipeline.width", Box::new(|p| p.width = 210), "224×126"),
            (
                "pipeline.camera.task",
                Box::new(|p| p.camera.task = "handover".into()),
                "trained on pick-place",
            ),
        ];
        for (key, change, says) in cases {
            let mut p = fitting();
            change(&mut p);
            let (k, m) = key_of(&p);
            assert_eq!(k, key, "{m}");
            assert!(m.contains(says), "{key}: {m}");
        }
    }

    /// A truncated weights file, a foreign network's file, and a bundle whose teacher is missing.
    #[test]
    fn broken_or_foreign_bundles_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let src = shipped();
        let ck = src.parent().unwrap();
        let copy = |name: &str| {
            std::fs::copy(ck.join(name), dir.path().join(name)).unwrap();
        };
        // No teacher beside it.
        copy("policy-r3dp-pick-place.safetensors");
        copy("policy-r3dp-pick-place.json");
        let mut p = fitting();
        p.models.bundle = Some(dir.path().join("policy-r3dp-pick-place.safetensors"));
        let (k, m) = key_of(&p);
        assert_eq!(k, "pipeline.models.bundle");
        assert!(m.contains("expected beside it"), "{m}");
        // Truncated weights.
        copy("teacher-vggt.safetensors");
        copy("tfpnet.safetensors");
        check(&p).unwrap();
        let w = dir.path().join("policy-r3dp-pick-place.safetensors");
        let bytes = std::fs::read(&w).unwrap();
        std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
        let (k, m) = key_of(&p);
        assert_eq!(k, "pipeline.models.bundle");
        assert!(m.contains("policy-r3dp-pick-place"), "{m}");
        // TFPNet's weights named as the bundle.
        copy("tfpnet.json");
        p.models.bundle = Some(dir.path().join("tfpnet.safetensors"));
        let (k, m) = key_of(&p);
        assert_eq!(k, "pipeline.models.bundle");
        assert!(m.contains("not a policy"), "{m}");
    }
}
