//! transforms.json of a capture folder: parsing never panics.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = geom::camera::parse_transforms(text, "fuzz/transforms.json");
    }
});
