//! The network: density σ(x) and view-dependent colour c(x, d) (the NeRF part), and the
//! potential ψ(p); each input through the sinusoidal encoding. The SE(3) potential is the
//! three-point sum φ(x, q) = Σ_k ψ(x + R(q) o_k) over the gripper points o_c, o_l, o_r, with
//! ∇_x φ = Σ_k ∇ψ(p_k) and the world-frame rotation-vector gradient ∇_r φ = Σ_k (R o_k) × ∇ψ(p_k)
//! (docs/method.md §2: no autodiff through quaternions). Position-only mode: φ = ψ(x).
//!
//! The centre point o_c is the palm, behind the TCP (see [`GripperPoints`]): with the paper's
//! centre at the TCP the three points are collinear and φ is exactly invariant under rotation
//! about the finger line, which the planner then never corrects (docs/method.md §2).
//!
//! Points are normalised as (p − centre) / scale before encoding; gradients are returned in world
//! units (the tangents carry the 1/scale).

use anyhow::{bail, Context, Result};
use autodiff::nn::{encode, encoding_dim, Mlp, ParamSet};
use autodiff::{Mat, Tape, Var};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Sinusoidal encoding levels L for positions.
    pub levels: usize,
    /// Encoding levels for view directions.
    pub dir_levels: usize,
    /// Density trunk: the width of its hidden layers.
    pub width: usize,
    /// Density trunk: its number of hidden layers.
    pub depth: usize,
    /// Feature size from the density trunk to the colour head.
    pub features: usize,
    /// The colour head's hidden width (one layer).
    pub colour_width: usize,
    /// ψ: the width of its hidden layers.
    pub psi_width: usize,
    /// ψ: its number of hidden layers.
    pub psi_depth: usize,
    /// The paper's earlier formulation: one point, no orientation.
    pub position_only: bool,
    /// Normalisation: points are mapped to (p − centre) / scale for σ and c. The centre is set
    /// from the grasp.
    pub centre: [f32; 3],
    /// Normalisation: the scale (m) of (p − centre) / scale for σ and c.
    pub scale: f32,
    /// ψ's own normalisation scale (m): larger means a smoother potential — the highest encoding
    /// frequency has wavelength psi_scale / 2^(L−1).
    pub psi_scale: f32,
    /// Where the centre gripper point sits.
    pub points: GripperPoints,
    /// The shape the goal-basin loss gives ψ near x* ([`BasinShape`]). Left out of
    /// `model.json` when `bowl` (a reader takes that as the default), so that every model file
    /// written before the field existed reads and hashes as it did.
    #[serde(skip_serializing_if = "BasinShape::is_bowl")]
    pub basin: BasinShape,
}

/// What ψ should look like near x* (the `basin` weight of the train and distill goal losses):
/// the direction of −∇ψ asked for at points drawn around x*.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BasinShape {
    /// An anisotropic bowl about x* ([`GraspBuffer::basin_stiffness`]): even about x*, so for
    /// any point set in a plane through the TCP (all three are) the half turn about the
    /// plane's normal, which maps each point to its opposite, leaves φ at x* unchanged, and a
    /// point set that a half turn permutes (`palm_and_tips`) has that second minimum too.
    #[default]
    Bowl,
    /// A well at each gripper point's place at the grasp, x* + R* o_k ([`GraspBuffer::wells`]):
    /// −∇ψ leads to the nearest well (softly: Gaussian weights of width [`WELL_WIDTH`] w). With
    /// a scalene point set only q* puts every point in a well.
    Wells,
}

impl BasinShape {
    pub fn is_bowl(&self) -> bool {
        *self == BasinShape::Bowl
    }
}

/// The width σ of each [`BasinShape::Wells`] well, in grasp widths.
pub const WELL_WIDTH: f32 = 0.25;

impl ModelConfig {
    /// Ranges serde cannot check: every field, the first one out of range named.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [("levels", self.levels), ("dir_levels", self.dir_levels)] {
            if v > 12 {
                bail!("{name} must be at most 12, got {v}");
            }
        }
        let sizes = [
            ("width", self.width),
            ("depth", self.depth),
            ("features", self.features),
            ("colour_width", self.colour_width),
            ("psi_width", self.psi_width),
            ("psi_depth", self.psi_depth),
        ];
        for (name, v) in sizes {
            if v == 0 {
                bail!("{name} must be at least 1, got 0");
            }
        }
        for (name, v) in [("scale", self.scale), ("psi_scale", self.psi_scale)] {
            if !(v.is_finite() && v > 0.0) {
                bail!("{name} must be finite and positive, got {v}");
            }
        }
        if !self.centre.iter().all(|c| c.is_finite()) {
            bail!("centre must be finite, got {:?}", self.centre);
        }
        Ok(())
    }
}

/// The three gripper points of the model. The finger tips are the grasp's o_l, o_r; what differs
/// is the centre point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GripperPoints {
    /// The palm, 0.6 w behind the TCP along the approach axis, and the two finger tips: a
    /// triangle moved along the approach axis so that its centroid is the TCP (the tips 0.2 w
    /// ahead of it, the palm 0.4 w behind). Every rotation moves some point, so φ sees all three
    /// rotation axes; and with the centroid at the TCP a potential that slopes the same way under
    /// all three points exerts no torque (a centroid off the TCP is swung downhill, which turns
    /// the gripper round far from the goal). At 0.6 w the goal basin ([`GraspBuffer::basin_stiffness`])
    /// is about as stiff about tool x as about y (1.2 : 1) and 4× stiffer about z; at 0.5 w y was
    /// a ninth of z, and the trained fields stopped 7.8° off about y.
    PalmAndTips,
    /// A scalene triangle: the palm 0.48 w behind the tips' line and 0.14 w along it towards
    /// o_l, so that palm, o_l and o_r make a 3-4-5 right triangle (palm–o_l 0.6 w, palm–o_r
    /// 0.8 w, o_l–o_r w), centred on the TCP as `palm_and_tips` is. `palm_and_tips` is symmetric
    /// under a half turn about the approach axis (the tips swap, the palm stays), so every field
    /// has an exact second minimum at q*·R_z(π); no rotation maps a scalene triangle onto
    /// itself, so no field need have one (docs/method.md §2).
    Scalene,
    /// The paper's centre at the TCP, o_c = 0: on the line of the finger tips, so rotation about
    /// tool y is invisible to φ. Kept as a named ablation row; the train stage warns.
    TcpAndTips,
}

/// How far the palm point sits behind the finger tips' line, in grasp widths.
pub const PALM_BEHIND_TIPS: f32 = 0.6;

/// The `scalene` palm: behind the tips' line and along it towards o_l, in grasp widths.
pub const SCALENE_PALM: (f32, f32) = (0.48, 0.14);

impl GripperPoints {
    /// The model's points (centre, left, right; tool frame, m) for finger tips `o_l`, `o_r`.
    pub fn offsets(self, o_l: [f32; 3], o_r: [f32; 3]) -> [[f32; 3]; 3] {
        match self {
            GripperPoints::TcpAndTips => [[0.0; 3], o_l, o_r],
            GripperPoints::PalmAndTips => {
                centred([[0.0, 0.0, -PALM_BEHIND_TIPS * width(o_l, o_r)], o_l, o_r])
            }
            GripperPoints::Scalene => {
                let w = width(o_l, o_r);
                let (behind, aside) = SCALENE_PALM;
                // Along the tips' line towards o_l (the tool's y for the grasp files' tips).
                let along: [f32; 3] = std::array::from_fn(|j| (o_l[j] - o_r[j]) / w.max(1e-12));
                let mid: [f32; 3] = std::array::from_fn(|j| 0.5 * (o_l[j] + o_r[j]));
                let palm = std::array::from_fn(|j| {
                    mid[j] + aside * w * along[j] - if j == 2 { behind * w } else { 0.0 }
                });
                centred([palm, o_l, o_r])
            }
        }
    }
}

/// The distance between the finger tips.
fn width(o_l: [f32; 3], o_r: [f32; 3]) -> f32 {
    (0..3)
        .map(|j| (o_l[j] - o_r[j]).powi(2))
        .sum::<f32>()
        .sqrt()
}

/// The points moved so that their centroid is the TCP.
fn centred(pts: [[f32; 3]; 3]) -> [[f32; 3]; 3] {
    let centroid: [f32; 3] = std::array::from_fn(|j| pts.iter().map(|p| p[j]).sum::<f32>() / 3.0);
    pts.map(|p| std::array::from_fn(|j| p[j] - centroid[j]))
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            levels: 6,
            dir_levels: 2,
            width: 64,
            depth: 4,
            features: 16,
            colour_width: 32,
            psi_width: 64,
            psi_depth: 4,
            position_only: false,
            centre: [0.0; 3],
            scale: 0.5,
            psi_scale: 1.5,
            points: GripperPoints::PalmAndTips,
            basin: BasinShape::Bowl,
        }
    }
}

/// The grasp as the model's fixed buffer.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct GraspBuffer {
    pub x: [f32; 3],
    /// q* as a rotation matrix, row-major.
    pub rot: [[f32; 3]; 3],
    /// The model's gripper points in the tool frame (m): centre, left, right (see
    /// [`GripperPoints`]; with `palm_and_tips` these are the grasp's tips moved by 0.2 w along the
    /// approach axis, not the grasp file's o_l, o_r).
    pub o_c: [f32; 3],
    pub o_l: [f32; 3],
    pub o_r: [f32; 3],
}

/// Why a collinear point set cannot plan orientation.
pub fn collinear_message(g: &GraspBuffer, axis: [f32; 3]) -> String {
    format!(
        "the gripper points o_c {:?}, o_l {:?}, o_r {:?} are collinear: φ cannot see a rotation \
         about the tool axis {axis:?}, so plans keep any start tilt about it",
        g.o_c, g.o_l, g.o_r
    )
}

impl GraspBuffer {
    /// The three gripper offsets, centre first.
    pub fn offsets(&self) -> [[f32; 3]; 3] {
        [self.o_c, self.o_l, self.o_r]
    }

    /// The half turns about a tool axis (tool-frame matrices, x then y then z) that map the
    /// offsets onto themselves as a set: under each, φ is the same at q* and q*·H everywhere.
    /// `palm_and_tips`: the half turn about z; `scalene`: none.
    pub fn half_turn_twins(&self) -> Vec<nalgebra::Matrix3<f64>> {
        let pts = self.offsets();
        let scale = pts
            .iter()
            .flatten()
            .fold(0f32, |m, v| m.max(v.abs()))
            .max(1e-6);
        (0..3)
            .filter(|&axis| {
                let turned = |p: &[f32; 3]| -> [f32; 3] {
                    std::array::from_fn(|j| if j == axis { p[j] } else { -p[j] })
                };
                pts.iter().all(|p| {
                    let q = turned(p);
                    pts.iter()
                        .any(|o| (0..3).all(|j| (o[j] - q[j]).abs() <= 1e-5 * scale))
                })
            })
            .map(|axis| {
                nalgebra::Matrix3::from_fn(|i, j| match (i == j, i == axis) {
                    (false, _) => 0.0,
                    (true, true) => 1.0,
                    (true, false) => -1.0,
                })
            })
            .collect()
    }

    /// The stiffness A of the goal basin ψ(p) ≈ (p − x*)ᵀ A (p − x*) (world frame, largest
    /// eigenvalue 1) under which Σ_k ψ(x + R o_k) has its minimum at q* and no other local one
    /// but the point set's symmetries: A = R* (tr(M) I − M + 0.1 tr(M) I) R*ᵀ with M = Σ_k o_k o_kᵀ.
    /// On the orientations, Σ_k o_kᵀ Rᵀ A R o_k = tr(Rᵀ A R M), a Brockett function whose local
    /// minima are all global when the eigenvalues are distinct; A's order is M's reversed, so the
    /// point set's long axis lies along the basin's shallow one (docs/method.md §2).
    pub fn basin_stiffness(&self) -> [[f32; 3]; 3] {
        let pts = self.offsets();
        let m: [[f32; 3]; 3] =
            std::array::from_fn(|i| std::array::from_fn(|j| pts.iter().map(|p| p[i] * p[j]).sum()));
        let tr = m[0][0] + m[1][1] + m[2][2];
        let a_tool: [[f32; 3]; 3] = std::array::from_fn(|i| {
            std::array::from_fn(|j| if i == j { 1.1 * tr - m[i][j] } else { -m[i][j] })
        });
        // R* A_tool R*ᵀ; its largest eigenvalue is at most 1.1 tr (A_tool ⪯ 1.1 tr I).
        let r = &self.rot;
        std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                let mut v = 0.0;
                for a in 0..3 {
                    for b in 0..3 {
                        v += r[i][a] * a_tool[a][b] * r[j][b];
                    }
                }
                v / (1.1 * tr).max(1e-12)
            })
        })
    }

    /// The gripper points' places at the grasp, x* + R* o_k (world frame), and the wells' width
    /// σ ([`WELL_WIDTH`] of the tips' distance).
    pub fn wells(&self) -> ([[f32; 3]; 3], f32) {
        let places = self
            .offsets()
            .map(|o| std::array::from_fn(|j| self.x[j] + rot_apply(&self.rot, &o)[j]));
        (places, WELL_WIDTH * width(self.o_l, self.o_r))
    }

    /// The directions −∇ψ should take at the points `ps` under `shape` (unit length; zero
    /// where undefined). The bowl's stiffness and the wells' places are worked out once.
    pub fn basin_directions(&self, shape: BasinShape, ps: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let unit = |v: [f32; 3]| {
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            if n > 1e-12 {
                v.map(|x| x / n)
            } else {
                [0.0; 3]
            }
        };
        match shape {
            BasinShape::Bowl => {
                let a = self.basin_stiffness();
                ps.iter()
                    .map(|p| {
                        let d: [f32; 3] = std::array::from_fn(|j| p[j] - self.x[j]);
                        unit(std::array::from_fn(|i| {
                            (0..3).map(|j| a[i][j] * d[j]).sum()
                        }))
                    })
                    .collect()
            }
            BasinShape::Wells => {
                // ∇ of −Σ_k exp(−|p − t_k|² / 2σ²), the weights taken relative to the nearest
                // well's so that far from every well the direction is still the nearest's.
                let (places, sigma) = self.wells();
                ps.iter()
                    .map(|p| {
                        let d2 = places.map(|t| (0..3).map(|j| (p[j] - t[j]).powi(2)).sum::<f32>());
                        let nearest = d2.iter().copied().fold(f32::INFINITY, f32::min);
                        let mut v = [0.0f32; 3];
                        for (t, d2) in places.iter().zip(d2) {
                            let wk = (-(d2 - nearest) / (2.0 * sigma * sigma)).exp();
                            for j in 0..3 {
                                v[j] += wk * (p[j] - t[j]);
                            }
                        }
                        unit(v)
                    })
                    .collect()
            }
        }
    }

    /// The tool-frame axis about which φ is blind when the three points lie on one line (within
    /// 1 mm of it), as a unit vector; None when they span a plane.
    pub fn blind_axis(&self) -> Option<[f32; 3]> {
        let [c, l, r] = self
            .offsets()
            .map(|o| nalgebra::Vector3::from(o.map(f64::from)));
        let longest = [l - c, r - c, l - r]
            .into_iter()
            .reduce(|best, e| if e.norm() > best.norm() { e } else { best })
            .expect("three edges");
        // The distance of the third point from the line through the other two.
        let off_line = (l - c).cross(&(r - c)).norm() / longest.norm().max(1e-12);
        let dir = longest / longest.norm().max(1e-12);
        (off_line < 1e-3).then(|| [dir.x as f32, dir.y as f32, dir.z as f32])
    }
}

#[derive(Clone)]
pub struct Model {
    pub cfg: ModelConfig,
    pub ps: ParamSet,
    density: Mlp,
    colour: Mlp,
    psi: Mlp,
    pub grasp: GraspBuffer,
}

pub fn rot_apply(r: &[[f32; 3]; 3], v: &[f32; 3]) -> [f32; 3] {
    std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

/// Results of the SE(3) potential on a batch of poses (tape values).
pub struct Se3Eval {
    pub phi: Var,
    /// ∇_x φ, one n×1 column per axis.
    pub gx: [Var; 3],
    /// ∇_r φ (world rotation vector), one n×1 column per axis.
    pub gr: [Var; 3],
}

impl Model {
    pub fn new(cfg: ModelConfig, grasp: GraspBuffer, seed: u64) -> Result<Model> {
        cfg.validate().context("model config")?;
        // The paper's collinear set is allowed only by name (its stage warns); any other
        // collinear set is a mistake.
        if let (false, GripperPoints::PalmAndTips | GripperPoints::Scalene, Some(axis)) =
            (cfg.position_only, cfg.points, grasp.blind_axis())
        {
            bail!("model: {}", collinear_message(&grasp, axis));
        }
        let mut ps = ParamSet::default();
        let e = encoding_dim(cfg.levels);
        let ed = encoding_dim(cfg.dir_levels);
        let mut sizes = vec![e];
        sizes.extend(std::iter::repeat_n(cfg.width, cfg.depth));
        sizes.push(1 + cfg.features);
        let density = Mlp::new(&mut ps, "density", &sizes, seed);
        let colour = Mlp::new(
            &mut ps,
            "colour",
            &[cfg.features + ed, cfg.colour_width, 3],
            seed.wrapping_add(1),
        );
        let mut psizes = vec![e];
        psizes.extend(std::iter::repeat_n(cfg.psi_width, cfg.psi_depth));
        psizes.push(1);
        let psi = Mlp::new(&mut ps, "psi", &psizes, seed.wrapping_add(2));
        Ok(Model {
            cfg,
            ps,
            density,
            colour,
            psi,
            grasp,
        })
    }

    /// Tensor names and shapes of the model (safetensors layout: `density.L.weight` (in × out),
    /// `density.L.bias` (1 × out), likewise `colour.*` and `psi.*`).
    pub fn tensor_names(&self) -> &[String] {
        &self.ps.names
    }

    fn normalise(&self, p: &Mat) -> Mat {
        self.normalise_with(p, self.cfg.scale)
    }

    fn normalise_with(&self, p: &Mat, s: f32) -> Mat {
        let c = self.cfg.centre;
        let mut out = p.clone();
        for row in out.d.chunks_mut(3) {
            for j in 0..3 {
                row[j] = (row[j] - c[j]) / s;
            }
        }
        out
    }

    /// σ (n×1, ≥ 0) and rgb (n×3, in (0, 1)) at world points `pts` seen along unit `dirs`.
    pub fn density_colour(&self, t: &mut Tape, vars: &[Var], pts: &Mat, dirs: &Mat) -> (Var, Var) {
        let (g, _) = encode(&self.normalise(pts), self.cfg.levels);
        let x = t.leaf(g);
        let out = self.density.forward(t, vars, x);
        let raw = t.col_slice(out, 0, 1);
        let sigma = t.softplus(raw);
        let feat = t.col_slice(out, 1, self.cfg.features);
        let (gd, _) = encode(dirs, self.cfg.dir_levels);
        let dv = t.leaf(gd);
        let inp = t.concat_cols(&[feat, dv]);
        let c = self.colour.forward(t, vars, inp);
        let rgb = t.sigmoid(c);
        (sigma, rgb)
    }

    /// ψ (n×1) and its world gradient (three n×1 columns) at world points.
    pub fn psi_grad(&self, t: &mut Tape, vars: &[Var], pts: &Mat) -> (Var, [Var; 3]) {
        let (g, dg) = encode(
            &self.normalise_with(pts, self.cfg.psi_scale),
            self.cfg.levels,
        );
        let inv = 1.0 / self.cfg.psi_scale;
        let x = t.leaf(g);
        let dx: Vec<Var> = dg
            .into_iter()
            .map(|mut d| {
                for v in d.d.iter_mut() {
                    *v *= inv;
                }
                t.leaf(d)
            })
            .collect();
        let (psi, grads) = self.psi.value_and_tangents(t, vars, x, &dx);
        (psi, [grads[0], grads[1], grads[2]])
    }

    /// ψ alone (no tangents): cheaper, for values.
    pub fn psi(&self, t: &mut Tape, vars: &[Var], pts: &Mat) -> Var {
        let (g, _) = encode(
            &self.normalise_with(pts, self.cfg.psi_scale),
            self.cfg.levels,
        );
        let x = t.leaf(g);
        self.psi.forward(t, vars, x)
    }

    /// The SE(3) potential at poses (positions `xs`, rotation matrices `rots`).
    pub fn se3(
        &self,
        t: &mut Tape,
        vars: &[Var],
        xs: &[[f32; 3]],
        rots: &[[[f32; 3]; 3]],
    ) -> Se3Eval {
        let n = xs.len();
        if self.cfg.position_only {
            let pts = Mat::from_vec(n, 3, xs.iter().flatten().copied().collect());
            let (phi, gx) = self.psi_grad(t, vars, &pts);
            let zero = t.leaf(Mat::zeros(n, 1));
            return Se3Eval {
                phi,
                gx,
                gr: [zero, zero, zero],
            };
        }
        let mut d = Vec::with_capacity(9 * n);
        let arms: Vec<Vec<[f32; 3]>> = self
            .grasp
            .offsets()
            .iter()
            .map(|o| rots.iter().map(|r| rot_apply(r, o)).collect())
            .collect();
        for a in &arms {
            for (x, ak) in xs.iter().zip(a) {
                d.extend([x[0] + ak[0], x[1] + ak[1], x[2] + ak[2]]);
            }
        }
        let pts = Mat::from_vec(3 * n, 3, d);
        let (psi, g) = self.psi_grad(t, vars, &pts);
        let rows = |k: usize| -> Vec<usize> { (k * n..(k + 1) * n).collect() };
        let part = |t: &mut Tape, v: Var, k: usize| t.gather_rows(v, &rows(k));
        let mut phi = part(t, psi, 0);
        for k in 1..3 {
            let pk = part(t, psi, k);
            phi = t.add(phi, pk);
        }
        let gk: Vec<[Var; 3]> = (0..3)
            .map(|k| [part(t, g[0], k), part(t, g[1], k), part(t, g[2], k)])
            .collect();
        let gx: [Var; 3] = std::array::from_fn(|j| {
            let s = t.add(gk[0][j], gk[1][j]);
            t.add(s, gk[2][j])
        });
        // ∇_r φ = Σ_k a_k × g_k, a_k = R o_k (a point at the TCP contributes nothing).
        let mut gr: Option<[Var; 3]> = None;
        for (arm, gkk) in arms.iter().zip(&gk) {
            if arm.iter().all(|a| *a == [0.0; 3]) {
                continue;
            }
            let col = |t: &mut Tape, j: usize| {
                t.leaf(Mat::from_vec(n, 1, arm.iter().map(|a| a[j]).collect()))
            };
            let (ax, ay, az) = (col(t, 0), col(t, 1), col(t, 2));
            let cross = |t: &mut Tape, a1: Var, g2: Var, a2: Var, g1: Var| {
                let p = t.mul(a1, g2);
                let q = t.mul(a2, g1);
                t.sub(p, q)
            };
            let c = [
                cross(t, ay, gkk[2], az, gkk[1]),
                cross(t, az, gkk[0], ax, gkk[2]),
                cross(t, ax, gkk[1], ay, gkk[0]),
            ];
            gr = Some(match gr {
                None => c,
                Some(prev) => std::array::from_fn(|j| t.add(prev[j], c[j])),
            });
        }
        let gr = gr.unwrap_or_else(|| {
            let zero = t.leaf(Mat::zeros(n, 1));
            [zero, zero, zero]
        });
        Se3Eval { phi, gx, gr }
    }

    /// Saves the weights as safetensors (f32, the shapes above) plus the config and grasp in a
    /// JSON sidecar written by the caller.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        params_to_safetensors(&self.ps)
    }

    /// Loads weights saved by [`Model::to_safetensors`] into a model built with the same config.
    pub fn load_safetensors(&mut self, bytes: &[u8], what: &str) -> Result<()> {
        load_params(&mut self.ps, bytes, what)
    }
}

/// A parameter set as safetensors: one F32 tensor per parameter, [rows, cols], by name.
pub fn params_to_safetensors(ps: &ParamSet) -> Result<Vec<u8>> {
    let bytes: Vec<Vec<u8>> = ps
        .mats
        .iter()
        .map(|m| m.d.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = ps
        .names
        .iter()
        .zip(&ps.mats)
        .zip(&bytes)
        .map(|((n, m), b)| {
            Ok((
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![m.r, m.c], b)?,
            ))
        })
        .collect::<Result<_, safetensors::SafeTensorError>>()?;
    Ok(safetensors::tensor::serialize(views, None)?)
}

/// Fills every parameter of `ps` from safetensors bytes (names and shapes must match; values
/// must be finite). `what` names the file in errors.
pub fn load_params(ps: &mut ParamSet, bytes: &[u8], what: &str) -> Result<()> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .with_context(|| format!("{what}: not a safetensors file"))?;
    for (name, m) in ps.names.iter().zip(ps.mats.iter_mut()) {
        let tv = st
            .tensor(name)
            .with_context(|| format!("{what}: tensor `{name}` missing"))?;
        if tv.dtype() != safetensors::Dtype::F32 || tv.shape() != [m.r, m.c] {
            bail!(
                "{what}: tensor `{name}` is {:?} {:?}, expected F32 [{}, {}]",
                tv.dtype(),
                tv.shape(),
                m.r,
                m.c
            );
        }
        let d: Vec<f32> = tv
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(i) = d.iter().position(|x| !x.is_finite()) {
            bail!("{what}: tensor `{name}` has a non-finite value at {i}");
        }
        m.d = d;
    }
    Ok(())
}
