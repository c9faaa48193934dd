//! `geom`: SE(3), cameras, ray-cast rendering, the signed EDT and 2D potentials, UR10
//! kinematics, scenes, grasps and start poses. It knows nothing of the runner or of training.
//!
//! Math types: nalgebra (f64) throughout; parry3d-f64 0.25 is chosen because it uses nalgebra
//! too, so there is no conversion layer (parry3d ≥ 0.26 would need one, in exactly one module).

// `!(x > 0.0)` is how the validators reject NaN along with non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::nonminimal_bool)]

pub mod arm;
pub mod arm_body;
pub mod audit;
pub mod camera;
pub mod capture;
pub mod checks;
pub mod draw;
pub mod edt;
pub mod execute;
pub mod fields;
pub mod grasp;
pub mod io;
pub mod render;
pub mod rng;
pub mod rrt;
pub mod rrt_joint;
pub mod scene;
pub mod ur10;
pub mod voxel;
