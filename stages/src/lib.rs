//! npf's stages, one module per stage: each a thin adapter from input files to the libraries
//! (`geom`, later `autodiff`) and back to output files. [`registry`] is what the binary offers.

pub mod artifacts;
pub mod audit;
pub mod checks;
pub mod common;
pub mod distill;
pub mod execute;
pub mod fidelity;
pub mod fields2d;
pub mod grasp;
pub mod hull;
pub mod import;
pub mod masks;
pub mod navfn;
mod once_per_run;
pub mod plan_arm;
pub mod plan_npf;
pub mod planning;
pub mod preview;
pub mod recon;
pub mod render;
pub mod rrt;
pub mod rrt_arm;
pub mod scene;
pub mod sheets;
pub mod starts;
pub mod train;

pub fn registry() -> flow::Registry {
    let mut r = flow::Registry::new();
    r.add(scene::SceneStage)
        .add(render::Render)
        .add(import::Import)
        .add(masks::Masks)
        .add(fields2d::Fields2d)
        .add(grasp::Grasp)
        .add(starts::Starts)
        .add(preview::Preview)
        .add(train::Train)
        .add(hull::Hull)
        .add(navfn::Navfn)
        .add(distill::Distill)
        .add(plan_npf::PlanNpf)
        .add(plan_arm::PlanArm)
        .add(execute::Execute)
        .add(audit::Audit)
        .add(fidelity::Fidelity)
        .add(rrt::GtGeometry)
        .add(rrt::PlanRrt)
        .add(rrt_arm::PlanRrtArm)
        .add(recon::Recon);
    r
}
