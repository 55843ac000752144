//! The frame header's `K` and `T_cw` are the cameras that drew the pixels: an object appears where its
//! 3-D position projects, at the depth the projection says, in both views.

use r3dp_sim::render::{Renderer, default_rig, ids};
use r3dp_sim::world::{BLOCK_HALF, Color, World};
use rapier3d::prelude::Vec3;

#[test]
fn objects_appear_where_k_and_t_cw_project_them() {
    for (width, height) in [(224, 126), (308, 168)] {
        for (i, (x, y)) in [(0.0, 0.0), (0.12, 0.2), (-0.1, -0.25), (0.2, -0.05)]
            .into_iter()
            .enumerate()
        {
            let mut w = World::new();
            // Park the grippers out of the way so the block is unoccluded.
            for g in &mut w.grippers {
                g.pos.z = 0.4;
                g.pos.x = -0.3;
            }
            let b = w.add_block(Color::Red, Vec3::new(x, y, BLOCK_HALF), 0.3 * i as f32);
            w.settle(0.3);
            let c = w.block_pose(b).translation;
            for cam in default_rig(width, height) {
                let view = Renderer::default().render(&w, &cam);
                let (mut su, mut sv, mut n) = (0.0, 0.0, 0.0);
                for (k, &id) in view.ids.iter().enumerate() {
                    if id == ids::BLOCK {
                        su += (k % width as usize) as f64 + 0.5;
                        sv += (k / width as usize) as f64 + 0.5;
                        n += 1.0;
                    }
                }
                assert!(n > 10.0, "{}: block barely visible ({n} px)", cam.name);
                let (uv, _) = cam.project([c.x as f64, c.y as f64, c.z as f64]).unwrap();
                let err = ((su / n - uv[0]).powi(2) + (sv / n - uv[1]).powi(2)).sqrt();
                assert!(
                    err < 1.5,
                    "{} at {width}×{height}, block at ({x}, {y}): silhouette centre is {err:.2} px from the projection",
                    cam.name
                );
                // The top face's centre: its pixel shows the block, and back-projecting that pixel's
                // centre through K⁻¹ and T_cw with the rendered depth lands on the top face's plane.
                let top = [c.x as f64, c.y as f64, (c.z + BLOCK_HALF) as f64];
                let (uv, _) = cam.project(top).unwrap();
                let (pu, pv) = (uv[0].floor(), uv[1].floor());
                let k = pv as usize * width as usize + pu as usize;
                assert_eq!(view.ids[k], ids::BLOCK, "{}: top centre pixel", cam.name);
                let ray =
                    cam.k.try_inverse().unwrap() * nalgebra::Vector3::new(pu + 0.5, pv + 0.5, 1.0);
                let pc = ray * f64::from(view.depth[k]);
                let pw =
                    cam.t_cw.try_inverse().unwrap() * nalgebra::Vector4::new(pc.x, pc.y, pc.z, 1.0);
                assert!(
                    (pw.z - top[2]).abs() < 5e-4 && (pw.x - top[0]).hypot(pw.y - top[1]) < 0.01,
                    "{}: pixel ({pu}, {pv}) back-projects to {:?}, top centre is {top:?}",
                    cam.name,
                    pw
                );
            }
        }
    }
}
