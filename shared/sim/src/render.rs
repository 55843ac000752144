//! RGB-D cameras by ray casting the scene's boxes with parry (the same shapes rapier simulates).
//!
//! Pinhole model in OpenCV convention: `x` right, `y` down, `z` forward; pixel `(u, v)` covers
//! `[u, u+1) × [v, v+1)`, so its ray passes through `(u + ½, v + ½)`. Depth is the camera-frame `z` of
//! the first hit (0 where the ray meets nothing), so `K · (X_c / z)` of a hit point lands back on its
//! pixel. Shading is Lambertian under one directional light with hard shadows.

use crate::world::{Arm, BLOCK_HALF, PAD_HALF, TABLE_HALF, World};
use nalgebra::{Matrix3, Matrix4, Point3, Vector3};
use rapier3d::parry::query::{Ray, RayCast};
use rapier3d::parry::shape::Cuboid;
use rapier3d::prelude::{Pose, Vec3};

/// Object ids in the id buffer.
pub mod ids {
    pub const BACKGROUND: u8 = 0;
    pub const TABLE: u8 = 1;
    /// Pad `i` has id `PAD + i`.
    pub const PAD: u8 = 10;
    /// Block `i` has id `BLOCK + i`.
    pub const BLOCK: u8 = 20;
    /// Gripper parts: `GRIPPER + arm`.
    pub const GRIPPER: u8 = 30;
}

/// A calibrated pinhole camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// Intrinsics `K`.
    pub k: Matrix3<f64>,
    /// World-to-camera transform `T_cw` (OpenCV axes).
    pub t_cw: Matrix4<f64>,
}

impl Camera {
    /// A camera at `eye` looking at `target`, world `z` up, with horizontal field of view `hfov_deg`.
    pub fn look_at(
        name: &str,
        eye: [f64; 3],
        target: [f64; 3],
        hfov_deg: f64,
        width: u32,
        height: u32,
    ) -> Self {
        let eye = Point3::from(eye);
        let z = (Point3::from(target) - eye).normalize();
        let x = z.cross(&Vector3::z()).normalize();
        let y = z.cross(&x);
        let r_cw = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        let t = -(r_cw * eye.coords);
        let mut t_cw = Matrix4::identity();
        t_cw.fixed_view_mut::<3, 3>(0, 0).copy_from(&r_cw);
        t_cw.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        let f = f64::from(width) / 2.0 / (hfov_deg.to_radians() / 2.0).tan();
        let k = Matrix3::new(
            f,
            0.0,
            f64::from(width) / 2.0,
            0.0,
            f,
            f64::from(height) / 2.0,
            0.0,
            0.0,
            1.0,
        );
        Self {
            name: name.to_owned(),
            width,
            height,
            k,
            t_cw,
        }
    }

    /// Pixel coordinates (continuous) and depth of a world point; `None` behind the camera.
    pub fn project(&self, p_world: [f64; 3]) -> Option<([f64; 2], f64)> {
        let pc = self.t_cw * nalgebra::Vector4::new(p_world[0], p_world[1], p_world[2], 1.0);
        if pc.z <= 1e-6 {
            return None;
        }
        let uv = self.k * Vector3::new(pc.x / pc.z, pc.y / pc.z, 1.0);
        Some(([uv.x, uv.y], pc.z))
    }

    /// `K` row-major, as the frame header carries it.
    pub fn k_row_major(&self) -> [f64; 9] {
        core::array::from_fn(|i| self.k[(i / 3, i % 3)])
    }

    /// `T_cw` row-major, as the frame header carries it.
    pub fn t_cw_row_major(&self) -> [f64; 16] {
        core::array::from_fn(|i| self.t_cw[(i / 4, i % 4)])
    }
}

/// The two cameras of the rig: `head` (above and behind the robot, tilted down) and `front` (facing
/// the robot across the table).
pub fn default_rig(width: u32, height: u32) -> Vec<Camera> {
    vec![
        Camera::look_at(
            "head",
            [-0.42, 0.0, 0.55],
            [0.08, 0.0, 0.0],
            72.0,
            width,
            height,
        ),
        Camera::look_at(
            "front",
            [0.70, 0.0, 0.32],
            [-0.05, 0.0, 0.04],
            70.0,
            width,
            height,
        ),
    ]
}

/// One rendered view.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    pub width: u32,
    pub height: u32,
    /// Planar `[3, H, W]` RGB.
    pub rgb: Vec<u8>,
    /// `[H, W]` camera-frame depth, m; 0 = nothing hit.
    pub depth: Vec<f32>,
    /// `[H, W]` object ids (see [`ids`]).
    pub ids: Vec<u8>,
}

/// A box to draw.
#[derive(Debug, Clone)]
struct Prim {
    shape: Cuboid,
    pose: Pose,
    albedo: [f32; 3],
    id: u8,
    /// Bounding sphere, for cheap rejection of rays.
    radius: f32,
}

impl Prim {
    fn new(half: Vec3, pose: Pose, albedo: [f32; 3], id: u8) -> Self {
        Self {
            shape: Cuboid::new(half),
            pose,
            albedo,
            id,
            radius: half.length(),
        }
    }

    /// Whether the ray can hit the bounding sphere within `max_t`.
    #[inline]
    fn may_hit(&self, ray: &Ray, dd: f32, max_t: f32) -> bool {
        let v = self.pose.translation - ray.origin;
        let t = v.dot(ray.dir) / dd;
        let closest = v - ray.dir * t.clamp(0.0, max_t);
        closest.length_squared() <= self.radius * self.radius
    }
}

const TABLE_RGB: [f32; 3] = [0.62, 0.50, 0.38];
const GRIPPER_RGB: [[f32; 3]; 2] = [[0.80, 0.55, 0.25], [0.25, 0.60, 0.65]];
const BACKGROUND_RGB: [f32; 3] = [0.72, 0.76, 0.80];
const AMBIENT: f32 = 0.35;

/// Draws the world from each camera.
pub struct Renderer {
    /// Direction *towards* the light.
    pub light: Vec3,
    pub shadows: bool,
    /// Ambient share of the shading, in [0, 1].
    pub ambient: f32,
}

impl Default for Renderer {
    fn default() -> Self {
        Self {
            light: Vec3::new(0.35, 0.25, 1.0).normalize(),
            shadows: true,
            ambient: AMBIENT,
        }
    }
}

impl Renderer {
    /// The renderer of one episode: the fixed light, or with `vary_light` a light direction within
    /// about 40° of the zenith and an ambient level in [0.25, 0.5], both drawn from `seed` (a stream of
    /// its own, so the spawn is unchanged).
    pub fn for_episode(shadows: bool, vary_light: bool, seed: u64) -> Self {
        let mut r = Self {
            shadows,
            ..Self::default()
        };
        if vary_light {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x4c49_4748_5400_0000);
            let (x, y) = (
                rng.random_range(-0.8f32..0.8),
                rng.random_range(-0.8f32..0.8),
            );
            r.light = Vec3::new(x, y, 1.0).normalize();
            r.ambient = rng.random_range(0.25f32..0.5);
        }
        r
    }
}

impl Renderer {
    fn prims(world: &World) -> (Prim, Vec<Prim>) {
        let [hx, hy, hz] = TABLE_HALF;
        let table = Prim::new(
            Vec3::new(hx, hy, hz),
            Pose::from_translation(Vec3::new(0.0, 0.0, -hz)),
            TABLE_RGB,
            ids::TABLE,
        );
        let mut prims = Vec::new();
        for (i, p) in world.pads.iter().enumerate() {
            prims.push(Prim::new(
                Vec3::from(PAD_HALF),
                Pose::from_translation(p.center),
                p.color.rgb(),
                ids::PAD + i as u8,
            ));
        }
        for (i, b) in world.blocks.iter().enumerate() {
            prims.push(Prim::new(
                Vec3::splat(BLOCK_HALF),
                world.block_pose(i),
                b.color.rgb(),
                ids::BLOCK + i as u8,
            ));
        }
        for arm in Arm::BOTH {
            let g = &world.grippers[arm as usize];
            let pose = g.pose();
            let (rgb, id) = (GRIPPER_RGB[arm as usize], ids::GRIPPER + arm as u8);
            // Palm above the fingers, a wrist post above the palm, two fingers either side of the
            // grasp point along the gripper's local y.
            let parts = [
                (Vec3::new(0.012, 0.05, 0.008), Vec3::new(0.0, 0.0, 0.026)),
                (Vec3::new(0.008, 0.008, 0.04), Vec3::new(0.0, 0.0, 0.074)),
                (
                    Vec3::new(0.010, 0.004, 0.018),
                    Vec3::new(0.0, g.gap / 2.0 + 0.004, 0.0),
                ),
                (
                    Vec3::new(0.010, 0.004, 0.018),
                    Vec3::new(0.0, -(g.gap / 2.0 + 0.004), 0.0),
                ),
            ];
            for (half, offset) in parts {
                prims.push(Prim::new(
                    half,
                    pose * Pose::from_translation(offset),
                    rgb,
                    id,
                ));
            }
        }
        (table, prims)
    }

    /// Renders one view of `world` through `cam`.
    pub fn render(&self, world: &World, cam: &Camera) -> View {
        let (table, prims) = Self::prims(world);
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut view = View {
            width: cam.width,
            height: cam.height,
            rgb: vec![0; 3 * w * h],
            depth: vec![0.0; w * h],
            ids: vec![ids::BACKGROUND; w * h],
        };
        // Camera centre and camera-to-world rotation, f32 for the per-pixel work.
        let r_cw = cam.t_cw.fixed_view::<3, 3>(0, 0).into_owned();
        let t = cam.t_cw.fixed_view::<3, 1>(0, 3).into_owned();
        let c = -(r_cw.transpose() * t);
        let origin = Vec3::new(c.x as f32, c.y as f32, c.z as f32);
        let r_wc = r_cw.transpose();
        let col = |j: usize| {
            Vec3::new(
                r_wc[(0, j)] as f32,
                r_wc[(1, j)] as f32,
                r_wc[(2, j)] as f32,
            )
        };
        let (ex, ey, ez) = (col(0), col(1), col(2));
        let (fx, fy, cx, cy) = (cam.k[(0, 0)], cam.k[(1, 1)], cam.k[(0, 2)], cam.k[(1, 2)]);
        let plane = w * h;
        const FAR: f32 = 100.0;
        for v in 0..h {
            let yc = ((v as f64 + 0.5 - cy) / fy) as f32;
            for u in 0..w {
                let xc = ((u as f64 + 0.5 - cx) / fx) as f32;
                // Unnormalised: z = 1 in the camera frame, so the time of impact *is* the depth.
                let ray = Ray::new(origin, ex * xc + ey * yc + ez);
                let dd = ray.dir.length_squared();
                let mut best: Option<(f32, Vec3, &Prim)> = None;
                if let Some(hit) = table
                    .shape
                    .cast_ray_and_get_normal(&table.pose, &ray, FAR, true)
                {
                    best = Some((hit.time_of_impact, hit.normal, &table));
                }
                for p in &prims {
                    let max_t = best.map_or(FAR, |b| b.0);
                    if !p.may_hit(&ray, dd, max_t) {
                        continue;
                    }
                    if let Some(hit) = p.shape.cast_ray_and_get_normal(&p.pose, &ray, max_t, true)
                        && hit.time_of_impact < max_t
                    {
                        best = Some((hit.time_of_impact, hit.normal, p));
                    }
                }
                let i = v * w + u;
                let rgb = match best {
                    None => BACKGROUND_RGB,
                    Some((toi, normal, prim)) => {
                        view.depth[i] = toi;
                        view.ids[i] = prim.id;
                        let point = ray.point_at(toi);
                        let lambert = normal.dot(self.light).max(0.0);
                        let lit = if lambert > 0.0
                            && self.shadows
                            && self.in_shadow(point + normal * 1e-4, &prims, prim.id)
                        {
                            0.0
                        } else {
                            lambert
                        };
                        let s = self.ambient + (1.0 - self.ambient) * lit;
                        prim.albedo.map(|a| a * s)
                    }
                };
                for (ch, value) in rgb.iter().enumerate() {
                    view.rgb[ch * plane + i] = (value.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
                }
            }
        }
        view
    }

    fn in_shadow(&self, from: Vec3, prims: &[Prim], self_id: u8) -> bool {
        let ray = Ray::new(from, self.light);
        prims.iter().any(|p| {
            // A gripper's parts overlap each other; do not let them shadow their own faces.
            (p.id != self_id || p.id < ids::GRIPPER)
                && p.may_hit(&ray, 1.0, 10.0)
                && p.shape.intersects_ray(&p.pose, &ray, 10.0)
        })
    }
}

/// Writes a planar RGB view as an 8-bit PNG.
pub fn write_png(view: &View, path: &std::path::Path) -> Result<(), crate::Error> {
    let (w, h) = (view.width as usize, view.height as usize);
    let plane = w * h;
    let mut interleaved = vec![0u8; 3 * plane];
    for i in 0..plane {
        for c in 0..3 {
            interleaved[3 * i + c] = view.rgb[c * plane + i];
        }
    }
    crate::write_atomic(path, |file| {
        let mut enc = png::Encoder::new(file, view.width, view.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(std::io::Error::other)?;
        writer
            .write_image_data(&interleaved)
            .map_err(std::io::Error::other)?;
        writer.finish().map_err(std::io::Error::other)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::World;

    #[test]
    fn look_at_is_a_rigid_opencv_transform() {
        let cam = Camera::look_at("c", [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], 60.0, 100, 50);
        let r = cam.t_cw.fixed_view::<3, 3>(0, 0).into_owned();
        assert!((r * r.transpose() - Matrix3::identity()).norm() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        // The target projects to the principal point; world up maps to image up (−y).
        let (uv, z) = cam.project([0.0, 0.0, 0.0]).unwrap();
        assert!((uv[0] - 50.0).abs() < 1e-9 && (uv[1] - 25.0).abs() < 1e-9);
        assert!((z - 14f64.sqrt()).abs() < 1e-9);
        let (up, _) = cam.project([0.0, 0.0, 0.1]).unwrap();
        assert!(up[1] < 25.0);
    }

    #[test]
    fn depth_reprojects_to_the_hit_point() {
        let world = World::new();
        let cam = &default_rig(224, 126)[0];
        let view = Renderer::default().render(&world, cam);
        // Every table pixel's depth puts its point back on the table plane z = 0.
        let k_inv = cam.k.try_inverse().unwrap();
        let t_wc = cam.t_cw.try_inverse().unwrap();
        let mut checked = 0;
        for v in (0..126).step_by(7) {
            for u in (0..224).step_by(7) {
                let i = v * 224 + u;
                if view.ids[i] != ids::TABLE {
                    continue;
                }
                let ray = k_inv * Vector3::new(u as f64 + 0.5, v as f64 + 0.5, 1.0);
                let pc = ray * f64::from(view.depth[i]);
                let pw = t_wc * nalgebra::Vector4::new(pc.x, pc.y, pc.z, 1.0);
                // Top face or (for grazing pixels) the table's front edge.
                if pw.z.abs() < 1e-3 {
                    checked += 1;
                }
            }
        }
        assert!(
            checked > 100,
            "only {checked} table pixels reprojected onto the top"
        );
    }
}
