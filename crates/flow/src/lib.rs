//! `flow`: a generic, content-addressed dataflow runner.
//!
//! It knows stages, params, files and hashes — nothing of robots, images or fields. A binary
//! registers its stages in a [`plan::Registry`], a `pipeline.ron` ([`spec`]) wires them into
//! studies, [`plan`] expands studies into a DAG of nodes, [`exec`] runs the nodes that are not
//! cached in the [`store`], and [`lock`] records every node's key and output hashes.
//!
//! Invariants: a node's key is a function of (stage, version, canonical params, input output
//! hashes) only; artifacts are immutable and named by content; publishing is atomic (blobs first,
//! then the record, each by rename), so a killed run leaves nothing half-written.

#[cfg(feature = "cli")]
pub mod bars;
#[cfg(feature = "cli")]
pub mod cli;
pub mod command;
pub mod exec;
pub mod host;
pub mod inspect;
pub mod key;
pub mod lock;
pub mod maintain;
pub mod nodelock;
pub mod outputs;
pub mod plan;
pub mod presets;
pub mod results;
pub mod slurm;
pub mod spec;
pub mod stage;
pub mod store;
pub mod timings;

pub use outputs::{file, files, optional, Output};
pub use plan::{Plan, Registry, Target};
pub use spec::Spec;
pub use stage::{InputFiles, Stage, StageCtx, TypedStage};
pub use store::Store;
