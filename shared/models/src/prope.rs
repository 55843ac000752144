//! PRoPE — projective positional encoding for multi-view attention (Li et al., "Cameras as Relative
//! Positional Encoding", 2025), following the reference `prope/per_img_camera.py`
//! (`prope_dot_product_attention`).
//!
//! Per head of width `d` (a multiple of 8), each token of camera `c` at patch `(x, y)` gets the
//! block-diagonal transform `D = diag(I_{d/8} ⊗ P_c, RoPE_x(x), RoPE_y(y))` with
//! `P_c = lift(K̃_c) · T_cw,c` and `K̃` the intrinsics normalised by the image size. Queries get `Dᵀ`,
//! keys and values `D⁻¹`, the attention output `D`; so logits depend only on `P_i P_j⁻¹` (relative
//! camera geometry) and relative patch offsets, and values are carried into the query's camera frame.
//! RoPE uses integer patch indices, base 100, "split" pairing, x on the third quarter and y on the last.
//!
//! Everything is composed from differentiable candle ops (no fused RoPE kernel, whose gradient candle
//! drops). Camera matrices are built in f64 with analytic inverses, then cast.

use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use r3dp_nn::ops::attention;

/// RoPE frequency base of the reference implementation.
const FREQ_BASE: f64 = 100.0;

/// One camera: intrinsics `K` (3×3, pixels) and world-to-camera `T_cw` (4×4), row-major.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Intrinsics for the image size given to [`Cameras::new`].
    pub k: [[f64; 3]; 3],
    /// World-to-camera extrinsics (SE(3)).
    pub t_cw: [[f64; 4]; 4],
}

type M4 = [[f64; 4]; 4];

fn matmul4(a: &M4, b: &M4) -> M4 {
    let mut o = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            o[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    o
}

fn transpose4(a: &M4) -> M4 {
    let mut o = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            o[i][j] = a[j][i];
        }
    }
    o
}

impl Camera {
    /// `(P, P⁻¹)` with `P = lift(K̃)·T_cw`, `K̃` normalised by `width × height`.
    fn projective(&self, width: f64, height: f64) -> Result<(M4, M4)> {
        let (fx, fy) = (self.k[0][0] / width, self.k[1][1] / height);
        let (cx, cy) = (self.k[0][2] / width - 0.5, self.k[1][2] / height - 0.5);
        if !(fx > 0.0
            && fy > 0.0
            && fx.is_finite()
            && fy.is_finite()
            && cx.is_finite()
            && cy.is_finite())
        {
            return Err(Error::Config {
                model: "prope",
                field: "K",
                value: format!("{:?}", self.k),
                expected: "positive, finite focal lengths".into(),
            });
        }
        let lift_k = [
            [fx, 0.0, cx, 0.0],
            [0.0, fy, cy, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let lift_k_inv = [
            [1.0 / fx, 0.0, -cx / fx, 0.0],
            [0.0, 1.0 / fy, -cy / fy, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let t = &self.t_cw;
        let mut t_inv = [[0.0; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                t_inv[i][j] = t[j][i];
            }
            t_inv[i][3] = -(0..3).map(|j| t[j][i] * t[j][3]).sum::<f64>();
        }
        t_inv[3][3] = 1.0;
        let (p, p_inv) = (matmul4(&lift_k, t), matmul4(&t_inv, &lift_k_inv));
        // The matrices are used in f32: a camera far away or with a tiny focal length overflows.
        if ![p, p_inv]
            .iter()
            .flatten()
            .flatten()
            .all(|&x| (x as f32).is_finite())
        {
            return Err(Error::Config {
                model: "prope",
                field: "camera",
                value: format!("K {:?}, T_cw {:?}", self.k, self.t_cw),
                expected: "a camera whose projective matrices fit f32".into(),
            });
        }
        Ok((p, p_inv))
    }

    /// Whether PRoPE can use this camera for a `width × height` image: positive, finite focal
    /// lengths and projective matrices that fit f32 (what [`Cameras::new`] checks per view).
    pub fn check(&self, width: usize, height: usize) -> Result<()> {
        self.projective(width as f64, height as f64).map(|_| ())
    }
}

/// The per-view matrices of a batch, as tensors `(b, views, 4, 4)`: `Pᵀ` for queries, `P⁻¹` for
/// keys and values, `P` for the output.
#[derive(Debug, Clone)]
pub struct Cameras {
    p: Tensor,
    p_t: Tensor,
    p_inv: Tensor,
    views: usize,
}

impl Cameras {
    /// `cams[b][v]` for a `width × height` image (the resolution `K` refers to).
    pub fn new(
        cams: &[Vec<Camera>],
        width: usize,
        height: usize,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self> {
        let views = cams.first().map_or(0, Vec::len);
        if views == 0 || cams.iter().any(|c| c.len() != views) {
            return Err(Error::Config {
                model: "prope",
                field: "cameras",
                value: format!("{:?}", cams.iter().map(Vec::len).collect::<Vec<_>>()),
                expected: "the same non-zero number of views in every batch element".into(),
            });
        }
        let (mut p, mut p_t, mut p_inv) = (Vec::new(), Vec::new(), Vec::new());
        for cam in cams.iter().flatten() {
            let (m, mi) = cam.projective(width as f64, height as f64)?;
            p.extend(m.iter().flatten());
            p_t.extend(transpose4(&m).iter().flatten());
            p_inv.extend(mi.iter().flatten());
        }
        let shape = (cams.len(), views, 4, 4);
        let t = |v: Vec<f64>| -> Result<Tensor> {
            Ok(Tensor::from_vec(v, shape, dev)?.to_dtype(dtype)?)
        };
        Ok(Self {
            p: t(p)?,
            p_t: t(p_t)?,
            p_inv: t(p_inv)?,
            views,
        })
    }

    /// Views per batch element.
    pub fn views(&self) -> usize {
        self.views
    }
}

/// PRoPE attention for one patch grid; holds the RoPE tables.
#[derive(Debug, Clone)]
pub struct Prope {
    head_dim: usize,
    tokens_per_view: usize,
    /// cos/sin for x and y, each `(1, 1, tokens_per_view, head_dim / 8)`.
    rope: [Tensor; 4],
}

impl Prope {
    /// Tables for heads of `head_dim` over a `patches_x × patches_y` grid (row-major tokens:
    /// `index = y · patches_x + x`).
    pub fn new(
        head_dim: usize,
        patches_x: usize,
        patches_y: usize,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self> {
        if head_dim == 0 || !head_dim.is_multiple_of(8) {
            return Err(Error::Config {
                model: "prope",
                field: "head_dim",
                value: head_dim.to_string(),
                expected: "a positive multiple of 8 (4×4 projective tiles on half, RoPE pairs on the rest)".into(),
            });
        }
        let nf = head_dim / 8;
        let n = patches_x * patches_y;
        let freqs: Vec<f64> = (0..nf)
            .map(|f| FREQ_BASE.powf(-(f as f64) / nf as f64))
            .collect();
        let table = |pos: &dyn Fn(usize) -> usize, trig: fn(f64) -> f64| -> Result<Tensor> {
            let v: Vec<f64> = (0..n)
                .flat_map(|i| freqs.iter().map(move |&w| trig(pos(i) as f64 * w)))
                .collect();
            Ok(Tensor::from_vec(v, (1, 1, n, nf), dev)?.to_dtype(dtype)?)
        };
        let px = |i: usize| i % patches_x;
        let py = |i: usize| i / patches_x;
        Ok(Self {
            head_dim,
            tokens_per_view: n,
            rope: [
                table(&px, f64::cos)?,
                table(&px, f64::sin)?,
                table(&py, f64::cos)?,
                table(&py, f64::sin)?,
            ],
        })
    }

    /// `softmax(q′k′ᵀ/√d)v′` with the PRoPE transforms; `q`, `k`, `v` are `(b, heads, views·tokens, d)`,
    /// camera-major. Returns the same shape.
    pub fn attention(&self, q: &Tensor, k: &Tensor, v: &Tensor, cams: &Cameras) -> Result<Tensor> {
        let (b, _h, s, d) = q.dims4()?;
        if d != self.head_dim
            || s != cams.views * self.tokens_per_view
            || k.dims() != q.dims()
            || v.dims() != q.dims()
        {
            return Err(Error::Shape {
                model: "prope",
                input: "q/k/v",
                actual: q.dims().to_vec(),
                expected: format!(
                    "(b, heads, {} views × {} tokens, {}) for q, k and v alike",
                    cams.views, self.tokens_per_view, self.head_dim
                ),
            });
        }
        if cams.p.dim(0)? != b {
            return Err(Error::Shape {
                model: "prope",
                input: "cameras",
                actual: cams.p.dims().to_vec(),
                expected: format!("batch {b}"),
            });
        }
        let q = self.transform(q, &cams.p_t, cams.views, false)?;
        let k = self.transform(k, &cams.p_inv, cams.views, false)?;
        let v = self.transform(v, &cams.p_inv, cams.views, false)?;
        let o = attention(&q, &k, &v)?;
        self.transform(&o, &cams.p, cams.views, true)
    }

    /// The block-diagonal transform: projective matrix on the first half, RoPE on the quarters.
    fn transform(
        &self,
        x: &Tensor,
        m: &Tensor,
        views: usize,
        inverse_rope: bool,
    ) -> Result<Tensor> {
        let (b, h, s, d) = x.dims4()?;
        let n = s / views;
        let proj = x
            .narrow(3, 0, d / 2)?
            .contiguous()?
            .reshape((b * h * views, n * d / 8, 4))?;
        // Each 4-chunk c ← M·c, i.e. rows × Mᵀ, one (4×4) matrix per (batch, head, view).
        let mt = m
            .transpose(2, 3)?
            .unsqueeze(1)?
            .broadcast_as((b, h, views, 4, 4))?
            .contiguous()?
            .reshape((b * h * views, 4, 4))?;
        let proj = proj.matmul(&mt)?.reshape((b, h, s, d / 2))?;
        let rx = self.rope_apply(&x.narrow(3, d / 2, d / 4)?, 0, views, inverse_rope)?;
        let ry = self.rope_apply(&x.narrow(3, 3 * d / 4, d / 4)?, 2, views, inverse_rope)?;
        Ok(Tensor::cat(&[&proj, &rx, &ry], 3)?)
    }

    /// Split-pairing rotation `(u, w) ← (cos·u + sin·w, −sin·u + cos·w)` (or its inverse).
    fn rope_apply(&self, x: &Tensor, table: usize, views: usize, inverse: bool) -> Result<Tensor> {
        let half = x.dim(3)? / 2;
        let rep = |t: &Tensor| -> Result<Tensor> { Ok(Tensor::cat(&vec![t; views], 2)?) };
        let (cos, sin) = (rep(&self.rope[table])?, rep(&self.rope[table + 1])?);
        let u = x.narrow(3, 0, half)?;
        let w = x.narrow(3, half, half)?;
        let (uc, us, wc, ws) = (
            u.broadcast_mul(&cos)?,
            u.broadcast_mul(&sin)?,
            w.broadcast_mul(&cos)?,
            w.broadcast_mul(&sin)?,
        );
        let (a, c) = if inverse {
            ((uc - ws)?, (us + wc)?)
        } else {
            ((uc + ws)?, (wc - us)?)
        };
        Ok(Tensor::cat(&[&a, &c], 3)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture() -> std::collections::HashMap<String, Tensor> {
        let path = format!(
            "{}/../../tests/data/prope_reference.safetensors",
            env!("CARGO_MANIFEST_DIR")
        );
        candle_core::safetensors::load(&path, &Device::Cpu)
            .unwrap_or_else(|e| panic!("{path}: {e}"))
    }

    fn cams_of(viewmats: &Tensor, ks: &Tensor) -> Vec<Vec<Camera>> {
        let vm = viewmats
            .to_vec3::<f64>()
            .unwrap_or_else(|_| viewmats.squeeze(0).unwrap().to_vec3().unwrap());
        let k = ks.squeeze(0).unwrap().to_vec3::<f64>().unwrap();
        vec![
            (0..k.len())
                .map(|c| Camera {
                    k: core::array::from_fn(|i| core::array::from_fn(|j| k[c][i][j])),
                    t_cw: core::array::from_fn(|i| core::array::from_fn(|j| vm[c][i][j])),
                })
                .collect(),
        ]
    }

    fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    #[test]
    fn matches_the_reference_implementation() {
        let f = fixture();
        let cams = Cameras::new(
            &cams_of(&f["viewmats"].squeeze(0).unwrap(), &f["Ks"]),
            42,
            28,
            DType::F64,
            &Device::Cpu,
        )
        .unwrap();
        let p = Prope::new(16, 3, 2, DType::F64, &Device::Cpu).unwrap();
        let out = p.attention(&f["q"], &f["k"], &f["v"], &cams).unwrap();
        let err = max_abs(&out, &f["out"]);
        assert!(err < 1e-10, "{err}");
    }

    fn rand(seed: u64, shape: &[usize]) -> Tensor {
        r3dp_nn::gradcheck::randn_f64(seed, shape)
    }

    fn rig(shift: &M4) -> Vec<Vec<Camera>> {
        let base = |a: f64, tx: f64| -> M4 {
            let (s, c) = a.sin_cos();
            [
                [c, 0.0, s, tx],
                [0.0, 1.0, 0.0, 0.3],
                [-s, 0.0, c, 1.5],
                [0.0, 0.0, 0.0, 1.0],
            ]
        };
        let k = [[40.0, 0.0, 21.0], [0.0, 38.0, 14.0], [0.0, 0.0, 1.0]];
        vec![vec![
            Camera {
                k,
                t_cw: matmul4(&base(0.1, 0.2), shift),
            },
            Camera {
                k: [[44.0, 0.0, 20.0], [0.0, 41.0, 15.0], [0.0, 0.0, 1.0]],
                t_cw: matmul4(&base(-0.7, -0.4), shift),
            },
        ]]
    }

    #[test]
    fn invariant_to_one_rigid_change_of_world_frame() {
        let (q, k, v) = (
            rand(1, &[1, 2, 12, 16]),
            rand(2, &[1, 2, 12, 16]),
            rand(3, &[1, 2, 12, 16]),
        );
        let p = Prope::new(16, 3, 2, DType::F64, &Device::Cpu).unwrap();
        let id: M4 =
            core::array::from_fn(|i| core::array::from_fn(|j| f64::from(u8::from(i == j))));
        // G⁻¹ for a rotation about z by 0.9 rad and a translation: T_cw → T_cw · G⁻¹.
        let (s, c) = 0.9f64.sin_cos();
        let g_inv = [
            [c, -s, 0.0, 1.0],
            [s, c, 0.0, -2.0],
            [0.0, 0.0, 1.0, 0.5],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let a = p
            .attention(
                &q,
                &k,
                &v,
                &Cameras::new(&rig(&id), 42, 28, DType::F64, &Device::Cpu).unwrap(),
            )
            .unwrap();
        let b = p
            .attention(
                &q,
                &k,
                &v,
                &Cameras::new(&rig(&g_inv), 42, 28, DType::F64, &Device::Cpu).unwrap(),
            )
            .unwrap();
        assert!(max_abs(&a, &b) < 1e-9, "{}", max_abs(&a, &b));
    }

    /// Row `r` (of width `d`) of a flat buffer.
    fn row(x: &[f64], r: usize, d: usize) -> &[f64] {
        &x[r * d..(r + 1) * d]
    }

    /// The split pair `(u, w)` rotated by `delta` (counter-clockwise): `Rot(Δ)·(u, w)`.
    fn rot(delta: f64, u: f64, w: f64) -> (f64, f64) {
        let (s, c) = delta.sin_cos();
        (c * u - s * w, s * u + c * w)
    }

    /// RoPE-only attention written out from its definition, independently of [`Prope`], for
    /// `(b, heads, views · px·py, d)` f64 inputs. With `Rot(Δ)` rotating each split pair `(u_f, w_f)`
    /// of a RoPE quarter (x: the third quarter, y: the last) by `Δ = (pos_i − pos_j) · 100^(−f/(d/8))`
    /// (patch positions `x = t mod px`, `y = t div px` of token `t` of its view):
    /// `logit_ij = (q_i·k_j over the first half + Σ q_i·Rot(Δ_ij)k_j over the quarters) / √d`,
    /// `a = softmax_j(logit)`, `out_i = Σ_j a_ij v_j` on the first half and `Σ_j a_ij Rot(Δ_ij)v_j`
    /// on the quarters. Relative offsets only, as RoPE promises.
    fn rope_only_attention(q: &Tensor, k: &Tensor, v: &Tensor, px: usize, py: usize) -> Tensor {
        let (b, h, s, d) = q.dims4().unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let (q, k, v) = (flat(q), flat(k), flat(v));
        let (n, nf) = (px * py, d / 8);
        let pos = |i: usize| ((i % n % px) as f64, (i % n / px) as f64);
        let freq = |f: usize| 100f64.powf(-(f as f64) / nf as f64);
        let mut out = vec![0.0; b * h * s * d];
        for bh in 0..b * h {
            for i in 0..s {
                let qi = row(&q, bh * s + i, d);
                let (xi, yi) = pos(i);
                let quarters = |j: usize| {
                    let (xj, yj) = pos(j);
                    [(d / 2, xi - xj), (3 * d / 4, yi - yj)]
                };
                let logits: Vec<f64> = (0..s)
                    .map(|j| {
                        let kj = row(&k, bh * s + j, d);
                        let mut l: f64 = (0..d / 2).map(|c| qi[c] * kj[c]).sum();
                        for (at, delta) in quarters(j) {
                            for f in 0..nf {
                                let (u, w) = rot(delta * freq(f), kj[at + f], kj[at + nf + f]);
                                l += qi[at + f] * u + qi[at + nf + f] * w;
                            }
                        }
                        l / (d as f64).sqrt()
                    })
                    .collect();
                let top = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = logits.iter().map(|l| (l - top).exp()).collect();
                let z: f64 = e.iter().sum();
                let o = &mut out[(bh * s + i) * d..(bh * s + i + 1) * d];
                for (j, ej) in e.iter().enumerate() {
                    let a = ej / z;
                    let vj = row(&v, bh * s + j, d);
                    for (oc, vc) in o[..d / 2].iter_mut().zip(&vj[..d / 2]) {
                        *oc += a * vc;
                    }
                    for (at, delta) in quarters(j) {
                        for f in 0..nf {
                            let (u, w) = rot(delta * freq(f), vj[at + f], vj[at + nf + f]);
                            o[at + f] += a * u;
                            o[at + nf + f] += a * w;
                        }
                    }
                }
            }
        }
        Tensor::from_vec(out, (b, h, s, d), &Device::Cpu).unwrap()
    }

    #[test]
    fn identical_cameras_reduce_to_rope_only_attention() {
        let (q, k, v) = (
            rand(4, &[1, 2, 12, 16]),
            rand(5, &[1, 2, 12, 16]),
            rand(6, &[1, 2, 12, 16]),
        );
        let p = Prope::new(16, 3, 2, DType::F64, &Device::Cpu).unwrap();
        // A camera with a non-trivial P: with both views the same, P_i·P_j⁻¹ = I and the projective
        // half must drop out entirely.
        let id: M4 =
            core::array::from_fn(|i| core::array::from_fn(|j| f64::from(u8::from(i == j))));
        let cam = rig(&id)[0][0];
        let same = Cameras::new(&[vec![cam, cam]], 42, 28, DType::F64, &Device::Cpu).unwrap();
        let got = p.attention(&q, &k, &v, &same).unwrap();
        let want = rope_only_attention(&q, &k, &v, 3, 2);
        assert!(max_abs(&got, &want) < 1e-9, "{}", max_abs(&got, &want));
        // Not vacuous: two different cameras do not reduce to it.
        let two = Cameras::new(&rig(&id), 42, 28, DType::F64, &Device::Cpu).unwrap();
        let moved = p.attention(&q, &k, &v, &two).unwrap();
        assert!(max_abs(&moved, &want) > 1e-3, "{}", max_abs(&moved, &want));
    }

    #[test]
    fn head_dim_not_a_multiple_of_eight_is_a_clear_error() {
        let e = Prope::new(12, 3, 2, DType::F32, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("head_dim = 12") && e.contains("multiple of 8"),
            "{e}"
        );
    }

    #[test]
    fn gradients_match_finite_differences() {
        let vars: Vec<_> = (0..3)
            .map(|i| candle_core::Var::from_tensor(&rand(10 + i, &[1, 1, 12, 8])).unwrap())
            .collect();
        let p = Prope::new(8, 3, 2, DType::F64, &Device::Cpu).unwrap();
        let cams = Cameras::new(
            &rig(&core::array::from_fn(|i| {
                core::array::from_fn(|j| f64::from(u8::from(i == j)))
            })),
            42,
            28,
            DType::F64,
            &Device::Cpu,
        )
        .unwrap();
        let r = r3dp_nn::gradcheck::check(
            |t| {
                p.attention(&t[0], &t[1], &t[2], &cams)
                    .map_err(candle_core::Error::wrap)
            },
            &vars,
            24,
        )
        .unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }
}
