//! pipeline.ron: parsing and checking never panic; a bad file is an error.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = flow::Spec::parse(std::path::Path::new("fuzz/pipeline.ron"), text);
    }
});
