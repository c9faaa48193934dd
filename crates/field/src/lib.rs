//! `field`: the SE(3) neural potential field — the model ([`model`]), its image-supervised
//! training ([`train`]), the SE(3) goal losses both share ([`goal`]), the navigation-function
//! distillation ([`distill`]) with its orientation terms ([`orient`]), body term ([`body`]) and on-policy examples ([`rollout`]), the repulsive
//! clearance head ([`clearance`]), the planner's evaluator ([`eval`]), descent ([`plan`]) and its whole-arm form ([`arm_plan`]).
//! Built on `autodiff` (which knows nothing of fields) and `geom`.

// `!(x > 0.0)` rejects NaN along with non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::too_many_arguments)]

pub mod arm_plan;
pub mod body;
pub mod clearance;
pub mod distill;
pub mod eval;
pub mod goal;
pub mod model;
pub mod navfield;
pub mod orient;
pub mod plan;
pub mod rollout;
pub mod train;
