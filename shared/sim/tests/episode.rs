//! Record → read back is bit-exact for frames, calibration and metadata; bad files fail clearly.

use r3dp_sim::{Env, EnvConfig, Episode, Expert, Task, episode};

#[test]
fn an_episode_reads_back_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let config = EnvConfig::default();
    let path = dir.path().join("pp.mcap");
    let meta = episode::record(Task::PickPlace, 3, config, &path, || {}).unwrap();
    assert!(meta.success);
    let ep = Episode::read(&path).unwrap();
    assert_eq!(ep.meta, meta);
    assert_eq!(ep.frames.len() as u32, meta.steps + 1);
    assert_eq!(
        (ep.depth.len(), ep.ids.len()),
        (ep.frames.len(), ep.frames.len())
    );
    assert!(!meta.vary_light);

    // The same episode simulated again gives the same bytes, frame by frame.
    let mut env = Env::new(Task::PickPlace, 3, config).unwrap();
    let mut expert = Expert::new(Task::PickPlace, &env.world);
    for (i, (t, h, payload)) in ep.frames.iter().enumerate() {
        let (h2, p2) = env.frame(i as u64, *t);
        assert_eq!(
            bytemuck::bytes_of(h),
            bytemuck::bytes_of(&h2),
            "frame {i} header"
        );
        assert!(payload == &p2, "frame {i} payload");
        // Depth (0.1 mm) and the id mask are the renderer's.
        let views = env.render();
        let depth: Vec<u16> = views
            .iter()
            .flat_map(|v| v.depth.iter().map(|&d| episode::quantize_depth(d)))
            .collect();
        let ids: Vec<u8> = views.iter().flat_map(|v| v.ids.iter().copied()).collect();
        assert!(ep.depth[i] == depth, "frame {i} depth");
        assert!(ep.ids[i] == ids, "frame {i} ids");
        if i < ep.actions.len() {
            let a = expert.act(&env.world);
            assert_eq!(a, ep.actions[i], "action {i}");
            env.step(&a).unwrap();
        }
    }
    // Calibration channels agree with the frame headers.
    let rec = r3dp_recording::Recording::read(&path).unwrap();
    for (v, name) in meta.views.iter().enumerate() {
        let m = rec.on(&format!("/{name}/calibration")).next().unwrap();
        let j: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        let k: Vec<f64> = serde_json::from_value(j["K"].clone()).unwrap();
        assert_eq!(k, ep.frames[0].1.intrinsics[v].to_vec());
        assert_eq!(
            rec.channel(&format!("/{name}/calibration"))
                .unwrap()
                .schema_name,
            "foxglove.CameraCalibration"
        );
    }
}

#[test]
fn paper_resolution_records() {
    let dir = tempfile::tempdir().unwrap();
    let config = EnvConfig {
        width: 308,
        height: 168,
        ..Default::default()
    };
    let path = dir.path().join("h.mcap");
    let meta = episode::record(Task::StackBlocks, 1, config, &path, || {}).unwrap();
    let ep = Episode::read(&path).unwrap();
    assert_eq!((ep.frames[0].1.width, ep.frames[0].1.height), (308, 168));
    assert!(meta.success);
}

#[test]
fn truncated_or_foreign_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    episode::record(Task::PickPlace, 0, EnvConfig::default(), &path, || {}).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let e = Episode::read(&cut).unwrap_err().to_string();
    assert!(
        e.contains("cut.mcap") && e.contains("byte offset") && e.contains("truncated"),
        "{e}"
    );

    // A valid MCAP that is not an episode.
    let other = dir.path().join("other.mcap");
    let w = r3dp_recording::Writer::create(&other).unwrap();
    w.finish().unwrap();
    let e = Episode::read(&other).unwrap_err().to_string();
    assert!(
        e.contains("other.mcap") && e.contains("not an R3DP episode"),
        "{e}"
    );

    let e = Episode::read(&dir.path().join("missing.mcap"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.mcap"), "{e}");
}

#[test]
fn depth_quantisation_and_the_seeded_light() {
    assert_eq!(episode::quantize_depth(0.0), 0);
    assert_eq!(episode::quantize_depth(0.81234), 8123);
    assert_eq!(
        episode::quantize_depth(7.0),
        0,
        "beyond 6.5535 m is invalid, not clamped"
    );
    assert_eq!(episode::quantize_depth(f32::NAN), 0);
    let config = EnvConfig {
        width: 56,
        height: 28,
        vary_light: true,
        ..Default::default()
    };
    let a = Env::new(Task::PickPlace, 4, config).unwrap();
    let b = Env::new(Task::PickPlace, 4, config).unwrap();
    let c = Env::new(Task::PickPlace, 5, config).unwrap();
    let fixed = Env::new(
        Task::PickPlace,
        4,
        EnvConfig {
            vary_light: false,
            ..config
        },
    )
    .unwrap();
    assert_eq!(a.render(), b.render(), "the light is seeded");
    assert_ne!(a.renderer.light, c.renderer.light);
    assert_ne!(a.render()[0].rgb, fixed.render()[0].rgb);
    // Geometry does not depend on the light.
    assert_eq!(a.render()[0].depth, fixed.render()[0].depth);
    assert_eq!(a.world.block_pose(0), fixed.world.block_pose(0));
}
