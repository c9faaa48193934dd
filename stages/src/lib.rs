//! npf's stages, one module per stage: each a thin adapter from input files to the libraries
//! (`geom`, `autodiff`) and back to output files. The registry is what the binary offers.

pub fn registry() -> flow::Registry {
    flow::Registry::new()
}
